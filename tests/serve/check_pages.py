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
        elif tag == "div" and "data-rank" in a:
            self.cards[self.section].append((int(a["data-id"]), a["data-similarity"]))


def page(path, status=200):
    code, ctype, body = get(path)
    if code != status:
        fail(f"GET {path}: {code}, expected {status}: {body[:400]!r}")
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
        fail(f"GET {src}: {code} {ctype!r}, expected 200 image/png")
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
index, _ = page("/")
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
print(f"/scan pages for {len(queries)} scans x (k 10, k 25, beams 30-120): top-k = l2v_topk, passes = l2v_topk_episodes, {len(checked_images)} PNGs decode")

# Bad input: pages with the reason, never a crash.
log_id = index.logs[0][0]
for path, status, reason in [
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
]:
    _, text = page(path, status)
    if reason not in text or 'id="error"' not in text:
        fail(f"GET {path}: the {status} page does not say {reason!r}: {text[-600:]}")
print("bad input: 404 pages for unknown logs, scans and pages; 400 pages naming the bad k, beam window or gap")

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
