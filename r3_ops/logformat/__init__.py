"""The raw log format (REFERENCE §3).

- :mod:`~r3_ops.logformat.contract`: topics, message types, frames, ``POINT_DTYPE``: the one
  place the writer and the reader take their names from.
- :mod:`~r3_ops.logformat.rosmsg`: the project's ROS 2 message definitions (``definition``).
- :mod:`~r3_ops.logformat.writer`: ``LogWriter`` (MCAP, zstd chunks, CRCs, atomic),
  ``point_cloud2``, ``flatten_summary``.
"""
