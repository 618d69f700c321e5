"""The ``dual-psd-calib`` command line tool."""
