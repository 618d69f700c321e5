"""Bag and result file I/O."""
