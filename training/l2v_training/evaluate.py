"""Evaluation on the held-back TEST buildings (never used for training or model selection).

All numbers in ``models/README.md`` / the manifest's ``metrics`` are computed here.
"""
from __future__ import annotations

import math
import time
from typing import List

import numpy as np
import torch
import torch.nn.functional as F

from . import bitmap as bmp
from . import similarity as simmod
from .data import Log

KS = (50, 100, 200)


# ------------------------------------------------------------------------ helpers

@torch.no_grad()
def embed_np(vae, bitmaps: np.ndarray, batch: int = 256) -> torch.Tensor:
    out = []
    for s in range(0, bitmaps.shape[0], batch):
        out.append(vae.embed(torch.from_numpy(bitmaps[s:s + batch])))
    return torch.cat(out) if out else torch.zeros(0, 32)


def raster_log(log: Log, idx, angle_offset: float = 0.0) -> np.ndarray:
    idx = np.asarray(idx)
    out = np.zeros((len(idx), 1, bmp.SIZE, bmp.SIZE), dtype=np.float32)
    for k, i in enumerate(idx):
        bmp.rasterize_into(out[k, 0], log.ranges[i], log.angle_min + angle_offset,
                           log.angle_increment, log.range_max)
    return out


def raw_vectors(log: Log, idx=None) -> np.ndarray:
    """Raw-scan baseline features: ranges with no-returns set to 10 m, clipped to 10 m
    (the bitmap's range), float64."""
    r = log.ranges if idx is None else log.ranges[np.asarray(idx)]
    r = r.astype(np.float64)
    bad = ~np.isfinite(r) | (r <= 0) | (r >= log.range_max)
    r = np.where(bad, bmp.RANGE_M, np.minimum(r, bmp.RANGE_M))
    return r


def rankdata(x: np.ndarray) -> np.ndarray:
    """Average ranks (1-based), like scipy.stats.rankdata."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x), dtype=np.float64)
    xs = x[order]
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and xs[j + 1] == xs[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1
        i = j + 1
    return ranks


def spearman(a, b) -> float:
    ra, rb = rankdata(a), rankdata(b)
    ra -= ra.mean(); rb -= rb.mean()
    den = math.sqrt(float((ra * ra).sum() * (rb * rb).sum()))
    return float((ra * rb).sum() / den) if den > 0 else float("nan")


@torch.no_grad()
def sim_scores(sim, q: torch.Tensor, db: torch.Tensor) -> np.ndarray:
    """similarity(q, each row of db) -> numpy [len(db)]."""
    return sim(q[None].expand(db.shape[0], -1), db).numpy()


# ------------------------------------------------------------------------ VAE

@torch.no_grad()
def reconstruction(vae, logs: List[Log], n: int, seed: int, png_path=None) -> dict:
    rng = np.random.default_rng(seed)
    sizes = np.array([len(l) for l in logs], dtype=np.float64)
    picks = [(int(k), int(rng.integers(len(logs[k])))) for k in
             rng.choice(len(logs), size=n, p=sizes / sizes.sum())]
    x = np.zeros((n, 1, bmp.SIZE, bmp.SIZE), dtype=np.float32)
    for t, (k, i) in enumerate(picks):
        lg = logs[k]
        bmp.rasterize_into(x[t, 0], lg.ranges[i], lg.angle_min, lg.angle_increment, lg.range_max)
    tp = fp = fn = 0.0
    tpt_p = tpt_r = 0.0
    tpk = 0.0
    probs = []
    for s in range(0, n, 128):
        xt = torch.from_numpy(x[s:s + 128])
        p = vae.decode_prob(vae.embed(xt))
        probs.append(p)
        pred = p > 0.5
        tgt = xt > 0.5
        tp += float((pred & tgt).sum()); fp += float((pred & ~tgt).sum()); fn += float((~pred & tgt).sum())
        dil_t = F.max_pool2d(tgt.float(), 3, 1, 1) > 0
        dil_p = F.max_pool2d(pred.float(), 3, 1, 1) > 0
        tpt_p += float((pred & dil_t).sum())
        tpt_r += float((tgt & dil_p).sum())
        # threshold-free operating point: the K most likely pixels, K = input's occupied count
        pf, tf = p.flatten(1), tgt.flatten(1)
        for row in range(pf.shape[0]):
            k = int(tf[row].sum())
            if k:
                tpk += float(tf[row][torch.topk(pf[row], k).indices].sum())
    npred, ntgt = tp + fp, tp + fn
    res = {"scans": n, "threshold": 0.5,
           "precision": tp / max(npred, 1), "recall": tp / max(ntgt, 1),
           "precision_1px": tpt_p / max(npred, 1), "recall_1px": tpt_r / max(ntgt, 1),
           "topk_precision_recall": tpk / max(ntgt, 1),
           "occupied_pixels_per_scan_target": ntgt / n, "occupied_pixels_per_scan_pred": npred / n}
    if png_path is not None:
        write_png(x[:8], torch.cat(probs)[:8].numpy(), png_path)
    return res


def write_png(inputs: np.ndarray, recons: np.ndarray, path, max_bytes: int = 500_000):
    """Top row: input bitmaps, bottom row: reconstructions (p in [0, 1], grey levels)."""
    from PIL import Image
    k = inputs.shape[0]
    for scale in (1, 2, 4):
        S = bmp.SIZE // scale
        pad = 4
        img = np.full((2 * S + 3 * pad, k * S + (k + 1) * pad), 128, dtype=np.uint8)
        for j in range(k):
            a = inputs[j, 0]
            b = recons[j, 0]
            if scale > 1:
                a = a.reshape(S, scale, S, scale).max((1, 3))
                b = b.reshape(S, scale, S, scale).max((1, 3))
            x0 = pad + j * (S + pad)
            img[pad:pad + S, x0:x0 + S] = (a * 255).astype(np.uint8)
            img[2 * pad + S:2 * pad + 2 * S, x0:x0 + S] = (np.clip(b, 0, 1) * 255).astype(np.uint8)
        Image.fromarray(img, mode="L").save(str(path), optimize=True)
        import os
        if os.path.getsize(path) <= max_bytes:
            return scale
    return scale


# ------------------------------------------------------------------------ similarity

@torch.no_grad()
def triple_accuracy(sim, pools: dict) -> dict:
    res = {}
    for m, pool in pools.items():
        if pool is None:
            continue
        l2a = (pool["q"] - pool["a"]).norm(dim=1)
        l2b = (pool["q"] - pool["b"]).norm(dim=1)
        pred_l2 = torch.where(l2a < l2b, 1.0, -1.0)
        res[m] = {"laser2vec": simmod.ranking_accuracy(sim, pool),
                  "embedding_l2": float((pred_l2 == pool["y"]).float().mean()),
                  "triples": int(pool["y"].shape[0])}
    return res


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@torch.no_grad()
def place_retrieval(vae, sim, log: Log, queries: int, seed: int, emb=None) -> dict:
    """Real revisits: positives = same building within 1.5 m, > 30 s apart (variant: and
    heading within 30 deg); candidates exclude scans within 30 s of the query."""
    rng = np.random.default_rng(seed)
    N = len(log)
    if emb is None:
        emb = embed_np(vae, raster_log(log, np.arange(N)))
    raw = raw_vectors(log)
    P = log.poses
    allidx = np.arange(N)
    cands = []
    for i in rng.permutation(N):
        sep = log.separated(np.full(N, i), allidx)
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        pos = sep & (d < 1.5)
        if pos.any():
            cands.append(int(i))
        if len(cands) >= queries:
            break
    out = {"queries": len(cands), "database": N}
    hits = {m: {"any": {1: 0, 10: 0}, "heading30": {1: 0, 10: 0}} for m in
            ("laser2vec", "embedding_l2", "raw_scan")}
    nq_head = 0
    for i in cands:
        sep = log.separated(np.full(N, i), allidx)
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        dh = np.abs(_wrap(P[:, 2] - P[i, 2]))
        pos = sep & (d < 1.5)
        pos_h = pos & (dh < np.radians(30))
        scores = {
            "laser2vec": sim_scores(sim, emb[i], emb),
            "embedding_l2": -(emb - emb[i]).norm(dim=1).numpy(),
            "raw_scan": -np.sqrt(((raw - raw[i]) ** 2).sum(1)),
        }
        has_h = pos_h.any()
        nq_head += int(has_h)
        for m, s in scores.items():
            s = np.where(sep, s, -np.inf)
            top = np.argsort(-s, kind="stable")[:10]
            for k in (1, 10):
                hits[m]["any"][k] += int(pos[top[:k]].any())
                if has_h:
                    hits[m]["heading30"][k] += int(pos_h[top[:k]].any())
    for m in hits:
        out[m] = {"recall@1": hits[m]["any"][1] / max(len(cands), 1),
                  "recall@10": hits[m]["any"][10] / max(len(cands), 1),
                  "heading30_recall@1": hits[m]["heading30"][1] / max(nq_head, 1),
                  "heading30_recall@10": hits[m]["heading30"][10] / max(nq_head, 1)}
    out["queries_with_heading30_positive"] = nq_head
    return out


def _shift(r: np.ndarray, k: int, fill: float) -> np.ndarray:
    """Robot turned in place by k beams: beam i sees what beam i+k saw (vacated beams =
    no return)."""
    out = np.full_like(r, fill)
    n = len(r)
    if k >= 0:
        out[:n - k] = r[k:]
    else:
        out[-k:] = r[:n + k]
    return out


@torch.no_grad()
def mnss(vae, sim, logs: List[Log], queries: int, db_size: int, seed: int) -> dict:
    """Multi-noise single-scan: the database is db_size copies of one scan turned in place
    by k ~ U{-45 deg .. 45 deg} (in beams; vacated beams are no return); the query is the
    original scan; Spearman rho between the similarity and -|rotation| over the top k."""
    rng = np.random.default_rng(seed)
    res = {m: {k: [] for k in KS} for m in ("laser2vec", "embedding_l2", "raw_scan")}
    for qn in range(queries):
        lg = logs[qn % len(logs)]
        i = int(rng.integers(len(lg)))
        kmax = int(round((math.pi / 4) / lg.angle_increment))
        ks = rng.integers(-kmax, kmax + 1, size=db_size)
        rmax_fill = np.float32(lg.range_max + 1.0)
        x = np.zeros((db_size + 1, 1, bmp.SIZE, bmp.SIZE), dtype=np.float32)
        bmp.rasterize_into(x[0, 0], lg.ranges[i], lg.angle_min, lg.angle_increment, lg.range_max)
        shifted = [_shift(lg.ranges[i], int(k), rmax_fill) for k in ks]
        for t, r in enumerate(shifted):
            bmp.rasterize_into(x[t + 1, 0], r, lg.angle_min, lg.angle_increment, lg.range_max)
        e = embed_np(vae, x)
        fake = Log(lg.name, lg.building, lg.path, np.stack([lg.ranges[i]] + shifted), lg.angle_min,
                   lg.angle_increment, lg.range_max, np.zeros((db_size + 1, 3)),
                   np.zeros(db_size + 1), False)
        raw = raw_vectors(fake)
        scores = {"laser2vec": sim_scores(sim, e[0], e[1:]),
                  "embedding_l2": -(e[1:] - e[0]).norm(dim=1).numpy(),
                  "raw_scan": -np.sqrt(((raw[1:] - raw[0]) ** 2).sum(1))}
        noise = np.abs(ks).astype(np.float64)
        for m, s in scores.items():
            order = np.argsort(-s, kind="stable")
            for k in KS:
                top = order[:k]
                res[m][k].append(spearman(s[top], -noise[top]))
    return {m: {str(k): float(np.nanmean(v)) for k, v in d.items()} for m, d in res.items()}


@torch.no_grad()
def snms(vae, sim, logs: List[Log], queries: int, db_size: int, seed: int) -> dict:
    """Single-noise multi-scan: the same rotation theta ~ U(0, pi/4) (added to angle_min)
    is applied to every database scan and to the query; Spearman rho between the scores of
    the original top k and the scores of the same items after the transformation."""
    rng = np.random.default_rng(seed)
    sizes = np.array([len(l) for l in logs], dtype=np.float64)
    res = {m: {k: [] for k in KS} for m in ("laser2vec", "embedding_l2", "raw_scan")}
    # one database per log group: scans from all test logs (same beam count needed only for
    # the raw baseline, so raw compares within the query's log)
    db = [(int(k), int(rng.integers(len(logs[k])))) for k in
          rng.choice(len(logs), size=db_size, p=sizes / sizes.sum())]
    for qn in range(queries):
        theta = float(rng.uniform(0, math.pi / 4))
        qk = int(rng.choice(len(logs), p=sizes / sizes.sum()))
        qi = int(rng.integers(len(logs[qk])))
        items = [(qk, qi)] + db
        x0 = np.zeros((len(items), 1, bmp.SIZE, bmp.SIZE), dtype=np.float32)
        x1 = np.zeros_like(x0)
        for t, (k, i) in enumerate(items):
            lg = logs[k]
            bmp.rasterize_into(x0[t, 0], lg.ranges[i], lg.angle_min, lg.angle_increment, lg.range_max)
            bmp.rasterize_into(x1[t, 0], lg.ranges[i], lg.angle_min + theta, lg.angle_increment, lg.range_max)
        e0, e1 = embed_np(vae, x0), embed_np(vae, x1)
        same = np.array([k == qk for k, _ in db])
        raw_q = raw_vectors(logs[qk], [qi])[0]
        raw_s = np.full(len(db), -np.inf)
        for t, (k, i) in enumerate(db):
            if k == qk:
                raw_s[t] = -np.sqrt(((raw_vectors(logs[k], [i])[0] - raw_q) ** 2).sum())
        s0 = {"laser2vec": sim_scores(sim, e0[0], e0[1:]),
              "embedding_l2": -(e0[1:] - e0[0]).norm(dim=1).numpy(), "raw_scan": raw_s}
        s1 = {"laser2vec": sim_scores(sim, e1[0], e1[1:]),
              "embedding_l2": -(e1[1:] - e1[0]).norm(dim=1).numpy(),
              "raw_scan": raw_s.copy()}  # ranges are unchanged by a rotation of angle_min
        for m in s0:
            order = np.argsort(-s0[m], kind="stable")
            if m == "raw_scan":
                order = order[same[order]]
            for k in KS:
                top = order[:k]
                res[m][k].append(spearman(s0[m][top], s1[m][top]))
    return {m: {str(k): float(np.nanmean(v)) for k, v in d.items()} for m, d in res.items()}


PAPER = {
    "mnss": {"laser2vec": {"50": 0.84, "100": 0.78, "200": 0.69},
             "raw_scan": {"50": 0.45, "100": 0.39, "200": 0.27}},
    "snms": {"laser2vec": {"50": 0.76, "100": 0.71, "200": 0.68},
             "raw_scan": {"50": 1.0, "100": 1.0, "200": 1.0}},
}


def evaluate_all(vae, sim, test_logs: List[Log], test_pools: dict, cfg: dict, seed: int,
                 png_path=None, log=print) -> dict:
    t0 = time.time()
    m = {"eval_config": dict(cfg, seed=seed)}
    if cfg["recon_scans"]:      # 0: an encoder without its decoder (export.OnnxEncoder)
        log("eval: reconstruction")
        m["reconstruction"] = reconstruction(vae, test_logs, cfg["recon_scans"], seed, png_path)
    log("eval: synthetic triples")
    m["triples"] = triple_accuracy(sim, test_pools)
    log("eval: place retrieval")
    m["place_retrieval"] = {}
    for k, lg in enumerate(test_logs):
        m["place_retrieval"][lg.name] = place_retrieval(vae, sim, lg, cfg["retrieval_queries"], seed + k)
        log(f"  {lg.name}: {m['place_retrieval'][lg.name]}")
    log("eval: MNSS / SNMS")
    m["mnss"] = mnss(vae, sim, test_logs, cfg["rho_queries"], cfg["mnss_db"], seed)
    m["snms"] = snms(vae, sim, test_logs, cfg["rho_queries"], cfg["snms_db"], seed)
    m["eval_seconds"] = time.time() - t0
    return m


# ------------------------------------------------------------------ v2: revisits, self-match

REVISIT_M, REVISIT_DEG, REVISIT_S = 1.5, 45.0, 30.0


def l2_scorer(emb: torch.Tensor):
    def f(i):
        return -(emb - emb[i]).norm(dim=1).numpy()
    return f


def mlp_scorer(sim, emb: torch.Tensor):
    def f(i):
        with torch.no_grad():
            return sim(emb[i][None].expand(emb.shape[0], -1), emb).numpy()
    return f


def revisit_queries(log: Log, queries: int, seed: int):
    """Random scans that have a revisit: a scan within REVISIT_M and REVISIT_DEG taken more
    than REVISIT_S apart (``Log.separated``)."""
    rng = np.random.default_rng(seed)
    N = len(log)
    P = log.poses
    allidx = np.arange(N)
    out = []
    for i in rng.permutation(N):
        sep = log.separated(np.full(N, i), allidx, seconds=REVISIT_S)
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        dh = np.abs(_wrap(P[:, 2] - P[i, 2]))
        if (sep & (d < REVISIT_M) & (dh < np.radians(REVISIT_DEG))).any():
            out.append(int(i))
            if len(out) >= queries:
                break
    return out


def revisit_recall(log: Log, scorer, qidx) -> dict:
    """recall@1/@10: a query is a hit if a revisit (same place: within 1.5 m, heading within
    45 deg, > 30 s apart) is in its top k; scans within 30 s of the query are not candidates."""
    N = len(log)
    P = log.poses
    allidx = np.arange(N)
    hits = {1: 0, 10: 0}
    for i in qidx:
        sep = log.separated(np.full(N, i), allidx, seconds=REVISIT_S)
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        dh = np.abs(_wrap(P[:, 2] - P[i, 2]))
        pos = sep & (d < REVISIT_M) & (dh < np.radians(REVISIT_DEG))
        s = np.where(sep, scorer(i), -np.inf)
        top = np.argsort(-s, kind="stable")[:10]
        for k in hits:
            hits[k] += int(pos[top[:k]].any())
    n = max(len(qidx), 1)
    return {"queries": len(qidx), "database": N, "recall@1": hits[1] / n, "recall@10": hits[10] / n}


HEADING_BINS = ((0, 10), (10, 20), (20, 30), (30, 45))
OFFSET_BINS = ((0.0, 0.3), (0.3, 0.6), (0.6, 1.0), (1.0, 1.5))


def revisit_breakdown(log: Log, scorer, qidx) -> dict:
    """Where revisit recall@10 is lost: the queries binned by how turned (the smallest heading
    difference of any of its revisits, degrees) and how far (the nearest revisit, metres) its
    easiest revisit is; per bin the number of queries and their recall@10 (same rules as
    ``revisit_recall``)."""
    N = len(log)
    P = log.poses
    allidx = np.arange(N)
    turn, off, hit = [], [], []
    for i in qidx:
        sep = log.separated(np.full(N, i), allidx, seconds=REVISIT_S)
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        dh = np.degrees(np.abs(_wrap(P[:, 2] - P[i, 2])))
        pos = sep & (d < REVISIT_M) & (dh < REVISIT_DEG)
        s = np.where(sep, scorer(i), -np.inf)
        top = np.argsort(-s, kind="stable")[:10]
        turn.append(dh[pos].min())
        off.append(d[pos].min())
        hit.append(bool(pos[top].any()))
    turn, off, hit = np.array(turn), np.array(off), np.array(hit)

    def bins(v, edges, unit):
        out = {}
        for lo, hi in edges:
            m = (v >= lo) & (v < hi)
            out[f"{lo}-{hi} {unit}"] = {"queries": int(m.sum()),
                                        "recall@10": float(hit[m].mean()) if m.any() else None}
        return out
    return {"turn": bins(turn, HEADING_BINS, "deg"), "offset": bins(off, OFFSET_BINS, "m")}


def self_match(log: Log, scorer, queries: int, seed: int) -> dict:
    """Is a scan its own best match?  For random scans i of the log: s(q_i, v_i) >= s(q_i, v_j)
    for every scan j of the log (a tie counts as a match: a robot standing still writes the
    same bitmap again); and the score levels: median s(q, q), median over queries of the
    median s(q, .) of scans > 10 m away, and of the best revisit (as in ``revisit_recall``)."""
    rng = np.random.default_rng(seed)
    N = len(log)
    P = log.poses
    allidx = np.arange(N)
    qs = rng.choice(N, size=min(queries, N), replace=False)
    ok, self_s, far_s, rev_s = 0, [], [], []
    for i in qs:
        s = scorer(int(i))
        ok += int(s[i] >= s.max())
        self_s.append(float(s[i]))
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        if (d > 10).any():
            far_s.append(float(np.median(s[d > 10])))
        sep = log.separated(np.full(N, i), allidx, seconds=REVISIT_S)
        dh = np.abs(_wrap(P[:, 2] - P[i, 2]))
        pos = sep & (d < REVISIT_M) & (dh < np.radians(REVISIT_DEG))
        if pos.any():
            rev_s.append(float(s[pos].max()))
    med = lambda v: float(np.median(v)) if v else None
    return {"self_match_queries": int(len(qs)), "self_match_rate": ok / max(len(qs), 1),
            "median_self": med(self_s), "median_far10m": med(far_s), "median_best_revisit": med(rev_s)}


def validation_report(log: Log, emb: torch.Tensor, sim=None, queries: int = 500, seed: int = 0,
                      breakdown: bool = False) -> dict:
    """Revisit recall (L2 on the embeddings and, with ``sim``, the MLP) and the MLP's
    self-match on one log; with ``breakdown``, ``revisit_breakdown`` of each."""
    qidx = revisit_queries(log, queries, seed)
    out = {"log": log.name, "embedding_l2": revisit_recall(log, l2_scorer(emb), qidx)}
    if breakdown:
        out["embedding_l2"]["breakdown"] = revisit_breakdown(log, l2_scorer(emb), qidx)
    if sim is not None:
        sc = mlp_scorer(sim, emb)
        out["laser2vec"] = revisit_recall(log, sc, qidx)
        out["laser2vec"].update(self_match(log, sc, queries, seed + 1))
        if breakdown:
            out["laser2vec"]["breakdown"] = revisit_breakdown(log, sc, qidx)
    return out


def evaluate_bundle(bundle, logs: List[Log], queries: int = 500, seed: int = 0, log=print,
                    breakdown: bool = False, table3: bool = False) -> dict:
    """The bundle as the extension uses it: encoder.onnx (onnxruntime, 1 thread) on the
    contract bitmaps, similarity.json (its float32 weights). ``breakdown``: recall@10 by how
    turned / offset the revisits are; ``table3``: a Table III-like partial-scan precision on
    each log (``partial.table3_precision``, L2 and the MLP)."""
    import json
    from pathlib import Path
    from . import export as ex
    bundle = Path(bundle)
    ex.verify_bundle(bundle)
    sess = ex.ort_session(bundle / "encoder.onnx")
    sim = simmod.from_json(json.loads((bundle / "similarity.json").read_text())).eval()
    res = {}
    for lg in logs:
        t = time.time()
        embs = []
        for s in range(0, len(lg), 256):
            x = raster_log(lg, np.arange(s, min(len(lg), s + 256)))
            embs.append(sess.run(["embedding"], {"bitmap": x})[0])
        emb = torch.from_numpy(np.concatenate(embs))
        res[lg.name] = validation_report(lg, emb, sim, queries, seed, breakdown)
        if table3:
            from . import data as datamod
            from . import partial

            class Enc:
                @staticmethod
                def embed(x):
                    return torch.from_numpy(sess.run(["embedding"], {"bitmap": x})[0])
            tset = partial.table3_set(Enc, lg, partial.load_templates(datamod.data_dir()), seed=seed + 5,
                                      log=lambda *a: None)
            res[lg.name]["table3"] = {"embedding_l2": partial.table3_precision(partial.l2_score, emb, tset),
                                      "laser2vec": partial.table3_precision(partial.mlp_score(sim), emb, tset)}
        log(f"{lg.name}: {json.dumps(res[lg.name])} ({time.time() - t:.0f}s)")
    return res
