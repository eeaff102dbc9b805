"""Planners over the world: the expert (``expert``: PIBT, LaCAM, A*), the collision shields (``shield``, central;
``distributed_shield``, agents agreeing among themselves) and the planning teacher (``teacher``).

Imports only :mod:`dcc_core.world`; never the policy.
"""
