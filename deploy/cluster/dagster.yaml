# Cluster instance ($DAGSTER_HOME/dagster.yaml with R3_DEPLOYMENT=cluster): runs, events and
# schedules in PostgreSQL (R3_POSTGRES_URL, as cluster.sh writes it to .cluster/env:
# postgresql+psycopg2://dagster:PASSWORD@127.0.0.1:55432/dagster); runs launched from the UI,
# sensors and schedules wait in a queue that the daemon drains.
telemetry:
  enabled: false
storage:
  postgres:
    postgres_url:
      env: R3_POSTGRES_URL
run_coordinator:
  module: dagster.core.run_coordinator
  class: QueuedRunCoordinator
# Runs launched by the daemon or the UI: Dagster's default launcher plus a worker health check
# (r3_assets/runtime/launcher.py), so run monitoring ends a run whose worker was killed.
run_launcher:
  module: r3_assets.runtime.launcher
  class: LocalRunLauncher
concurrency:
  runs:
    # one backfill run per partition: at most four run processes at once (each one mostly
    # waits for its Celery steps), at most two of them from the same backfill
    max_concurrent_runs: 4
    tag_concurrency_limits:
      - key: "dagster/backfill"
        limit: 2
  pools:
    # heavy steps (simulation, ingest, detection, training: pool "heavy") at most two at once
    # across all workers
    default_limit: 2
# The daemon (`dagster-daemon run`) watches runs: see deploy/dagster.yaml for the values.
run_monitoring:
  enabled: true
  start_timeout_seconds: 180
  cancel_timeout_seconds: 180
  max_resume_run_attempts: 0       # the default run launcher cannot resume a crashed run
  free_slots_after_run_end_seconds: 60
