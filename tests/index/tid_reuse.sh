#!/usr/bin/env bash
# The TID-reuse race of an l2v index scan (issue 12), staged step by step with two sessions:
# an index scan keeps copies of the leaves it read (heap TID + score) and holds no pins on
# them, so VACUUM can remove rows the scan has already scored and a new row can take over
# their TID while the scan is still returning rows. The scan must never return that new row
# in the old row's place.
#
# It cannot, and this shows it: VACUUM removes only rows whose deletion every snapshot sees,
# the scan's own included (its MVCC snapshot holds back the xmin horizon), and the new row is
# inserted after VACUUM freed the TID, so after the scan's snapshot was taken: the heap fetch
# of that TID finds a tuple the snapshot cannot see and the executor skips it. The script
# checks each precondition of the race (every leaf copied before VACUUM, the rows removed
# from index and heap, a new row at a removed row's TID, that row scoring above everything)
# and then that the open cursor returns exactly the rows of its snapshot in the exact order,
# and a new query returns the new rows first.
# Expects the extension installed (scripts/setup.sh). Usage: tests/index/tid_reuse.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
extension_db tidreuse "${L2V_TIDREUSE_PORT:-54364}" tid
Q="rnd_emb(100003)"   # the query: not a row of the table
q <<SQL
CREATE TABLE t (id bigint, embedding l2v_embedding) WITH (autovacuum_enabled = off);
INSERT INTO t SELECT i, rnd_emb(i) FROM generate_series(1, 3000) i;
CREATE INDEX t_l2v ON t USING l2v (embedding);
SQL
blk() { echo "(ctid::text::point)[0]::int"; }
# The victims: every row of one heap page in the middle of the table (not the last one,
# which VACUUM would truncate).
VICTIM_BLK=$(q -c "SELECT max($(blk)) / 2 FROM t")
q -c "CREATE TABLE victims AS SELECT id, ctid::text AS tid FROM t WHERE $(blk) = $VICTIM_BLK"
log "victims: the $(q -c 'SELECT count(*) FROM victims') rows of heap block $VICTIM_BLK"
q -c "DELETE FROM t WHERE $(blk) = $VICTIM_BLK"
# What the cursor must return: the rows of its snapshot (taken after the DELETE), best first,
# ties by TID as the index breaks them.
q -c "CREATE TABLE expected AS SELECT array_agg(id ORDER BY l2v_similarity($Q, embedding) DESC, ctid) AS ids FROM t"

# Session A: the long scan, a cursor open across the other session's VACUUM and INSERT.
coproc A { stdbuf -oL "$PG_BIN/psql" -X -q -At -h "$DIR/data" -p "$PORT" -U postgres -d tid 2>&1; }
exec 7>&"${A[1]}" 8<&"${A[0]}"   # coproc descriptors are closed in subshells ($(a ...)); copies are not
a() {  # a SQL: run SQL in session A, print its output
    printf '%s;\n\\echo __done__\n' "$1" >&7
    local line
    while IFS= read -r -t 120 line <&8; do
        [ "$line" = __done__ ] && return 0
        printf '%s\n' "$line"
    done
    log "session A did not answer"; return 1
}
fails=0
a "SET enable_seqscan = off; SET l2v.search_k = 1000000"   # k above the row count: no leaf is pruned
a "BEGIN; DECLARE c CURSOR FOR SELECT id FROM t ORDER BY embedding <~> $Q"
first=$(a "FETCH 1 FROM c")
stats=$(a "SELECT (l2v_last_scan_stats()->>'leaves_visited') = (l2v_last_scan_stats()->>'leaves_total')")
check "the scan copied every leaf (victims included) before VACUUM" "$stats"

# Session B: VACUUM removes the victims from the index and the heap while the cursor is
# open (INDEX_CLEANUP ON: no bypass of the index pass for few dead rows), then new rows,
# each with the query itself as embedding (scoring near the top), take over their TIDs.
q -c "VACUUM (INDEX_CLEANUP ON) t"
check "VACUUM removed the victims from the heap" \
    "$(q -c "SELECT count(*) = 0 FROM t WHERE $(blk) = $VICTIM_BLK")"
q -c "INSERT INTO t SELECT -i, $Q FROM generate_series(1, 200) i"
check "a new row took over a victim's TID" \
    "$(q -c "SELECT count(*) > 0 FROM t JOIN victims v ON t.ctid::text = v.tid WHERE t.id < 0")"
log "$(q -c "SELECT count(*) FROM t JOIN victims v ON t.ctid::text = v.tid WHERE t.id < 0") victim TIDs reused by new rows"

# The cursor goes on: the rows of its snapshot, in the exact order, no new row.
rest=$(a "FETCH ALL FROM c" | paste -sd, -)
a "COMMIT" >/dev/null
got="{$first${rest:+,$rest}}"
check "the open cursor returned exactly its snapshot's rows in the exact order" \
    "$(q -c "SELECT ids = '$got'::bigint[] FROM expected")"
check "no new row came out of the open cursor" "$(q -c "SELECT NOT ('$got'::bigint[] && ARRAY(SELECT -i FROM generate_series(1, 200) i)::bigint[])")"
# A new scan sees the new rows where their score puts them, not in a victim's place.
sql_knn_check_functions | q
check "a new scan returns every row, the new ones included, in the brute-force order" \
    "$(q -c "SET enable_seqscan = off; SELECT answer($Q, 100000) = brute($Q, 100000) AND cardinality(answer($Q, 100000)) = (SELECT count(*) FROM t)")"
check "l2v_index_check accepts the index" "$(q -c "SELECT l2v_index_check('t_l2v') IS NOT NULL")"
[ "$fails" = 0 ] || { log "TID reuse test: $fails FAILED"; exit 1; }
log "TID reuse test passed"
