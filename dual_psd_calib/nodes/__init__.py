"""rclpy nodes: thin shells around ``dual_psd_calib.core`` (parameters in, topics and services out)."""
