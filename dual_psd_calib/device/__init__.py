"""The real dual-PSD device: serial protocol, port lifecycle, spot decoding, a fake device. No ROS."""
