"""Tracking: following each band over time, through crossings, thread wraps and exits."""
