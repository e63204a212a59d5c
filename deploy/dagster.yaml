# Local instance ($DAGSTER_HOME/dagster.yaml): SQLite storage in $DAGSTER_HOME.
telemetry:
  enabled: false
# Runs launched by the daemon or the UI: Dagster's default launcher plus a worker health check
# (r3_assets/runtime/launcher.py), so run monitoring ends a run whose worker was killed.
run_launcher:
  module: r3_assets.runtime.launcher
  class: LocalRunLauncher
concurrency:
  pools:
    # heavy steps (simulation, ingest, detection, training: pool "heavy") at most one per core
    default_limit: 2
  runs:
    max_concurrent_runs: 2
# The daemon (`dagster dev`, `dagster-daemon run`) watches runs: a run whose worker is gone
# (LocalRunLauncher's health check) is marked failed, a run stuck in STARTING or
# CANCELING is ended after the timeouts (Dagster's defaults, 180 s) and the concurrency slots a
# finished run still holds (its process killed mid-step) are freed after
# free_slots_after_run_end_seconds (Dagster's documented example is 300 s; no run of this project
# needs its slots once ended, one minute leaves its last events time to land). Runs of
# `r3 materialize` whose process died are also reaped by the next `r3 materialize`
# (r3_assets/runtime/runs.py), with or without the daemon.
run_monitoring:
  enabled: true
  start_timeout_seconds: 180
  cancel_timeout_seconds: 180
  max_resume_run_attempts: 0       # the default run launcher cannot resume a crashed run
  free_slots_after_run_end_seconds: 60
