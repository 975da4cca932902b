#!/usr/bin/env bash
# l2v serve (README "Viewer"): two real logs ingested into a throwaway cluster, the viewer
# started on it; check_pages.py fetches every page and image (PNG), compares each scan
# page's top-k and passes with l2v_topk / l2v_topk_episodes, checks the 404/400 pages and
# renders a scan page in headless Chromium to a non-blank screenshot; registered collections
# (with and without log/time columns and ranges, one with hostile names) are listed, their
# pages render and their top-k and passes equal l2v_topk / l2v_topk_episodes over them. Then the database is
# stopped: pages say so (503) and the server stays up, and answers again once it is back.
# L2V_SERVE_SCREENSHOT=FILE keeps the screenshot (docs/viewer.png is one).
# Expects the extension installed (scripts/setup.sh) and target/release/l2v built.
source "$(dirname "${BASH_SOURCE[0]}")/../../scripts/lib.sh"
cd "$L2V_ROOT"
L2V="$L2V_ROOT/target/release/l2v"
logs=("$L2V_DATA_DIR/carmen-corrected/orebro-corrected.log.gz" "$L2V_DATA_DIR/carmen-corrected/seattle-corrected.log.gz")
for f in "${logs[@]}"; do
    [ -r "$f" ] || { log "SKIP tests/serve: the shared data is absent ($f)"; exit 0; }
done
fail() { log "serve test FAILED: $*"; [ -f "${DIR:-}/serve.log" ] && tail -20 "$DIR/serve.log"; exit 1; }

throwaway_cluster serve "${L2V_SERVE_PORT:-54500}"
SERVE_PID=""
trap '[ -n "$SERVE_PID" ] && kill "$SERVE_PID" 2>/dev/null; cluster_stop "$DIR/data"; rm -rf "$DIR"' EXIT
URL="host=$DIR/data port=$PORT user=postgres dbname=l2v"
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE l2v" >/dev/null
"$L2V" ingest "${logs[@]}" --db "$URL" >"$DIR/ingest.txt" 2>&1 || fail "ingest: $(cat "$DIR/ingest.txt")"
# and a log without embeddings: its scans show, their matches are replaced by the reason
"$L2V" simulate --out "$DIR/sim.log" --scans 100 >/dev/null
"$L2V" ingest "$DIR/sim.log" --no-embed --db "$URL" >>"$DIR/ingest.txt" 2>&1 || fail "ingest --no-embed: $(cat "$DIR/ingest.txt")"
log "ingested $(psql_at "$DIR/data" "$PORT" l2v -At -c "SELECT count(*) FROM l2v_scans") scans: ${#logs[@]} real logs, and 100 simulated scans without embeddings"

# Registered collections besides l2v_scans (check_pages.py reads them): one with a log and
# a time column and ranges, one with neither nor ranges (the embedding only), and one whose
# schema, table and columns are named with quotes, semicolons and angle brackets.
psql_at "$DIR/data" "$PORT" l2v -v ON_ERROR_STOP=1 -q >/dev/null <<'SQL' || fail "creating the test collections"
CREATE TABLE fleet (id bigint PRIMARY KEY, log text, stamp timestamptz, ranges real[], angle_min real, angle_increment real, range_max real, emb l2v_embedding);
INSERT INTO fleet SELECT id, 'run-' || log_id, stamp, ranges, angle_min, angle_increment, range_max, embedding FROM l2v_scans WHERE embedding IS NOT NULL;
SELECT l2v_register_collection('fleet', 'id', 'emb');
CREATE TABLE bare (id integer PRIMARY KEY, embedding l2v_embedding);
INSERT INTO bare SELECT id, embedding FROM l2v_scans WHERE embedding IS NOT NULL AND seq % 3 = 0;
SELECT l2v_register_collection('bare');
CREATE SCHEMA "sch;ema";
CREATE TABLE "sch;ema"."fleet'""); DROP TABLE l2v_scans; --" ("row id" bigint, "emb""x" l2v_embedding, "my <log>" text, "t;ime" double precision, ranges real[], angle_min real, angle_increment real);
INSERT INTO "sch;ema"."fleet'""); DROP TABLE l2v_scans; --"
    SELECT id, embedding, 'log <' || log_id || '> & "' || log_id || '"', extract(epoch FROM stamp), ranges, angle_min, angle_increment FROM l2v_scans WHERE embedding IS NOT NULL AND seq % 2 = 0;
SELECT l2v_register_collection('"sch;ema"."fleet''""); DROP TABLE l2v_scans; --"', 'row id', 'emb"x');
SQL

WEB_PORT="$(free_port "${L2V_SERVE_WEB_PORT:-54550}")"
WEB="http://127.0.0.1:$WEB_PORT"
"$L2V" serve --db "$URL" --port "$WEB_PORT" >"$DIR/serve.log" 2>&1 &
SERVE_PID=$!
for _ in $(seq 100); do
    curl -s -o /dev/null "$WEB/" && break
    kill -0 "$SERVE_PID" 2>/dev/null || fail "l2v serve exited"
    sleep 0.2
done
shot="${L2V_SERVE_SCREENSHOT:-$DIR/scan.png}"
python3 tests/serve/check_pages.py "$WEB" "$shot" -- "$PG_BIN/psql" -h "$DIR/data" -p "$PORT" -U postgres -d l2v || fail "page checks"

# A database with nothing ingested: / says so.
psql_at "$DIR/data" "$PORT" postgres -c "CREATE DATABASE empty" >/dev/null
EMPTY_PORT="$(free_port $((WEB_PORT + 1)))"
"$L2V" serve --db "host=$DIR/data port=$PORT user=postgres dbname=empty" --port "$EMPTY_PORT" >"$DIR/serve-empty.log" 2>&1 &
EMPTY_PID=$!
for _ in $(seq 100); do curl -s -o "$DIR/empty.html" "http://127.0.0.1:$EMPTY_PORT/" && break; sleep 0.2; done
kill "$EMPTY_PID"
grep -q "has no <code>l2v_logs</code>" "$DIR/empty.html" || fail "/ of an empty database: $(cat "$DIR/empty.html")"

# The database goes away: a clear page, and the server lives on.
cluster_stop "$DIR/data"
for path in / "/scan/1/10"; do
    code=$(curl -s -o "$DIR/down.html" -w '%{http_code}' "$WEB$path")
    [ "$code" = 503 ] || fail "GET $path with the database down: $code, expected 503"
    grep -q "The database is not reachable" "$DIR/down.html" || fail "GET $path with the database down: $(cat "$DIR/down.html")"
done
kill -0 "$SERVE_PID" 2>/dev/null || fail "l2v serve died when the database went down"
cluster_start "$DIR/data" "$PORT"
code=$(curl -s -o /dev/null -w '%{http_code}' "$WEB/")
[ "$code" = 200 ] || fail "GET / once the database is back: $code"
log "database down: 503 pages saying so, the server stayed up and answers again once it is back"
log "serve test passed"
