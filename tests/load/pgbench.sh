#!/usr/bin/env bash
# Concurrency and load: pgbench runs W writers and R readers at once against one table with
# an l2v index, for a bounded time. Writers insert ROWS_PER_TX freshly encoded scans a
# transaction (real CARMEN scans through l2v_encode when ../shared/data is there, else
# synthetic embeddings); readers run l2v_topk and a filtered ORDER BY embedding <~> q LIMIT 10
# (index scans). Afterwards: no failed transaction, every written row is there (rows before +
# writer transactions × ROWS_PER_TX), and the index answers exactly like a sequential scan.
# Prints the throughput table. Expects the extension installed (scripts/setup.sh).
# Usage: tests/load/pgbench.sh   (L2V_LOAD_SECONDS=15 L2V_LOAD_WRITERS=2 L2V_LOAD_READERS=2)
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
SECS="${L2V_LOAD_SECONDS:-15}"; W="${L2V_LOAD_WRITERS:-2}"; R="${L2V_LOAD_READERS:-2}"; ROWS_PER_TX=10
throwaway_cluster load "${L2V_LOAD_PORT:-54390}"
q() { psql_at "$DIR/data" "$PORT" load -At "$@"; }
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE load"
q -c "CREATE EXTENSION laser2vec"
sql_rnd_emb | q
q -c "CREATE TABLE scans (id bigserial PRIMARY KEY, grp int, embedding l2v_embedding)"
if load_carmen_scans "$DIR/data" "$PORT" load src intel-corrected.log.gz >/dev/null; then
    SOURCE="real scans (intel), encoded by the writers with l2v_encode"
    q -c "INSERT INTO scans (grp, embedding) SELECT id % 5, l2v_encode(ranges, angle_min, angle_increment, range_max) FROM src"
    NSRC=$(q -c "SELECT count(*) FROM src")
    # rows id s .. s+9 of src (ids are 1..NSRC): exactly ROWS_PER_TX scans a transaction
    WRITE="INSERT INTO scans (grp, embedding) SELECT id % 5, l2v_encode(ranges, angle_min, angle_increment, range_max) FROM src WHERE id BETWEEN :s AND :s + $((ROWS_PER_TX - 1));"
else
    log "no real data at $L2V_DATA_DIR/carmen-corrected: synthetic embeddings"
    SOURCE="synthetic embeddings (no real data found)"
    NSRC=100000
    q -c "INSERT INTO scans (grp, embedding) SELECT i % 5, rnd_emb(i) FROM generate_series(1, 1000) i"
    WRITE="INSERT INTO scans (grp, embedding) SELECT i % 5, rnd_emb(:s * 100 + i) FROM generate_series(1, $ROWS_PER_TX) i;"
fi
q -c "CREATE INDEX scans_l2v ON scans USING l2v (embedding)" -c "SELECT l2v_register_collection('scans')" \
  -c "CREATE TABLE queries AS SELECT row_number() OVER (ORDER BY id) AS qid, embedding FROM scans WHERE id % 97 = 1" \
  -c "VACUUM ANALYZE scans" >/dev/null
BEFORE=$(q -c "SELECT count(*) FROM scans"); NQ=$(q -c "SELECT count(*) FROM queries")
cat >"$DIR/writer.sql" <<SQL
\\set s random(1, $((NSRC - ROWS_PER_TX + 1)))
$WRITE
SQL
cat >"$DIR/reader.sql" <<SQL
\\set q random(1, $NQ)
SELECT count(*) FROM l2v_topk((SELECT embedding FROM queries WHERE qid = :q), 10);
SELECT id FROM scans WHERE grp = :q % 5 ORDER BY embedding <~> (SELECT embedding FROM queries WHERE qid = :q) LIMIT 10;
SQL
log "load: $W writers and $R readers for $SECS s on $BEFORE rows of $SOURCE"
bench() { "$PG_BIN/pgbench" -n -h "$DIR/data" -p "$PORT" -U postgres -c "$1" -j "$1" -T "$SECS" -f "$2" load; }
bench "$W" "$DIR/writer.sql" >"$DIR/writers.out" 2>&1 & WP=$!
bench "$R" "$DIR/reader.sql" >"$DIR/readers.out" 2>&1 & RP=$!
wait "$WP" || { cat "$DIR/writers.out"; log "writers' pgbench failed"; exit 1; }
wait "$RP" || { cat "$DIR/readers.out"; log "readers' pgbench failed"; exit 1; }

# field FILE PATTERN: the first number after PATTERN in pgbench's report.
field() { sed -n "s/^$2[^0-9]*\([0-9.]*\).*/\1/p" "$1" | head -1; }
printf '\n| role | clients | transactions | failed | tps | latency avg ms |\n|---|---|---|---|---|---|\n'
for role in writers readers; do
    f="$DIR/$role.out"; n=$W; [ $role = readers ] && n=$R
    printf '| %s | %s | %s | %s | %s | %s |\n' "$role" "$n" "$(field "$f" 'number of transactions actually processed')" \
        "$(field "$f" 'number of failed transactions')" "$(printf %.1f "$(field "$f" 'tps = ')")" "$(printf %.1f "$(field "$f" 'latency average')")"
done
echo
WTX=$(field "$DIR/writers.out" 'number of transactions actually processed')
RTX=$(field "$DIR/readers.out" 'number of transactions actually processed')
FAILED=$(( $(field "$DIR/writers.out" 'number of failed transactions') + $(field "$DIR/readers.out" 'number of failed transactions') ))
AFTER=$(q -c "SELECT count(*) FROM scans")
sql_knn_check_functions | sed 's/FROM t /FROM scans /' | q
q >"$DIR/checks.txt" <<SQL
SELECT 'no failed transactions: ' || ($FAILED = 0 AND $WTX > 0 AND $RTX > 0);
SELECT 'rows = before + writer transactions x $ROWS_PER_TX: ' || ($AFTER = $BEFORE + $WTX * $ROWS_PER_TX);
-- run_without(query, settings...): the query's bigint[] answer, planned with those enable_* off
CREATE FUNCTION run_without(query text, VARIADIC off text[]) RETURNS bigint[] LANGUAGE plpgsql AS \$f\$
DECLARE r bigint[]; BEGIN
  PERFORM set_config(off[i], 'off', true) FROM generate_subscripts(off, 1) i;
  EXECUTE query INTO r; RETURN r; END \$f\$;
-- the same query through the index and through a sequential scan + sort (ties by ctid, as the index breaks them)
SELECT 'index scan = seq scan: ' || bool_and(
         run_without(format('SELECT array_agg(id) FROM (SELECT id FROM scans WHERE grp = %s ORDER BY embedding <~> %L LIMIT 10) s', qid % 5, embedding), 'enable_seqscan')
       = run_without(format('SELECT array_agg(id) FROM (SELECT id FROM scans WHERE grp = %s ORDER BY l2v_similarity(%L, embedding) DESC, ctid LIMIT 10) s', qid % 5, embedding), 'enable_indexscan', 'enable_bitmapscan')
       AND run_without(format('SELECT answer(%L, 50)', embedding), 'enable_seqscan')
         = run_without(format('SELECT brute(%L, 50)', embedding), 'enable_indexscan', 'enable_bitmapscan'))
  FROM queries WHERE qid <= 5;
SELECT 'l2v_topk = seq scan: ' || bool_and(
         (SELECT array_agg(id ORDER BY similarity DESC, id) FROM l2v_topk(embedding, 20))
       = run_without(format('SELECT array_agg(id) FROM (SELECT id FROM scans ORDER BY l2v_similarity(%L, embedding) DESC, id LIMIT 20) s', embedding), 'enable_indexscan', 'enable_bitmapscan'))
  FROM queries WHERE qid <= 5;
$(sql_index_check scans_l2v)
SQL
cat "$DIR/checks.txt"
log "rows: $BEFORE before, $AFTER after, $WTX writer transactions x $ROWS_PER_TX; $RTX reader transactions"
expected=4; grep -q '^l2v_index_check' "$DIR/checks.txt" && expected=5
if grep -q ': false' "$DIR/checks.txt" || [ "$(grep -c ': true' "$DIR/checks.txt")" -ne $expected ]; then
    log "load test FAILED"; tail -5 "$DIR/writers.out" "$DIR/readers.out"; exit 1
fi
log "load test passed"
