#!/usr/bin/env bash
# l2v_topk without an index, per scoring kernel (l2v.kernel), in SQL: the 910 real intel
# scans embedded and tiled to 200,200 rows with small perturbations, k = 200, three
# queries each (after one warm-up), in a throwaway cluster; also checks that the fastest
# path returns exactly the f32-scalar answer. Expects the extension installed.
# Usage: scripts/bench_kernels_sql.sh [TILES] (default 220 copies of each scan)
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
TILES="${1:-220}"
throwaway_cluster kbench "${L2V_BENCH_PORT:-54520}"
P() { psql_at "$DIR/data" "$PORT" postgres -At "$@"; }
load_carmen_scans "$DIR/data" "$PORT" postgres raw intel-corrected.log.gz 910 >/dev/null \
    || { log "no real data at $L2V_DATA_DIR/carmen-corrected"; exit 1; }
P -c "CREATE EXTENSION laser2vec" \
  -c "CREATE TABLE base AS SELECT id, l2v_encode(ranges, angle_min, angle_increment, range_max) e FROM raw" \
  -c "CREATE TABLE t AS SELECT (b.id * 1000 + g)::bigint AS id,
        (SELECT array_agg((x + 0.01 * sin(g * 7.1 + i))::real) FROM unnest(b.e::real[]) WITH ORDINALITY u(x, i))::l2v_embedding AS embedding
        FROM base b, generate_series(1, $TILES) g" \
  -c "SELECT l2v_register_collection('t')" >/dev/null
echo "l2v_topk(q, 200) without an index, $(P -c "SELECT count(*) FROM t") rows, $(nproc) cores, $(date -u +%F)"
echo
echo "| l2v.kernel | ms per query (3 queries) |"
echo "|---|---|"
for k in f32-avx512 bf16-amx; do
    ms=$(P -c "SET l2v.kernel = '$k'" -c "SELECT count(*) FROM l2v_topk((SELECT embedding FROM t WHERE id = 5001), 200)" -c "\\timing on" \
           -c "SELECT count(*) FROM l2v_topk((SELECT embedding FROM t WHERE id = 5001), 200)" \
           -c "SELECT count(*) FROM l2v_topk((SELECT embedding FROM t WHERE id = 70003), 200)" \
           -c "SELECT count(*) FROM l2v_topk((SELECT embedding FROM t WHERE id = 400017), 200)" | grep '^Time' | awk '{print $2}' | paste -sd' ')
    echo "| $k | $ms |"
done
answer() { P -c "SET l2v.kernel = '$1'" -c "SELECT array_agg(id ORDER BY similarity DESC, id) FROM l2v_topk((SELECT embedding FROM t WHERE id = 70003), 200)"; }
same=$([ "$(answer bf16-amx)" = "$(answer f32-scalar)" ] && echo true || echo false)
echo
echo "bf16-amx answer = f32-scalar answer: $same"
