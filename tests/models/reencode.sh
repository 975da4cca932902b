#!/usr/bin/env bash
# A model upgrade loses nothing (README "Upgrading the model"):
#  1. a collection (l2v ingest of real scans, or a simulated log) and its l2v index are made
#     with model A (the built-in one);
#  2. a second bundle B is installed (l2v.model_path) and made the database's default
#     (ALTER DATABASE ... SET l2v.model): l2v_topk still returns exactly A's answers, and
#     ORDER BY <~> on the A collection is a clear ERROR, never B's scores on A's embeddings;
#  3. l2v reencode migrates the collection to B, interrupted once (--fail-after) and resumed,
#     while a reader runs l2v_topk throughout;
#  4. afterwards every embedding equals a fresh encode with B, l2v_topk equals a brute force
#     under B, the index records B, and every answer the reader got was entirely A's or
#     entirely B's, without an error.
# Prints the re-encoding rate and the time it implies per million scans.
# Expects the extension installed (scripts/setup.sh) and target/release/l2v built.
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
cd "$L2V_ROOT"
L2V="$L2V_ROOT/target/release/l2v"
throwaway_cluster reencode "${L2V_REENCODE_PORT:-54390}"
fail() { log "reencode test FAILED: $*"; exit 1; }
q() { psql_at "$DIR/data" "$PORT" l2v -At "$@"; }
URL="host=$DIR/data port=$PORT user=postgres dbname=l2v"

B=$(install_derived_model "$DIR/data" "$PORT")
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE l2v" >/dev/null

log_file="$L2V_DATA_DIR/carmen-corrected/intel-corrected.log.gz"
if [ ! -r "$log_file" ]; then
    log "no real data at $L2V_DATA_DIR: a simulated log instead"
    log_file="$DIR/sim.log"
    "$L2V" simulate --out "$log_file" --scans 900 >/dev/null
fi
"$L2V" ingest "$log_file" --db "$URL" >"$DIR/ingest.txt" || fail "ingest: $(cat "$DIR/ingest.txt")"
q -c "CREATE INDEX l2v_scans_l2v ON l2v_scans USING l2v (embedding)" >/dev/null
A=$(q -c "SELECT l2v_model_info()->>'model_id'")
N=$(q -c "SELECT count(*) FROM l2v_scans")
[ "$A" != "$B" ] || fail "the derived bundle has the built-in model's id"
[ "$(q -c "SELECT count(*) FROM l2v_models() WHERE model_id IN ('$A', '$B')")" = 2 ] || fail "l2v_models() does not list A and B"
log "$N scans embedded with model A = $A; model B = $B installed"

QUERIES="3, 77, 150, 301, 444, 612, 700, 855"
topk_sql() {
    echo "SELECT s.id || ' ' || (SELECT string_agg(t.id || ':' || t.similarity, ',' ORDER BY t.similarity DESC, t.id)
            FROM l2v_topk(s.embedding, 10, 'l2v_scans') t) FROM l2v_scans s WHERE s.id IN ($QUERIES) ORDER BY s.id"
}
q -c "$(topk_sql)" >"$DIR/a.txt"
[ "$(wc -l <"$DIR/a.txt")" = 8 ] || fail "expected 8 answers: $(cat "$DIR/a.txt")"

q -c "ALTER DATABASE l2v SET l2v.model = '$B'" >/dev/null
[ "$(q -c "SHOW l2v.model")" = "$B" ] || fail "B is not the database's model"
q -c "$(topk_sql)" >"$DIR/a_under_b.txt"
cmp -s "$DIR/a.txt" "$DIR/a_under_b.txt" || fail "l2v_topk changed when B became the default: $(diff "$DIR/a.txt" "$DIR/a_under_b.txt" | head -4)"
# Scoring A's embeddings with B is refused when the query is planned, whatever the plan
# (also as a session's first statement, before the library is loaded).
for plan in "SET enable_seqscan = off" "SET enable_indexscan = off"; do
    if out=$(q -c "$plan" -c "SELECT id FROM l2v_scans ORDER BY embedding <~> (SELECT embedding FROM l2v_scans WHERE id = 3) LIMIT 5" 2>&1); then
        fail "ORDER BY <~> on the A collection under model B was not refused ($plan): $out"
    fi
    grep -q "was embedded with model $A, but this query would score it with this session's model (l2v.model) $B" <<<"$out" || fail "unexpected error: $out"
done
log "B is the database's model: l2v_topk gives A's answers, ORDER BY <~> on the A collection is refused (index or sequential plan)"

# Without ranges there is nothing to re-encode from: a clear error saying how to get them,
# and ingesting the same log again fills them in (embeddings and ids unchanged).
q -c "CREATE TABLE kept AS SELECT id, ranges FROM l2v_scans WHERE id % 100 = 5" -c "UPDATE l2v_scans SET ranges = NULL WHERE id % 100 = 5" >/dev/null
if "$L2V" reencode --db "$URL" --collection l2v_scans >"$DIR/re0.out" 2>"$DIR/re0.err"; then fail "reencode ran without ranges"; fi
grep -q "have an embedding but no ranges" "$DIR/re0.err" && grep -q "Ingest their logs again" "$DIR/re0.err" || fail "unexpected error without ranges: $(cat "$DIR/re0.err")"
"$L2V" ingest "$log_file" --db "$URL" >"$DIR/ingest2.txt" || fail "second ingest: $(cat "$DIR/ingest2.txt")"
[ "$(q -c "SELECT count(*) FROM l2v_scans s JOIN kept k USING (id) WHERE s.ranges = k.ranges")" = "$(q -c "SELECT count(*) FROM kept")" ] \
    || fail "ingesting again did not fill in the ranges"
[ "$(q -c "SELECT count(*) FROM l2v_scans")" = "$N" ] || fail "ingesting again changed the row count"
q -c "$(topk_sql)" | cmp -s - "$DIR/a.txt" || fail "ingesting again changed the answers"
log "without ranges reencode says how to get them; ingesting the log again filled in $(q -c "SELECT count(*) FROM kept") scans' ranges"

# A reader throughout the migration: each line is one l2v_topk answer (or an ERROR).
touch "$DIR/reading"
(
    while [ -e "$DIR/reading" ]; do q -c "$(topk_sql)" 2>&1 || true; done
) >"$DIR/reader.txt" &
READER=$!
sleep 1

if "$L2V" reencode --db "$URL" --collection l2v_scans --batch 300 --fail-after 1 >"$DIR/re1.out" 2>"$DIR/re1.err"; then
    fail "--fail-after 1 did not stop the run"
fi
grep -q "stopped after 1 batches" "$DIR/re1.err" || fail "first run: $(cat "$DIR/re1.err")"
[ "$(q -c "SELECT model_id FROM l2v_collections WHERE collection = 'l2v_scans'::regclass")" = "$A" ] || fail "the interrupted run switched the model"
"$L2V" reencode --db "$URL" --collection l2v_scans --batch 300 >"$DIR/re2.out" 2>"$DIR/re2.err" || fail "resumed run: $(cat "$DIR/re2.err")"
grep -q "resuming, 300 of $N rows" "$DIR/re2.err" || fail "the second run did not resume: $(cat "$DIR/re2.err")"
sleep 1
rm -f "$DIR/reading"
wait "$READER"
log "$(cat "$DIR/re2.out")"

[ "$(q -c "SELECT model_id FROM l2v_collections WHERE collection = 'l2v_scans'::regclass")" = "$B" ] || fail "the registry does not record B"
[ "$(q -c "SELECT l2v_index_check('l2v_scans_l2v')->>'model_id'")" = "$B" ] || fail "the index does not record B"
[ "$(q -c "SELECT count(*) FROM pg_class WHERE relname LIKE 'l2v_reencode_%'")" = 0 ] || fail "the side table was left behind"
stale=$(q -c "SELECT count(*) FROM l2v_scans WHERE embedding IS DISTINCT FROM l2v_encode(ranges, angle_min, angle_increment, range_max, model => '$B')")
[ "$stale" = 0 ] || fail "$stale embeddings differ from a fresh encode with B"
q -c "$(topk_sql)" >"$DIR/b.txt"
q -c "SELECT s.id || ' ' || (SELECT string_agg(x.id || ':' || x.sim, ',' ORDER BY x.sim DESC, x.id) FROM
        (SELECT t.id, l2v_similarity(s.embedding, t.embedding, '$B') AS sim FROM l2v_scans t
          ORDER BY l2v_similarity(s.embedding, t.embedding, '$B') DESC, t.id LIMIT 10) x)
        FROM l2v_scans s WHERE s.id IN ($QUERIES) ORDER BY s.id" >"$DIR/b_brute.txt"
cmp -s "$DIR/b.txt" "$DIR/b_brute.txt" || fail "l2v_topk under B differs from brute force: $(diff "$DIR/b.txt" "$DIR/b_brute.txt" | head -4)"
! cmp -s "$DIR/a.txt" "$DIR/b.txt" || fail "B gives A's answers: the test would not see a mix"
index_b=$(q -c "SET enable_seqscan = off" -c "SELECT string_agg(id::text, ',') FROM (SELECT id FROM l2v_scans ORDER BY embedding <~> (SELECT embedding FROM l2v_scans WHERE id = 3) LIMIT 10) s")
[ "$index_b" = "$(grep '^3 ' "$DIR/b.txt" | cut -d' ' -f2 | tr ',' '\n' | cut -d: -f1 | paste -sd,)" ] || fail "ORDER BY <~> through the rebuilt index differs from l2v_topk under B"

grep -q ERROR "$DIR/reader.txt" && fail "the reader got an error: $(grep -m3 ERROR "$DIR/reader.txt")"
reads=$(wc -l <"$DIR/reader.txt")
mixed=$(cat "$DIR/a.txt" "$DIR/b.txt" | awk -v f="$DIR/reader.txt" 'BEGIN {} { ok[$0] = 1 } END { n = 0; while ((getline l < f) > 0) if (!(l in ok)) n++; print n }')
[ "$mixed" = 0 ] || fail "$mixed of $reads reader answers were neither A's nor B's"
a_reads=$(grep -cxFf "$DIR/a.txt" "$DIR/reader.txt" || true)
b_reads=$(grep -cxFf "$DIR/b.txt" "$DIR/reader.txt" || true)
rate=$(grep -o '[0-9]* rows/s' "$DIR/re2.out" | cut -d' ' -f1)
log "reader: $reads answers during the migration, $a_reads entirely A's, $b_reads entirely B's, none mixed, no error"
log "re-encoding: $rate rows/s on this machine, so $(awk -v r="$rate" 'BEGIN { printf "%.0f", 1e6 / r / 60 }') min per million scans (plus the swap)"
log "reencode test passed: $N scans moved from $A to $B"
