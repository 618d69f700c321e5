"""Joint zero-offset calibration with a laser pointer and a dual-PSD device.

The numerical core (``dual_psd_calib.core``) is plain numpy/scipy and never
imports rclpy; the ROS nodes (``dual_psd_calib.nodes``) are thin shells on it.
"""

__version__ = "0.1.0"
