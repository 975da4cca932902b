#!/usr/bin/env bash
# Benchmark (docs/scale-out.md): one node vs a coordinator over 2 postgres_fdw shards, all on
# this machine (127.0.0.1). The 910 distinct real intel scans encoded with l2v_encode, tiled
# to N rows with small perturbations (as scripts/bench_index.sh); the single node's table and
# the sharded collection (scripts/l2v_shard.sql, PARTITION BY HASH (id)) hold the same rows,
# each with l2v indexes. Q queries, top-K: p50/p95 of ORDER BY embedding <~> q LIMIT K and of
# l2v_topk(q, K) at the single node and at the coordinator, each shard's own ORDER BY (its
# rows scored, from l2v_last_scan_stats) and the coordinator's overhead; answers compared.
# Usage: tests/shard/bench.sh   (L2V_SHARD_BENCH_N=200000 L2V_SHARD_BENCH_Q=20 L2V_SHARD_BENCH_K=200)
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
N="${L2V_SHARD_BENCH_N:-200000}"; Q="${L2V_SHARD_BENCH_Q:-20}"; K="${L2V_SHARD_BENCH_K:-200}"
throwaway_cluster shardbench "${L2V_SHARD_BENCH_PORT:-54420}"
COORD="$DIR/data"; S1="$DIR/s1"; S2="$DIR/s2"
trap 'cluster_stop "$S1"; cluster_stop "$S2"; cluster_stop "$COORD"; [ -n "${L2V_KEEP:-}" ] || rm -rf "$DIR"' EXIT
P1="$(free_port $((PORT + 1)))"; cluster_start "$S1" "$P1"
P2="$(free_port $((P1 + 1)))"; cluster_start "$S2" "$P2"
c() { psql_at "$COORD" "$PORT" coord -At "$@"; }
sh() { if [ "$1" = 1 ]; then shift; psql_at "$S1" "$P1" shard -At "$@"; else shift; psql_at "$S2" "$P2" shard -At "$@"; fi; }
psql_at "$COORD" "$PORT" postgres -c "CREATE DATABASE coord" -c "CREATE DATABASE single" >/dev/null
one() { psql_at "$COORD" "$PORT" single -At "$@"; }   # the single node: a database of its own (no helper there)
one -c "CREATE EXTENSION laser2vec" >/dev/null
for i in 1 2; do sh "$i" -d postgres -c "CREATE DATABASE shard" >/dev/null; done
c -c "CREATE EXTENSION laser2vec" >/dev/null
load_carmen_scans "$COORD" "$PORT" coord raw intel-corrected.log.gz 3000 >/dev/null || { log "no real data at $L2V_DATA_DIR/carmen-corrected: benchmark skipped"; exit 0; }
t0=$(date +%s)
c >/dev/null <<SQL
SELECT setseed(0.42);
CREATE TABLE real_emb AS SELECT row_number() OVER (ORDER BY min(id)) - 1 AS rid, (array_agg(e))[1]::real[] AS v FROM (
  SELECT id, l2v_encode(ranges, angle_min, angle_increment, range_max) AS e FROM raw) s GROUP BY e::real[]::text;
CREATE TABLE noise AS SELECT n, array_agg((0.0228 * sqrt(-2 * ln(1 - random())) * cos(2 * pi() * random()))::real ORDER BY d) AS e
  FROM generate_series(0, 4095) n, generate_series(1, 32) d GROUP BY n;
CREATE FUNCTION plus(a real[], b real[]) RETURNS l2v_embedding LANGUAGE sql IMMUTABLE AS
  \$\$ SELECT array_agg(a[d] + b[d] ORDER BY d)::l2v_embedding FROM generate_series(1, 32) d \$\$;
CREATE TABLE single (id bigint PRIMARY KEY, grp int, embedding l2v_embedding);
INSERT INTO single SELECT i, i % 5, CASE WHEN i < (SELECT count(*) FROM real_emb) THEN r.v::l2v_embedding
                                 ELSE plus(r.v, (SELECT e FROM noise WHERE n = (i * 2654435761) % 4096)) END
  FROM generate_series(0, $N - 1) i JOIN real_emb r ON r.rid = i % (SELECT count(*) FROM real_emb);
CREATE TABLE queries AS SELECT row_number() OVER ()::int AS qid, plus(embedding::real[], (SELECT e FROM noise WHERE n = 7)) AS q
  FROM (SELECT embedding FROM single ORDER BY random() LIMIT $Q) s;
\i $L2V_ROOT/scripts/l2v_shard.sql
CREATE TABLE scans (id bigint NOT NULL, grp int, embedding l2v_embedding) PARTITION BY HASH (id);
SELECT l2v_register_collection('scans');
SELECT l2v_shard.add_shard('scans', 'shard1', '127.0.0.1', $P1, 'shard', 'FOR VALUES WITH (MODULUS 2, REMAINDER 0)', 'postgres');
SELECT l2v_shard.add_shard('scans', 'shard2', '127.0.0.1', $P2, 'shard', 'FOR VALUES WITH (MODULUS 2, REMAINDER 1)', 'postgres');
SQL
log "$N rows generated at the coordinator ($(( $(date +%s) - t0 )) s); loading the shards"
one -c "CREATE TABLE single (id bigint PRIMARY KEY, grp int, embedding l2v_embedding)" -c "CREATE TABLE queries (qid int, q l2v_embedding)"
c -c "COPY single TO STDOUT" | one -c "COPY single FROM STDIN"
c -c "COPY queries TO STDOUT" | one -c "COPY queries FROM STDIN"
one -c "CREATE INDEX single_l2v ON single USING l2v (embedding)" -c "VACUUM ANALYZE single" -c "SELECT l2v_register_collection('single')" >/dev/null
for i in 1 2; do sh "$i" -c "DROP INDEX scans_l2v"; done
c -c "ALTER SERVER shard1 OPTIONS (ADD batch_size '1000')" -c "ALTER SERVER shard2 OPTIONS (ADD batch_size '1000')" \
  -c "INSERT INTO scans SELECT * FROM single" -c "ANALYZE scans" >/dev/null
for i in 1 2; do
    sh "$i" -c "CREATE INDEX scans_l2v ON scans USING l2v (embedding)" -c "VACUUM ANALYZE scans"
    c -c "COPY queries TO STDOUT" | sh "$i" -c "CREATE TABLE queries (qid int, q l2v_embedding)" -c "COPY queries FROM STDIN"
done
c -c "SELECT * FROM l2v_shard.check_models('scans')" >/dev/null

TIMER="CREATE FUNCTION bench_run(plan text, tab text, k int) RETURNS TABLE(qid int, ms float8, scored bigint, ids bigint[]) LANGUAGE plpgsql AS \$f\$
DECLARE r record; t0 timestamptz;
BEGIN
  FOR r IN SELECT qq.qid, qq.q FROM queries qq ORDER BY qq.qid LOOP
    qid := r.qid; t0 := clock_timestamp();
    IF plan = 'topk' THEN
      EXECUTE format('SELECT array_agg(id ORDER BY similarity DESC, id) FROM l2v_topk(\$1, %s, %L)', k, tab) INTO ids USING r.q;
    ELSE
      EXECUTE format('SELECT array_agg(id) FROM (SELECT id FROM %I ORDER BY embedding <~> \$1 LIMIT %s) s', tab, k) INTO ids USING r.q;
    END IF;
    ms := extract(epoch FROM clock_timestamp() - t0) * 1000;
    scored := CASE WHEN to_regclass(tab) IS NOT NULL AND (SELECT relkind FROM pg_class WHERE oid = to_regclass(tab)) = 'r'
                   THEN (l2v_last_scan_stats()->>'rows_scored')::bigint END;
    RETURN NEXT;
  END LOOP;
END \$f\$;"
SUMMARY="SELECT plan, round(percentile_cont(0.5) WITHIN GROUP (ORDER BY ms)::numeric, 1), round(percentile_cont(0.95) WITHIN GROUP (ORDER BY ms)::numeric, 1),
               coalesce(round(avg(scored))::text, '') FROM runs GROUP BY plan ORDER BY plan"
one -c "$TIMER" -c "CREATE TABLE runs (plan text, qid int, ms float8, scored bigint, ids bigint[])" >/dev/null
c -c "$TIMER" -c "CREATE TABLE runs (plan text, qid int, ms float8, scored bigint, ids bigint[])" >/dev/null
for i in 1 2; do sh "$i" -c "$TIMER" -c "CREATE TABLE runs (plan text, qid int, ms float8, scored bigint, ids bigint[])" >/dev/null; done
for rep in warm timed; do   # a warm-up round (caches, connections), then the timed one
    one -c "TRUNCATE runs" \
      -c "INSERT INTO runs SELECT '1 node: ORDER BY <~> LIMIT $K', * FROM bench_run('order', 'single', $K)" \
      -c "INSERT INTO runs SELECT '1 node: l2v_topk', * FROM bench_run('topk', 'single', $K)" >/dev/null
    c -c "TRUNCATE runs" \
      -c "INSERT INTO runs SELECT '2 shards: coordinator ORDER BY <~> LIMIT $K', * FROM bench_run('order', 'scans', $K)" \
      -c "INSERT INTO runs SELECT '2 shards: coordinator l2v_topk', * FROM bench_run('topk', 'scans', $K)" >/dev/null
    for i in 1 2; do sh "$i" -c "TRUNCATE runs" -c "INSERT INTO runs SELECT 'shard$i alone: ORDER BY <~> LIMIT $K', * FROM bench_run('order', 'scans', $K)" >/dev/null; done
done
# Answers compared: the same kind of query, by ids in order, else by the similarities in order
# (rows whose float4 <~> ties may come in another order, or swap at the LIMIT).
one -c "COPY runs TO STDOUT" | c -c "COPY runs FROM STDIN"
c -c "CREATE FUNCTION sims(q l2v_embedding, ids bigint[]) RETURNS real[] LANGUAGE sql AS
      \$\$ SELECT array_agg(l2v_similarity(q, b.embedding) ORDER BY o) FROM unnest(ids) WITH ORDINALITY u(id, o) JOIN scans b USING (id) \$\$" >/dev/null
cmp_sql="FROM runs a JOIN runs b USING (qid) JOIN queries USING (qid) WHERE a.plan LIKE '1 node: %' AND b.plan LIKE '2 shards: coordinator %'
           AND substr(a.plan, 9) = substr(b.plan, 23)"
ids_differ=$(c -c "SELECT count(*) $cmp_sql AND a.ids IS DISTINCT FROM b.ids")
wrong=$(c -c "SELECT count(*) $cmp_sql AND sims(q, a.ids) IS DISTINCT FROM sims(q, b.ids)")
# where they differ: the plan, the query, the first rank that differs and both similarities there
c -c "SELECT 'differs: ' || b.plan || ', query ' || qid || ', rank ' || r || ': ' || x || ' vs ' || y FROM (
        SELECT b.plan, qid, (SELECT min(o) FROM unnest(sims(q, a.ids), sims(q, b.ids)) WITH ORDINALITY u(x, y, o) WHERE x IS DISTINCT FROM y) AS r,
               sims(q, a.ids) AS sa, sims(q, b.ids) AS sb $cmp_sql) b, LATERAL (SELECT sa[r] AS x, sb[r] AS y) z WHERE r IS NOT NULL" >&2

n1=$(sh 1 -c "SELECT count(*) FROM scans"); n2=$(sh 2 -c "SELECT count(*) FROM scans")
echo "Command: \`tests/shard/bench.sh\` (L2V_SHARD_BENCH_N=$N, Q=$Q, K=$K), $(date -u +%F), $(nproc) cores, load average at end: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "Rows: $N (shard1 $n1, shard2 $n2). Coordinator answers whose ids differ from the single node's: $ids_differ of $((2 * Q)); whose similarities differ: $wrong."
echo
echo "| plan | p50 ms | p95 ms | rows scored (mean) |"
echo "|---|---:|---:|---:|"
{ c -c "$SUMMARY"; sh 1 -c "$SUMMARY"; sh 2 -c "$SUMMARY"; } | awk -F'|' '{ printf "| %s | %s | %s | %s |\n", $1, $2, $3, $4 }'
