"""Sinks: where results go (trajectory CSV, overlay video, later the database and dashboard)."""
