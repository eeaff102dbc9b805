"""dcc_ros: the online half of dcc-ros, thin rclpy shells over dcc_core and a TorchScript policy file."""
