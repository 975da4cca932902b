#!/usr/bin/env bash
# Benchmark of top-k search inside PostgreSQL (issue 4's table), on real embeddings: every
# scan of ../shared/data/{fullrate,carmen-corrected} ingested and encoded with `l2v ingest`
# (l2v_encode, the shipped model), tiled to N rows with small perturbations (Gaussian,
# σ = 0.0228 per dimension, as in the core benchmark), queries = random rows + the same noise.
#
#   scripts/bench_index.sh                      # N = 100000 and 1000000, k = 200
#   L2V_BENCH_NS="100000" L2V_BENCH_QUERIES=10 scripts/bench_index.sh
#
# Connects with the usual libpq variables (PGHOST, PGPORT, PGUSER) as a superuser and
# (re)creates the database l2v_bench. One backend; the exact plans run on 1 thread and on
# every core (l2v.threads, at most 8). Per N it prints, over the same queries: an L2 seq
# scan of the same rows as 32-d points (contrib `cube`, `ORDER BY c <-> q LIMIT k`: the
# yardstick, its p50 is the ratio column's denominator), the linear scan in SQL (seq scan
# + top-N sort by the similarity), l2v_topk without an index
# (the extension's brute-force block kernel over every row), the l2v index (Algorithm 1 with
# certified pruning, exact) through ORDER BY <~> LIMIT k and through l2v_topk (both
# l2v_topk plans also with l2v.topk_direct_read = off: reading through an SQL query, as
# before the direct read of src/direct_read.rs), the index in
# anytime mode (l2v.max_evaluations) at the smallest budget (in rows) with mean recall ≥ 0.99 and none below 0.9, leaves
# taken by bound and (l2v.anytime_order = distance) by box distance; rows
# scored per query; index build time and bytes per row; insert throughput into the indexed
# table; l2v_index_check time. Then the same index under a distance-like synthetic model
# (sigmoid(4 − ‖q − v‖₁), one IBP bounds tightly) to show what the pruning does when the
# bounds are tight. Exactness is checked against the seq scan's similarities.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
NS="${L2V_BENCH_NS:-100000 1000000}"; K="${L2V_BENCH_K:-200}"; Q="${L2V_BENCH_QUERIES:-20}"
QSEQ="${L2V_BENCH_SEQ_QUERIES:-5}"   # the slow linear plans run on the first QSEQ queries
T="${L2V_BENCH_THREADS:-$(nproc)}"; [ "$T" -le 8 ] || T=8   # "all cores": l2v.threads' cap
DATA="${L2V_DATA_DIR:-$ROOT/../shared/data}"
PSQL=(psql -X -q -v ON_ERROR_STOP=1 -At)
export PGOPTIONS="${PGOPTIONS:-} -c client_min_messages=warning"
[ -d "$DATA/fullrate" ] || { echo "SKIP: no real data at $DATA"; exit 0; }
python3 -c "import numpy" 2>/dev/null || { echo "bench_index.sh: needs python3 with numpy (scripts/bench_rows.py makes the rows)" >&2; exit 1; }
L2V="$ROOT/target/release/l2v"
[ -x "$L2V" ] || (cd "$ROOT" && cargo build --release -q -p l2v-cli)

BUNDLE="$(mktemp -d /tmp/l2v-bench-model.XXXXXX)"; chmod 755 "$BUNDLE"
trap 'rm -rf "$BUNDLE"' EXIT
cp "$ROOT"/models/{manifest.json,encoder.onnx,reference.json} "$BUNDLE"/
python3 - "$BUNDLE" <<'PY'
import hashlib, json, sys
d = sys.argv[1]; D = 32
w1 = [[(-1.0 if j == i else 0.0) for j in range(D)] + [(1.0 if j == i else 0.0) for j in range(D)] for i in range(D)] \
   + [[(1.0 if j == i else 0.0) for j in range(D)] + [(-1.0 if j == i else 0.0) for j in range(D)] for i in range(D)]
w2 = [[1.0] * (2 * D)] + [[0.0] * (2 * D) for _ in range(15)]
w3 = [[-1.0] + [0.0] * 15]
mlp = {"format": "l2v-similarity-mlp/1", "embedding_dim": D, "layers": [
    {"weight": w1, "bias": [0.0] * (2 * D)}, {"weight": w2, "bias": [0.0] * 16}, {"weight": w3, "bias": [4.0]}]}
b = json.dumps(mlp).encode(); open(f"{d}/similarity.json", "wb").write(b)
m = json.load(open(f"{d}/manifest.json")); m["files"]["similarity"]["sha256"] = hashlib.sha256(b).hexdigest()
m["model_id"] = "bench-l1kernel"; json.dump(m, open(f"{d}/manifest.json", "w"), indent=1)
PY

"${PSQL[@]}" -d postgres -c "DROP DATABASE IF EXISTS l2v_bench" -c "CREATE DATABASE l2v_bench"
DB=(-d l2v_bench)
URL="dbname=l2v_bench${PGHOST:+ host=$PGHOST}${PGPORT:+ port=$PGPORT}${PGUSER:+ user=$PGUSER}"
t0=$(date +%s.%N)
"$L2V" ingest "$DATA"/fullrate/*.scans.txt.gz "$DATA"/carmen-corrected/*.log.gz --db "$URL" --jobs 1 >/dev/null
REAL=$("${PSQL[@]}" "${DB[@]}" -c "SELECT count(*) FROM l2v_scans WHERE embedding IS NOT NULL")
echo "# Index benchmark (issues 4 and 12)"
echo
echo "Command: \`PGHOST=… PGPORT=… L2V_BENCH_NS=\"$NS\" L2V_BENCH_QUERIES=$Q scripts/bench_index.sh\` ($(date -u +%F), laser2vec $("${PSQL[@]}" "${DB[@]}" -c "SELECT extversion FROM pg_extension WHERE extname = 'laser2vec'"), similarity.json sha256 $(sha256sum "$ROOT/models/similarity.json" | cut -c1-16)…)  "
echo "# $REAL real scans ingested and encoded in $(printf '%.0f' "$(echo "$(date +%s.%N) - $t0" | bc)") s; model $("${PSQL[@]}" "${DB[@]}" -c "SELECT l2v_model_info()->>'model_id'")"
echo "# $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores visible; load average at start: $(cut -d' ' -f1-3 /proc/loadavg); shared_buffers $("${PSQL[@]}" "${DB[@]}" -c 'SHOW shared_buffers') (at 1M rows the index is ~175 MB and the table ~160 MB: below ~1GB, scans also read pages from the OS cache)"

"${PSQL[@]}" "${DB[@]}" <<'SQL'
SET check_function_bodies = off;
CREATE EXTENSION IF NOT EXISTS cube;
SELECT setseed(0.42);
CREATE TABLE real_emb AS SELECT row_number() OVER (ORDER BY log_id, seq) - 1 AS rid, embedding::real[] AS v
  FROM l2v_scans WHERE embedding IS NOT NULL;
-- 4096 perturbations, σ = 0.0228 per dimension (Box–Muller)
CREATE TABLE noise AS SELECT n, array_agg((0.0228 * sqrt(-2 * ln(1 - random())) * cos(2 * pi() * random()))::real ORDER BY d) AS e
  FROM generate_series(0, 4095) n, generate_series(1, 32) d GROUP BY n;
CREATE FUNCTION plus(a real[], b real[]) RETURNS l2v_embedding LANGUAGE sql IMMUTABLE AS
  $$ SELECT array_agg(a[d] + b[d] ORDER BY d)::l2v_embedding FROM generate_series(1, 32) d $$;
-- Times one plan over the queries; checks each answer's similarities against the seq scan's.
CREATE FUNCTION bench_run(plan text, k int, nq int, budget int DEFAULT 0, threads int DEFAULT 0)
RETURNS TABLE(qid int, ms float8, scored bigint, ids bigint[]) LANGUAGE plpgsql AS $$
DECLARE r record; t0 timestamptz;
BEGIN
  PERFORM set_config('l2v.max_evaluations', budget::text, true);
  PERFORM set_config('l2v.threads', threads::text, true);
  PERFORM set_config('enable_indexscan', CASE WHEN plan IN ('index', 'index_distance', 'topk', 'topk_sql') THEN 'on' ELSE 'off' END, true);
  PERFORM set_config('enable_seqscan', CASE WHEN plan IN ('index', 'index_distance', 'topk', 'topk_sql') THEN 'off' ELSE 'on' END, true);
  -- index_distance: an anytime scan that takes leaves by box distance (l2v.anytime_order)
  PERFORM set_config('l2v.anytime_order', CASE WHEN plan = 'index_distance' THEN 'distance' ELSE 'bounds' END, true);
  -- *_sql: l2v_topk reading through an SQL query (its path before the direct read)
  PERFORM set_config('l2v.topk_direct_read', CASE WHEN plan LIKE '%\_sql' THEN 'off' ELSE 'on' END, true);
  FOR r IN SELECT qq.qid, qq.q FROM queries qq WHERE qq.qid <= nq ORDER BY qq.qid LOOP
    qid := r.qid;
    t0 := clock_timestamp();
    IF plan LIKE 'topk%' THEN
      SELECT array_agg(id ORDER BY similarity DESC, id) INTO ids FROM l2v_topk(r.q, k, 'bench');
    ELSIF plan = 'l2seq' THEN
      SELECT array_agg(id) INTO ids FROM (SELECT id FROM bench_l2 ORDER BY c OPERATOR(public.<->) public.cube(r.q::real[]::float8[]) LIMIT k) s;
    ELSIF plan = 'seqscan' THEN
      -- by the similarity itself: ORDER BY <~> sorts by 1 − similarity in float4, which
      -- ties rows whose similarities differ, so its order could not be compared exactly
      SELECT array_agg(id) INTO ids FROM (SELECT id FROM bench ORDER BY l2v_similarity(r.q, embedding) DESC, ctid LIMIT k) s;
    ELSE
      SELECT array_agg(id) INTO ids FROM (SELECT id FROM bench ORDER BY embedding <~> r.q LIMIT k) s;
    END IF;
    ms := extract(epoch FROM clock_timestamp() - t0) * 1000;
    scored := CASE WHEN plan IN ('index', 'index_distance') THEN (l2v_last_scan_stats()->>'rows_scored')::bigint
                   WHEN plan LIKE 'topk%' THEN (l2v_last_scan_stats()->>'rows_scored')::bigint
                   ELSE (SELECT count(*) FROM bench) END;
    RETURN NEXT;
  END LOOP;
END $$;
CREATE FUNCTION sims(q l2v_embedding, ids bigint[]) RETURNS real[] LANGUAGE sql AS
  $$ SELECT array_agg(l2v_similarity(q, b.embedding) ORDER BY o) FROM unnest(ids) WITH ORDINALITY u(id, o) JOIN bench b USING (id) $$;
SQL

# the tiles of every N's rows, dumped once for scripts/bench_rows.py
TILES="$BUNDLE/tiles"; mkdir "$TILES"
"${PSQL[@]}" "${DB[@]}" -c "COPY real_emb (rid, v) TO STDOUT" > "$TILES/real"
"${PSQL[@]}" "${DB[@]}" -c "COPY noise (n, e) TO STDOUT" > "$TILES/noise"

# anytime_ladder PLAN RUN: runs bench_run(RUN) at budgets of 2,000 … 1,000,000 rows (absolute: the
# rows an anytime query needs grow far slower than N, so fractions of N started a 10M run at
# 50,000 rows), below N, into runs as PLAN, smallest first, until mean recall ≥ 0.99 with no
# query below 0.9 (issue 12's bar); prints "B rows: R (worst W);" each.
# Each budget's queries run once untimed first, in the same session (as the exact index plans
# do): the times are of a server whose pages and directory are in memory, not of the first
# touch of each leaf, which read it from the OS (a fresh backend per budget, and a larger
# budget reads leaves the smaller ones did not).
anytime_ladder() {
  local out="" b rec
  for b in 2000 3000 5000 6000 7000 7500 8000 8750 10000 12500 15000 20000 30000 50000 100000 200000 500000 1000000; do
    [ "$b" -lt "$N" ] || break
    rec=$("${PSQL[@]}" "${DB[@]}" <<SQL
DO \$\$ BEGIN PERFORM count(*) FROM bench_run('$2', $K, $Q, $b); END \$\$;
INSERT INTO runs SELECT '$1', *, $b FROM bench_run('$2', $K, $Q, $b);
SELECT round(avg(x), 3) || ' ' || round(min(x), 3) FROM (
  SELECT cardinality(ARRAY(SELECT unnest(r.ids) INTERSECT SELECT unnest(t.ids)))::numeric / $K AS x
    FROM runs r JOIN truth t USING (qid) WHERE r.plan = '$1' AND r.budget = $b) s;
SQL
)
    out="$out $b rows: ${rec% *} (worst ${rec#* });"
    if [ "$(echo "${rec% *} >= 0.99 && ${rec#* } >= 0.9" | bc)" = 1 ]; then break; fi
  done
  echo "$out"
}
row() { printf '| %9s | %-52s | %8s | %8s | %8s | %11s | %7s | %s |\n' "$@"; }
for N in $NS; do
  echo
  echo "## N = $N, top-$K, $Q queries ($QSEQ for the linear plans)"
  echo
  row N plan "p50 ms" "p95 ms" "÷ L2" "rows scored" recall notes
  row ---: --- ---: ---: ---: ---: ---: ---
  "${PSQL[@]}" "${DB[@]}" -c "DROP TABLE IF EXISTS bench, bench_l2, queries, truth, runs" \
    -c "CREATE TABLE bench (id bigint, embedding l2v_embedding)"
  # row i = real_emb[i mod R] (+ noise[(i · 2654435761) mod 4096] from i = R on), made by
  # scripts/bench_rows.py bit for bit as SQL would (SQL took minutes a million rows)
  python3 "$ROOT/scripts/bench_rows.py" "$N" "$TILES/real" "$TILES/noise" \
    | "${PSQL[@]}" "${DB[@]}" -c "COPY bench FROM STDIN (FORMAT binary)"
  "${PSQL[@]}" "${DB[@]}" <<SQL
VACUUM ANALYZE bench;
CREATE TABLE bench_l2 AS SELECT id, public.cube(embedding::real[]::float8[]) AS c FROM bench;
VACUUM ANALYZE bench_l2;
SELECT l2v_register_collection('bench');
-- the same queries in every run (setseed holds for this session only)
SELECT setseed(0.7);
CREATE TABLE queries AS SELECT row_number() OVER ()::int AS qid, plus(embedding::real[], (SELECT e FROM noise WHERE n = 7)) AS q
  FROM (SELECT embedding FROM bench ORDER BY random(), id LIMIT $Q) s;
CREATE TABLE runs (plan text, qid int, ms float8, scored bigint, ids bigint[], budget int DEFAULT 0, threads int DEFAULT 1);
INSERT INTO runs SELECT 'l2seq', * FROM bench_run('l2seq', $K, $Q);
INSERT INTO runs SELECT 'seqscan', * FROM bench_run('seqscan', $K, $QSEQ);
INSERT INTO runs SELECT 'topk_noindex', *, 0, 1 FROM bench_run('topk_noindex', $K, $QSEQ, 0, 1);
INSERT INTO runs SELECT 'topk_noindex', *, 0, $T FROM bench_run('topk_noindex', $K, $Q, 0, $T);
INSERT INTO runs SELECT 'topk_noindex_sql', *, 0, $T FROM bench_run('topk_noindex_sql', $K, $Q, 0, $T);
SQL
  build=$("${PSQL[@]}" "${DB[@]}" <<SQL
CREATE TEMP TABLE t0 AS SELECT clock_timestamp() AS t;
CREATE INDEX bench_l2v ON bench USING l2v (embedding);
SELECT round(extract(epoch FROM clock_timestamp() - t)::numeric, 1) || ' ' || round(pg_relation_size('bench_l2v')::numeric / $N, 1) FROM t0;
SQL
)
  "${PSQL[@]}" "${DB[@]}" <<SQL
DO \$\$ BEGIN PERFORM count(*) FROM bench_run('index', $K, $Q, 0, 1); PERFORM count(*) FROM bench_run('topk', $K, $Q, 0, 1); END \$\$;
INSERT INTO runs SELECT 'index', *, 0, 1 FROM bench_run('index', $K, $Q, 0, 1);
INSERT INTO runs SELECT 'topk', *, 0, 1 FROM bench_run('topk', $K, $Q, 0, 1);
INSERT INTO runs SELECT 'index', *, 0, $T FROM bench_run('index', $K, $Q, 0, $T);
INSERT INTO runs SELECT 'topk', *, 0, $T FROM bench_run('topk', $K, $Q, 0, $T);
INSERT INTO runs SELECT 'topk_sql', *, 0, 1 FROM bench_run('topk_sql', $K, $Q, 0, 1);
-- the exact answer of each query, checked against the seq scan where it ran
CREATE TABLE truth AS SELECT qid, ids FROM runs WHERE plan = 'index' AND threads = 1;
SQL
  # anytime: budgets in rows, smallest first, until mean recall ≥ 0.99 (worst ≥ 0.9); leaves by
  # bound (plan anytime) and by box distance (anytime_distance, l2v.anytime_order = distance)
  ladder=$(anytime_ladder anytime index); ladder_d=$(anytime_ladder anytime_distance index_distance)
  "${PSQL[@]}" "${DB[@]}" <<SQL
WITH s AS (
  SELECT r.plan, r.budget, r.threads, percentile_cont(0.5) WITHIN GROUP (ORDER BY r.ms) AS p50, percentile_cont(0.95) WITHIN GROUP (ORDER BY r.ms) AS p95,
         avg(r.scored) AS scored,
         avg(cardinality(ARRAY(SELECT unnest(r.ids) INTERSECT SELECT unnest(t.ids)))::numeric / $K) AS recall,
         min(cardinality(ARRAY(SELECT unnest(r.ids) INTERSECT SELECT unnest(t.ids)))::numeric / $K) AS worst,
         bool_and(r.plan IN ('anytime', 'anytime_distance', 'l2seq') OR r.ids = t.ids OR sims(q.q, r.ids) = sims(q.q, t.ids)) AS same
    FROM runs r JOIN truth t USING (qid) JOIN queries q USING (qid) GROUP BY r.plan, r.budget, r.threads),
l2 AS (SELECT p50 FROM s WHERE plan = 'l2seq'),
exact AS (SELECT bool_and(sims(q.q, r.ids) = sims(q.q, t.ids)) AS ok FROM runs r JOIN truth t USING (qid) JOIN queries q USING (qid) WHERE r.plan = 'seqscan')
SELECT format('| %9s | %-52s | %8s | %8s | %8s | %11s | %7s | %s |', $N,
  CASE plan WHEN 'l2seq' THEN 'L2 seq scan, cube <-> (32 float8; not the similarity)'
            WHEN 'seqscan' THEN 'linear scan in SQL (seq scan + top-N sort)'
            WHEN 'topk_noindex' THEN 'l2v_topk, no index (brute-force kernel)'
            WHEN 'topk_noindex_sql' THEN 'l2v_topk, no index, read through SQL'
            WHEN 'index' THEN 'l2v index, exact (ORDER BY <~> LIMIT k)'
            WHEN 'topk' THEN 'l2v index, exact (l2v_topk)'
            WHEN 'topk_sql' THEN 'l2v index, exact (l2v_topk read through SQL)'
            WHEN 'anytime_distance' THEN 'l2v index, anytime by distance (max_evaluations ' || budget || ')'
            ELSE 'l2v index, anytime by bound (max_evaluations ' || budget || ')' END
    || CASE WHEN plan IN ('topk_noindex', 'topk_noindex_sql', 'index', 'topk', 'topk_sql') THEN ', ' || threads || CASE threads WHEN 1 THEN ' thread' ELSE ' threads' END ELSE '' END,
  round(p50::numeric, 1), round(p95::numeric, 1), round((p50 / (SELECT p50 FROM l2))::numeric, 2), round(scored),
  CASE WHEN plan = 'l2seq' THEN '' ELSE round(recall, 3)::text END,
  CASE WHEN plan = 'l2seq' THEN 'exact L2 top-k (another metric): the yardstick'
       WHEN plan IN ('anytime', 'anytime_distance') THEN 'approximate; worst query ' || round(worst, 3)
       WHEN plan = 'index' THEN 'exact: same similarities as the seq scan: ' || (SELECT ok FROM exact)
       ELSE 'exact: ' || same END)
FROM s WHERE plan NOT IN ('anytime', 'anytime_distance') OR budget = (SELECT max(budget) FROM runs r WHERE r.plan = s.plan)
ORDER BY CASE plan WHEN 'l2seq' THEN -1 WHEN 'seqscan' THEN 0 WHEN 'topk_noindex' THEN 1 WHEN 'topk_noindex_sql' THEN 1.5
                   WHEN 'index' THEN 2 WHEN 'topk' THEN 3 WHEN 'topk_sql' THEN 3.5 WHEN 'anytime' THEN 4 ELSE 5 END, threads;
SQL
  # The rows are made first (plus() and the noise look-up cost more than the insert), so
  # the time is the INSERT's own: the heap and the l2v index. The same rows into a copy of
  # the table without the index tell the index's share.
  ins=$("${PSQL[@]}" "${DB[@]}" <<SQL
CREATE TEMP TABLE staged AS SELECT $N + i AS id, plus(r.v, (SELECT e FROM noise WHERE n = (i * 40503) % 4096)) AS embedding
  FROM generate_series(0, 9999) i JOIN real_emb r ON r.rid = (i * 7) % (SELECT count(*) FROM real_emb);
CREATE TEMP TABLE plain (LIKE bench);
CREATE TEMP TABLE t0 AS SELECT clock_timestamp() AS t;
INSERT INTO plain SELECT * FROM staged;
CREATE TEMP TABLE t1 AS SELECT clock_timestamp() AS t;
INSERT INTO bench SELECT * FROM staged;
SELECT round(10000 / extract(epoch FROM clock_timestamp() - (SELECT t FROM t1))::numeric) || ' rows/s (without the index: '
       || round(10000 / extract(epoch FROM (SELECT t FROM t1) - (SELECT t FROM t0))::numeric) || ' rows/s)' FROM t0;
SQL
)
  chk=$("${PSQL[@]}" "${DB[@]}" <<SQL
CREATE TEMP TABLE t0 AS SELECT clock_timestamp() AS t;
SELECT (l2v_index_check('bench_l2v')->>'heap_rows_missing') \\g /dev/null
SELECT round(extract(epoch FROM clock_timestamp() - t)::numeric, 1) FROM t0;
SQL
)
  echo
  echo "Anytime mean recall by l2v.max_evaluations:$ladder"
  echo
  echo "The same by box distance (l2v.anytime_order = distance):$ladder_d"
  echo
  echo "N = $N: CREATE INDEX $(cut -d' ' -f1 <<<"$build") s, $(cut -d' ' -f2 <<<"$build") index bytes per row ($(echo "$(cut -d' ' -f2 <<<"$build") - 128" | bc) beyond the 128-byte embedding); INSERT into the indexed table (one statement, 10000 rows made beforehand): $ins; l2v_index_check: $chk s."
  # the same index under the distance-like model, checked against its own seq scan
  "${PSQL[@]}" "${DB[@]}" <<SQL
SET l2v.model_dir = '$BUNDLE';
-- a registered collection is scored only with its own model: this one is scored with another
SELECT l2v_unregister_collection('bench') \\g /dev/null
DROP INDEX bench_l2v;
CREATE INDEX bench_l2v ON bench USING l2v (embedding);
CREATE TEMP TABLE l1 AS SELECT * FROM bench_run('index', $K, $Q, 0, $T);
CREATE TEMP TABLE l1_seq AS SELECT * FROM bench_run('seqscan', $K, $QSEQ);
SELECT format('| %9s | %-52s | %8s | %8s | %8s | %11s | %7s | %s |', $N, 'l2v index, exact, distance-like model, ' || $T || ' threads',
  round(percentile_cont(0.5) WITHIN GROUP (ORDER BY ms)::numeric, 1), round(percentile_cont(0.95) WITHIN GROUP (ORDER BY ms)::numeric, 1), '',
  round(avg(scored)), '',
  'sigmoid(4 − ‖q − v‖₁), certified pruning at work; same similarities as its seq scan: '
    || (SELECT bool_and(sims(q.q, a.ids) = sims(q.q, b.ids)) FROM l1 a JOIN l1_seq b USING (qid) JOIN queries q USING (qid))) FROM l1;
SQL
done
