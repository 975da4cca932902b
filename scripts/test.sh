#!/usr/bin/env bash
# Every test: core crates, in-database pgrx tests, pg_regress suites, training (Python)
# tests, and the integration tests that cross Rust and Python. Needs scripts/setup.sh first.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
cd "$L2V_ROOT"
export L2V_ONNXRUNTIME="$L2V_ROOT/.ort/$ORT_FILE"

log "cargo test: l2v-core, l2v-cli"
cargo test --release -p l2v-core -p l2v-cli

log "cargo pgrx test pg15 (in-database tests)"
PGRX_DATA="$(mktemp -d /tmp/l2v-pgrx-test.XXXXXX)"
chown postgres:postgres "$PGRX_DATA" 2>/dev/null || true
cargo pgrx test pg15 --runas postgres --pgdata "$PGRX_DATA"
rm -rf "$PGRX_DATA"
# cargo pgrx test installed a debug build with test functions: put the release one back.
cargo pgrx install --release --pg-config "$PG_CONFIG" >/dev/null 2>&1

log "pg_regress suites (tests/regress)"
bash scripts/regress.sh

log "training tests (pytest)"
python3 -m pytest -q training/tests tests/integration

log "all tests passed"
