"""Point clouds to object lists, and how good they are (REFERENCE §4).

- :mod:`~r3_ops.perception.ground`: ``segment_ground`` (polar-grid ground removal).
- :mod:`~r3_ops.perception.clustering`: ``euclidean_clusters`` (exact voxel Euclidean
  clustering), ``cluster_hulls``, ``merge_hulls``, ``cluster_points``.
- :mod:`~r3_ops.perception.gjk`: ``gjk_distance`` / ``gjk_distances`` (convex hull distances).
- :mod:`~r3_ops.perception.boxfit`: ``fit_boxes`` (oriented boxes on hull points).
- :mod:`~r3_ops.perception.detect`: ``detect`` (an OBJECT_LISTS table from POINT_CLOUDS),
  ``detect_frame``, ``rig_config``, ``filter_vehicles``.
- :mod:`~r3_ops.perception.rigs`: ``Rig``, ``sensor_model`` (the sensor catalogue),
  ``load_rig``, ``log_rig`` (a log's ``/tf_static`` with the project's sensor models).
- :mod:`~r3_ops.perception.detection_quality`: ``detection_counts`` / ``summarize_quality``
  (precision, recall and errors per range bin against ground truth), ``count_frame``,
  ``bev_iou``, ``returns_in_boxes``, ``frame_bev_png``.
- :mod:`~r3_ops.perception.lidar_eval`: ``evaluate`` / ``evaluate_source`` (the detector on
  labelled real sweeps), ``summary``, ``format_summary``.
"""
