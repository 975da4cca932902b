#!/usr/bin/env bash
# A sharded collection (issue 15, docs/scale-out.md): a coordinator and two shard clusters on
# 127.0.0.1. The coordinator's table scans is PARTITION BY HASH (id) with two postgres_fdw
# foreign partitions, one per shard, made by scripts/l2v_shard.sql (l2v_shard.add_shard: the
# server ships laser2vec's operators, is async_capable and pins the collection's model; each
# shard has the table, its l2v index and its registration). A single-node table single at
# the coordinator holds the same rows. Real CARMEN scans (intel) encoded with l2v_encode when
# ../shared/data is there, else synthetic embeddings (said so).
# Checked: EXPLAIN VERBOSE shows a Merge Append over the shards' Foreign Scans with the remote
# ORDER BY ... OPERATOR(public.<~>); for every query (>= 20) the coordinator's ORDER BY <~>
# LIMIT k (with and without a filter) and l2v_topk equal the single node's; l2v_shard.
# check_models passes; a stopped shard is an ERROR naming it (ORDER BY and l2v_topk), never a
# partial answer; after a restart the answers are back; a shard whose table is registered
# and indexed with another model fails check_models with an ERROR naming it, and queries fail.
# Expects the extension installed (scripts/setup.sh). L2V_KEEP=1 keeps the directory.
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
throwaway_cluster shard "${L2V_SHARD_PORT:-54410}"
COORD="$DIR/data"; S1="$DIR/s1"; S2="$DIR/s2"
trap 'cluster_stop "$S1"; cluster_stop "$S2"; cluster_stop "$COORD"; [ -n "${L2V_KEEP:-}" ] || rm -rf "$DIR"' EXIT
P1="$(free_port $((PORT + 1)))"; cluster_start "$S1" "$P1"
P2="$(free_port $((P1 + 1)))"; cluster_start "$S2" "$P2"
for sd in "$S1" "$S2"; do   # each shard logs the plans it runs (checked below: its l2v index scans)
    printf "session_preload_libraries = 'auto_explain'\nauto_explain.log_min_duration = 0\n" >>"$sd/postgresql.conf"
    as_postgres "$PG_BIN/pg_ctl" -D "$sd" reload >/dev/null
done
c() { psql_at "$COORD" "$PORT" coord -At "$@"; }
s1() { psql_at "$S1" "$P1" shard -At "$@"; }
s2() { psql_at "$S2" "$P2" shard -At "$@"; }
psql_at "$COORD" "$PORT" postgres -c "CREATE DATABASE coord" >/dev/null
psql_at "$S1" "$P1" postgres -c "CREATE DATABASE shard" >/dev/null
psql_at "$S2" "$P2" postgres -c "CREATE DATABASE shard" >/dev/null
c -c "CREATE EXTENSION laser2vec" >/dev/null
sql_rnd_emb | c >/dev/null

# The rows: distinct embeddings (the robot standing still repeats a scan exactly, and exact
# ties may come in any order), grp for the filtered queries.
if load_carmen_scans "$COORD" "$PORT" coord raw intel-corrected.log.gz 3000 >/dev/null; then
    c -c "CREATE TABLE pool AS SELECT row_number() OVER (ORDER BY min(id))::bigint AS id, (array_agg(e))[1] AS embedding FROM (
            SELECT id, l2v_encode(ranges, angle_min, angle_increment, range_max) AS e FROM raw) s GROUP BY e::real[]::text" >/dev/null
    log "rows: $(c -c 'SELECT count(*) FROM pool') distinct real scans (intel, of 3000) encoded with l2v_encode"
else
    log "no real data at $L2V_DATA_DIR/carmen-corrected: synthetic embeddings"
    c -c "CREATE TABLE pool AS SELECT i::bigint AS id, rnd_emb(i) AS embedding FROM generate_series(1, 3000) i" >/dev/null
fi

# The single node, and the sharded collection made by the helpers.
c >/dev/null <<SQL
CREATE TABLE single (id bigint PRIMARY KEY, grp int, embedding l2v_embedding);
INSERT INTO single SELECT id, id % 5, embedding FROM pool;
CREATE INDEX single_l2v ON single USING l2v (embedding);
SELECT l2v_register_collection('single');
\i $L2V_ROOT/scripts/l2v_shard.sql
CREATE TABLE scans (id bigint NOT NULL, grp int, embedding l2v_embedding) PARTITION BY HASH (id);
SELECT l2v_register_collection('scans');
SELECT l2v_shard.add_shard('scans', 'shard1', '127.0.0.1', $P1, 'shard', 'FOR VALUES WITH (MODULUS 2, REMAINDER 0)', 'postgres');
SELECT l2v_shard.add_shard('scans', 'shard2', '127.0.0.1', $P2, 'shard', 'FOR VALUES WITH (MODULUS 2, REMAINDER 1)', 'postgres');
INSERT INTO scans SELECT id, id % 5, embedding FROM pool;
ANALYZE single;
ANALYZE scans;
SQL
s1 -c "ANALYZE scans"; s2 -c "ANALYZE scans"
N=$(c -c "SELECT count(*) FROM single")
n1=$(s1 -c "SELECT count(*) FROM scans"); n2=$(s2 -c "SELECT count(*) FROM scans")
[ "$((n1 + n2))" = "$N" ] && [ "$n1" -gt 0 ] && [ "$n2" -gt 0 ] || { log "shards hold $n1 + $n2 rows, expected $N"; exit 1; }
log "coordinator :$PORT, shard1 :$P1 ($n1 rows), shard2 :$P2 ($n2 rows); single node: $N rows"
c -c "SELECT 'check_models: ' || string_agg(server || ' ' || model_id, ', ' ORDER BY server) FROM l2v_shard.check_models('scans')"

# The plan: each shard's ordered scan (remote ORDER BY with the operator shipped), merged.
Q1="(SELECT embedding FROM pool WHERE id = 3)"
plan=$(c -c "EXPLAIN (VERBOSE, COSTS OFF) SELECT id FROM scans ORDER BY embedding <~> $Q1 LIMIT 10")
fplan=$(c -c "EXPLAIN (VERBOSE, COSTS OFF) SELECT id FROM scans WHERE grp = 2 ORDER BY embedding <~> $Q1 LIMIT 10")
for pl in "$plan" "$fplan"; do
    if ! grep -q "Merge Append" <<<"$pl" || [ "$(grep -c "Remote SQL: .*ORDER BY .*OPERATOR(public.<~>)" <<<"$pl")" != 2 ]; then
        log "expected a Merge Append over two Foreign Scans with a remote ORDER BY <~>:"; echo "$pl"; exit 1
    fi
done
grep -q "WHERE ((grp = 2))" <<<"$fplan" || { log "the filter is not shipped:"; echo "$fplan"; exit 1; }
for sp in s1 s2; do
    $sp -c "EXPLAIN (COSTS OFF) SELECT id FROM scans ORDER BY embedding <~> (SELECT embedding FROM scans LIMIT 1) LIMIT 10" | grep -q "Index Scan using scans_l2v" \
        || { log "$sp does not plan its l2v index scan"; exit 1; }
done
# The concurrent form (docs/scale-out.md; what l2v_topk runs): one ordered, limited branch per shard, an Append of Async Foreign Scans.
aplan=$(c -c "EXPLAIN (VERBOSE, COSTS OFF) (SELECT id, embedding <~> $Q1 AS d FROM scans_shard1 ORDER BY 2 LIMIT 10)
                UNION ALL (SELECT id, embedding <~> $Q1 AS d FROM scans_shard2 ORDER BY 2 LIMIT 10)")
if [ "$(grep -c "Async Foreign Scan" <<<"$aplan")" != 2 ] || [ "$(grep -c "Remote SQL: .*ORDER BY .*OPERATOR(public.<~>).* LIMIT 10" <<<"$aplan")" != 2 ]; then
    log "expected an Append of 2 Async Foreign Scans with a remote ORDER BY <~> LIMIT:"; echo "$aplan"; exit 1
fi
log "plan: Merge Append over the 2 shards' Foreign Scans, remote ORDER BY embedding OPERATOR(public.<~>) (filter shipped too); the concurrent form: Async Foreign Scans, remote ORDER BY ... LIMIT"
echo "$plan" | sed 's/^/    /' >&2

# The answers: ids and similarities of each query, at the coordinator and on the single node.
QIDS="SELECT id FROM pool WHERE id % (($N / 24) + 1) = 1"
answers() {   # TABLE
    c <<SQL
SELECT 'knn ' || q.id || ': ' || string_agg(k.id || '=' || k.d, ',' ORDER BY k.o)
  FROM pool q, LATERAL (SELECT id, d, row_number() OVER () AS o FROM (SELECT id, embedding <~> q.embedding AS d FROM $1 ORDER BY embedding <~> q.embedding LIMIT 20) a) k
 WHERE q.id IN ($QIDS) GROUP BY q.id ORDER BY q.id;
SELECT 'filtered ' || q.id || ': ' || string_agg(k.id || '=' || k.d, ',' ORDER BY k.o)
  FROM pool q, LATERAL (SELECT id, d, row_number() OVER () AS o FROM (SELECT id, embedding <~> q.embedding AS d FROM $1 WHERE grp = q.id % 5 ORDER BY embedding <~> q.embedding LIMIT 10) a) k
 WHERE q.id IN ($QIDS) GROUP BY q.id ORDER BY q.id;
SELECT 'topk ' || q.id || ': ' || string_agg(k.id || '=' || k.similarity, ',' ORDER BY k.similarity DESC, k.id)
  FROM pool q, l2v_topk(q.embedding, 20, '$1') k WHERE q.id IN ($QIDS) GROUP BY q.id ORDER BY q.id;
SQL
}
idx_scans() { cat "$S1/server.log" "$S2/server.log" | grep -c "Index Scan using scans_l2v on public.scans\|Index Scan using scans_l2v on scans" || true; }
answers single >"$DIR/single.txt"
before=$(idx_scans)
answers scans >"$DIR/sharded.txt"
used=$(( $(idx_scans) - before ))
nq=$(grep -c '^knn ' "$DIR/single.txt" || true)
lines=$(wc -l <"$DIR/single.txt")
[ "$nq" -ge 20 ] && [ "$lines" = $((3 * nq)) ] || { log "expected >= 20 queries of 3 kinds, got $nq queries, $lines lines"; exit 1; }
if ! cmp -s "$DIR/single.txt" "$DIR/sharded.txt"; then
    log "the coordinator's answers differ from the single node's"; diff "$DIR/single.txt" "$DIR/sharded.txt" | head -20; exit 1
fi
# Each of the 3 x nq answers ran an l2v index scan on each shard (l2v_topk: the ordered fan-out, not a full read).
[ "$used" -ge $((6 * nq)) ] || { log "the shards ran $used l2v index scans for $((3 * nq)) answers, expected >= $((6 * nq))"; exit 1; }
log "answers: $nq queries x (ORDER BY <~> LIMIT 20, filtered LIMIT 10, l2v_topk k=20): coordinator = single node ($used l2v index scans on the shards)"

# A stopped shard: an ERROR naming it, for ORDER BY and for l2v_topk; never a partial answer.
cluster_stop "$S2"
for q in "SELECT id FROM scans ORDER BY embedding <~> $Q1 LIMIT 10" "SELECT id FROM l2v_topk($Q1, 10, 'scans')" \
         "SELECT count(*) FROM scans"; do
    if out=$(c -c "$q" 2>&1); then log "a query with shard2 stopped did not fail: $q -> $out"; exit 1; fi
    grep -q 'could not connect to server "shard2"' <<<"$out" && grep -q "port $P2" <<<"$out" \
        || { log "the error does not name shard2 (127.0.0.1:$P2): $out"; exit 1; }
done
if out=$(c -c "SELECT * FROM l2v_shard.check_models('scans')" 2>&1); then log "check_models passed with shard2 stopped"; exit 1; fi
grep -q "shard \"shard2\" (127.0.0.1:$P2, database shard)" <<<"$out" || { log "check_models does not name shard2: $out"; exit 1; }
log "shard2 stopped: ERROR $(grep -m1 ERROR <<<"$out" | cut -c1-160)"
log "  (queries: $(c -c "SELECT 1 FROM scans LIMIT 1" 2>&1 | grep -m1 ERROR | cut -c1-120))"
cluster_start "$S2" "$P2"
answers scans >"$DIR/sharded.2.txt"
cmp -s "$DIR/single.txt" "$DIR/sharded.2.txt" || { log "answers differ after shard2 restarted"; exit 1; }
log "shard2 restarted: answers equal the single node's again"

# A model mismatch: shard2's table registered and indexed with another model (a derived bundle).
B=$(install_derived_model "$S2" "$P2")
A=$(c -c "SELECT model_id FROM l2v_collections WHERE collection = 'scans'::regclass")
s2 >/dev/null <<SQL
SET l2v.model = '$B';
SELECT l2v_register_collection('scans');
REINDEX INDEX scans_l2v;
SQL
if out=$(c -c "SELECT * FROM l2v_shard.check_models('scans')" 2>&1); then log "check_models passed with shard2 on model $B"; exit 1; fi
grep -q "shard \"shard2\" (127.0.0.1:$P2, database shard) runs model $A (its table public.scans is registered with $B), but collection public.scans was registered with model $A" <<<"$out" \
    || { log "check_models does not name shard2's mismatch: $out"; exit 1; }
log "model mismatch: $(grep -m1 ERROR <<<"$out")"
for q in "SELECT id FROM scans ORDER BY embedding <~> $Q1 LIMIT 10" "SELECT id FROM l2v_topk($Q1, 10, 'scans')"; do
    if out=$(c -c "$q" 2>&1); then log "a query over shard2's other model did not fail: $q"; exit 1; fi
    log "  query: $(grep -m1 ERROR <<<"$out" | cut -c1-200)"
done
log "shard test passed"
