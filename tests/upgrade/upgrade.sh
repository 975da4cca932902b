#!/usr/bin/env bash
# ALTER EXTENSION laser2vec UPDATE from the first release (0.1.0) to the current one (through
# every upgrade script: 0.1.0 → 0.2.0 → 0.3.0 → 0.4.0 → 0.5.0 → 0.6.0) keeps
# every answer, rebuilds the l2v indexes in the new on-disk format, and leaves the same
# extension objects as a fresh CREATE EXTENSION.
#
# The database starts from the 0.1.0 install script, but only the current library is
# installed, so its l2v indexes are already built in the current format and the upgrades'
# REINDEX would be harmless and untested. To test them, the meta page of each index is set
# back to format 1 (the 0.1.0 library's) while the cluster is down, and after an update to
# 0.5.0 back to format 2 (0.5.0's): the library must refuse the index each time until the
# next update has rebuilt it.
# Expects the extension installed (scripts/setup.sh). Usage: tests/upgrade/upgrade.sh
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
throwaway_cluster upgrade "${L2V_UPGRADE_PORT:-54380}"
q() { local db="$1"; shift; psql_at "$DIR/data" "$PORT" "$db" -At "$@"; }
fail() { log "upgrade test FAILED: $*"; exit 1; }
q postgres -c "CREATE DATABASE old" -c "CREATE DATABASE fresh" >/dev/null

q old >/dev/null <<SQL
CREATE EXTENSION laser2vec VERSION '0.1.0';
$(sql_rnd_emb)
CREATE TABLE scans (id bigint PRIMARY KEY, w float8, embedding l2v_embedding);
-- synthetic rows through the array input, and some through the text input
INSERT INTO scans SELECT i, i * 0.05, rnd_emb(i) FROM generate_series(1, 1500) i;
INSERT INTO scans SELECT 2000 + i, i * 0.07, rnd_emb(i * 7919)::text::l2v_embedding
  FROM generate_series(1, 200) i;
CREATE SCHEMA "Other Schema";
CREATE TABLE "Other Schema".t (id bigint, embedding l2v_embedding);
INSERT INTO "Other Schema".t SELECT id, embedding FROM scans WHERE id % 3 = 0;
CREATE INDEX "Mixed Case" ON "Other Schema".t USING l2v (embedding) WITH (leaf_size = 20);
SQL
if load_carmen_scans "$DIR/data" "$PORT" old raw intel-corrected.log.gz 300 >/dev/null; then
    q old -c "INSERT INTO scans SELECT 10000 + id, id * 0.03, l2v_encode(ranges, angle_min, angle_increment, range_max) FROM raw" >/dev/null
    log "real scans: $(q old -c 'SELECT count(*) FROM raw') (intel) encoded with l2v_encode"
else
    log "no real data at $L2V_DATA_DIR/carmen-corrected: synthetic embeddings only"
fi
q old >/dev/null <<'SQL'
CREATE INDEX scans_l2v ON scans USING l2v (embedding);
SELECT l2v_register_collection('scans');
SQL

TOPK_SQL="SELECT string_agg(t.id || ':' || t.similarity, ',' ORDER BY t.similarity DESC, t.id)
            FROM scans s, l2v_topk(s.embedding, 10) t WHERE s.id IN (3, 77, 1499, 2050, 10042)"
answers() {
    q old -c "$TOPK_SQL" \
          -c "SET enable_seqscan = off" \
          -c "SELECT string_agg(id::text, ',') FROM (SELECT id FROM scans ORDER BY embedding <~> (SELECT embedding FROM scans WHERE id = 42) LIMIT 25) s" \
          -c "SELECT string_agg(id::text, ',') FROM (SELECT id FROM scans WHERE w < 20 ORDER BY embedding <~> (SELECT embedding FROM scans WHERE id = 900) LIMIT 10) s" \
          -c "SELECT string_agg(id::text, ',') FROM (SELECT id FROM \"Other Schema\".t ORDER BY embedding <~> (SELECT embedding FROM scans WHERE id = 5) LIMIT 10) s" \
          -c "SELECT count(*), md5(string_agg(embedding::text, '|' ORDER BY id)) FROM scans"
}
answers >"$DIR/before.txt"
[ "$(wc -l <"$DIR/before.txt")" = 5 ] || fail "expected 5 answers, got: $(cat "$DIR/before.txt")"
! grep -qx '' "$DIR/before.txt" || fail "an empty answer: $(cat "$DIR/before.txt")"
explain=$(q old -c "SET enable_seqscan = off" -c "EXPLAIN (COSTS OFF) SELECT id FROM scans ORDER BY embedding <~> (SELECT embedding FROM scans WHERE id = 42) LIMIT 25")
grep -q "Index Scan using scans_l2v" <<<"$explain" || fail "the ORDER BY query does not use the l2v index: $explain"

# set_format N: both indexes' meta pages set back to on-disk format N while the cluster is
# down (u32 version after the u32 magic, right after the 24-byte page header; the cluster has
# no data checksums), their relfilenodes noted in `filenodes`; then the library must refuse
# them.
l2v_indexes="FROM pg_class c JOIN pg_am a ON a.oid = c.relam WHERE a.amname = 'l2v'"
set_format() {
    local files out
    files=$(q old -c "SELECT pg_relation_filepath(c.oid) $l2v_indexes")
    q old -c "DROP TABLE IF EXISTS filenodes" -c "CREATE TABLE filenodes AS SELECT c.oid, c.relfilenode $l2v_indexes" >/dev/null
    cluster_stop "$DIR/data"
    for f in $files; do printf "\\00$1\\000\\000\\000" | dd of="$DIR/data/$f" bs=1 seek=28 conv=notrunc status=none; done
    cluster_start "$DIR/data" "$PORT"
    if out=$(q old -c "SET enable_seqscan = off" -c "SELECT id FROM scans ORDER BY embedding <~> (SELECT embedding FROM scans WHERE id = 42) LIMIT 1" 2>&1); then
        fail "a format-$1 index was not refused: $out"
    fi
    grep -q "has on-disk format $1; this library reads format 3" <<<"$out" || fail "unexpected error for a format-$1 index: $out"
}
set_format 1

# 0.1.0 and 0.2.0 left a registry row behind when a registered table was dropped; the update
# to 0.3.0 deletes such rows.
q old -c "CREATE TABLE gone (id bigint, embedding l2v_embedding)" -c "SELECT l2v_register_collection('gone')" -c "DROP TABLE gone" >/dev/null
dangling_sql="SELECT count(*) FROM l2v_collections c WHERE NOT EXISTS (SELECT 1 FROM pg_class r WHERE r.oid = c.collection)"
[ "$(q old -c "$dangling_sql")" = 1 ] || fail "the old version did not leave the dangling registry row this test expects"

# To 0.5.0 first (0.1.0 → 0.2.0 rebuilds the indexes, in this library's format), then the
# indexes back to format 2 (0.5.0's), which this library refuses too, so that the last step
# (0.5.0 → 0.6.0) must rebuild them itself.
q old -c "ALTER EXTENSION laser2vec UPDATE TO '0.5.0'" 2>"$DIR/update.log" >/dev/null || fail "ALTER EXTENSION UPDATE TO 0.5.0: $(cat "$DIR/update.log")"
set_format 2
q old -c "ALTER EXTENSION laser2vec UPDATE" 2>"$DIR/update.log" >/dev/null || fail "ALTER EXTENSION UPDATE: $(cat "$DIR/update.log")"
rebuilt=$(q old -c "SELECT count(*) FROM filenodes f JOIN pg_class c ON c.oid = f.oid WHERE c.relfilenode <> f.relfilenode")
version=$(q old -c "SELECT extversion FROM pg_extension WHERE extname = 'laser2vec'")
answers >"$DIR/after.txt"
# 0.4.0: <=> (the Superset-safe spelling of <~>) is served by the index built before the
# update, with the same answer; DISTINCT works on the upgraded type.
explain_alias=$(q old -c "SET enable_seqscan = off" -c "EXPLAIN (COSTS OFF) SELECT id FROM scans ORDER BY embedding <=> (SELECT embedding FROM scans WHERE id = 42) LIMIT 25")
grep -q "Index Scan using scans_l2v" <<<"$explain_alias" || fail "ORDER BY <=> does not use the l2v index after the update: $explain_alias"
alias_answer=$(q old -c "SET enable_seqscan = off" -c "SELECT string_agg(id::text, ',') FROM (SELECT id FROM scans ORDER BY embedding <=> (SELECT embedding FROM scans WHERE id = 42) LIMIT 25) s")
[ "$alias_answer" = "$(sed -n 2p "$DIR/before.txt")" ] || fail "ORDER BY <=> answers $alias_answer, ORDER BY <~> answered $(sed -n 2p "$DIR/before.txt")"
[ "$(q old -c "SELECT count(DISTINCT embedding) > 1000 FROM scans")" = t ] || fail "count(DISTINCT embedding) after the update"
# 0.5.0: = HASHES and MERGES: a hash join and a merge join of embeddings, each with the
# nested loop's answer.
join_sql="SELECT count(*) FROM scans a JOIN scans b ON a.embedding = b.embedding"
nested=$(q old -c "SET enable_hashjoin = off" -c "SET enable_mergejoin = off" -c "$join_sql")
for j in hashjoin mergejoin; do
    other=$([ $j = hashjoin ] && echo mergejoin || echo hashjoin)
    plan=$(q old -c "SET enable_nestloop = off" -c "SET enable_$other = off" -c "EXPLAIN (COSTS OFF) $join_sql")
    grep -q "$([ $j = hashjoin ] && echo 'Hash Join' || echo 'Merge Join')" <<<"$plan" || fail "no $j on = after the update: $plan"
    got=$(q old -c "SET enable_nestloop = off" -c "SET enable_$other = off" -c "$join_sql")
    [ "$got" = "$nested" ] || fail "the $j on = counts $got rows, the nested loop $nested"
done
checks=$(q old -c "SELECT count(*) FROM (SELECT l2v_index_check(c.oid) r $l2v_indexes) s
                     WHERE (r->>'format_version')::int = 3 AND (r->>'index_rows')::bigint > 0 AND (r->>'heap_rows_missing')::bigint = 0")

# A release that ships another model: with a second bundle installed and made the
# database's default, the upgraded collection still answers exactly as before (it is
# searched with the model it recorded) until it is re-encoded (tests/models/reencode.sh).
B=$(install_derived_model "$DIR/data" "$PORT")
q postgres -c "ALTER DATABASE old SET l2v.model = '$B'" >/dev/null
[ "$(q old -c "SELECT model_id FROM l2v_models() WHERE in_use")" = "$B" ] || fail "the second model is not the database's default"
q old -c "$TOPK_SQL" >"$DIR/after_b.txt"
head -1 "$DIR/before.txt" | cmp -s - "$DIR/after_b.txt" || fail "l2v_topk changed once another model became the default: $(cat "$DIR/after_b.txt")"
q postgres -c "ALTER DATABASE old RESET l2v.model" >/dev/null

# The upgraded extension's objects = a fresh install's: each member object, its comment, and
# the full definition of each function; plus the registry's grants and policies.
objects() {
    q "$1" <<'SQL'
SELECT pg_describe_object(d.classid, d.objid, d.objsubid)
       || coalesce(' -- ' || obj_description(d.objid, d.classid::regclass::text), '')
       || CASE WHEN d.classid = 'pg_proc'::regclass THEN E'\n' || pg_get_functiondef(d.objid) ELSE '' END
  FROM pg_depend d JOIN pg_extension e ON e.oid = d.refobjid
 WHERE d.refclassid = 'pg_extension'::regclass AND e.extname = 'laser2vec' AND d.deptype = 'e'
 ORDER BY 1;
SELECT oprname, oprleft::regtype, oprright::regtype, oprcanhash, oprcanmerge FROM pg_operator
 WHERE oprleft = 'l2v_embedding'::regtype OR oprright = 'l2v_embedding'::regtype ORDER BY 1, 2, 3;
SELECT relacl FROM pg_class WHERE oid = 'l2v_collections'::regclass;
SELECT policyname, cmd, roles, qual, with_check FROM pg_policies WHERE tablename = 'l2v_collections' ORDER BY 1;
SQL
}
q fresh -c "CREATE EXTENSION laser2vec" >/dev/null
objects old >"$DIR/objects-upgraded.txt"
objects fresh >"$DIR/objects-fresh.txt"
members=$(q fresh -c "SELECT count(*) FROM pg_depend WHERE refclassid = 'pg_extension'::regclass AND deptype = 'e'")

want_version=$(sed -n 's/^version = "\(.*\)"/\1/p' "$L2V_ROOT/Cargo.toml" | head -1)
[ "$version" = "$want_version" ] || fail "extversion is '$version' after the update, not $want_version"
[ "$rebuilt" = 2 ] || fail "the update rebuilt $rebuilt l2v indexes, not 2: $(cat "$DIR/update.log")"
[ "$checks" = 2 ] || fail "l2v_index_check passed on $checks of 2 indexes"
[ "$(q old -c "$dangling_sql")" = 0 ] || fail "the update left a registry row of a dropped table"
cmp -s "$DIR/before.txt" "$DIR/after.txt" || { diff "$DIR/before.txt" "$DIR/after.txt" | head || true; fail "answers changed"; }
cmp -s "$DIR/objects-upgraded.txt" "$DIR/objects-fresh.txt" \
    || { diff "$DIR/objects-upgraded.txt" "$DIR/objects-fresh.txt" | head -20 || true; fail "upgraded objects differ from a fresh install's"; }
# The previous releases' models (models/installed/: v1 and v2) are installed beside the new built-in
# one under $libdir, where the default l2v.model_path finds them (checked in a database whose
# path is the default), so collections encoded with them keep answering after the upgrade.
for d in "$L2V_ROOT"/models/installed/*/; do
    [ -f "$d/manifest.json" ] || continue
    v=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["model_id"])' "$d/manifest.json")
    src=$(q fresh -c "SET l2v.model_path = ''" -c "SELECT source FROM l2v_models() WHERE model_id = '$v'")
    case "$src" in "$("$PG_CONFIG" --pkglibdir)/laser2vec/models/"*) ;; *) fail "the previous model $v is not installed under \$libdir/laser2vec/models (l2v_models: '$src')" ;; esac
    got=$(q fresh -c "SET l2v.model_path = ''" -c "SELECT l2v_similarity(e, e, '$v') > 0 FROM (SELECT l2v_encode(array_fill(3::real, ARRAY[180]), -pi()::real / 2, (pi() / 180)::real, 80::real, model => '$v') AS e) s")
    [ "$got" = t ] || fail "the installed previous model $v does not encode and score ('$got')"
    log "previous model $v: installed at $src, encodes and scores"
done
log "upgrade test passed: 0.1.0 → $version, $rebuilt l2v indexes rebuilt and checked, identical answers (also with a second model $B made the default), the same $members extension objects as a fresh install"
