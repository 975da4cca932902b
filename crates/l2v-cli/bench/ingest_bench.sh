#!/usr/bin/env bash
# End-to-end ingest throughput of `l2v` on one log (default: the largest shared log,
# fullrate/intel.scans.txt.gz, 13,631 scans), phase by phase, as a table:
#
#   read      l2v info: decompress, parse, build scans (no database)
#   copy      l2v ingest --no-embed: read + sha256 + binary COPY + INSERT (no model)
#   encode    l2v ingest: all of the above + l2v_encode (rasterize + ONNX) per scan
#   re-run    l2v ingest again: the idempotency check (sha256 + one lookup)
#   index     CREATE INDEX with a laser2vec index access method, where the extension has one
#   top-k     l2v query --k 20: one exact l2v_topk over every scan
#
# Usage: crates/l2v-cli/bench/ingest_bench.sh [LOG] [--jobs N]
# Env:   L2V_BENCH_DB_URL  an existing database (libpq key=value) to use; it must be
#                          empty of l2v tables. Unset: a throwaway cluster is made and removed.
#        L2V_BIN           the l2v binary (default: a release build, made if missing)
#        L2V_DATA_DIR      the shared data (default: <repo>/../shared/data)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)"
DATA="${L2V_DATA_DIR:-$ROOT/../shared/data}"
LOG="${1:-$DATA/fullrate/intel.scans.txt.gz}"
JOBS=1
[ "${2:-}" = "--jobs" ] && JOBS="${3:-1}"
[ -e "$LOG" ] || { echo "no log at $LOG (set L2V_DATA_DIR or pass a LOG)" >&2; exit 1; }

L2V="${L2V_BIN:-${CARGO_TARGET_DIR:-$ROOT/target}/release/l2v}"
if [ ! -x "$L2V" ]; then
    echo "building l2v (release)..." >&2
    (cd "$ROOT" && cargo build --release -p l2v-cli --quiet)
fi

PGBIN="$(pg_config --bindir 2>/dev/null || echo /usr/lib/postgresql/15/bin)"
WORK="$(mktemp -d /tmp/l2v-bench.XXXXXX)"
source "$ROOT/crates/l2v-cli/bench/cluster.sh"
cleanup() {
    bench_cluster_stop
    rm -rf "$WORK"
}
trap cleanup EXIT
if [ -n "${L2V_BENCH_DB_URL:-}" ]; then
    ADMIN="$L2V_BENCH_DB_URL"
else
    bench_cluster $(( 55000 + RANDOM % 5000 ))
fi
export PGOPTIONS="-c client_min_messages=warning"
PSQL=(psql -X -q -v ON_ERROR_STOP=1)

now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.3f", b - a }'; }
ROWS=()
row() { # phase scans seconds
    local rate="-"
    [ "$2" != "-" ] && rate=$(awk -v n="$2" -v s="$3" 'BEGIN { printf "%.0f", (s > 0 ? n / s : 0) }')
    ROWS+=("$(printf '%-8s %8s %9.2f %10s' "$1" "$2" "$3" "$rate")")
}
fresh_db() {
    "${PSQL[@]}" "$ADMIN" -c "DROP DATABASE IF EXISTS $1 WITH (FORCE)" -c "CREATE DATABASE $1"
    echo "$ADMIN dbname=$1"
}

SCANS=$("$L2V" info "$LOG" | head -1 | sed -E 's/.* ([0-9]+) laser scans.*/\1/')

t0=$(now); "$L2V" info "$LOG" >/dev/null; t1=$(now)
row read "$SCANS" "$(since "$t0" "$t1")"

DB=$(fresh_db l2v_bench_copy)
t0=$(now); "$L2V" ingest "$LOG" --db "$DB" --no-embed --jobs "$JOBS" >/dev/null; t1=$(now)
row copy "$SCANS" "$(since "$t0" "$t1")"

DB=$(fresh_db l2v_bench)
t0=$(now); "$L2V" ingest "$LOG" --db "$DB" --jobs "$JOBS" >/dev/null; t1=$(now)
row encode "$SCANS" "$(since "$t0" "$t1")"
STORED=$("${PSQL[@]}" -tA "$DB" -c "SELECT count(embedding) FROM l2v_scans")
[ "$STORED" = "$SCANS" ] || { echo "expected $SCANS embedded scans, the table has $STORED" >&2; exit 1; }

t0=$(now); "$L2V" ingest "$LOG" --db "$DB" >/dev/null; t1=$(now)
row re-run "$SCANS" "$(since "$t0" "$t1")"

AM=$("${PSQL[@]}" -tA "$DB" -c "SELECT amname FROM pg_am WHERE amtype = 'i' AND amname LIKE 'l2v%' LIMIT 1")
if [ -n "$AM" ]; then
    t0=$(now); "${PSQL[@]}" "$DB" -c "CREATE INDEX ON l2v_scans USING $AM (embedding)"; t1=$(now)
    row index "$SCANS" "$(since "$t0" "$t1")"
else
    ROWS+=("$(printf '%-8s %8s %9s %10s' index - - "-  (no laser2vec index access method yet)")")
fi

t0=$(now); "$L2V" query --db "$DB" --like "1:$((SCANS / 2))" --k 20 >/dev/null; t1=$(now)
row top-k "$SCANS" "$(since "$t0" "$t1")"

echo "l2v ingest benchmark: $(basename "$LOG"), $SCANS scans, --jobs $JOBS, $(nproc) CPUs, $(date -u +%Y-%m-%d)"
printf '%-8s %8s %9s %10s\n' phase scans seconds "scans/s"
printf '%s\n' "${ROWS[@]}"
