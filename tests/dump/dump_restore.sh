#!/usr/bin/env bash
# pg_dump + restore of a database with embeddings, an l2v index and a registered collection
# gives identical answers: the l2v_embedding type round-trips through the dump, the index is
# rebuilt, and the collection registry (an extension configuration table) comes along.
# Expects the extension installed (scripts/setup.sh). Usage: tests/dump/dump_restore.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
throwaway_cluster dump "${L2V_DUMP_PORT:-54370}"   # pg_dump (as postgres) writes into $DIR
q() { local db="$1"; shift; psql_at "$DIR/data" "$PORT" "$db" -At "$@"; }
q postgres -c "CREATE DATABASE src" -c "CREATE DATABASE dst" >/dev/null
q src >/dev/null <<'SQL'
CREATE EXTENSION laser2vec;
CREATE TABLE scans (id bigint PRIMARY KEY, w float8, embedding l2v_embedding);
INSERT INTO scans SELECT i, i * 0.05,
  l2v_encode(ARRAY(SELECT (1.5 + (i % 17) * 0.3 + sin(b / 9.0 + i) * 0.4)::real FROM generate_series(0, 179) b), (-pi() / 2)::real, (pi() / 179)::real)
  FROM generate_series(1, 500) i;
CREATE INDEX scans_l2v ON scans USING l2v (embedding);
SELECT l2v_register_collection('scans');
SQL
answers() {
    q "$1" -c "SELECT string_agg(t.id || ':' || t.similarity, ',' ORDER BY t.similarity DESC, t.id)
                 FROM scans s, l2v_topk(s.embedding, 10) t WHERE s.id IN (3, 77, 250, 499)" \
           -c "SET enable_seqscan = off" \
           -c "SELECT string_agg(id::text, ',') FROM (SELECT id FROM scans ORDER BY embedding <~> (SELECT embedding FROM scans WHERE id = 42) LIMIT 25) s" \
           -c "SELECT md5(string_agg(embedding::text, '|' ORDER BY id)) FROM scans"
}
answers src >"$DIR/before.txt"
as_postgres "$PG_BIN/pg_dump" -h "$DIR/data" -p "$PORT" -U postgres -Fc -f "$DIR/src.dump" src
as_postgres "$PG_BIN/pg_restore" -h "$DIR/data" -p "$PORT" -U postgres -d dst "$DIR/src.dump"
answers dst >"$DIR/after.txt"
[ "$(wc -l <"$DIR/before.txt")" = 3 ] || { log "expected 3 answers, got: $(cat "$DIR/before.txt")"; exit 1; }
registered=$(q dst -c "SELECT count(*) FROM l2v_collections WHERE collection = 'scans'::regclass")
indexed=$(q dst -c "SELECT count(*) FROM pg_indexes WHERE indexname = 'scans_l2v'")
if [ "$registered" = 1 ] && [ "$indexed" = 1 ] && [ -s "$DIR/before.txt" ] && cmp -s "$DIR/before.txt" "$DIR/after.txt"; then
    log "dump/restore test passed: identical top-k, index scans and embeddings after restore"
else
    log "dump/restore test FAILED (registered=$registered indexed=$indexed)"; diff "$DIR/before.txt" "$DIR/after.txt" | head; exit 1
fi
