"""dcc_core: the offline half of dcc-ros (grid world, DCC network, training, evaluation).

This package never imports ROS; the ROS nodes in ``dcc_ros`` are thin shells over it.
"""

__version__ = "0.1.0"
