#!/usr/bin/env bash
# Crash safety of building and vacuuming an l2v index: kill -9 the postmaster (from a backend
# polling pg_stat_progress_*, so the kill lands inside the operation) while
#   1. CREATE INDEX ... USING l2v builds on 60,000 rows,
#   2. CREATE INDEX CONCURRENTLY builds,
#   3. VACUUM (slowed by vacuum_cost_delay) cleans the index after a big DELETE,
# restart (WAL replay) after each, and check: every row is there, the index is absent (1),
# invalid and droppable (2) or valid (3), and once (re)built or vacuumed it answers exactly
# like a brute-force sort and holds every live row (and l2v_index_check accepts it, where
# that function exists). Expects the extension installed (scripts/setup.sh).
# Usage: tests/crash/build_vacuum_crash.sh   (L2V_CRASH_ROWS=60000)
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
throwaway_cluster crash2 "${L2V_CRASH_PORT:-54354}"
ROWS="${L2V_CRASH_ROWS:-60000}"
q() { psql_at "$DIR/data" "$PORT" crash -At "$@"; }
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE crash"
q -c "CREATE EXTENSION laser2vec"
sql_rnd_emb | q
q -c "CREATE TABLE t (id bigint, embedding l2v_embedding)" \
  -c "INSERT INTO t SELECT i, rnd_emb(i) FROM generate_series(1, $ROWS) i" \
  -c "CREATE TABLE qs AS SELECT i, rnd_emb(i * 7919) AS q FROM generate_series(1, 3) i"
sql_knn_check_functions | q

# crash_during NAME CONDITION SQL: run SQL (statement by statement), kill -9 everything once
# CONDITION holds, restart; fails if SQL ends by itself (finished or failed) instead.
crash_during() {
    kill_postmaster_when "$DIR/data" "$PORT" crash "$2"
    if q <<<"$3" >"$DIR/op.out" 2>&1; then log "$1 finished before the kill: the test could not crash it"; exit 1; fi
    wait_killed "$DIR/data"
    if grep -q "ERROR" "$DIR/op.out" || ! grep -q "server closed the connection\|terminating connection\|connection to server was lost" "$DIR/op.out"; then
        log "$1 failed by itself, not by the crash:"; cat "$DIR/op.out"; exit 1
    fi
    restart_after_crash "$DIR/data"
    log "$1: killed mid-operation ($(wc -w <"$DIR/killed") processes), recovered"
}
# checks LABEL ROWS: every row present, index scans exact and complete; prints "...: true/false".
checks() {
    q <<SQL
SET enable_seqscan = off;
SELECT '$1, rows present: ' || (count(*) = $2) FROM t;
SELECT '$1, index = brute force: ' || bool_and(answer(q, k) = brute(q, k)) FROM qs, (VALUES (30)) ks(k);
SELECT '$1, index holds every live row: ' || ((SELECT count(*) FROM (SELECT id FROM t ORDER BY embedding <~> rnd_emb(1) LIMIT 10000000) s) = $2);
SELECT '$1, scan went through the index: ' || ((l2v_last_scan_stats()->>'leaves_total')::int > 0);
$(sql_index_check t_l2v)
SQL
}
BUILDING="EXISTS (SELECT 1 FROM pg_stat_progress_create_index WHERE relid = 't'::regclass AND phase LIKE 'building index%')"

# 1. plain CREATE INDEX: its transaction never committed, so no index remains.
crash_during "CREATE INDEX" "$BUILDING" "CREATE INDEX t_l2v ON t USING l2v (embedding)"
state1=$(q -c "SELECT coalesce((SELECT indisvalid::text FROM pg_index WHERE indexrelid = to_regclass('t_l2v')), 'absent')")
log "after the crash the index is: $state1"
[ "$state1" = absent ] || [ "$state1" = true ] || { log "unexpected index state $state1"; exit 1; }
[ "$state1" = absent ] && q -c "CREATE INDEX t_l2v ON t USING l2v (embedding)"
checks "after CREATE INDEX crash" "$ROWS" | tee "$DIR/checks.txt"

# 2. CREATE INDEX CONCURRENTLY: leaves an invalid index, which DROP INDEX removes.
q -c "DROP INDEX t_l2v"
crash_during "CREATE INDEX CONCURRENTLY" "$BUILDING" "CREATE INDEX CONCURRENTLY t_l2v ON t USING l2v (embedding)"
state2=$(q -c "SELECT coalesce((SELECT indisvalid::text FROM pg_index WHERE indexrelid = to_regclass('t_l2v')), 'absent')")
log "after the crash the concurrently built index is: $state2 (false = invalid)"
[ "$state2" = false ] || [ "$state2" = true ] || { log "unexpected index state $state2"; exit 1; }
[ "$state2" = false ] && q -c "DROP INDEX t_l2v" -c "CREATE INDEX CONCURRENTLY t_l2v ON t USING l2v (embedding)"
checks "after CREATE INDEX CONCURRENTLY crash" "$ROWS" | tee -a "$DIR/checks.txt"

# 3. VACUUM after deleting 60% of the rows, killed while it vacuums the index.
q -c "DELETE FROM t WHERE id % 5 <> 0"
LIVE=$((ROWS / 5))
crash_during "VACUUM" \
    "EXISTS (SELECT 1 FROM pg_stat_progress_vacuum WHERE relid = 't'::regclass AND phase = 'vacuuming indexes')" \
    "SET vacuum_cost_delay = 2; SET vacuum_cost_limit = 20;
     VACUUM t;"
state3=$(q -c "SELECT coalesce((SELECT indisvalid::text FROM pg_index WHERE indexrelid = to_regclass('t_l2v')), 'absent')")
[ "$state3" = true ] || { log "index after the VACUUM crash: $state3, expected valid"; exit 1; }
checks "after VACUUM crash" "$LIVE" | tee -a "$DIR/checks.txt"
q -c "VACUUM t" -c "INSERT INTO t SELECT -i, rnd_emb(-i) FROM generate_series(1, 500) i"
checks "after VACUUM crash, a full VACUUM and inserts" "$((LIVE + 500))" | tee -a "$DIR/checks.txt"

expected=$((4 * 4)); grep -q '^l2v_index_check' "$DIR/checks.txt" && expected=$((5 * 4))
if grep -q ': false' "$DIR/checks.txt" || [ "$(grep -c ': true' "$DIR/checks.txt")" -ne $expected ]; then
    log "build/vacuum crash test FAILED"; exit 1
fi
log "build/vacuum crash test passed"
