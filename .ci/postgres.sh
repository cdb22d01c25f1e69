#!/usr/bin/env bash
# A throw-away PostgreSQL server for the tests, bound to 127.0.0.1 on a free port.
#
#   .ci/postgres.sh          install (Debian packages, if missing), initialise, start; prints
#                            one line: FLOODRL_TEST_POSTGRES_URL=postgresql://...
#   .ci/postgres.sh --stop   stop the server (the data folder is kept for the next start)
#
# Idempotent: a running server is reused and its URL printed again. Works as root (the cluster
# runs as the `postgres` system user) and as an ordinary user (the cluster runs as that user).
# The folder is $FLOODRL_PG_DIR (default ${TMPDIR:-/tmp}/floodrl-postgres); the URL is also
# written to $FLOODRL_PG_DIR/env. Only stdout carries the URL line; progress goes to stderr.
#
# In .ci/run:  export "$(.ci/postgres.sh)"
set -euo pipefail

DIR="${FLOODRL_PG_DIR:-${TMPDIR:-/tmp}/floodrl-postgres}"
DATA="$DIR/data"
SOCK="$DIR/sock"
ROLE=floodrl
DB=floodrl

say() { echo "postgres.sh: $*" >&2; }

find_bin() {
    local dir
    for dir in /usr/lib/postgresql/*/bin; do
        if [[ -x "$dir/pg_ctl" && -x "$dir/initdb" ]]; then echo "$dir"; fi
    done | sort -V | tail -n 1
}

BIN="$(find_bin)"
if [[ -z "$BIN" ]]; then
    if [[ "$(id -u)" -ne 0 ]]; then
        say "PostgreSQL is not installed and installing it needs root (apt-get install postgresql)"
        exit 1
    fi
    say "installing PostgreSQL from the Debian packages"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq --no-install-recommends postgresql >&2
    BIN="$(find_bin)"
    [[ -n "$BIN" ]] || { say "pg_ctl not found after installing postgresql"; exit 1; }
fi

# The server refuses to run as root: run it as `postgres` when we are root.
if [[ "$(id -u)" -eq 0 ]]; then
    RUNAS=postgres
    id -u "$RUNAS" >/dev/null 2>&1 || useradd --system --home-dir /var/lib/postgresql \
        --shell /usr/sbin/nologin "$RUNAS"
    as_server() { runuser -u "$RUNAS" -- "$@"; }
else
    RUNAS="$(id -un)"
    as_server() { "$@"; }
fi

pg_ctl_() { as_server "$BIN/pg_ctl" -D "$DATA" "$@"; }

if [[ "${1:-}" == "--stop" ]]; then
    if [[ -f "$DATA/PG_VERSION" ]] && pg_ctl_ status >/dev/null 2>&1; then
        pg_ctl_ -m fast -w stop >&2
    fi
    exit 0
fi

free_port() {
    python3 - <<'EOF'
import socket
s = socket.socket()
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1])
s.close()
EOF
}

port_free() {
    python3 - "$1" <<'EOF'
import socket, sys
s = socket.socket()
try:
    s.bind(("127.0.0.1", int(sys.argv[1])))
except OSError:
    sys.exit(1)
finally:
    s.close()
EOF
}

mkdir -p "$DIR"
chmod 700 "$DIR"
mkdir -p "$SOCK"
[[ "$(id -u)" -ne 0 ]] || chown -R "$RUNAS" "$DIR"

if [[ ! -f "$DATA/PG_VERSION" ]]; then
    say "initialising a cluster in $DATA"
    rm -rf "$DATA"
    python3 -c 'import secrets; print(secrets.token_hex(16))' > "$DIR/password"
    chmod 600 "$DIR/password"
    [[ "$(id -u)" -ne 0 ]] || chown "$RUNAS" "$DIR/password"
    # Local socket connections (only the server's user can reach $SOCK) are trusted; TCP on
    # 127.0.0.1 needs the password.
    as_server "$BIN/initdb" -D "$DATA" -U postgres --auth-local=trust \
        --auth-host=scram-sha-256 -E UTF8 --no-locale >&2
fi

if ! pg_ctl_ status >/dev/null 2>&1; then
    PORT="$(cat "$DIR/port" 2>/dev/null || true)"
    if [[ -z "$PORT" ]] || ! port_free "$PORT"; then
        PORT="$(free_port)"
    fi
    echo "$PORT" > "$DIR/port"
    say "starting on 127.0.0.1:$PORT"
    pg_ctl_ -l "$DIR/server.log" -w -t 60 \
        -o "-c listen_addresses=127.0.0.1 -p $PORT -k $SOCK -c fsync=off" start >&2 || {
        say "start failed; last lines of $DIR/server.log:"
        tail -n 20 "$DIR/server.log" >&2 || true
        exit 1
    }
fi
PORT="$(cat "$DIR/port")"
PASSWORD="$(cat "$DIR/password")"

psql_() { as_server "$BIN/psql" -h "$SOCK" -p "$PORT" -U postgres -d postgres -v ON_ERROR_STOP=1 \
    -qtA "$@"; }
for _ in $(seq 1 30); do
    psql_ -c "select 1" >/dev/null 2>&1 && break
    sleep 0.5
done
if [[ "$(psql_ -c "select 1 from pg_roles where rolname = '$ROLE'")" != "1" ]]; then
    psql_ -c "create role $ROLE login password '$PASSWORD'" >/dev/null
fi
if [[ "$(psql_ -c "select 1 from pg_database where datname = '$DB'")" != "1" ]]; then
    psql_ -c "create database $DB owner $ROLE" >/dev/null
fi

URL="postgresql://$ROLE:$PASSWORD@127.0.0.1:$PORT/$DB"
echo "FLOODRL_TEST_POSTGRES_URL=$URL" > "$DIR/env"
chmod 600 "$DIR/env"
echo "FLOODRL_TEST_POSTGRES_URL=$URL"
