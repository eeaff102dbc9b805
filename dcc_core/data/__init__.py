"""What is read and written: random instances and curricula (``instances``), test sets in the published format
(``testsets``), MovingAI / nav2 maps (``maps``) and episode traces (``trace``).

Imports only :mod:`dcc_core.world`.
"""
