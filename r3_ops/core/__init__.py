"""Shared vocabulary: table schemas, category keys, additive table sums."""
