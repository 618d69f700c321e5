"""The calibration report: figures (matplotlib, Agg) and the HTML page around them."""
