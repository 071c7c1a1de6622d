"""The synthetic box trainer: a ground-truth renderer and its scenarios."""
