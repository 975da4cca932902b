#!/usr/bin/env bash
# What a model upgrade costs: `l2v reencode` of one collection from the built-in model to a
# second installed bundle (tests/models/derive_bundle.py), on the largest shared log
# (default fullrate/intel.scans.txt.gz, 13,631 scans) ingested into a throwaway cluster with
# an l2v index. Prints a table: rows, encoding time and rate, the swap (one transaction:
# UPDATE of every row + REINDEX + registry), and what that implies per million scans.
# Usage: crates/l2v-cli/bench/reencode_bench.sh [LOG]
source "$(dirname "${BASH_SOURCE[0]}")/../../../scripts/lib.sh"
cd "$L2V_ROOT"
LOG="${1:-$L2V_DATA_DIR/fullrate/intel.scans.txt.gz}"
[ -e "$LOG" ] || { echo "no log at $LOG (set L2V_DATA_DIR or pass a LOG)" >&2; exit 1; }
L2V="$L2V_ROOT/target/release/l2v"
[ -x "$L2V" ] || cargo build --release -p l2v-cli --quiet
throwaway_cluster reencode-bench "${L2V_BENCH_PORT:-54395}"
B=$(install_derived_model "$DIR/data" "$PORT")
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE bench" >/dev/null
URL="host=$DIR/data port=$PORT user=postgres dbname=bench"
"$L2V" ingest "$LOG" --db "$URL" >/dev/null
psql_at "$DIR/data" "$PORT" bench -c "CREATE INDEX ON l2v_scans USING l2v (embedding)" >/dev/null
out=$("$L2V" reencode --db "$URL" --collection l2v_scans --model "$B" 2>/dev/null)
rows=$(sed -E 's/.*: ([0-9]+) rows re-encoded.*/\1/' <<<"$out")
enc=$(sed -E 's/.*; ([0-9.]+) s encoding.*/\1/' <<<"$out")
rate=$(sed -E 's/.*\(([0-9]+) rows\/s\).*/\1/' <<<"$out")
swap=$(sed -E 's/.*, ([0-9.]+) s swap.*/\1/' <<<"$out")
echo "l2v reencode, $(basename "$LOG"), $(nproc) cores, $(date -u +%F)"
echo
echo "| rows | encoding s | rows/s | swap s | per 1M scans: encoding min | swap min (linear) |"
echo "|---:|---:|---:|---:|---:|---:|"
awk -v n="$rows" -v e="$enc" -v r="$rate" -v s="$swap" 'BEGIN { printf "| %d | %.1f | %d | %.1f | %.1f | %.1f |\n", n, e, r, s, 1e6 / r / 60, s * 1e6 / n / 60 }'
