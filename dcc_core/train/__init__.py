"""Training of the DCC policy: DAgger imitation, Q-learning fine-tuning, and the paper's Ape-X on Ray.

Modules: ``config`` (one dataclass per algorithm), ``replay`` (prioritized sequence replay, chunking,
n-step targets), ``common`` (collector, replayed-mask unroll, checkpoints, logs), ``imitation``,
``finetune``, ``apex``, ``export`` and ``cli`` (``dcc-train``).
"""
