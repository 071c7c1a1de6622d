"""Benchmarks: speed and accuracy measured on the synthetic box trainer (never timed tests)."""
