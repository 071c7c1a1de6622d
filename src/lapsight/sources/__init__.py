"""Sources: where frames come from (the synthetic box trainer; camera, file and stream later)."""
