"""The real dual-PSD device: serial protocol, port lifecycle, spot decoding, the serial spot source, a fake
device; what every spot source shares (sampling.py). No ROS."""
