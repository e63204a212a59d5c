"""Object lists to tracks (REFERENCE §5).

- :mod:`~r3_ops.tracking.track`: ``TrackingConfig``, ``run`` (a TRACKS table from OBJECT_LISTS
  and EGO_STATES), ``track_scenario``, ``motion_model`` / ``motion_jacobian`` (the CTRA EKF).
- :mod:`~r3_ops.tracking.tracking_quality`: ``tracking_quality`` (CLEAR-MOT, IDF1, motion
  errors against ground truth), ``summarize_quality``, ``noisy_detections``,
  ``detector_and_reference_quality``.
"""
