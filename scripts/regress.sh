#!/usr/bin/env bash
# pg_regress suites of tests/regress against a throwaway cluster (cargo pgrx regress cannot
# run as root). Expects the extension installed (scripts/setup.sh). `--update` rewrites
# the expected files from the results, for reviewing with git diff.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
cd "$L2V_ROOT"
throwaway_cluster regress "${L2V_REGRESS_PORT:-54339}"
OUT="$DIR/out"
mkdir -p "$OUT"; chmod 777 "$OUT"
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE l2v_regress"
PG_REGRESS="$("$PG_CONFIG" --pkglibdir)/pgxs/src/test/regress/pg_regress"
tests=$(cd tests/regress/sql && ls *.sql | sed 's/\.sql$//')
status=0
as_postgres "$PG_REGRESS" --use-existing --host="$DIR/data" --port="$PORT" --user=postgres \
    --dbname=l2v_regress --inputdir=tests/regress --outputdir="$OUT" $tests || status=$?
if [ "${1:-}" = "--update" ]; then
    cp "$OUT"/results/*.out tests/regress/expected/
    log "expected files updated from results"
elif [ $status -ne 0 ]; then
    cat "$OUT/regression.diffs" 2>/dev/null | head -200
fi
exit $status
