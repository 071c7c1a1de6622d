"""Skill assessment: motion metrics, online feedback, task profiles and session history."""
