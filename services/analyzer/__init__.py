"""The analyzer: frame sources, calibration, fit loop, publisher."""
