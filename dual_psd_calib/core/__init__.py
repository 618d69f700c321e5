"""Plain-Python numerical core: no ROS imports anywhere below this package."""
