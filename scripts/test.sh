#!/usr/bin/env bash
# Every test: core crates, in-database pgrx tests, pg_regress suites, training (Python)
# tests, and the integration tests that cross Rust and Python. Needs scripts/setup.sh first.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
cd "$L2V_ROOT"
export L2V_ONNXRUNTIME="$L2V_ROOT/.ort/$ORT_FILE"

# A throwaway cluster for the CLI's end-to-end tests (ingest into a real database).
throwaway_cluster e2e "${L2V_E2E_PORT:-54360}"
export L2V_TEST_DB_URL="host=$DIR/data port=$PORT user=postgres dbname=postgres"

log "cargo test: l2v-core, l2v-cli"
cargo test --release -p l2v-core -p l2v-cli

log "cargo pgrx test pg15 (in-database tests, in a private copy of PostgreSQL)"
# The test build (debug, with test functions) is installed only into a private PostgreSQL copy (lib.sh private_pg):
# no cluster of the system installation (a demo, a user's) ever loads or loses it.
private_pg
live_so="$("$PG_CONFIG" --pkglibdir)/laser2vec.so"
live_before="$(stat -c '%i %Y %s' "$live_so" 2>/dev/null || echo none)"
PGRX_DATA="$(mktemp -d /tmp/l2v-pgrx-test.XXXXXX)"
chown postgres:postgres "$PGRX_DATA" 2>/dev/null || true
cargo pgrx test pg15 --runas postgres --pgdata "$PGRX_DATA"
rm -rf "$PGRX_DATA"
unset PGRX_HOME
live_after="$(stat -c '%i %Y %s' "$live_so" 2>/dev/null || echo none)"
[ "$live_before" = "$live_after" ] || { log "cargo pgrx test changed the installed $live_so ($live_before -> $live_after)"; exit 1; }
log "the installed $live_so was not touched by the in-database tests"

log "pg_regress suites (tests/regress)"
bash scripts/regress.sh

log "crash test: kill -9 during bulk inserts into an indexed table"
bash tests/crash/index_crash.sh

log "crash test: kill -9 during CREATE INDEX, CREATE INDEX CONCURRENTLY and VACUUM"
bash tests/crash/build_vacuum_crash.sh

log "damaged index files: XX002 naming the index and block, never a crash"
bash tests/index/corrupt_index.sh

log "CREATE INDEX: its phases in pg_stat_progress_create_index; a cancel during the ε-graph build ends it there"
bash tests/index/build_cancel.sh

log "TID reuse: a cursor across VACUUM and inserts that take over scored TIDs"
bash tests/index/tid_reuse.sh

log "directory cache: kept between scans, read again after any change to a directory page"
bash tests/index/directory_cache.sh

log "dump/restore: pg_dump + pg_restore give identical answers"
bash tests/dump/dump_restore.sh

log "upgrade: ALTER EXTENSION laser2vec UPDATE from 0.1.0 keeps answers and objects"
bash tests/upgrade/upgrade.sh

log "models side by side: a collection keeps its model's answers; l2v reencode migrates it under a reader"
bash tests/models/reencode.sh

log "viewer: l2v serve's pages, PNGs and top-k equal l2v_topk; 404/400 pages; headless Chromium screenshot; database down"
bash tests/serve/serve.sh

log "replication: a streaming standby answers like the primary"
bash tests/replication/standby.sh

log "shards: a coordinator over 2 postgres_fdw shards answers like one node; a stopped shard and a model mismatch are ERRORs naming it"
bash tests/shard/shards.sh

log "load: pgbench writers and readers on one indexed table"
bash tests/load/pgbench.sh

log "training tests (pytest)"
# training/tests/test_logs.py fine-tunes a few steps on a shared bag (train --logs --from models/)
# with the target/release/l2v that cargo test built above
L2V_CLI="$L2V_ROOT/target/release/l2v" python3 -m pytest -q training/tests tests/integration

log "Python package laser2vec (python/): psycopg 3, psycopg2, SQLAlchemy and pandas against the e2e cluster"
# a pytest run of its own: training/tests and python/tests each have a conftest.py
python3 -m pytest -q python/tests

log "l2v eval --quick"; cargo run --release -q -p l2v-cli -- eval --quick --out "$(mktemp -d)"

log "all tests passed"
