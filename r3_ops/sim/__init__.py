"""The driving simulator (REFERENCE §4): writes raw MCAP logs with ground truth.

- :mod:`~r3_ops.sim.simulate`: ``simulate(preset, seed, out_dir)``, ``write_scenario``,
  ``simulate_dynamics``, ``SimulatorConfig`` (the log writer itself is
  :class:`r3_ops.logformat.writer.LogWriter`).
- :mod:`~r3_ops.sim.presets`: ``preset_scenarios`` (tiny, small, paper).
- :mod:`~r3_ops.sim.roads`, :mod:`~r3_ops.sim.traffic`, :mod:`~r3_ops.sim.behaviours`,
  :mod:`~r3_ops.sim.world`: road networks, IDM + MOBIL traffic, expert and abnormal egos.
- :mod:`~r3_ops.sim.scene`, :mod:`~r3_ops.sim.lidar`: scene geometry and ``cast_sweep``.
- :mod:`~r3_ops.sim.synthetic`: ``synthetic_traffic``, ``scene_from_world``,
  ``integrate_motion`` (scenes with exact truth, for tracker tests).
"""
