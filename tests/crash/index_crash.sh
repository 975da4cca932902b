#!/usr/bin/env bash
# Crash safety of the l2v index: kill -9 the postmaster during a bulk insert into an indexed
# table, restart (WAL replay of the Generic WAL records), then check that the index answers
# exactly like a brute-force sort and like a freshly rebuilt index, and holds every row.
# Expects the extension installed (scripts/setup.sh). Usage: tests/crash/index_crash.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
throwaway_cluster crash "${L2V_CRASH_PORT:-54352}"
q() { psql_at "$DIR/data" "$PORT" crash -At "$@"; }
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE crash"
q -c "CREATE EXTENSION laser2vec"
sql_rnd_emb | q
q <<'SQL'
CREATE TABLE t (id bigint, embedding l2v_embedding);
INSERT INTO t SELECT i, rnd_emb(i) FROM generate_series(1, 3000) i;
CREATE INDEX t_l2v ON t USING l2v (embedding);
SQL
# Bulk insert in many small transactions (new leaves, new directory pages, widened boxes).
( for b in $(seq 0 400); do
    q -c "INSERT INTO t SELECT i, rnd_emb(i) FROM generate_series(10000 + $b * 200, 10000 + $b * 200 + 199) i" >/dev/null 2>&1 || exit 0
    echo "$b" >>"$DIR/committed"   # psql returned: this batch is committed
  done ) &
LOADER=$!
sleep "${L2V_CRASH_AFTER_S:-4}"
log "kill -9 postmaster $(head -1 "$DIR/data/postmaster.pid") (the loader is mid-insert)"
crash_postmaster "$DIR/data"
wait "$LOADER" || true
restart_after_crash "$DIR/data"
grep -q "redo done\|database system is ready" "$DIR/data/server.log" && log "recovered: $(grep -c 'redo' "$DIR/data/server.log") redo lines in the log"
committed=$(wc -l <"$DIR/committed" 2>/dev/null || echo 0)
log "$committed insert batches committed before the crash"
OUT="$DIR/checks.txt"
sql_knn_check_functions | q
q >"$OUT" <<SQL
SET enable_seqscan = off;
CREATE TABLE qs AS SELECT i, rnd_emb(i * 7919) AS q, k FROM generate_series(1, 10) i, (VALUES (1), (10), (200)) ks(k);
SELECT 'rows in table: ' || count(*) FROM t;
SELECT 'index holds every row: ' || ((SELECT count(*) FROM (SELECT id FROM t ORDER BY embedding <~> rnd_emb(1) LIMIT 10000000) s) = (SELECT count(*) FROM t));
CREATE TABLE before AS SELECT i, k, answer(q, k) AS a FROM qs;
SELECT 'after crash, index = brute force: ' || bool_and(answer(q, k) = brute(q, k)) FROM qs;
REINDEX INDEX t_l2v;
SELECT 'after crash, index = fresh REINDEX: ' || bool_and(b.a = answer(qs.q, qs.k)) FROM qs JOIN before b USING (i, k);
INSERT INTO t VALUES (-1, rnd_emb(-1));
SELECT 'inserts still work: ' || ((SELECT count(*) FROM (SELECT id FROM t ORDER BY embedding <~> rnd_emb(1) LIMIT 10000000) s WHERE id = -1) = 1);
SELECT 'no committed row lost: ' || ((SELECT count(*) FROM t WHERE id >= 10000 AND id < 10000 + $committed * 200) = $committed * 200);
$(sql_index_check t_l2v)
SQL
cat "$OUT"
expected=5; grep -q '^l2v_index_check' "$OUT" && expected=6
if grep -q ': false' "$OUT" || [ "$(grep -c ': true' "$OUT")" -ne $expected ]; then
    log "crash test FAILED"; exit 1
fi
log "crash test passed"
