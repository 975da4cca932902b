#!/usr/bin/env bash
# Streaming ingest of large bags: memory must not grow with the file (issue 17).
#
# For each size (MB) and each of ROS 1 (lz4 chunks), MCAP (zstd chunks) and rosbag2
# sqlite3, writes a synthetic bag (bench/synth_bag.rs: /scan LaserScans and 2 MB camera
# images, one after every 10 scans) into a temporary directory, ingests it with
# `--no-embed` and with encoding into a throwaway cluster, and prints a table: file size,
# scans, wall time, scans/s, MB/s of the file, and the l2v process's peak RSS
# (/usr/bin/time -v). Each bag is deleted before the next is written (disk).
#
# Usage: crates/l2v-cli/bench/streaming_bench.sh [MB ...]        (default: 1024 4096)
# Env:   L2V_BIN      the l2v binary (default: a release build, made if missing)
#        L2V_BENCH_TMP where the bags go (default: /tmp); needs the largest size free, twice
# Needs the laser2vec extension installed in the PostgreSQL on PATH (scripts/lib.sh
# install_extension) for the encoding rows.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)"
SIZES=("$@")
[ ${#SIZES[@]} -gt 0 ] || SIZES=(1024 4096)
L2V="${L2V_BIN:-${CARGO_TARGET_DIR:-$ROOT/target}/release/l2v}"
SYNTH="${CARGO_TARGET_DIR:-$ROOT/target}/release/examples/synth_bag"
(cd "$ROOT" && cargo build --release -p l2v-cli --example synth_bag --quiet)
[ -x "$L2V" ] || (cd "$ROOT" && cargo build --release -p l2v-cli --quiet)

PGBIN="$(pg_config --bindir 2>/dev/null || echo /usr/lib/postgresql/15/bin)"
WORK="$(mktemp -d "${L2V_BENCH_TMP:-/tmp}/l2v-stream-bench.XXXXXX")"
source "$ROOT/crates/l2v-cli/bench/cluster.sh"
cleanup() {
    bench_cluster_stop
    rm -rf "$WORK"
}
trap cleanup EXIT
bench_cluster $(( 55400 + RANDOM % 100 ))
export PGOPTIONS="-c client_min_messages=warning"
PSQL=(psql -X -q -v ON_ERROR_STOP=1)
fresh_db() {
    "${PSQL[@]}" "$ADMIN" -c "DROP DATABASE IF EXISTS $1 WITH (FORCE)" -c "CREATE DATABASE $1"
    echo "$ADMIN dbname=$1"
}

ROWS=()
# ingest_row FORMAT FILE SCANS MODE [flags]: one timed ingest into a fresh database.
ingest_row() {
    local fmt=$1 file=$2 scans=$3 mode=$4; shift 4
    local db; db=$(fresh_db l2v_stream_bench)
    /usr/bin/time -v -o "$WORK/time" "$L2V" ingest "$file" --db "$db" "$@" >"$WORK/out" 2>&1 || { cat "$WORK/out" >&2; exit 1; }
    local got; got=$("${PSQL[@]}" -tA "$db" -c "SELECT count(*) FROM l2v_scans")
    [ "$got" = "$scans" ] || { echo "$fmt: expected $scans scans, the table has $got" >&2; cat "$WORK/out" >&2; exit 1; }
    local wall rss bytes
    wall=$(awk -F': ' '/Elapsed \(wall clock\)/ { n = split($2, t, ":"); s = 0; for (i = 1; i <= n; i++) s = s * 60 + t[i]; print s }' "$WORK/time")
    rss=$(awk -F': ' '/Maximum resident set size/ { printf "%.0f", $2 / 1024 }' "$WORK/time")
    bytes=$(stat -c %s "$file")
    ROWS+=("$(awk -v f="$fmt" -v m="$mode" -v b="$bytes" -v n="$scans" -v w="$wall" -v r="$rss" \
        'BEGIN { printf "%-9s %-10s %9.0f %7d %8.1f %8.0f %8.0f %9d", f, m, b / 1e6, n, w, n / w, b / 1e6 / w, r }')")
}

for mb in "${SIZES[@]}"; do
    for spec in rosbag1:bag mcap:mcap sqlite3:db3; do
        fmt=${spec%%:*}
        file="$WORK/synthetic.${spec##*:}"
        echo "writing a $mb MB $fmt bag..." >&2
        scans=$("$SYNTH" "$fmt" "$file" "$mb")
        ingest_row "$fmt" "$file" "$scans" no-embed --no-embed
        ingest_row "$fmt" "$file" "$scans" encode
        rm -f "$file"
    done
done

echo "l2v streaming ingest benchmark: synthetic bags (/scan 720 beams + 2 MB images, 1 per 10 scans), $(nproc) CPUs, $(date -u +%Y-%m-%d)"
printf '%-9s %-10s %9s %7s %8s %8s %8s %9s\n' format mode "file MB" scans "wall s" "scans/s" "MB/s" "peak MB"
printf '%s\n' "${ROWS[@]}"
