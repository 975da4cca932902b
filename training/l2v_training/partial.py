"""Partial-scan queries (paper Table III) for the similarity head: the templates and the
injection of ``crates/l2v-core/src/eval/templates.rs`` / ``eval/experiments.rs::subset``,
in Python, for training pairs on the TRAIN buildings and a Table III-like precision on the
VALIDATION building (aces).

* ``inject``: ``templates.rs::inject`` — the target's readings over the template's bearings
  replaced by the template's (nearest template beam per target beam), turned by ``rotation``,
  N(0, sigma^2) range noise on returns; a template "no return" stays no return.
* ``TEMPLATES``: the nine geometric templates that ``l2v eval`` found in train-building logs
  (docs/results/eval.md section 4: log, scan, beam window; the leg_tracker person is left out,
  it needs the bag reader).
* ``table3_precision``: for each template, ``injected`` random scans of the database get it
  (identical: same bearings, no noise; noised: turned by U(-30, 30) deg and sigma 0.05 m), the
  query is the template alone (its beam window's bitmap), the score is the fraction of the
  top ``k`` that contain it — ``experiments.rs::subset`` with the database = one log.
* ``partial_pairs``: training pairs of the same kind on the train logs: a random window of
  10-91 degrees of a random scan (the templates span 10-91 beams of 1 deg) as the query, a
  random train scan with it injected (identical or noised, half each) as the positive, that
  scan without it as a hard negative.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from . import bitmap as bmp

# name, log (relative to the data dir), scan index, first beam, last beam (eval.md section 4)
TEMPLATES = [
    ("left", "carmen-corrected/intel-corrected.log.gz", 76, 91, 127),
    ("right", "carmen-corrected/intel-corrected.log.gz", 82, 51, 90),
    ("door", "carmen-corrected/intel-corrected.log.gz", 618, 24, 33),
    ("two_doors", "carmen-corrected/orebro-corrected.log.gz", 92, 56, 68),
    ("convex_corner", "carmen-corrected/intel-corrected.log.gz", 14, 135, 157),
    ("concave_corner", "carmen-corrected/intel-corrected.log.gz", 40, 45, 63),
    ("wall_ahead", "carmen-corrected/intel-corrected.log.gz", 213, 60, 120),
    ("hall", "carmen-corrected/acapulco-corrected.log.gz", 11, 45, 135),
    ("small_object", "carmen-corrected/intel-corrected.log.gz", 21, 43, 55),
]
NOISED = {"identical": (0.0, 0.0), "noised": (math.radians(30.0), 0.05)}   # max rotation, sigma


def _is_return(r, range_max):
    return np.isfinite(r) & (r > 0) & (r < range_max)


def inject(target_ranges, t_amin, t_inc, t_rmax, src_ranges, s_amin, s_inc, s_rmax, first, last,
           rotation, sigma, rng):
    """Port of ``templates.rs::inject`` (target geometry t_*, template scan s_* with its
    window ``first..=last``); float32 ranges out."""
    out = np.asarray(target_ranges, np.float32).copy()
    a0 = s_amin + first * s_inc + rotation
    a1 = s_amin + last * s_inc + rotation
    half = 0.5 * max(s_inc, t_inc)
    a = t_amin + np.arange(out.size) * t_inc
    i = np.rint((a - rotation - s_amin) / s_inc)
    sel = (a >= a0 - half) & (a <= a1 + half) & (i >= first) & (i <= last)
    j = np.flatnonzero(sel)
    r = np.asarray(src_ranges, np.float64)[i[sel].astype(np.int64)]
    ret = _is_return(r, s_rmax)
    noise = rng.standard_normal(j.size) if sigma > 0 else np.zeros(j.size)
    noisy = np.maximum(r + sigma * noise, 0.01)
    val = np.where(ret & (noisy < t_rmax), noisy, np.inf)
    out[j] = val.astype(np.float32)
    return out


def load_templates(data_dir):
    """The templates as (name, ranges, angle_min, angle_increment, range_max, first, last)."""
    from . import data as datamod
    logs, out = {}, []
    for name, path, scan, first, last in TEMPLATES:
        if path not in logs:
            logs[path] = datamod.read_log(data_dir / path, None)
        lg = logs[path]
        out.append((name, lg.ranges[scan], lg.angle_min, lg.angle_increment, lg.range_max, first, last))
    return out


def _raster(ranges, amin, inc, rmax, first=None, last=None):
    x = np.zeros((1, 1, bmp.SIZE, bmp.SIZE), np.float32)
    bmp.rasterize_into(x[0, 0], ranges, amin, inc, rmax, first, last)
    return x


def table3_set(enc, db_log, templates, injected=500, seed=0, log=print):
    """The fixed part of the Table III-like test (what the encoder sees, computed once for a
    frozen encoder): per template and variant, the query embedding, the database scans that
    get the template and their embeddings once injected."""
    rng = np.random.default_rng(seed)
    out = []
    for variant, (max_rot, sigma) in NOISED.items():
        for name, r, amin, inc, rmax, first, last in templates:
            at = rng.choice(len(db_log), size=min(injected, len(db_log)), replace=False)
            x = np.zeros((len(at), 1, bmp.SIZE, bmp.SIZE), np.float32)
            for t, i in enumerate(at):
                rot = max_rot * (2.0 * rng.random() - 1.0)
                inj = inject(db_log.ranges[i], db_log.angle_min, db_log.angle_increment, db_log.range_max,
                             r, amin, inc, rmax, first, last, rot, sigma, rng)
                bmp.rasterize_into(x[t, 0], inj, db_log.angle_min, db_log.angle_increment, db_log.range_max)
            emb = torch.cat([enc.embed(x[s:s + 256]) for s in range(0, len(x), 256)])
            q = enc.embed(_raster(r, amin, inc, rmax, first, last))[0]
            out.append({"variant": variant, "template": name, "q": q, "at": torch.from_numpy(at), "inj": emb})
    log(f"table III set on {db_log.name}: {len(templates)} templates x {len(NOISED)} variants, "
        f"{injected} injected scans each")
    return out


@torch.no_grad()
def table3_precision(score, db_emb, tset, k=200) -> dict:
    """``score(q [32], rows [N, 32]) -> [N]``: precision of the top k per template and variant,
    and the mean per variant."""
    res = {v: {} for v in NOISED}
    for t in tset:
        s = score(t["q"], db_emb).clone()
        s[t["at"]] = score(t["q"], t["inj"])
        top = torch.argsort(s, descending=True, stable=True)[:k]
        pos = torch.zeros(s.numel(), dtype=torch.bool)
        pos[t["at"]] = True
        res[t["variant"]][t["template"]] = float(pos[top].float().mean())
    return {"precision": res, "mean": {v: float(np.mean(list(r.values()))) for v, r in res.items()}, "k": k}


def mlp_score(model):
    def f(q, rows):
        model.eval()
        return model.logit(q[None].expand(rows.shape[0], -1), rows)
    return f


def l2_score(q, rows):
    return -(rows - q[None]).norm(dim=1)


def random_window(rng, a):
    """(first, last): a random 10-91 deg beam window of log ``a``'s scans inside the front
    180 degrees, like the template finders' windows."""
    inc = a.angle_increment
    L = max(2, int(round(math.radians(rng.uniform(10.0, 91.0)) / inc)))
    lo = max(0, int(math.ceil((-math.pi / 2 - a.angle_min) / inc)))
    hi = min(a.n_beams - 1, int(math.floor((math.pi / 2 - a.angle_min) / inc)))
    first = int(rng.integers(lo, max(lo + 1, hi - L + 2)))
    return first, min(hi, first + L - 1)


def partial_pairs(enc, logs, embs, n, seed, batch=256, log=print):
    """``n`` training pairs on the train logs: q = a 10-91 deg window of a scan, pos = another
    random train scan with it injected (identical or noised), neg = index of that scan
    (its embedding is ``embs``). Returns q [n, 32], pos [n, 32], neg_log, neg_scan."""
    rng = np.random.default_rng(seed)
    w = np.array([len(l) for l in logs], np.float64) ** 0.5
    p = w / w.sum()
    qs, ps, nl, ns = [], [], [], []
    xq = np.zeros((batch, 1, bmp.SIZE, bmp.SIZE), np.float32)
    xp = np.zeros_like(xq)
    for s0 in range(0, n, batch):
        m = min(batch, n - s0)
        xq[:] = 0.0
        xp[:] = 0.0
        for t in range(m):
            a = logs[int(rng.choice(len(logs), p=p))]
            i = int(rng.integers(len(a)))
            inc = a.angle_increment
            first, last = random_window(rng, a)
            k = int(rng.choice(len(logs), p=p))
            b = logs[k]
            j = int(rng.integers(len(b)))
            max_rot, sigma = NOISED["noised"] if rng.random() < 0.5 else NOISED["identical"]
            rot = max_rot * (2.0 * rng.random() - 1.0)
            inj = inject(b.ranges[j], b.angle_min, b.angle_increment, b.range_max,
                         a.ranges[i], a.angle_min, inc, a.range_max, first, last, rot, sigma, rng)
            bmp.rasterize_into(xq[t, 0], a.ranges[i], a.angle_min, inc, a.range_max, first, last)
            bmp.rasterize_into(xp[t, 0], inj, b.angle_min, b.angle_increment, b.range_max)
            nl.append(k)
            ns.append(j)
        qs.append(enc.embed(xq[:m]))
        ps.append(enc.embed(xp[:m]))
    nl, ns = np.array(nl), np.array(ns)
    neg = torch.stack([embs[logs[k].name][j] for k, j in zip(nl, ns)])
    log(f"partial-scan pairs: {n} (window 10-91 deg, injected identical / noised)")
    return {"q": torch.cat(qs), "pos": torch.cat(ps), "neg": neg}


def in_batch(rng, pairs, n):
    """q [n, 32], candidates [n, 2n, 32] (every sampled positive, then every hard negative),
    positive = the diagonal of the first block: for multi_positive_nce."""
    idx = torch.from_numpy(rng.integers(0, pairs["q"].shape[0], n))
    q, pos, neg = pairs["q"][idx], pairs["pos"][idx], pairs["neg"][idx]
    cands = torch.cat([pos[None].expand(n, n, -1), neg[None].expand(n, n, -1)], 1)
    m = torch.zeros(n, 2 * n, dtype=torch.bool)
    m[torch.arange(n), torch.arange(n)] = True
    return q, cands, m, torch.ones_like(m)
