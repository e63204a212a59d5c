"""The assets, one module per chain."""
