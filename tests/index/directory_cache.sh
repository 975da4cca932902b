#!/usr/bin/env bash
# The directory cache of l2v index scans (src/index/directory.rs): a backend keeps an index's
# directory of leaf boxes between scans and reuses it only when every directory page still
# has the LSN it had. Shown in one session (the cache is per backend): the first scan reads
# and keeps it, the next reuses it, a row inserted by this session or by another backend
# makes the next scan read it again (and find the row), REINDEX (a new relfilenode) too;
# unlogged indexes and l2v.directory_cache_mb = 0 are never kept. Every answer (all rows, in
# order) is checked against a sequential scan's (ties by TID).
# Expects the extension installed (scripts/setup.sh). Usage: tests/index/directory_cache.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
extension_db dircache "${L2V_DIRCACHE_PORT:-54368}" dc
fails=0
q <<'SQL'
CREATE TABLE t (id bigint, embedding l2v_embedding);
INSERT INTO t SELECT i, rnd_emb(i) FROM generate_series(1, 5000) i;
CREATE INDEX t_l2v ON t USING l2v (embedding);
CREATE UNLOGGED TABLE u (id bigint, embedding l2v_embedding);
INSERT INTO u SELECT id, embedding FROM t;
CREATE INDEX u_l2v ON u USING l2v (embedding);
-- probe(table, query, id): how the index scan got its directory, whether its order of all
-- rows is the sequential scan's, and whether row id is in it.
CREATE FUNCTION probe(tab regclass, qe l2v_embedding, want bigint DEFAULT NULL) RETURNS text LANGUAGE plpgsql AS $$
DECLARE by_index bigint[]; by_seq bigint[]; dir text; kept boolean;
BEGIN
  PERFORM set_config('enable_seqscan', 'off', true);
  EXECUTE format('SELECT array_agg(id) FROM (SELECT id FROM %s ORDER BY embedding <~> $1) s', tab) INTO by_index USING qe;
  dir := l2v_last_scan_stats()->>'directory';
  -- a kept directory keeps the first layers of the bounds the scan computed; one read for
  -- this scan only is gone with it (NULL)
  kept := coalesce((l2v_last_scan_stats()->>'first_layers_kept')::int > 0, false);
  PERFORM set_config('enable_seqscan', 'on', true);
  PERFORM set_config('enable_indexscan', 'off', true);
  EXECUTE format('SELECT array_agg(id) FROM (SELECT id FROM %s ORDER BY l2v_similarity($1, embedding) DESC, ctid) s', tab) INTO by_seq USING qe;
  PERFORM set_config('enable_indexscan', 'on', true);
  RETURN dir || '|' || (by_index = by_seq) || '|' || coalesce(want = ANY(by_index), false) || '|' || kept;
END $$;
SQL
# One session; `\!` runs another backend's INSERT in the middle of it. An inserted row is a
# copy of the query's best row.
best() { echo "(SELECT id FROM t ORDER BY l2v_similarity(rnd_emb($1), embedding) DESC, ctid LIMIT 1)"; }
out=$(psql_at "$DIR/data" "$PORT" dc -At <<SQL
SELECT probe('t', rnd_emb(900001));
SELECT probe('t', rnd_emb(900001));
SELECT probe('t', rnd_emb(900002));
INSERT INTO t SELECT -1, embedding FROM t WHERE id = $(best 900002);
SELECT probe('t', rnd_emb(900002), -1);
SELECT probe('t', rnd_emb(900002), -1);
\! "$PG_BIN/psql" -X -q -h "$DIR/data" -p "$PORT" -U postgres -d dc -c "INSERT INTO t SELECT -2, embedding FROM t WHERE id = $(best 900003)"
SELECT probe('t', rnd_emb(900003), -2);
REINDEX INDEX t_l2v;
SELECT probe('t', rnd_emb(900003), -2);
SELECT probe('t', rnd_emb(900003), -2);
SELECT probe('u', rnd_emb(900001));
SELECT probe('u', rnd_emb(900001));
SET l2v.directory_cache_mb = 0;
SELECT probe('t', rnd_emb(900001));
SQL
)
printf '%s\n' "$out" | sed 's/^/    /' >&2
line() { printf '%s\n' "$out" | sed -n "${1}p"; }
is() { [ "$(line "$1")" = "$2" ] && echo t || line "$1"; }
check "first scan: directory read and kept (with its bounds' first layers), exact" "$(is 1 'read, kept|true|false|true')"
check "second scan, same query: directory cached, exact" "$(is 2 'cached|true|false|true')"
check "another query: cached, exact" "$(is 3 'cached|true|false|true')"
check "after this session's INSERT: read again, exact, the new row in it" "$(is 4 'read, kept|true|true|true')"
check "then cached again" "$(is 5 'cached|true|true|true')"
check "after another backend's INSERT: read again, exact, its row in it" "$(is 6 'read, kept|true|true|true')"
check "after REINDEX: read (a new relfilenode), exact" "$(is 7 'read, kept|true|true|true')"
check "then cached" "$(is 8 'cached|true|true|true')"
check "unlogged index: never kept (nor its first layers)" "$([ "$(line 9)$(line 10)" = 'read|true|false|falseread|true|false|false' ] && echo t || echo "$(line 9) $(line 10)")"
check "l2v.directory_cache_mb = 0: not used" "$(is 11 'read|true|false|false')"
[ "$fails" = 0 ] || { log "directory cache test: $fails FAILED"; exit 1; }
log "directory cache test passed"
