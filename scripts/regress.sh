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
# Damaged model bundles for 07_hostile, under the output dir (the suite finds it as
# PG_ABS_BUILDDIR): each a copy of models/ with one file broken; where "sha ok", the manifest
# names the broken file's sha256, so the damage is met by the parser or ONNX Runtime, not
# by the identity check.
make_bundle() {  # NAME FILE sha-ok|sha-stale COMMAND (COMMAND rewrites FILE in place)
    local b="$OUT/bundles/$1" old new
    mkdir -p "$b"; cp models/manifest.json models/encoder.onnx models/similarity.json models/reference.json "$b/"
    old=$(sha256sum "$b/$2" | cut -d' ' -f1)
    (cd "$b" && eval "$4")
    new=$(sha256sum "$b/$2" | cut -d' ' -f1)
    [ "$3" = sha-ok ] && sed -i "s/$old/$new/" "$b/manifest.json"
    return 0
}
make_bundle truncated_similarity similarity.json sha-stale 'head -c 1000 similarity.json >x && mv x similarity.json'
make_bundle garbled_similarity similarity.json sha-ok 'printf "{\"format\": \"l2v-similarity-mlp/1\", \"layers\": [[1, 2" >similarity.json'
make_bundle wrong_shape_similarity similarity.json sha-ok "python3 -c 'import json; j = json.load(open(\"similarity.json\")); j[\"layers\"][1][\"weight\"] = j[\"layers\"][1][\"weight\"][:3]; json.dump(j, open(\"similarity.json\", \"w\"))'"
make_bundle truncated_encoder encoder.onnx sha-ok 'head -c 5000 encoder.onnx >x && mv x encoder.onnx'
make_bundle garbled_encoder encoder.onnx sha-ok 'head -c 100000 /dev/zero | tr "\\0" "\\377" | dd of=encoder.onnx bs=100 seek=2 conv=notrunc status=none'
make_bundle empty_manifest manifest.json sha-stale 'echo "{}" >manifest.json'
# A second model for 10_models, installed side by side (l2v.model_path = bundles/installed).
python3 tests/models/derive_bundle.py models "$OUT/bundles/installed/derived" >/dev/null
chmod -R a+rX "$OUT/bundles"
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
