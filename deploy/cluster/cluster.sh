#!/usr/bin/env bash
# A cluster on this machine, loopback only: PostgreSQL (Dagster run/event/schedule storage),
# Redis (Celery broker and result backend) and Celery worker processes executing Dagster steps.
#
#   deploy/cluster/cluster.sh up      start everything, write <dir>/env (source it to use it)
#   deploy/cluster/cluster.sh down    stop the workers, Redis and PostgreSQL (data is kept)
#
# Settings (environment):
#   R3_CLUSTER_DIR   state folder (databases, logs, pid files)     default <repo>/.cluster
#   R3_PG_PORT       PostgreSQL port on 127.0.0.1                   default 55432
#   R3_REDIS_PORT    Redis port on 127.0.0.1                        default 56379
#   R3_WORKERS       Celery worker processes                        default 2
#   R3_WORKER_POOL   Celery pool of each worker (prefork | solo)    default prefork
#   PYTHON           the Python with the project installed         default <repo>/.venv/bin/python
# Debian packages: postgresql redis-server.
set -euo pipefail

REPO="$(cd "$(dirname "$0")/../.." && pwd)"
DIR="${R3_CLUSTER_DIR:-$REPO/.cluster}"
PG_PORT="${R3_PG_PORT:-55432}"
REDIS_PORT="${R3_REDIS_PORT:-56379}"
WORKERS="${R3_WORKERS:-2}"
POOL="${R3_WORKER_POOL:-prefork}"
PYTHON="${PYTHON:-$REPO/.venv/bin/python}"
PG_BIN="$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)"
PG_BIN="${PG_BIN:-$(dirname "$(command -v pg_ctl)")}"

as_postgres() {
  # PostgreSQL refuses to run as root: use the Debian "postgres" account then.
  if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

write_env() {
  cat >"$DIR/env" <<EOF
export R3_DEPLOYMENT=cluster
export R3_BROKER=redis://127.0.0.1:$REDIS_PORT/0
export R3_POSTGRES_URL=postgresql+psycopg2://r3@127.0.0.1:$PG_PORT/r3
export DAGSTER_HOME=$DIR/dagster_home
EOF
}

up() {
  mkdir -p "$DIR/dagster_home" "$DIR/redis" "$DIR/logs"
  [ -f "$DIR/.gitignore" ] || echo "*" >"$DIR/.gitignore"
  cp "$REPO/deploy/cluster/dagster.yaml" "$DIR/dagster_home/dagster.yaml"
  write_env
  # shellcheck disable=SC1091
  . "$DIR/env"

  if [ ! -f "$DIR/pg/PG_VERSION" ]; then
    mkdir -p "$DIR/pg"
    [ "$(id -u)" = 0 ] && chown postgres: "$DIR/pg"
    as_postgres "$PG_BIN/initdb" -D "$DIR/pg" -U r3 --auth=trust -E UTF8 >"$DIR/logs/initdb.log"
  fi
  [ "$(id -u)" = 0 ] && chown postgres: "$DIR/logs"
  if ! as_postgres "$PG_BIN/pg_ctl" -D "$DIR/pg" status >/dev/null 2>&1; then
    as_postgres "$PG_BIN/pg_ctl" -D "$DIR/pg" -w -t 60 -l "$DIR/logs/postgres.log" \
      -o "-c listen_addresses=127.0.0.1 -p $PG_PORT -k $DIR/pg -c max_connections=200" start >/dev/null
  fi
  "$PG_BIN/psql" -h 127.0.0.1 -p "$PG_PORT" -U r3 -d postgres -tAc \
    "SELECT 1 FROM pg_database WHERE datname = 'r3'" | grep -q 1 \
    || "$PG_BIN/createdb" -h 127.0.0.1 -p "$PG_PORT" -U r3 r3

  if ! { [ -f "$DIR/redis.pid" ] && kill -0 "$(cat "$DIR/redis.pid")" 2>/dev/null; }; then
    redis-server --bind 127.0.0.1 --port "$REDIS_PORT" --protected-mode yes --dir "$DIR/redis" \
      --save "" --appendonly no --daemonize yes --pidfile "$DIR/redis.pid" \
      --logfile "$DIR/logs/redis.log"
  fi
  for _ in $(seq 100); do
    redis-cli -h 127.0.0.1 -p "$REDIS_PORT" ping 2>/dev/null | grep -q PONG && break
    sleep 0.1
  done

  for i in $(seq "$WORKERS"); do
    pidfile="$DIR/worker-$i.pid"
    if [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then continue; fi
    rm -f "$pidfile"
    # dagster_celery.app reads deploy/cluster/dagster_celery_config.py (broker from R3_BROKER)
    PYTHONPATH="$REPO/deploy/cluster:$REPO${PYTHONPATH:+:$PYTHONPATH}" \
      "$PYTHON" -m celery -A dagster_celery.app worker -n "r3-worker-$i@%h" -Q dagster \
      --pool "$POOL" --concurrency 1 --prefetch-multiplier=1 --loglevel INFO \
      --pidfile "$pidfile" --logfile "$DIR/logs/worker-$i.log" --detach
  done
  for i in $(seq "$WORKERS"); do
    for _ in $(seq 300); do
      grep -q "ready\." "$DIR/logs/worker-$i.log" 2>/dev/null && break
      sleep 0.2
    done
    grep -q "ready\." "$DIR/logs/worker-$i.log" || { echo "worker $i did not start" >&2; exit 1; }
  done
  echo "cluster up: PostgreSQL 127.0.0.1:$PG_PORT, Redis 127.0.0.1:$REDIS_PORT, $WORKERS workers"
  echo "use it with: . $DIR/env"
}

stop_pid() {
  local pidfile="$1" pid
  [ -f "$pidfile" ] || return 0
  pid="$(cat "$pidfile")"
  if kill -0 "$pid" 2>/dev/null; then
    kill -TERM "$pid"
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -0 "$pid" 2>/dev/null && kill -KILL "$pid"
  fi
  rm -f "$pidfile"
}

down() {
  for pidfile in "$DIR"/worker-*.pid; do [ -e "$pidfile" ] && stop_pid "$pidfile"; done
  stop_pid "$DIR/redis.pid"
  if [ -f "$DIR/pg/PG_VERSION" ] && as_postgres "$PG_BIN/pg_ctl" -D "$DIR/pg" status >/dev/null 2>&1; then
    as_postgres "$PG_BIN/pg_ctl" -D "$DIR/pg" -w -m fast stop >/dev/null
  fi
  echo "cluster down (data kept in $DIR)"
}

case "${1:-}" in
  up) up ;;
  down) down ;;
  *) echo "usage: $0 up|down" >&2; exit 2 ;;
esac
