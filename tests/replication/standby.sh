#!/usr/bin/env bash
# Streaming replication of l2v data and the l2v index: a primary and a hot standby made by
# pg_basebackup -R. On the primary: a table of embeddings (real CARMEN scans encoded with
# l2v_encode when ../shared/data is there, else synthetic ones), CREATE INDEX USING l2v, a
# registered collection, then inserts, deletes + VACUUM, REINDEX. After each phase the
# standby replays up to the primary's current WAL position, and both must give identical
# answers: index-ordered ORDER BY <~> LIMIT k (the plan is checked), a filtered variant,
# l2v_topk and count(*). The standby reads the index only through WAL replay (Generic WAL).
# Expects the extension installed (scripts/setup.sh). Usage: tests/replication/standby.sh
# (L2V_KEEP=1 keeps the throwaway directory with both servers' logs and answers.)
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
throwaway_cluster repl "${L2V_REPL_PORT:-54380}"
PRIMARY="$DIR/data"; STANDBY="$DIR/standby"
trap 'cluster_stop "$STANDBY"; cluster_stop "$PRIMARY"; [ -n "${L2V_KEEP:-}" ] || rm -rf "$DIR"' EXIT
p() { psql_at "$PRIMARY" "$PORT" repl -At "$@"; }
p -d postgres -c "CREATE DATABASE repl" >/dev/null
p -c "CREATE EXTENSION laser2vec" >/dev/null
sql_rnd_emb | p >/dev/null

# The pool of embeddings the phases draw rows from.
if load_carmen_scans "$PRIMARY" "$PORT" repl scans intel-corrected.log.gz 2000 >/dev/null; then
    p -c "CREATE TABLE pool AS SELECT id, l2v_encode(ranges, angle_min, angle_increment, range_max) AS embedding FROM scans"
    log "pool: $(p -c 'SELECT count(*) FROM pool') real scans (intel) encoded with l2v_encode"
else
    log "no real data at $L2V_DATA_DIR/carmen-corrected: synthetic embeddings"
    p -c "CREATE TABLE pool AS SELECT i::bigint AS id, rnd_emb(i) AS embedding FROM generate_series(1, 3000) i"
fi
N=$(p -c "SELECT count(*) FROM pool")

# Phase 1 data before the standby exists (it arrives with the base backup), the rest by WAL.
p >/dev/null <<SQL
CREATE TABLE t (id bigint PRIMARY KEY, grp int, embedding l2v_embedding);
INSERT INTO t SELECT id, id % 5, embedding FROM pool WHERE id <= $N / 2;
SQL
SPORT="$(free_port $((PORT + 1)))"
as_postgres "$PG_BIN/pg_basebackup" -h 127.0.0.1 -p "$PORT" -U postgres -D "$STANDBY" -R -X stream -c fast 2>&1 \
    | { grep -v 'skipping special file ".*s.PGSQL' || true; } >&2   # the socket lives in the data dir
chmod 700 "$STANDBY"
cat >>"$STANDBY/postgresql.conf" <<CONF
port = $SPORT
unix_socket_directories = '$STANDBY'
hot_standby = on
CONF
as_postgres "$PG_BIN/pg_ctl" -D "$STANDBY" -l "$STANDBY/server.log" -w -t 60 start >/dev/null
s() { psql_at "$STANDBY" "$SPORT" repl -At "$@"; }
[ "$(s -c 'SELECT pg_is_in_recovery()')" = t ] || { log "standby is not in recovery"; exit 1; }

# wait_replay: the standby has replayed everything the primary has written so far.
wait_replay() {
    local lsn i
    lsn=$(p -c "SELECT pg_current_wal_insert_lsn()")
    for i in $(seq 1 300); do
        [ "$(s -c "SELECT pg_last_wal_replay_lsn() >= '$lsn'::pg_lsn")" = t ] && return 0
        sleep 0.1
    done
    log "standby did not replay up to $lsn in 30 s"; return 1
}

# The answers compared between the two servers (queries are rows of the pool, which both have).
QIDS="SELECT id FROM pool WHERE id % (($N / 6) + 1) = 3"
answers() {
    "$@" <<SQL
SET enable_seqscan = off;
EXPLAIN (COSTS OFF) SELECT id FROM t ORDER BY embedding <~> (SELECT embedding FROM pool WHERE id = 3) LIMIT 10;
EXPLAIN (COSTS OFF) SELECT id FROM t WHERE grp = 2 ORDER BY embedding <~> (SELECT embedding FROM pool WHERE id = 3) LIMIT 10;
SELECT 'count: ' || count(*) FROM t;
SELECT 'knn ' || q.id || ': ' || string_agg(k.id::text, ',' ORDER BY k.o)
  FROM pool q, LATERAL (SELECT id, row_number() OVER () AS o FROM (SELECT id FROM t ORDER BY embedding <~> q.embedding LIMIT 30) a) k
 WHERE q.id IN ($QIDS) GROUP BY q.id ORDER BY q.id;
SELECT 'filtered ' || q.id || ': ' || string_agg(k.id::text, ',' ORDER BY k.o)
  FROM pool q, LATERAL (SELECT id, row_number() OVER () AS o FROM (SELECT id FROM t WHERE grp = q.id % 5 ORDER BY embedding <~> q.embedding LIMIT 15) a) k
 WHERE q.id IN ($QIDS) GROUP BY q.id ORDER BY q.id;
$(sql_index_check t_l2v)
SQL
}
topk_answers() {
    "$@" -c "SELECT 'topk ' || q.id || ': ' || string_agg(k.id || '=' || k.similarity, ',' ORDER BY k.similarity DESC, k.id)
               FROM pool q, l2v_topk(q.embedding, 20) k WHERE q.id IN ($QIDS) GROUP BY q.id ORDER BY q.id"
}
# KNOWN BUG (src/collections.rs, src/types.rs): l2v_topk looks things up with pgrx's
# Spi::get_one*, which runs them as read-write SPI and so assigns a transaction id, which a
# hot standby refuses ("cannot assign TransactionIds during recovery"). While this marker is
# 1 the standby must fail exactly so (and the test says when the fix lands); set it to 0 then.
TOPK_ON_STANDBY_KNOWN_BUG="${TOPK_ON_STANDBY_KNOWN_BUG:-0}"  # fixed: read-only lookups (src/spi.rs)
phase=0
compare() {
    phase=$((phase + 1))
    wait_replay
    answers p >"$DIR/primary.$phase.txt"
    answers s >"$DIR/standby.$phase.txt"
    topk_answers p >>"$DIR/primary.$phase.txt"
    if [ "$TOPK_ON_STANDBY_KNOWN_BUG" = 1 ]; then
        if topk_answers s >/dev/null 2>"$DIR/topk.err" || ! grep -q "cannot assign TransactionIds during recovery" "$DIR/topk.err"; then
            log "l2v_topk on the standby no longer fails as the known bug did: set TOPK_ON_STANDBY_KNOWN_BUG=0"; cat "$DIR/topk.err"; exit 1
        fi
        grep '^topk ' "$DIR/primary.$phase.txt" >>"$DIR/standby.$phase.txt"   # compared on the primary only
    else
        topk_answers s >>"$DIR/standby.$phase.txt"
    fi
    local plans lines
    plans=$(grep -c "Index Scan using t_l2v on t" "$DIR/standby.$phase.txt" || true)
    lines=$(grep -c '^\(knn\|filtered\|topk\) ' "$DIR/primary.$phase.txt" || true)
    if [ "$plans" != 2 ] || [ "$lines" -lt 9 ]; then
        log "phase $phase ($1): expected 2 index-scan plans and >= 9 answers, got $plans and $lines"; cat "$DIR/standby.$phase.txt"; exit 1
    fi
    if ! cmp -s "$DIR/primary.$phase.txt" "$DIR/standby.$phase.txt"; then
        log "phase $phase ($1): standby answers differ from the primary"; diff "$DIR/primary.$phase.txt" "$DIR/standby.$phase.txt" | head -20; exit 1
    fi
    log "phase $phase ($1): standby = primary ($(grep '^count' "$DIR/primary.$phase.txt"), $lines answers$([ "$TOPK_ON_STANDBY_KNOWN_BUG" = 1 ] && echo ', l2v_topk: known bug on the standby'))"
}

p -c "CREATE INDEX t_l2v ON t USING l2v (embedding)" -c "SELECT l2v_register_collection('t')" >/dev/null
compare "CREATE INDEX"
for b in 0 1 2 3; do   # several transactions: new leaves and widened boxes on the primary
    p -c "INSERT INTO t SELECT id, id % 5, embedding FROM pool WHERE id > $N / 2 AND id % 4 = $b"
done
compare "inserts"
p -c "DELETE FROM t WHERE id % 7 = 0 OR id BETWEEN $N / 3 AND $N / 3 + 50" -c "VACUUM t"
compare "DELETE + VACUUM"
p -c "INSERT INTO t SELECT -id, 0, embedding FROM pool WHERE id % 7 = 0"   # reuses freed space
p -c "REINDEX INDEX t_l2v"
compare "insert + REINDEX"
log "replication test passed"
