#!/usr/bin/env bash
# A throwaway PostgreSQL for tests and benchmarks, on 127.0.0.1 only.
#
#   eval "$(bash scripts/pg.sh start /tmp/lamp-pg)"   # prints: export LAMP_TEST_DATABASE_URL=...
#   bash scripts/pg.sh stop /tmp/lamp-pg              # stops the server and removes the directory
#   bash scripts/pg.sh pause|resume /tmp/lamp-pg      # stop / start the server, data kept (outage rehearsals)
#
# Uses the Debian PostgreSQL binaries (/usr/lib/postgresql/<N>/bin, or PG_BIN). PostgreSQL refuses
# to run as root, so when run as root the cluster belongs to (and runs as) the `postgres` user.
# The server listens on a free loopback port (PG_PORT to choose one), trusts local connections
# (throwaway data only) and has a database `lamp`.
set -euo pipefail

cmd="${1:-}"
DIR="${2:-${TMPDIR:-/tmp}/lamp-pg}"
PG_BIN="${PG_BIN:-$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)}"
if [[ -z "$PG_BIN" || ! -x "$PG_BIN/pg_ctl" ]]; then
  echo "pg.sh: no PostgreSQL binaries found (install the Debian package postgresql or set PG_BIN)" >&2
  exit 2
fi

as_pg() {
  if [[ "$(id -u)" == "0" ]]; then runuser -u postgres -- "$@"; else "$@"; fi
}

# Small, fast and loopback only: no fsync (throwaway data), sockets in the data dir.
start_server() {
  as_pg "$PG_BIN/pg_ctl" -D "$DIR/data" -l "$DIR/data/server.log" -w -t 60 \
    -o "-c listen_addresses=127.0.0.1 -p $1 -k $DIR/data -c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=100 -c shared_buffers=64MB" \
    start >/dev/null || { cat "$DIR/data/server.log" >&2; exit 1; }
}

case "$cmd" in
  start)
    PORT="${PG_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
    rm -rf "$DIR"
    mkdir -p "$DIR"
    if [[ "$(id -u)" == "0" ]]; then
      chown postgres:postgres "$DIR"
      runuser -u postgres -- test -w "$DIR" \
        || { echo "pg.sh: the postgres user cannot reach $DIR (a parent directory is private?): choose another DIR" >&2; exit 1; }
    fi
    as_pg "$PG_BIN/initdb" -D "$DIR/data" -U postgres --auth=trust -E UTF8 --no-instructions >"$DIR/initdb.log" 2>&1 \
      || { cat "$DIR/initdb.log" >&2; exit 1; }
    start_server "$PORT"
    as_pg "$PG_BIN/createdb" -h 127.0.0.1 -p "$PORT" -U postgres lamp
    echo "$PORT" >"$DIR/port"
    echo "export LAMP_TEST_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:$PORT/lamp"
    ;;
  pause)  # stop the server but keep its data (an outage rehearsal); `resume` starts it again
    as_pg "$PG_BIN/pg_ctl" -D "$DIR/data" -m fast -w -t 30 stop >/dev/null
    ;;
  resume)
    start_server "$(cat "$DIR/port")"
    ;;
  stop)
    if [[ -d "$DIR/data" ]]; then
      as_pg "$PG_BIN/pg_ctl" -D "$DIR/data" -m fast -w -t 30 stop >/dev/null 2>&1 || true
    fi
    rm -rf "$DIR"
    ;;
  *)
    echo "usage: $0 start|pause|resume|stop [DIR]" >&2
    exit 2
    ;;
esac
