#!/usr/bin/env bash
# A cluster on this machine, loopback only: PostgreSQL (Dagster run/event/schedule storage),
# Redis (Celery broker and result backend) and Celery worker processes executing Dagster steps.
#
# Every local user reaches 127.0.0.1, so both servers demand a password. PostgreSQL: scram-sha-256
# on its socket and on 127.0.0.1 (pg_hba.conf); Dagster connects as the role "dagster", which
# owns the database "dagster" and is no superuser (a superuser runs programs as the server's
# account, e.g. COPY ... FROM PROGRAM); the bootstrap superuser "postgres" has a random password
# of its own that Dagster never sees. Redis: bound to 127.0.0.1, protected mode, requirepass
# (in a 0600 config file, not on the command line where `ps` shows it). The secrets are made
# once into <dir>/secrets/ (mode 0600); <dir>/env (0600) carries them in R3_BROKER and
# R3_POSTGRES_URL.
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

secret() {
  # <dir>/secrets/$1: 24 random bytes as 48 hex digits (192 bits; safe in URLs and SQL
  # literals), made once, mode 0600
  local file="$DIR/secrets/$1"
  if [ ! -s "$file" ]; then
    (umask 077; od -An -N24 -tx1 /dev/urandom | tr -d ' \n' >"$file")
  fi
  chmod 600 "$file"
  cat "$file"
}

write_env() {
  (umask 077; cat >"$DIR/env" <<EOF
export R3_DEPLOYMENT=cluster
export R3_BROKER=redis://:$(secret redis)@127.0.0.1:$REDIS_PORT/0
export R3_POSTGRES_URL=postgresql+psycopg2://dagster:$(secret pg_dagster)@127.0.0.1:$PG_PORT/dagster
export DAGSTER_HOME=$DIR/dagster_home
EOF
  )
  chmod 600 "$DIR/env"
}

as_superuser() {
  # psql as the bootstrap superuser over 127.0.0.1, its password from a 0600 pgpass file
  PGPASSFILE="$DIR/secrets/pgpass" "$PG_BIN/psql" -h 127.0.0.1 -p "$PG_PORT" -U postgres \
    -d postgres -v ON_ERROR_STOP=1 -tA "$@"
}

init_postgres() {
  # a new cluster where every connection needs a password; the superuser's comes from a file
  # the postgres account reads once
  local pwfile
  mkdir -p "$DIR/pg"
  pwfile="$(mktemp)"
  secret pg_superuser >"$pwfile"
  if [ "$(id -u)" = 0 ]; then chown postgres: "$DIR/pg" "$pwfile"; fi
  as_postgres "$PG_BIN/initdb" -D "$DIR/pg" -U postgres --pwfile="$pwfile" \
    --auth-local=scram-sha-256 --auth-host=scram-sha-256 -E UTF8 >"$DIR/logs/initdb.log"
  rm -f "$pwfile"
}

setup_database() {
  # the role Dagster uses: LOGIN with a password, no superuser, no role or database creation;
  # it owns the database "dagster" (Dagster creates its tables there)
  local password
  password="$(secret pg_dagster)"
  if ! as_superuser -c "SELECT 1 FROM pg_roles WHERE rolname = 'dagster'" | grep -q 1; then
    as_superuser -c "CREATE ROLE dagster LOGIN NOSUPERUSER NOCREATEDB NOCREATEROLE" >/dev/null
  fi
  as_superuser -c "ALTER ROLE dagster PASSWORD '$password'" >/dev/null
  if ! as_superuser -c "SELECT 1 FROM pg_database WHERE datname = 'dagster'" | grep -q 1; then
    as_superuser -c "CREATE DATABASE dagster OWNER dagster" >/dev/null
  fi
  as_superuser -c "REVOKE ALL ON DATABASE dagster FROM PUBLIC" >/dev/null
}

write_redis_conf() {
  (umask 077; cat >"$DIR/redis.conf" <<EOF
bind 127.0.0.1
port $REDIS_PORT
protected-mode yes
requirepass $(secret redis)
dir $DIR/redis
save ""
appendonly no
daemonize yes
pidfile $DIR/redis.pid
logfile $DIR/logs/redis.log
EOF
  )
}

up() {
  mkdir -p "$DIR/dagster_home" "$DIR/redis" "$DIR/logs" "$DIR/secrets"
  chmod 700 "$DIR/secrets"
  [ -f "$DIR/.gitignore" ] || echo "*" >"$DIR/.gitignore"
  cp "$REPO/deploy/cluster/dagster.yaml" "$DIR/dagster_home/dagster.yaml"
  write_env
  # shellcheck disable=SC1091
  . "$DIR/env"

  if [ ! -f "$DIR/pg/PG_VERSION" ]; then
    init_postgres
  elif as_postgres grep -Eq '^[^#]*[[:space:]]trust([[:space:]]|$)' "$DIR/pg/pg_hba.conf"; then
    echo "$DIR/pg was made by an older cluster.sh that trusts every local user: run" \
      "'$0 down', remove $DIR/pg and run '$0 up' again" >&2
    exit 1
  fi
  (umask 077; echo "127.0.0.1:$PG_PORT:*:postgres:$(secret pg_superuser)" >"$DIR/secrets/pgpass")
  [ "$(id -u)" = 0 ] && chown postgres: "$DIR/logs"
  if ! as_postgres "$PG_BIN/pg_ctl" -D "$DIR/pg" status >/dev/null 2>&1; then
    as_postgres "$PG_BIN/pg_ctl" -D "$DIR/pg" -w -t 60 -l "$DIR/logs/postgres.log" \
      -o "-c listen_addresses=127.0.0.1 -p $PG_PORT -k $DIR/pg -c max_connections=200" start >/dev/null
  fi
  setup_database

  write_redis_conf
  if ! { [ -f "$DIR/redis.pid" ] && kill -0 "$(cat "$DIR/redis.pid")" 2>/dev/null; }; then
    redis-server "$DIR/redis.conf"
  fi
  for _ in $(seq 100); do
    REDISCLI_AUTH="$(secret redis)" redis-cli --no-auth-warning -h 127.0.0.1 -p "$REDIS_PORT" \
      ping 2>/dev/null | grep -q PONG && break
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
