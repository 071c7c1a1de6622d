"""Detection: colour thresholds, regions of interest and the band corners in one frame."""
