"""Tracks to metric tables: features, models, scores, metrics and plots."""
