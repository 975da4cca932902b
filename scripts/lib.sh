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
        if ! as_postgres "$PG_BIN/pg_ctl" -D "$dir" -l "$dir/server.log" -w -t 60 start >/dev/null; then
            # (a test's trap removes the directory: say why here)
            echo "cluster_start: the server in $dir (port $port) did not start; the end of its log:" >&2
            tail -n 30 "$dir/server.log" >&2
            return 1
        fi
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

# extension_db NAME BASEPORT DB: a throwaway cluster (throwaway_cluster NAME BASEPORT) with a
# database DB holding the extension and rnd_emb(); defines q ARGS... (psql -At on DB).
extension_db() {
    throwaway_cluster "$1" "$2"
    L2V_DB="$3"
    q() { psql_at "$DIR/data" "$PORT" "$L2V_DB" -At "$@"; }
    psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE $L2V_DB"
    q -c "CREATE EXTENSION laser2vec"
    sql_rnd_emb | q
}

# psql_at DIR PORT DB ARGS...: psql over the cluster's own socket directory.
psql_at() {
    local dir="$1" port="$2" db="$3"
    shift 3
    "$PG_BIN/psql" -X -q -v ON_ERROR_STOP=1 -h "$dir" -p "$port" -U postgres -d "$db" "$@"
}

# --- helpers for the reliability tests (tests/replication, tests/crash, tests/load) ---

# check WHAT OUTPUT: logs "ok: WHAT" when OUTPUT is "t", else "FAILED: WHAT" and counts it in
# $fails (the caller sets fails=0 and exits non-zero at the end if it grew).
check() {
    if [ "$2" = t ]; then log "ok: $1"; else log "FAILED: $1 (got: $2)"; fails=$((fails + 1)); fi
}

# SQL defining rnd_emb(seed): a deterministic synthetic embedding per seed, for tests that
# need many rows without the encoder (feed it to psql).
sql_rnd_emb() {
    cat <<'SQL'
CREATE FUNCTION rnd_emb(seed bigint) RETURNS l2v_embedding LANGUAGE sql IMMUTABLE PARALLEL SAFE AS $$
  SELECT array_agg((sin(seed * 12.9898 + d * 78.233) * 0.8)::real ORDER BY d)::l2v_embedding FROM generate_series(1, 32) d $$;
SQL
}

# load_carmen_scans DIR PORT DB TABLE LOG [MAX]: TABLE(id bigint, ranges real[], angle_min,
# angle_increment, range_max) from the FLASER lines of $L2V_DATA_DIR/carmen-corrected/LOG
# (180 beams from -90°, 1° apart; readings from 40 m up are "no return"). Returns 1, creating
# nothing, when the data is absent, so callers can fall back to rnd_emb.
load_carmen_scans() {
    local dir="$1" port="$2" db="$3" table="$4" f="$L2V_DATA_DIR/carmen-corrected/$5" max="${6:-100000}"
    [ -r "$f" ] || return 1
    psql_at "$dir" "$port" "$db" -c "CREATE TABLE $table (id bigserial, ranges real[], angle_min real DEFAULT -pi() / 2,
        angle_increment real DEFAULT pi() / 180, range_max real DEFAULT 40)"
    zcat "$f" | awk -v max="$max" '$1 == "FLASER" && $2 == 180 && n < max { n++; s = "{" $3; for (i = 4; i <= 182; i++) s = s "," $i; print s "}" }' \
        | psql_at "$dir" "$port" "$db" -c "\\copy $table (ranges) FROM STDIN"
}

# crash_postmaster DATADIR: kill -9 the postmaster and its children (no shutdown checkpoint),
# and wait until they are gone.
crash_postmaster() {
    local pm children c
    pm=$(head -1 "$1/postmaster.pid")
    children=$(pgrep -P "$pm" || true)
    kill -9 "$pm"
    for c in $children; do kill -9 "$c" 2>/dev/null || true; done
    for c in $pm $children; do while kill -0 "$c" 2>/dev/null; do sleep 0.2; done; done
}

# restart_after_crash DATADIR: start the cluster again (crash recovery replays the WAL).
restart_after_crash() {
    if ! as_postgres "$PG_BIN/pg_ctl" -D "$1" -l "$1/server.log" -w -t 120 start >/dev/null; then
        tail -20 "$1/server.log"; return 1
    fi
}

# sql_index_check INDEX: SQL (for psql, uses \gexec) printing "l2v_index_check INDEX: ok"
# when l2v_index_check(regclass) exists and accepts the index; prints nothing when the
# function does not exist yet (it errors on a damaged index, which fails the caller).
sql_index_check() {
    cat <<SQL
SELECT format('SELECT %L || (l2v_index_check(%L) IS NOT NULL)::text', 'l2v_index_check $1: ', '$1')
 WHERE to_regprocedure('l2v_index_check(regclass)') IS NOT NULL \\gexec
SQL
}

# SQL defining answer(q, k) (ids of t by ORDER BY embedding <~> q LIMIT k, the l2v index's
# order when it is chosen) and brute(q, k) (the same by a sort on the learned similarity,
# ties by ctid as the index breaks them), for the crash tests' table t(id, embedding).
sql_knn_check_functions() {
    cat <<'SQL'
CREATE FUNCTION answer(q l2v_embedding, k int) RETURNS bigint[] LANGUAGE sql AS $f$
  SELECT array_agg(id) FROM (SELECT id FROM t ORDER BY embedding <~> q LIMIT k) s $f$;
CREATE FUNCTION brute(q l2v_embedding, k int) RETURNS bigint[] LANGUAGE sql AS $f$
  SELECT array_agg(id) FROM (SELECT id FROM t ORDER BY l2v_similarity(q, embedding) DESC, ctid LIMIT k) s $f$;
SQL
}

# kill_postmaster_when DATADIR PORT DB CONDITION: in the background, poll CONDITION (SQL,
# e.g. on pg_stat_progress_*) from a backend, and the moment it holds kill -9 the postmaster
# and all its children from there (no time lost to a round trip). Sets KILLER (its pid); then
# `wait_killed DATADIR` waits until every killed process is gone. Gives up after about 60 s
# without killing anything (wait_killed then fails).
kill_postmaster_when() {
    local dir="$1" port="$2" db="$3" cond="$4" pm
    pm=$(head -1 "$dir/postmaster.pid")
    rm -f "$dir/../killed"
    psql_at "$dir" "$port" "$db" >/dev/null 2>&1 <<SQL &
DO \$\$ BEGIN
  FOR i IN 1..600000 LOOP
    PERFORM pg_stat_clear_snapshot();   -- progress views are otherwise read once per transaction
    IF $cond THEN RETURN; END IF;
    PERFORM pg_sleep(0.0001);
  END LOOP;
  RAISE EXCEPTION 'condition never held';   -- psql stops here: nothing is killed
END \$\$;
COPY (SELECT 1) TO PROGRAM 'pids="$pm \$(pgrep -P $pm | tr "\\n" " ")"; echo \$pids > $dir/../killed; kill -9 \$pids';
SQL
    KILLER=$!
}
wait_killed() {
    local p
    wait "$KILLER" || true
    [ -s "$1/../killed" ] || { log "the condition never held: nothing was killed"; return 1; }
    for p in $(cat "$1/../killed"); do while kill -0 "$p" 2>/dev/null; do sleep 0.1; done; done
}

# --- installing the extension without disturbing running clusters ---

# install_extension: build the release extension (`cargo pgrx package`) and install its
# files into the PostgreSQL of $PG_CONFIG, each by writing a temporary file next to its
# target and renaming it over the target. A running cluster keeps the library it mapped
# (the old inode) and new backends load the new one; overwriting a mapped .so in place
# kills the backends using it (SIGBUS), which is why `cargo pgrx install` is not used.
install_extension() {
    local sudo="" pkg f dest
    [ "$(id -u)" = 0 ] || sudo=sudo
    cargo pgrx package --pg-config "$PG_CONFIG" >/dev/null
    pkg="$L2V_ROOT/target/release/laser2vec-pg$("$PG_CONFIG" --version | sed -E 's/[^0-9]*([0-9]+).*/\1/')"
    [ -d "$pkg" ] || { log "cargo pgrx package wrote no $pkg"; return 1; }
    (cd "$pkg" && find . -type f) | while read -r f; do
        dest="/${f#./}"
        $sudo install -D -m 0644 "$pkg/$f" "$dest.l2v-new"
        $sudo mv -f "$dest.l2v-new" "$dest"
    done
    # Bundles of earlier releases (models/installed/<name>/), so that collections encoded
    # with them keep answering after an upgrade: $libdir/laser2vec/models/<name>/, where the
    # default l2v.model_path finds them. Each is written beside the directory and renamed
    # into place, so a backend listing bundles never sees half a bundle.
    local models tmp name
    models="$("$PG_CONFIG" --pkglibdir)/laser2vec/models"
    for d in models/installed/*/; do
        [ -f "$d/manifest.json" ] || continue
        name="$(basename "$d")"; tmp="$models/../.l2v-new-$name"
        $sudo rm -rf "$tmp" && $sudo mkdir -p "$tmp" "$models"
        $sudo install -m 0644 "$d"/manifest.json "$d"/encoder.onnx "$d"/similarity.json "$d"/reference.json "$tmp/"
        [ -d "$models/$name" ] && $sudo mv "$models/$name" "$models/../.l2v-old-$name"
        $sudo mv "$tmp" "$models/$name"
        $sudo rm -rf "$models/../.l2v-old-$name"
    done
    # cargo pgrx writes the current version's script and the upgrade scripts, not the
    # install scripts of earlier releases: copy those, so CREATE EXTENSION ... VERSION works.
    for f in sql/laser2vec--[0-9]*.[0-9]*.[0-9]*.sql; do
        case "$f" in *--*--*) continue ;; esac
        dest="$("$PG_CONFIG" --sharedir)/extension/$(basename "$f")"
        $sudo install -m 0644 "$f" "$dest.l2v-new" && $sudo mv -f "$dest.l2v-new" "$dest"
    done
}

# private_pg: a private copy of the system PostgreSQL ($PG_CONFIG's installation) in
# /var/tmp/l2v-pg-private-<hash of the checkout's path> (outside the checkout, which may sit
# in a directory the postgres user cannot enter, such as a mktemp -d), with its own $libdir
# and extension directory, for `cargo pgrx test`:
# PostgreSQL finds its libdir and sharedir relative to its own binary, so a test build
# installed there is never loaded by a cluster of the system installation. Sets
# PRIVATE_PG_CONFIG and PGRX_HOME (a pgrx configuration naming it). Refreshed when the
# system's postgres binary changes.
private_pg() {
    local bindir libdir sharedir incdir root stamp want
    bindir="$("$PG_CONFIG" --bindir)"; libdir="$("$PG_CONFIG" --pkglibdir)"
    sharedir="$("$PG_CONFIG" --sharedir)"; incdir="$("$PG_CONFIG" --includedir)"
    root="/var/tmp/l2v-pg-private-$(printf '%s' "$L2V_ROOT" | md5sum | cut -c1-12)"
    want="$(md5sum "$bindir/postgres" | cut -d' ' -f1) $ORT_FILE"
    stamp="$root/.stamp"
    if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
        log "making a private copy of PostgreSQL for the in-database tests ($root)"
        rm -rf "$root"
        mkdir -p "$root" && chmod 755 "$root"
        local d
        for d in "$bindir" "$libdir" "$sharedir" "$incdir"; do
            mkdir -p "$root$(dirname "$d")"
            cp -a "$d" "$root$d"
        done
        # the shipped extension files of the system install are not the test build's
        rm -rf "$root$libdir/laser2vec.so" "$root$sharedir/extension/laser2vec"*
        install -D -m 0644 "$L2V_ROOT/.ort/$ORT_FILE" "$root$libdir/laser2vec/$ORT_FILE"
        chmod -R a+rX "$root"
        echo "$want" >"$stamp"
    fi
    PRIVATE_PG_CONFIG="$root$bindir/pg_config"
    [ "$("$PRIVATE_PG_CONFIG" --pkglibdir)" = "$root$libdir" ] || { log "the private PostgreSQL copy does not relocate"; return 1; }
    export PGRX_HOME="$L2V_ROOT/target/pgrx-home"
    if ! grep -qs "$PRIVATE_PG_CONFIG" "$PGRX_HOME/config.toml"; then
        mkdir -p "$PGRX_HOME"
        cargo pgrx init --pg15 "$PRIVATE_PG_CONFIG" >/dev/null
    fi
}

# install_derived_model DATADIR PORT: a second model bundle (tests/models/derive_bundle.py
# from models/) installed for the cluster in DATADIR: under DATADIR/../models, named by
# l2v.model_path in its postgresql.conf, reloaded. Prints the new model_id.
install_derived_model() {
    local dir="$1" models id
    models="$(dirname "$1")/models"
    mkdir -p "$models"
    id=$(python3 "$L2V_ROOT/tests/models/derive_bundle.py" "$L2V_ROOT/models" "$models/derived")
    chmod -R a+rX "$models"
    echo "l2v.model_path = '$models'" >>"$dir/postgresql.conf"
    as_postgres "$PG_BIN/pg_ctl" -D "$dir" reload >/dev/null
    echo "$id"
}
