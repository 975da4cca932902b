#!/usr/bin/env bash
# Times ./scripts/demo.sh as a new user meets it: a fresh clone of this checkout's HEAD in a
# mode-755 temporary directory, with the shared data (the parent of $L2V_DATA_DIR) copied
# beside it as shared/, nothing built. What the machine already holds is not redone: Debian
# packages, cargo-pgrx, pgrx's config, the cargo registry cache (a machine without
# cargo-pgrx adds its install, about 6 minutes). The demo installs its build into the system
# PostgreSQL, as it always does. Prints a table: wall and CPU time, the release build's
# share, the load average before and after (the machine may be shared: read them together).
# Usage: scripts/bench_demo.sh [PORT]   (the demo cluster's port, default 54329)
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
PORT="${1:-54329}"
commit=$(git -C "$L2V_ROOT" rev-parse --short HEAD)
[ -z "$(git -C "$L2V_ROOT" status --porcelain --untracked-files=no)" ] || log "note: uncommitted changes are not in the clone; it times $commit"
T=$(mktemp -d /tmp/l2v-fresh-demo.XXXXXX); chmod 755 "$T"
trap 'cluster_stop "$T/laser2vec/.pg/data"; rm -rf "$T"' EXIT
git clone -q "$L2V_ROOT" "$T/laser2vec"
git -C "$T/laser2vec" checkout -q "$(git -C "$L2V_ROOT" rev-parse HEAD)"
cp -a "$(dirname "$L2V_DATA_DIR")" "$T/shared"
load_before=$(cut -d' ' -f1-3 /proc/loadavg)
TIMEFORMAT='%R %U %S'
# the clone finds its data as ../shared/data, as a user's checkout does: no inherited paths
{ time (cd "$T/laser2vec" && env -u L2V_DATA_DIR -u L2V_ROOT L2V_PGPORT="$PORT" ./scripts/demo.sh >"$T/demo.log" 2>&1); } 2>"$T/time.txt" \
    || { tail -30 "$T/demo.log"; log "the fresh demo failed"; exit 1; }
load_after=$(cut -d' ' -f1-3 /proc/loadavg)
read -r wall user sys <"$T/time.txt"
build=$(sed -n 's/.*Finished `release` profile.* in \(.*\)$/\1/p' "$T/demo.log" | head -1)
passes=$(grep -c '^ *[0-9]* | ' "$T/demo.log" || true)
mmss() { awk -v s="$1" 'BEGIN { printf "%d min %02d s", s / 60, s % 60 }'; }
printf '| commit | wall | CPU user + sys | release build of the extension | load average before → after | passes printed |\n'
printf '|---|---|---|---|---|---|\n'
printf '| %s | %s | %s + %s | %s | %s → %s | %s |\n' "$commit" "$(mmss "$wall")" "$(mmss "$user")" "$(mmss "$sys")" "${build:-?}" "$load_before" "$load_after" "$passes"
