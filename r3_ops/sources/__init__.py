"""Where data enters: MCAP logs (streaming frame assembly) and the R3 light release
(REFERENCE §3, §4).

- :mod:`~r3_ops.sources.catalogue`: ``scan_logs`` (a folder's good, quarantined and
  still-being-written logs), ``read_log_file`` / ``read_log_summary`` (a log's scenario record
  without reading its messages), ``logs_fingerprint`` (a partition's data version).
- :mod:`~r3_ops.sources.ingest`: ``open_log`` / ``read_log`` (POINT_CLOUDS, EGO_STATES and
  GROUND_TRUTH from one streaming pass), ``FrameAssembler`` (sweeps, INS and truth into frames),
  ``FrameTree`` (``/tf_static``), ``decode_point_cloud2`` / ``decode_foxglove_point_cloud``,
  ``compensate_sweep`` (motion compensation), ``read_extrinsics``.
- :mod:`~r3_ops.sources.release`: ``open_release`` (the release archive or folder as EGO_STATES
  and TRACKS per scenario), ``release_fingerprint``.
"""
