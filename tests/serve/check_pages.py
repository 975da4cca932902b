"""Checks a running `l2v serve` (tests/serve/serve.sh starts it): every page answers, every
image on it is a PNG, the top-k and passes on a scan page are exactly what l2v_topk and
l2v_topk_episodes return, bad input gets 404/400 pages with the reason, and a headless
Chromium screenshot of a scan page is not blank.

usage: check_pages.py URL SCREENSHOT -- PSQL ARGS...   (psql connected to the database)
"""
import html.parser
import io
import shutil
import struct
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request

import numpy as np
from PIL import Image

BASE, SHOT = sys.argv[1], sys.argv[2]
PSQL = sys.argv[sys.argv.index("--") + 1:]
checked_images = set()


def fail(msg):
    print(f"serve test FAILED: {msg}", file=sys.stderr)
    sys.exit(1)


def sql(q):
    out = subprocess.run(PSQL + ["-X", "-At", "-v", "ON_ERROR_STOP=1", "-c", q], check=True, capture_output=True, text=True).stdout
    return [line.split("|") for line in out.splitlines() if line]


def get(path):
    try:
        with urllib.request.urlopen(BASE + path, timeout=120) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type", ""), e.read()


class Page(html.parser.HTMLParser):
    """The parts of a page the checks read: images, links, log rows, match cards by section."""

    def __init__(self, text):
        super().__init__()
        self.imgs, self.links, self.logs, self.marks = [], [], [], []
        self.passes, self.pass_lines, self.collections, self.groups, self.rows = [], [], [], [], []
        self.cards = {"topk": [], "episodes": []}
        self.section = None
        self.svgs = 0
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if a.get("id") in self.cards:
            self.section = a["id"]
        if tag == "img":
            self.imgs.append(a["src"])
        elif tag == "a":
            self.links.append(a["href"])
        elif tag == "svg":
            self.svgs += 1
            self.svg_log = int(a["data-log"])
        elif tag == "tr" and a.get("class") == "log":
            self.logs.append((int(a["data-id"]), int(a["data-scans"])))
        elif tag == "circle" and a.get("class") in ("query", "match"):
            self.marks.append((a["class"], self.svg_log, int(a["data-seq"])))
        elif tag == "circle" and a.get("class") == "pass":
            self.passes.append((self.svg_log, int(a["data-seq"])))
        elif tag == "polyline" and a.get("class") == "pass":
            self.pass_lines.append((self.svg_log, int(a["data-seq"]), len(a["points"].split())))
        elif tag == "tr" and a.get("class") == "collection":
            self.collections.append((a["data-name"], a["data-rows"]))
        elif tag == "tr" and a.get("class") == "group":
            self.groups.append((a["data-log"], int(a["data-rows"])))
        elif tag == "div" and "data-row" in a:
            self.rows.append(int(a["data-row"]))
        elif tag == "div" and "data-rank" in a:
            self.cards[self.section].append((int(a["data-id"]), a["data-similarity"]))


def page(path, status=200):
    code, ctype, body = get(path)
    if code != status:
        text = body.decode(errors="replace")
        at = text.find('id="error"')
        fail(f"GET {path}: {code}, expected {status}: {text[at:at + 600] if at >= 0 else text[:400]}")
    if not ctype.startswith("text/html"):
        fail(f"GET {path}: Content-Type {ctype!r}, expected text/html")
    p = Page(body.decode())
    for src in p.imgs:
        png(src.replace("&amp;", "&"))
    return p, body.decode()


def png(src):
    """The image decodes as a 256x256 PNG; returns its count of lit pixels."""
    if src in checked_images:
        return None
    code, ctype, body = get(src)
    if code != 200 or ctype != "image/png":
        text = body.decode(errors="replace")
        at = text.find('id="error"')
        fail(f"GET {src}: {code} {ctype!r}, expected 200 image/png: {text[at:at + 600] if at >= 0 else ''}")
    im = Image.open(io.BytesIO(body))
    if im.format != "PNG" or im.size != (256, 256):
        fail(f"{src}: {im.format} {im.size}, expected a 256x256 PNG")
    im.load()
    checked_images.add(src)
    return int((np.asarray(im.convert("L")) > 127).sum())


def f32(s):
    return struct.unpack("f", struct.pack("f", float(s)))[0]


def same_ranking(what, cards, rows):
    want = [(int(i), f32(s)) for i, s in rows]
    got = [(i, f32(s)) for i, s in cards]
    if got != want:
        fail(f"{what}: the page shows {got}, SQL says {want}")


# / : every log, with its scan count
index, index_text = page("/")
logs = sql("SELECT log_id, count(*) FROM l2v_scans GROUP BY log_id ORDER BY log_id")
if index.logs != [(int(a), int(b)) for a, b in logs]:
    fail(f"/ lists {index.logs}, the database has {logs}")
for log_id, _ in index.logs:
    p, _ = page(f"/log/{log_id}")
    if p.svgs != 1 or not any(h.startswith(f"/scan/{log_id}/") for h in p.links) or len(p.imgs) < 10:
        fail(f"/log/{log_id}: expected a trajectory with scan links and a strip of bitmaps")
print(f"/ and /log/N for {len(index.logs)} logs: 200, {len(checked_images)} PNGs decode")

# A scan without an embedding: its page shows it, and says why there are no matches.
no_emb = sql("SELECT log_id, seq FROM l2v_scans WHERE embedding IS NULL ORDER BY id LIMIT 1")
if not no_emb:
    fail("the test database has no scan without an embedding (serve.sh ingests one log --no-embed)")
p, text = page(f"/scan/{no_emb[0][0]}/{no_emb[0][1]}")
if "has no embedding (ingested with --no-embed?)" not in text or p.cards["topk"]:
    fail("the page of a scan without an embedding does not say why it has no matches")
embedded = [int(r[0]) for r in sql("SELECT DISTINCT log_id FROM l2v_scans WHERE embedding IS NOT NULL ORDER BY 1")]

EMB = "(SELECT embedding FROM l2v_scans WHERE log_id = {l} AND seq = {s})"
WIN = ("(SELECT l2v_encode(ranges, angle_min, angle_increment, {f}, {t}, range_max, "
       "(SELECT model_id FROM l2v_collections WHERE collection = 'l2v_scans'::regclass)) FROM l2v_scans WHERE log_id = {l} AND seq = {s})")
queries = [(embedded[0], 10), (embedded[0], 150), (embedded[-1], 77)]
for log_id, seq in queries:
    for k, window in ((10, None), (25, None), (5, (30, 120))):
        extra = f"&first={window[0]}&last={window[1]}" if window else ""
        path = f"/scan/{log_id}/{seq}?k={k}{extra}"
        p, text = page(path)
        q = (WIN.format(f=window[0], t=window[1], l=log_id, s=seq) if window else EMB.format(l=log_id, s=seq))
        same_ranking(f"{path} top-k", p.cards["topk"], sql(f"SELECT id, similarity FROM l2v_topk({q}, {k}, 'l2v_scans') ORDER BY similarity DESC, id"))
        same_ranking(f"{path} passes", p.cards["episodes"], sql(
            f"SELECT id, similarity FROM l2v_topk_episodes({q}, {k}, 'l2v_scans', gap => 10, time_column => 'stamp', log_column => 'log_id') ORDER BY similarity DESC, id"))
        # Every pass is marked on its log's trajectory: its best scan a dot, and (the scans
        # have times) the stretch of the log within the gap of it a highlighted line.
        want = sorted((int(l), int(s)) for l, s in sql(f"SELECT s.log_id, s.seq FROM l2v_topk_episodes({q}, {k}, 'l2v_scans', gap => 10, time_column => 'stamp', log_column => 'log_id') t JOIN l2v_scans s USING (id)"))
        if sorted(p.passes) != want or sorted((l, s) for l, s, n in p.pass_lines if n >= 1) != want:
            fail(f"{path}: the trajectories mark the passes {sorted(p.passes)} (lines {sorted(p.pass_lines)}), l2v_topk_episodes says {want}")
        others = sql(f"SELECT count(*) FROM l2v_scans WHERE log_id <> {log_id} AND id IN ({','.join(str(i) for i, _ in p.cards['topk'])})")
        if others[0][0] != "0" and "distance only within the same log: logs have their own map frames" not in text:
            fail(f"{path}: matches of other logs do not say why their distance is not shown")
        if ("query", log_id, seq) not in p.marks:
            fail(f"{path}: the query is not marked on its trajectory")
        # Every match is marked on its log's trajectory (by rank).
        want = sorted((int(l), int(s)) for l, s in sql(f"SELECT s.log_id, s.seq FROM l2v_topk({q}, {k}, 'l2v_scans') t JOIN l2v_scans s USING (id) WHERE NOT (s.log_id = {log_id} AND s.seq = {seq})"))
        got = sorted((l, s) for c, l, s in p.marks if c == "match")
        if got != want:
            fail(f"{path}: the trajectories mark {got}, the top-k is {want}")
        if window:
            full, part = png(f"/png/{log_id}/{seq}"), png(f"/png/{log_id}/{seq}?first={window[0]}&last={window[1]}")
            if full is not None and part is not None and not part <= full:
                fail(f"the window's bitmap has more pixels ({part}) than the whole scan's ({full})")
print(f"/scan pages for {len(queries)} scans x (k 10, k 25, beams 30-120): top-k = l2v_topk, passes = l2v_topk_episodes (marked on the trajectories), {len(checked_images)} PNGs decode")


# Registered collections (serve.sh makes fleet, bare and one with hostile names).
def lit(v):
    return "'" + v.replace("'", "''") + "'"


def ident(v):
    return '"' + v.replace('"', '""') + '"'


registered = sql("SELECT pg_catalog.format('%I.%I', n.nspname, r.relname) FROM l2v_collections c JOIN pg_class r ON r.oid = c.collection "
                 "JOIN pg_namespace n ON n.oid = r.relnamespace ORDER BY 1")
want = [(name, sql(f"SELECT count(*) FROM {name}")[0][0]) for (name,) in registered]
if sorted(index.collections) != sorted(want):
    fail(f"/ lists the collections {index.collections}, l2v_collections has {want}")
HOSTILE = '"sch;ema"."fleet\'""); DROP TABLE l2v_scans; --"'
if HOSTILE not in dict(index.collections) or HOSTILE in index_text:
    fail(f"/ does not list {HOSTILE} escaped")


def collection(name, columns, has_log, has_time, has_ranges, emb, id_col):
    """The collection's page and a few of its rows' pages, against l2v_topk / l2v_topk_episodes."""
    carry = "".join(f"&{k}={urllib.parse.quote(v, safe='')}" for k, v in columns.items())
    base = f"/c/{urllib.parse.quote(name, safe='')}"
    p, text = page(f"{base}?k=10{carry}")
    if any(ch in name for ch in "\"'<>&") and name in text:
        fail(f"{base}: the name {name!r} is not escaped")
    for what, there in (("log-column", has_log), ("time-column", has_time), ("ranges", has_ranges)):
        if (f'id="{what}"' in text) != there or (f'id="no-{what}"' in text) == there:
            fail(f"{base}: expected {what} {'found' if there else 'missing, naming the column needed'}")
    if not has_time and "named <code>stamp</code>" not in text:
        fail(f"{base}: the page without a time column does not name the column needed")
    if len(p.rows) < 10 or (len(p.imgs) > 0) != has_ranges or (not has_ranges and "embedding only" not in text):
        fail(f"{base}: expected rows {'with bitmaps' if has_ranges else 'as embedding only'}: {len(p.rows)} rows, {len(p.imgs)} images")
    rel = name
    log, time = columns.get("log_column", "log" if has_log else None), columns.get("time_column", "stamp" if has_time else None)
    if has_log:
        groups = sql(f"SELECT {ident(log)}::text, count(*) FROM {rel} GROUP BY 1 ORDER BY 1")
        if sorted(p.groups) != sorted((g, int(n)) for g, n in groups):
            fail(f"{base}: the logs {p.groups}, SQL says {groups}")
        g = groups[0][0]
        gp, _ = page(f"{base}?log={urllib.parse.quote(g, safe='')}{carry}")
        if not gp.rows or sql(f"SELECT count(*) FROM {rel} WHERE {ident(log)}::text <> {lit(g)} AND {ident(id_col)} IN ({','.join(map(str, gp.rows))})")[0][0] != "0":
            fail(f"{base}?log={g}: the rows are not all of log {g!r}")
    q_rel = lit(rel) + "::regclass"
    emb_ident, id_ident = ident(emb), ident(id_col)
    for row in p.rows[:3]:
        path = f"{base}/{row}?k=10{carry}"
        rp, rtext = page(path)
        q = f"(SELECT {emb_ident} FROM {rel} WHERE {id_ident} = {row})"
        same_ranking(f"{path} top-k", rp.cards["topk"], sql(f"SELECT id, similarity FROM l2v_topk({q}, 10, {q_rel}) ORDER BY similarity DESC, id"))
        if has_time:
            log_arg = lit(log) if log else "NULL"
            same_ranking(f"{path} passes", rp.cards["episodes"], sql(
                f"SELECT id, similarity FROM l2v_topk_episodes({q}, 10, {q_rel}, gap => 10, time_column => {lit(time)}, log_column => {log_arg}) ORDER BY similarity DESC, id"))
        elif rp.cards["episodes"] or "has no time column" not in rtext or "named stamp" not in rtext:
            fail(f"{path}: without a time column the passes are not replaced by the column needed")
    return base, p.rows


fleet, fleet_rows = collection("public.fleet", {}, True, True, True, "emb", "id")
bare, bare_rows = collection("public.bare", {}, False, False, False, "embedding", "id")
hostile, _ = collection(HOSTILE, {"log_column": "my <log>", "time_column": "t;ime"}, True, True, True, 'emb"x', "row id")
# Found by name only when they are named so: without the URL's columns it has neither.
collection(HOSTILE, {}, False, False, True, 'emb"x', "row id")
if sql("SELECT to_regclass('l2v_scans') IS NOT NULL")[0][0] != "t":
    fail("l2v_scans is gone")


def error_pages(cases):
    """Each (path, status, reason): that status, on an error page saying the reason."""
    for path, status, reason in cases:
        _, text = page(path, status)
        if reason not in text or 'id="error"' not in text:
            fail(f"GET {path}: the {status} page does not say {reason!r}: {text[-600:]}")


print(f"collections: / lists {len(want)} (l2v_collections); fleet (log, time, ranges), bare (embedding only, the time column needed named) "
      f"and {HOSTILE} (escaped, its columns named by the URL): top-k = l2v_topk(q, k, collection), passes = l2v_topk_episodes")

# Bad input: pages with the reason, never a crash (collections' too).
log_id = index.logs[0][0]
error_pages([
    ("/c/nope", 404, "There is no registered collection"),
    (f"{fleet}/999999999", 404, "has no row with id = 999999999"),
    (f"{fleet}/abc", 404, "is not a number"),
    (f"{fleet}/{fleet_rows[0]}?k=0", 400, "k must be from 1 to 100"),
    (f"{fleet}?time_column=nope", 400, "has no such column"),
    (f"{fleet}?time_column=log", 400, "is text, not a number or timestamp"),
    (f"{bare}/{bare_rows[0]}/png", 404, "holds no ranges"),
    ("/log/999999", 404, "There is no log 999999"),
    ("/log/abc", 404, "is not a number"),
    (f"/scan/{log_id}/999999", 404, "has no scan 999999"),
    ("/scan/999999/0", 404, "There is no log 999999"),
    (f"/png/{log_id}/999999", 404, "has no scan 999999"),
    ("/nothing/here", 404, "There is no such page"),
    ("/log/%FF", 404, "Invalid UTF-8"),
    (f"/scan/{log_id}/10?k=0", 400, "k must be from 1 to 100"),
    (f"/scan/{log_id}/10?k=101", 400, "k must be from 1 to 100"),
    (f"/scan/{log_id}/10?k=abc", 400, "k must be a number"),
    (f"/scan/{log_id}/10?first=5", 400, "needs both first and last"),
    (f"/scan/{log_id}/10?first=10&last=5", 400, "must satisfy 0 &lt;= first_beam &lt;= last_beam"),
    (f"/scan/{log_id}/10?first=0&last=100000", 400, "must satisfy 0 &lt;= first_beam &lt;= last_beam"),
    (f"/png/{log_id}/10?first=-1&last=3", 400, "must satisfy"),
    (f"/scan/{log_id}/10?gap=-1", 400, "gap must be"),
])
print("bad input: 404 pages for unknown logs, scans, collections, rows and pages; 400 pages naming the bad k, beam window, gap or column")

# The scan page in a real browser: a screenshot that is not blank.
browser = shutil.which("chromium") or shutil.which("chromium-browser")
if not browser:
    fail("no chromium (scripts/setup.sh installs the Debian package)")
url = f"{BASE}/scan/{log_id}/150?k=10"
subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--hide-scrollbars",
                "--window-size=1280,1600", "--virtual-time-budget=20000", f"--screenshot={SHOT}", url],
               check=True, capture_output=True, timeout=180)
im = np.asarray(Image.open(SHOT).convert("RGB")).astype(int)
background = im[-1, -1]
differ = (np.abs(im - background).max(axis=2) > 40).mean()
dark = (im.max(axis=2) < 30).mean()
# The page's bitmaps are black squares: a screenshot without them did not load the images.
if differ < 0.05 or dark < 0.02:
    fail(f"the screenshot {SHOT} of {url} looks blank ({differ:.1%} of it differs from the background, {dark:.1%} is dark)")
print(f"chromium screenshot of {url}: {im.shape[1]}x{im.shape[0]}, {differ:.0%} non-background, {dark:.0%} bitmap black")
