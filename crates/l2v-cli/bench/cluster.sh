# Sourced by the bench scripts here: a throwaway PostgreSQL cluster for a benchmark, in
# $WORK/data, durability off (fsync, synchronous_commit: a benchmark measures the ingest,
# not the disk's flushes). bench_cluster PORT: starts it, sets PGDATA_DIR and ADMIN (a libpq
# key=value string); bench_cluster_stop stops it. Needs PGBIN and WORK.

# initdb refuses to run as root: use the postgres account then.
run_pg() { if [ "$(id -u)" = 0 ]; then sudo -u postgres "$@"; else "$@"; fi; }

bench_cluster() {
    PGDATA_DIR="$WORK/data"
    [ "$(id -u)" = 0 ] && chown postgres "$WORK"
    run_pg "$PGBIN/initdb" -D "$PGDATA_DIR" -A trust -U postgres >/dev/null
    run_pg "$PGBIN/pg_ctl" -D "$PGDATA_DIR" -l "$WORK/pg.log" -w \
        -o "-p $1 -k $WORK -c listen_addresses='' -c fsync=off -c synchronous_commit=off" start >/dev/null
    ADMIN="host=$WORK port=$1 user=postgres dbname=postgres"
}

bench_cluster_stop() {
    if [ -n "${PGDATA_DIR:-}" ]; then
        run_pg "$PGBIN/pg_ctl" -D "$PGDATA_DIR" -m immediate stop >/dev/null 2>&1 || true
    fi
}
