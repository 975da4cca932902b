#!/usr/bin/env bash
# CREATE INDEX reports its phases in pg_stat_progress_create_index, and a cancel that arrives
# while it builds the ε-graph (the longest phase: minutes at 10M rows) ends it there: the
# statement fails with 57014, the graph phase is the last one the view shows (the build never
# reaches "writing leaves"), no index is left behind, and a new build then succeeds, its
# writing phase counting every row.
# The build's own unit test (l2v-core graph::build_polls_often_and_a_poll_can_cancel_it)
# shows the graph polls every 4,096 rows of work and that an unwinding poll ends it; this
# shows the index build wires the interrupt check into it. How long the cancel took is
# printed, not asserted.
# Expects the extension installed (scripts/setup.sh). Usage: tests/index/build_cancel.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
N="${L2V_BUILD_CANCEL_ROWS:-400000}"
extension_db buildcancel "${L2V_BUILD_CANCEL_PORT:-54366}" bc
fails=0
q -c "CREATE TABLE t (id bigint, embedding l2v_embedding)"
q -c "INSERT INTO t SELECT i, rnd_emb(i) FROM generate_series(1, $N) i"
log "$N rows"

# watch APP: polls the progress view of the backend named APP every 20 ms until it is gone,
# printing each change as "phase|tuples_done|tuples_total|ms since start" (the phase less
# PostgreSQL's "building index: "), and "ended|ms" once it is gone; with CANCEL_AT set, cancels
# that backend when its phase is CANCEL_AT and prints "cancel|ms".
watch() {
    q <<SQL
DO \$\$
DECLARE
  t0 timestamptz := clock_timestamp();
  last text := '';
  cur text;
  cancelled boolean := false;
BEGIN
  LOOP
    PERFORM pg_stat_clear_snapshot();   -- the activity views are cached per transaction
    SELECT regexp_replace(p.phase, '^building index: ', '') || '|' || p.tuples_done || '|' || p.tuples_total INTO cur
      FROM pg_stat_progress_create_index p JOIN pg_stat_activity a USING (pid)
     WHERE a.application_name = '$1';
    IF cur IS NULL THEN
      IF last <> '' THEN
        RAISE NOTICE 'ended|%', round(extract(epoch FROM clock_timestamp() - t0) * 1000);
        EXIT;
      END IF;
      EXIT WHEN clock_timestamp() - t0 > interval '120 s';
    ELSIF cur <> last THEN
      RAISE NOTICE '%|%', cur, round(extract(epoch FROM clock_timestamp() - t0) * 1000);
      last := cur;
    END IF;
    IF NOT cancelled AND '${CANCEL_AT:-}' <> '' AND cur LIKE '${CANCEL_AT:-}|%' THEN
      PERFORM pg_cancel_backend(pid) FROM pg_stat_activity WHERE application_name = '$1';
      cancelled := true;
      RAISE NOTICE 'cancel|%', round(extract(epoch FROM clock_timestamp() - t0) * 1000);
    END IF;
    PERFORM pg_sleep(0.02);
  END LOOP;
END \$\$;
SQL
}
build() {  # build APP OUTFILE: CREATE INDEX in the background as application APP
    PGAPPNAME="$1" "$PG_BIN/psql" -X -q -h "$DIR/data" -p "$PORT" -U postgres -d bc \
        -v VERBOSITY=verbose -c "CREATE INDEX t_l2v ON t USING l2v (embedding)" > "$2" 2>&1 &
}

# 1. Cancelled while building the ε-graph.
build cancelled "$DIR/cancelled.out"
bpid=$!
seen=$(CANCEL_AT="building the epsilon-graph" watch cancelled 2>&1 | sed -n 's/^.*NOTICE:  //p')
wait "$bpid" && rc=0 || rc=$?
printf '%s\n' "$seen" | sed 's/^/    progress: /' >&2
check "the progress view showed the heap load and the graph phase" \
    "$(printf '%s\n' "$seen" | grep -q '^loading rows|' && printf '%s\n' "$seen" | grep -q '^building the epsilon-graph|' && echo t)"
check "the cancel was sent during the graph phase" "$(printf '%s\n' "$seen" | grep -q '^cancel|' && echo t)"
check "CREATE INDEX failed with 57014 (canceling statement due to user request)" \
    "$([ "$rc" != 0 ] && grep -q '57014' "$DIR/cancelled.out" && echo t)"
check "the build ended in the graph phase: it never reached writing leaves" \
    "$(printf '%s\n' "$seen" | grep -q '^writing leaves|' && echo f || echo t)"
g0=$(printf '%s\n' "$seen" | sed -n 's/^building the epsilon-graph|[^|]*|[^|]*|//p' | head -1)
c0=$(printf '%s\n' "$seen" | sed -n 's/^cancel|//p')
e0=$(printf '%s\n' "$seen" | sed -n 's/^ended|//p')
log "graph phase began at ${g0:-?} ms, cancel sent at ${c0:-?} ms, the build gone from the view by ${e0:-?} ms; CREATE INDEX said: $(grep -m1 ERROR "$DIR/cancelled.out")"
check "no index was left behind, the table is whole" \
    "$(q -c "SELECT to_regclass('t_l2v') IS NULL AND (SELECT count(*) FROM t) = $N")"

# 2. The same build, not cancelled: every phase, the writing phase counting all rows.
build whole "$DIR/whole.out"
bpid=$!
seen=$(watch whole 2>&1 | sed -n 's/^.*NOTICE:  //p')
wait "$bpid" && rc=0 || rc=$?
printf '%s\n' "$seen" | sed 's/^/    progress: /' >&2
check "the second CREATE INDEX succeeded" "$([ "$rc" = 0 ] && echo t)"
check "it went through writing leaves with tuples_total = $N" \
    "$(printf '%s\n' "$seen" | grep -q "^writing leaves|[0-9]*|$N|" && echo t)"
check "l2v_index_check accepts the index" "$(q -c "SELECT l2v_index_check('t_l2v') IS NOT NULL")"
[ "$fails" = 0 ] || { log "build cancel test: $fails FAILED"; cat "$DIR"/*.out >&2; exit 1; }
log "build cancel test passed"
