"""Every stage's frozen config dataclass, apart from the stage's code.

The definitions need the configs' values (code versions, ``r3_assets.stages.Stages``) but none of
the algorithms, so the configs live in these light modules (standard library and numpy only):
loading the definitions imports them and no stage module (no torch, numba, scikit-learn, scipy or
the simulator; docs/ARCHITECTURE.md, Start-up). Each stage module re-exports its config, so
``from r3_ops.tracking.track import TrackingConfig`` keeps working.

- :mod:`~r3_ops.config.sources`: ``IngestConfig``, ``ReleaseConfig``.
- :mod:`~r3_ops.config.perception`: ``GroundConfig``, ``ClusterConfig``, ``BoxFitConfig``,
  ``VehicleFilter``, ``DetectionConfig`` (``DEFAULT_DETECTION``), ``QualityConfig``.
- :mod:`~r3_ops.config.tracking`: ``TrackingConfig``, ``QualityConfig``, ``NoiseConfig``.
- :mod:`~r3_ops.config.learning`: ``FeatureConfig``, ``TrainingConfig``, ``PublishedConfig``
  (``PUBLISHED_FEATURES``).
- :mod:`~r3_ops.config.sim`: the simulator's ``SimulatorConfig``, ``RoadConfig``,
  ``TrafficConfig``, ``ExpertConfig``, ``NuisanceConfig``, ``EgoConfig``, ``LidarConfig``.
"""
