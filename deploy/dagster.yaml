# Local instance ($DAGSTER_HOME/dagster.yaml): SQLite storage in $DAGSTER_HOME.
telemetry:
  enabled: false
concurrency:
  pools:
    # heavy steps (simulation, ingest, detection, training: pool "heavy") at most one per core
    default_limit: 2
  runs:
    max_concurrent_runs: 2
