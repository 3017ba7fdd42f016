"""iloco: real-time visual-inertial SLAM for LiDAR iPhones."""

__version__ = "0.1.0"
