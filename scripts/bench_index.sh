#!/usr/bin/env bash
# Benchmark of the l2v index: exact indexed top-k vs a sequential scan + sort, on N synthetic
# embeddings (clusters of rows, like the scans of a robot log: consecutive scans are alike).
#
#   scripts/bench_index.sh            # N=100000, k=200, 20 queries
#   L2V_BENCH_N=20000 scripts/bench_index.sh
#
# Connects with the usual libpq variables (PGHOST, PGPORT, PGUSER), as a superuser, and
# creates the database l2v_bench. Two similarity models are measured:
#   * shipped  — the built-in bundle (the smoke model in models/ is near-constant: its scores
#                of all rows differ by ~1e-4, so no bound can prune and the index scores
#                everything; it shows the index's overhead),
#   * l1kernel — a synthetic 3-layer MLP in the same format, sigmoid(4 − ‖q − v‖₁), a
#                similarity with the spread of a trained model (and one IBP bounds tightly).
set -euo pipefail
N="${L2V_BENCH_N:-100000}"; K="${L2V_BENCH_K:-200}"; Q="${L2V_BENCH_QUERIES:-20}"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PSQL=(psql -X -q -v ON_ERROR_STOP=1 -At)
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
"${PSQL[@]}" "${DB[@]}" <<SQL
CREATE EXTENSION laser2vec;
SELECT setseed(0.42);
CREATE TABLE centres AS SELECT c, array_agg((random() * 2 - 1)::real ORDER BY d) AS v
  FROM generate_series(0, $N / 500) c, generate_series(1, 32) d GROUP BY c;
CREATE TABLE bench (id bigint, embedding l2v_embedding);
INSERT INTO bench SELECT i, (SELECT array_agg(v[d] + (0.1 * sqrt(-2 * ln(1 - random())) * cos(2 * pi() * random()))::real ORDER BY d)
                              FROM generate_series(1, 32) d)::l2v_embedding
  FROM generate_series(1, $N) i JOIN centres ON c = i / 500;
CREATE TABLE queries AS SELECT row_number() OVER () AS qid, embedding AS q FROM bench ORDER BY random() LIMIT $Q;
VACUUM ANALYZE bench;
CREATE FUNCTION bench_run(indexed boolean, k int) RETURNS TABLE(ms float8, scored bigint, exact boolean) LANGUAGE plpgsql AS \$\$
DECLARE r record; t0 timestamptz; got bigint[]; want bigint[];
BEGIN
  FOR r IN SELECT q FROM queries ORDER BY qid LOOP
    PERFORM set_config('enable_indexscan', CASE WHEN indexed THEN 'on' ELSE 'off' END, true);
    t0 := clock_timestamp();
    SELECT array_agg(id) INTO got FROM (SELECT id FROM bench ORDER BY embedding <~> r.q LIMIT k) s;
    ms := extract(epoch FROM clock_timestamp() - t0) * 1000;
    scored := CASE WHEN indexed THEN (l2v_last_scan_stats()->>'rows_scored')::bigint ELSE (SELECT count(*) FROM bench) END;
    PERFORM set_config('enable_indexscan', 'off', true);
    SELECT array_agg(id) INTO want FROM (SELECT id FROM bench ORDER BY l2v_similarity(r.q, embedding) DESC, ctid LIMIT k) s;
    -- compare similarities in order (ties may be listed in either order by the seq sort)
    exact := (SELECT array_agg(l2v_similarity(r.q, b.embedding) ORDER BY o) FROM unnest(got) WITH ORDINALITY u(id, o) JOIN bench b USING (id))
           = (SELECT array_agg(l2v_similarity(r.q, b.embedding) ORDER BY o) FROM unnest(want) WITH ORDINALITY u(id, o) JOIN bench b USING (id));
    RETURN NEXT;
  END LOOP;
END \$\$;
SQL
# same_order: the k rows' similarities, in order, equal a brute-force ORDER BY l2v_similarity DESC.
# (A seq scan sorts by 1 − similarity in float4, which can tie rows whose similarities differ.)
printf '%-9s %-8s %8s %8s %8s %12s %10s %10s %10s\n' model plan N p50_ms p95_ms rows_scored same_order build_s bytes/row
for model in shipped l1kernel; do
  SET=""; [ "$model" = l1kernel ] && SET="SET l2v.model_dir = '$BUNDLE';"
  "${PSQL[@]}" "${DB[@]}" -c "DROP INDEX IF EXISTS bench_l2v" >/dev/null
  build=$("${PSQL[@]}" "${DB[@]}" <<SQL
$SET
SELECT set_config('maintenance_work_mem', '512MB', false) \\g /dev/null
CREATE TEMP TABLE t0 AS SELECT clock_timestamp() AS t;
CREATE INDEX bench_l2v ON bench USING l2v (embedding);
SELECT round(extract(epoch FROM clock_timestamp() - t)::numeric, 2) || ' ' || round(pg_relation_size('bench_l2v')::numeric / $N, 1) FROM t0;
SQL
)
  for indexed in true false; do
    plan=$([ $indexed = true ] && echo index || echo seqscan)
    "${PSQL[@]}" "${DB[@]}" <<SQL
$SET
SELECT format('%-9s %-8s %8s %8s %8s %12s %10s %10s %10s', '$model', '$plan', $N,
              round(percentile_cont(0.5) WITHIN GROUP (ORDER BY ms)::numeric, 1),
              round(percentile_cont(0.95) WITHIN GROUP (ORDER BY ms)::numeric, 1),
              round(avg(scored)), bool_and(exact), split_part('$build', ' ', 1), split_part('$build', ' ', 2))
  FROM bench_run($indexed, $K);
SQL
  done
done
