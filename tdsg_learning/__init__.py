"""tdsg_learning: offline TDSG learning library (PyTorch, NumPy, MuJoCo). Never imports rclpy."""

__version__ = "0.1.0"
