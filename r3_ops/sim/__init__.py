"""The driving simulator: scene geometry, LiDAR ray casting, roads, traffic and the MCAP writer."""
