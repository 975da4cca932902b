# Shared helpers for the scripts: paths, logging, and a local PostgreSQL cluster owned by
# the `postgres` OS user (PostgreSQL refuses to run as root), listening on 127.0.0.1 only.
set -euo pipefail

L2V_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export L2V_ROOT
export L2V_DATA_DIR="${L2V_DATA_DIR:-$L2V_ROOT/../shared/data}"
export PATH="$HOME/.cargo/bin:$PATH"
PG_CONFIG="${PG_CONFIG:-/usr/lib/postgresql/15/bin/pg_config}"
PG_BIN="$("$PG_CONFIG" --bindir 2>/dev/null || echo /usr/lib/postgresql/15/bin)"
ORT_VERSION=1.32.0
ORT_FILE="libonnxruntime.so.$ORT_VERSION"

log() { printf '\033[1m==> %s\033[0m\n' "$*" >&2; }

as_postgres() {
    if [ "$(id -u)" = 0 ]; then sudo -u postgres "$@"; else "$@"; fi
}

# free_port BASE: the first port from BASE up that nothing listens on (test clusters must
# not collide with a cluster left running, or with each other).
free_port() {
    local p
    for p in $(seq "$1" $(($1 + 100))); do
        if ! (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then echo "$p"; return 0; fi
    done
    echo "no free port from $1" >&2; return 1
}

# cluster_start DIR PORT: create (once) and start a cluster in DIR on 127.0.0.1:PORT.
cluster_start() {
    local dir="$1" port="$2"
    mkdir -p "$dir"
    [ "$(id -u)" = 0 ] && chown postgres:postgres "$dir"
    chmod 700 "$dir"
    if [ ! -f "$dir/PG_VERSION" ]; then
        as_postgres "$PG_BIN/initdb" -D "$dir" -U postgres --auth=trust -E UTF8 --locale=C.UTF-8 >/dev/null
        cat >>"$dir/postgresql.conf" <<CONF
listen_addresses = '127.0.0.1'
port = $port
unix_socket_directories = '$dir'
shared_buffers = 256MB
max_wal_size = 2GB
fsync = on
CONF
    fi
    if ! as_postgres "$PG_BIN/pg_ctl" -D "$dir" status >/dev/null 2>&1; then
        as_postgres "$PG_BIN/pg_ctl" -D "$dir" -l "$dir/server.log" -w -t 60 start >/dev/null
    fi
}

cluster_stop() {
    local dir="$1"
    if [ -f "$dir/PG_VERSION" ] && as_postgres "$PG_BIN/pg_ctl" -D "$dir" status >/dev/null 2>&1; then
        as_postgres "$PG_BIN/pg_ctl" -D "$dir" -m fast -w stop >/dev/null
    fi
}

# throwaway_cluster NAME BASEPORT: a fresh cluster for a test, in /tmp/l2v-NAME.XXXXXX on the
# first free port from BASEPORT; sets DIR and PORT, and stops and removes it on exit. The
# directory is world-writable so server-side tools running as postgres can write there.
throwaway_cluster() {
    PORT="$(free_port "$2")"
    DIR="$(mktemp -d "/tmp/l2v-$1.XXXXXX")"; chmod 777 "$DIR"
    trap 'cluster_stop "$DIR/data"; rm -rf "$DIR"' EXIT
    cluster_start "$DIR/data" "$PORT"
}

# psql_at DIR PORT DB ARGS...: psql over the cluster's own socket directory.
psql_at() {
    local dir="$1" port="$2" db="$3"
    shift 3
    "$PG_BIN/psql" -X -q -v ON_ERROR_STOP=1 -h "$dir" -p "$port" -U postgres -d "$db" "$@"
}
