#!/usr/bin/env bash
# A damaged l2v index is reported, never crashes a backend: for each kind of damage, stop a
# throwaway cluster, write bad bytes into the index's relation file, start it again, and
# check that the index scan, INSERT, VACUUM and l2v_index_check that meet the damage raise
# SQLSTATE XX002 (index corrupted) naming the index and the block, and that the server is
# still up. Expects the extension installed (scripts/setup.sh). Usage: tests/index/corrupt_index.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
extension_db corrupt "${L2V_CORRUPT_PORT:-54360}" corrupt
q <<'SQL'
CREATE TABLE t (id bigint, embedding l2v_embedding);
INSERT INTO t SELECT i, rnd_emb(i) FROM generate_series(1, 600) i;
CREATE INDEX t_l2v ON t USING l2v (embedding);
CHECKPOINT;
SQL
FILE="$DIR/data/$(q -c "SELECT pg_relation_filepath('t_l2v')")"
cluster_stop "$DIR/data"
cp "$FILE" "$DIR/t_l2v.good"
# The first directory page, from the meta page (Meta.first_dir: page contents + 16 bytes).
DIR_BLK=$(python3 -c "import struct,sys; print(struct.unpack_from('<I', open(sys.argv[1],'rb').read(), 24 + 16)[0])" "$FILE")
log "index file $FILE, first directory page: block $DIR_BLK"

# poke BLOCK OFFSET FORMAT VALUE: write VALUE (struct FORMAT, little-endian) at byte OFFSET
# of block BLOCK of the index, in a copy of the intact file.
poke() {
    cp "$DIR/t_l2v.good" "$FILE"
    python3 - "$FILE" "$@" <<'PY'
import struct, sys
path, blk, off, fmt, val = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
with open(path, 'r+b') as f:
    f.seek(blk * 8192 + off)
    f.write(struct.pack('<' + fmt, val))
PY
}

fails=0
# expect NAME BLOCK SQL...: with the damage in place, the statements (run in turn) must end
# in ERROR XX002 naming t_l2v and BLOCK, and the server must still answer afterwards.
expect() {
    local name="$1" blk="$2" out s
    # search_k above the row count: the scan reads every leaf (none pruned by its bound).
    local args=(-c '\set VERBOSITY verbose' -c "SET enable_seqscan = off" -c "SET l2v.search_k = 1000000")
    for s in "${@:3}"; do args+=(-c "$s"); done
    out=$(q -v ON_ERROR_STOP=1 "${args[@]}" 2>&1 || true)
    if grep -q "ERROR:  XX002: l2v index \"t_l2v\" is corrupted: block $blk " <<<"$out" && [ "$(q -c 'SELECT 1')" = 1 ]; then
        log "ok: $name: $(grep -o 'is corrupted: .*' <<<"$out" | head -1)"
    else
        log "FAILED: $name: expected XX002 on block $blk, got:"; echo "$out" | tail -5; fails=$((fails + 1))
    fi
}
damage() {  # damage BLOCK OFFSET FORMAT VALUE: restart the cluster with that damage
    poke "$@"; cluster_start "$DIR/data" "$PORT"
}
SCAN="SELECT id FROM t ORDER BY embedding <~> rnd_emb(7) LIMIT 5"

# Line pointer word: lp_off (15 bits) | lp_flags (2) << 15 | lp_len (15) << 17.
lp() { echo $(($1 | $2 << 15 | $3 << 17)); }

damage 0 24 I 0                                   # meta magic
expect "meta page magic" 0 "$SCAN"
expect "meta page magic, INSERT" 0 "INSERT INTO t VALUES (0, rnd_emb(0))"
cluster_stop "$DIR/data"

damage 0 $((24 + 24)) I 9999                      # Meta.last_leaf past the end
expect "meta page's last leaf past the end" 0 "INSERT INTO t VALUES (0, rnd_emb(0))"
cluster_stop "$DIR/data"

damage 1 $((8192 - 2)) H 0                        # leaf block 1: page id in the special space
expect "leaf page id" 1 "$SCAN"
expect "leaf page id, VACUUM" 1 "DELETE FROM t WHERE id < 10" "VACUUM t"
expect "leaf page id, l2v_index_check" 1 "SELECT l2v_index_check('t_l2v')"
cluster_stop "$DIR/data"

damage 2 24 I "$(lp 8100 1 168)"                  # leaf block 2, item 1 past the special space
expect "leaf item outside the page" 2 "$SCAN"
expect "leaf item outside the page, VACUUM" 2 "DELETE FROM t WHERE id < 10" "VACUUM t"
cluster_stop "$DIR/data"

damage 2 28 I "$(lp 8000 1 100)"                  # leaf block 2, item 2 of the wrong size
expect "leaf item of the wrong size" 2 "$SCAN"
cluster_stop "$DIR/data"

damage "$DIR_BLK" $((8192 - 2)) H 0               # directory page: page id in the special space
expect "directory page id" "$DIR_BLK" "$SCAN"
expect "directory page id, INSERT" "$DIR_BLK" "INSERT INTO t VALUES (0, rnd_emb(0))"
cluster_stop "$DIR/data"

damage "$DIR_BLK" $((8192 - 8)) I "$DIR_BLK"      # directory page linked to itself
expect "directory chain loop" "$DIR_BLK" "$SCAN"
cluster_stop "$DIR/data"

damage "$DIR_BLK" $((8192 - 8)) I 7777            # directory link past the end
expect "directory link past the end" "$DIR_BLK" "$SCAN"
cluster_stop "$DIR/data"

# The first directory entry's block number (the item nearest the end of the item space:
# the first item added sits just below the special space; a DirItem is 392 bytes).
damage "$DIR_BLK" $((8192 - 8 - 392)) I 5555
expect "directory entry past the end" "$DIR_BLK" "$SCAN"
cluster_stop "$DIR/data"

# The intact file back: everything works again.
cp "$DIR/t_l2v.good" "$FILE"; cluster_start "$DIR/data" "$PORT"
[ "$(q -c "SET enable_seqscan = off; $SCAN" | wc -l)" = 5 ] || { log "FAILED: the intact index does not answer"; fails=$((fails + 1)); }
if grep -q "terminated by signal" "$DIR/data/server.log"; then
    log "FAILED: a backend crashed"; grep "terminated by signal" "$DIR/data/server.log"; fails=$((fails + 1))
fi
[ "$fails" = 0 ] || { log "corrupt index test: $fails FAILED"; exit 1; }
log "corrupt index test passed: every damage raised XX002, no backend crashed"
