"""Similarity MLP (paper section V) and the construction of its training triples.

Model: x = concat(q, v) (64) -> Linear(64, 128) -> ReLU -> Linear(128, 64) -> ReLU ->
Linear(64, 1) -> sigmoid.  Trained as a siamese network: s_A = f(q, A), s_B = f(q, B),
``MarginRankingLoss(margin=0.01)`` with y = +1 when A is the more similar one.

Triples (q, A, B, y, difficulty) are built from real scans at the *scan* level (beams are
mixed / injected / rotated, then rasterized with the contract rasterizer) by:

* ``mixing``    q = A with a contiguous block of beams replaced by B's beams (same log, so
  the same beam geometry); the block covers a fraction f of the FOV, f in [0, .35] or
  [.65, 1] (f = 0: q = A, f = 1: q = B; fractions near one half are rejected); the label
  prefers the majority source.  difficulty = 1 - |2f - 1|.
* ``rotation``  three copies of A rotated by 0, t1, t2 (t ~ U(-90, 90) deg, added to
  angle_min); the middle angle is q, the extremes are A and B; the one with the smaller
  rotation relative to q is preferred.  difficulty = min(dA, dB) / max(dA, dB).
* ``injection`` q = a contiguous window (10-40 % of the beams) of a scan C, shifted by k
  beams (|k| <= 30 deg worth of beams, 0 half of the time: "rotate q before insertion");
  A' = A with that shifted window replaced by q's beams, B' = B with a window of another
  scan D injected the same way (so both candidates are modified); A' is preferred.
  difficulty = 1 - window fraction (smaller windows are harder).
* ``real``      (4th method) q = scan i, positive = a scan of the same building within
  1.5 m and 30 deg heading taken > 30 s apart, negative = a scan of the same building
  more than 4 m away.  difficulty = 4 / negative distance (closer negatives are harder).

A common random rotation (and mirror) is applied to all three scans of a triple of the
first three methods, which keeps the label.

v2 methods (pose ground truth of the log via ``places.PlaceIndex``; hard negatives = far
scans that are close in the frozen VAE's embedding):

* ``identical`` q = scan i (half of the time with <= 3 cm range noise), A = scan i, B = a
  pose neighbour, a revisit, a hard negative or a random scan; A is preferred (s(q, q) must
  be the max of s(q, .)).
* ``subset``    q = a contiguous window of scan i (5-50 % of the beams, log-uniform: the
  paper's Table III template widths) with range noise sigma ~ U(0, 0.1) m, A = scan i (half
  of the time turned by U(-30, 30) deg), B = a hard negative or a random scan.
* ``revisit``   q = scan i, A = a revisit (within 1.5 m and 45 deg, separated in time),
  B = a hard negative (> 8 m) or a random scan > 8 m away.

Besides the ranking label y, these triples carry absolute targets for the pairs (q, A) and
(q, B) (``la``/``lb``, NaN where there is none): IDENTICAL for q = A, SAME for a subset of A or
a revisit, DIFFERENT for a scan > 8 m away; a binary cross-entropy on them (plus q against
a scan of another log, DIFFERENT) calibrates the scores: identical ~1, unrelated ~0.

v3 (``head.py``): ``init_l2_like`` (a start ~ squared L2), ``multi_positive_nce`` (listwise
retrieval loss on the logit) and ``fit_logit_calibration`` / ``fold_logit_calibration`` (a
ranking-preserving sigmoid(a z + c) fit on validation pairs, folded into layer 3).
"""
from __future__ import annotations

import json
import math
from typing import List

import numpy as np
import torch
from torch import nn

from . import bitmap as bmp

H1, H2 = 128, 64
METHODS = ["mixing", "rotation", "injection", "real", "identical", "subset", "revisit"]
PAPER_METHODS = ["mixing", "rotation", "injection"]
V2_METHODS = ["mixing", "rotation", "injection", "identical", "subset", "revisit"]
# absolute targets of the calibration loss (not 1/0: a saturated float32 sigmoid ties)
IDENTICAL, SAME, DIFFERENT = 0.98, 0.9, 0.02


class SimilarityMLP(nn.Module):
    def __init__(self, dim: int = 32, h1: int = H1, h2: int = H2):
        super().__init__()
        self.l1 = nn.Linear(2 * dim, h1)
        self.l2 = nn.Linear(h1, h2)
        self.l3 = nn.Linear(h2, 1)
        # per-dimension standardisation of the embeddings (fitted on the training pool),
        # folded into the first layer when exported (to_json), so the file is the plain MLP
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def logit(self, q, v):
        """The output before the sigmoid (what ranking losses and the calibration see)."""
        x = torch.cat([(q - self.mean) / self.std, (v - self.mean) / self.std], dim=-1)
        x = torch.relu(self.l1(x))
        x = torch.relu(self.l2(x))
        return self.l3(x).squeeze(-1)

    def forward(self, q, v):
        return torch.sigmoid(self.logit(q, v))


ARCH = {"input": "concat(query embedding, row embedding) = 64",
        "layers": [[64, H1, "relu"], [H1, H2, "relu"], [H2, 1, "sigmoid"]]}


def _f32_json(x: float) -> float:
    # shortest repr of the float32 value, as a float64 JSON number (round-trips exactly)
    return float(str(np.float32(x)))


def folded_first_layer(model: SimilarityMLP):
    """W1, b1 (float64) of the first layer with the input standardisation folded in:
    W1 ((x - m) / s) + b1 = (W1 / s) x + (b1 - W1 (m / s))."""
    W = model.l1.weight.detach().double().cpu().numpy()
    b = model.l1.bias.detach().double().cpu().numpy()
    m = model.mean.detach().double().cpu().numpy()
    sd = model.std.detach().double().cpu().numpy()
    m2, s2 = np.concatenate([m, m]), np.concatenate([sd, sd])
    return W / s2[None, :], b - W @ (m2 / s2)


def to_json(model: SimilarityMLP) -> dict:
    layers = []
    W1, b1 = folded_first_layer(model)
    for k, lin in enumerate((model.l1, model.l2, model.l3)):
        if k == 0:
            w, b = W1.astype(np.float32), b1.astype(np.float32)
        else:
            w = lin.weight.detach().cpu().numpy().astype(np.float32)
            b = lin.bias.detach().cpu().numpy().astype(np.float32)
        layers.append({"weight": [[_f32_json(v) for v in row] for row in w],
                       "bias": [_f32_json(v) for v in b]})
    return {"format": "l2v-similarity-mlp/1", "embedding_dim": model.l1.in_features // 2,
            "layers": layers}


def arch(h1: int = H1, h2: int = H2) -> dict:
    return {"input": ARCH["input"], "layers": [[64, h1, "relu"], [h1, h2, "relu"], [h2, 1, "sigmoid"]]}


def from_json(d: dict) -> SimilarityMLP:
    assert d["format"] == "l2v-similarity-mlp/1"
    dim = d["embedding_dim"]
    L = d["layers"]
    m = SimilarityMLP(dim, len(L[0]["bias"]), len(L[1]["bias"]))
    with torch.no_grad():
        for lin, layer in zip((m.l1, m.l2, m.l3), L):
            lin.weight.copy_(torch.tensor(layer["weight"], dtype=torch.float32))
            lin.bias.copy_(torch.tensor(layer["bias"], dtype=torch.float32))
    return m


def exported(model: SimilarityMLP) -> SimilarityMLP:
    """The network exactly as similarity.json stores it (standardisation folded into the first
    layer, float32 weights): what the extension computes, for reference values."""
    return from_json(to_json(model)).eval()


def numpy_forward(d: dict, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Reference forward of similarity.json in float32 numpy (what the extension does)."""
    x = np.concatenate([q, v], axis=-1).astype(np.float32)
    Ls = d["layers"]
    for k, layer in enumerate(Ls):
        W = np.array(layer["weight"], dtype=np.float32)
        b = np.array(layer["bias"], dtype=np.float32)
        x = x @ W.T + b
        x = np.maximum(x, 0) if k < len(Ls) - 1 else 1.0 / (1.0 + np.exp(-x))
    return x[..., 0]


U32 = 2.0 ** -24     # unit roundoff of float32


def forward_error_bound(d: dict, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A certified bound on |fl(s(q, v)) - s(q, v)| for ANY float32 evaluation of
    similarity.json: any order of summation, with or without fma (numpy, PyTorch, the Rust
    kernels all sum differently).  Two such evaluations differ by at most twice this.

    Per layer y = W x + b with an input carrying error e (|e| <= E), a float32 dot product of
    n terms plus the bias is within gamma_{n+1} (|W| |x^| + |b|) of its exact value
    (gamma_m = m u / (1 - m u), Higham, Accuracy and Stability, 3.1), and |x^| <= |h| + E with
    h the exact activation, so E' = |W| E + gamma_{n+1} (|W| (|h| + E) + |b|); ReLU is exact
    and 1-Lipschitz.  The sigmoid is 1/4-Lipschitz; its own float32 evaluation (exp within a
    few ulp, an add, a divide, on a value <= 1) adds 8 u.  h is computed in float64 (its own
    error, ~1e-16 relative, is covered by the 1e-6 slack)."""
    x = np.concatenate([q, v], axis=-1).astype(np.float32).astype(np.float64)
    err = np.zeros_like(x)
    Ls = d["layers"]
    for k, layer in enumerate(Ls):
        W = np.array(layer["weight"], dtype=np.float32).astype(np.float64)
        b = np.array(layer["bias"], dtype=np.float32).astype(np.float64)
        n = W.shape[1]
        gamma = (n + 1) * U32 / (1 - (n + 1) * U32)
        A = np.abs(W)
        err = err @ A.T + gamma * ((np.abs(x) + err) @ A.T + np.abs(b))
        x = x @ W.T + b
        if k < len(Ls) - 1:
            x = np.maximum(x, 0)
    return (err[..., 0] / 4 + 8 * U32) * (1 + 1e-6)


# ----------------------------------------------------------------------------- triples

class ScanSpec:
    """A scan to rasterize: ranges + geometry + optional window."""
    __slots__ = ("ranges", "angle_min", "inc", "rmax", "first", "last")

    def __init__(self, ranges, angle_min, inc, rmax, first=None, last=None):
        self.ranges, self.angle_min, self.inc, self.rmax = ranges, angle_min, inc, rmax
        self.first, self.last = first, last

    def rotated(self, theta):
        return ScanSpec(self.ranges, self.angle_min + theta, self.inc, self.rmax,
                        self.first, self.last)

    def mirrored(self):
        n = len(self.ranges)
        f = None if self.last is None else n - 1 - self.last
        l = None if self.first is None else n - 1 - self.first
        return ScanSpec(self.ranges[::-1].copy(), -(self.angle_min + (n - 1) * self.inc),
                        self.inc, self.rmax, f, l)

    def raster(self, out):
        bmp.rasterize_into(out, self.ranges, self.angle_min, self.inc, self.rmax,
                           self.first, self.last)


def _spec(log, i):
    return ScanSpec(log.ranges[i], log.angle_min, log.angle_increment, log.range_max)


def _common_aug(rng, specs):
    theta = rng.uniform(-math.pi, math.pi)
    flip = rng.random() < 0.5
    out = []
    for s in specs:
        s = s.rotated(theta)
        out.append(s.mirrored() if flip else s)
    return out


def _far_index(rng, log, i, min_dist=2.0, tries=20):
    N = len(log)
    for _ in range(tries):
        j = int(rng.integers(N))
        if np.hypot(*(log.poses[i, :2] - log.poses[j, :2])) > min_dist:
            return j
    return int(rng.integers(N))


def triple_mixing(rng, log, ctx=None):
    n = log.n_beams
    i = int(rng.integers(len(log)))
    j = _far_index(rng, log, i)
    while True:
        f = rng.uniform(0, 1)
        if not (0.35 <= f <= 0.65):
            break
    if rng.random() < 0.1:
        f = float(rng.integers(2))  # exact copies of A or B
    m = int(round(f * n))
    s0 = int(rng.integers(0, n - m + 1))
    q = log.ranges[i].copy()
    q[s0:s0 + m] = log.ranges[j][s0:s0 + m]
    A, B = _spec(log, i), _spec(log, j)
    Q = ScanSpec(q, log.angle_min, log.angle_increment, log.range_max)
    y = 1.0 if m / n < 0.5 else -1.0
    return _common_aug(rng, [Q, A, B]), y, 1.0 - abs(2 * m / n - 1)


def triple_rotation(rng, log, ctx=None):
    i = int(rng.integers(len(log)))
    t = sorted([0.0, rng.uniform(-math.pi / 2, math.pi / 2), rng.uniform(-math.pi / 2, math.pi / 2)])
    lo, mid, hi = t
    dA, dB = mid - lo, hi - mid
    base = _spec(log, i)
    flip = rng.random() < 0.5
    if flip:
        base = base.mirrored()
    Q, A, B = base.rotated(mid), base.rotated(lo), base.rotated(hi)
    if rng.random() < 0.5:
        A, B, dA, dB = B, A, dB, dA
    y = 1.0 if dA < dB else -1.0
    diff = min(dA, dB) / max(max(dA, dB), 1e-9)
    return [Q, A, B], y, diff


def _inject(rng, log, target_i, src_i, frac, shift):
    n = log.n_beams
    m = max(2, int(round(frac * n)))
    lo = max(0, -shift)
    hi = min(n - m, n - m - shift)
    s0 = int(rng.integers(lo, hi + 1))
    r = log.ranges[target_i].copy()
    r[s0 + shift:s0 + shift + m] = log.ranges[src_i][s0:s0 + m]
    return r, s0 + shift, s0 + shift + m - 1


def triple_injection(rng, log, ctx=None):
    n = log.n_beams
    N = len(log)
    a = int(rng.integers(N))
    b = _far_index(rng, log, a)
    c = _far_index(rng, log, a)
    d = _far_index(rng, log, c)
    frac = rng.uniform(0.1, 0.4)
    kmax = int(round((math.pi / 6) / log.angle_increment))
    shift = 0 if rng.random() < 0.5 else int(rng.integers(-kmax, kmax + 1))
    rA, f0, f1 = _inject(rng, log, a, c, frac, shift)
    shift2 = 0 if rng.random() < 0.5 else int(rng.integers(-kmax, kmax + 1))
    rB, _, _ = _inject(rng, log, b, d, rng.uniform(0.1, 0.4), shift2)
    Q = ScanSpec(rA, log.angle_min, log.angle_increment, log.range_max, f0, f1)
    A = ScanSpec(rA, log.angle_min, log.angle_increment, log.range_max)
    B = ScanSpec(rB, log.angle_min, log.angle_increment, log.range_max)
    if rng.random() < 0.5:
        return _common_aug(rng, [Q, A, B]), 1.0, 1.0 - frac
    return _common_aug(rng, [Q, B, A]), -1.0, 1.0 - frac


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def triple_real(rng, log, ctx=None, tries=50):
    """None if no revisit pair is found for a few random queries."""
    P = log.poses
    N = len(log)
    for _ in range(tries):
        i = int(rng.integers(N))
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        dh = np.abs(_wrap(P[:, 2] - P[i, 2]))
        idx = np.arange(N)
        sep = log.separated(np.full(N, i), idx)
        pos = np.flatnonzero((d < 1.5) & (dh < math.radians(30)) & sep)
        neg = np.flatnonzero(d > 4.0)
        if pos.size == 0 or neg.size == 0:
            continue
        j = int(rng.choice(pos))
        k = int(rng.choice(neg))
        Q, A, B = _spec(log, i), _spec(log, j), _spec(log, k)
        diff = min(1.0, 4.0 / d[k])
        if rng.random() < 0.5:
            return [Q, A, B], 1.0, diff
        return [Q, B, A], -1.0, diff
    return None


def _other(rng, log, ctx, i, p_hard=0.5):
    """A negative for scan i: a hard negative (far, close in embedding) with p_hard, else a
    random scan more than FAR_M away (any other scan if the log has no pose ground truth).
    Returns (j, is_far)."""
    from . import places
    ix = ctx.get("index") if ctx else None
    bank = ctx.get("bank") if ctx else None
    if ix is not None and ix.ok:
        j = places.hard_negative(rng, ix, i, bank if rng.random() < p_hard else None, 10)
        if j is not None:
            return j, True
    j = int(rng.integers(len(log)))
    while j == i and len(log) > 1:
        j = int(rng.integers(len(log)))
    return j, False


def _swap(rng, Q, A, B, la, lb, diff):
    if rng.random() < 0.5:
        return [Q, A, B], 1.0, diff, la, lb
    return [Q, B, A], -1.0, diff, lb, la


def triple_identical(rng, log, ctx=None):
    from . import places
    N = len(log)
    i = int(rng.integers(N))
    ix = ctx.get("index") if ctx else None
    r = rng.random()
    j, lb = None, float("nan")
    if ix is not None and ix.ok and r < 2 / 3:
        cand = ix.near(i) if r < 1 / 3 else ix.revisits(i)
        if cand.size:
            j = int(rng.choice(cand))
    if j is None:
        j, far = _other(rng, log, ctx, i)
        lb = DIFFERENT if far else float("nan")
    A = _spec(log, i)
    Q = places.noisy(A, rng, float(rng.uniform(0, 0.03))) if rng.random() < 0.5 else A
    Q, A, B = _common_aug(rng, [Q, A, _spec(log, j)])
    return _swap(rng, Q, A, B, IDENTICAL, lb, 0.5)


def triple_subset(rng, log, ctx=None):
    from . import places
    i = int(rng.integers(len(log)))
    A = _spec(log, i)
    Q = places.noisy(places.window(A, rng, *places.SUBSET_FRAC, log_uniform=True), rng,
                     float(rng.uniform(0, 0.1)))
    if rng.random() < 0.5:
        A = A.rotated(float(rng.uniform(-math.pi / 6, math.pi / 6)))
    j, _ = _other(rng, log, ctx, i)
    frac = (Q.last - Q.first + 1) / log.n_beams
    Q, A, B = _common_aug(rng, [Q, A, _spec(log, j)])
    # a far scan may well contain a small window's structure: no absolute target for (q, B)
    return _swap(rng, Q, A, B, SAME, float("nan"), 1.0 - frac)


def triple_revisit(rng, log, ctx=None, tries=50):
    ix = ctx.get("index") if ctx else None
    if ix is None or not ix.ok or not ix.has_revisit.any():
        return None
    cand = np.flatnonzero(ix.has_revisit)
    i = int(rng.choice(cand))
    j = int(rng.choice(ix.revisits(i)))
    k, far = _other(rng, log, ctx, i)
    if not far:
        return None
    hard = 1.0 - min(1.0, float(np.hypot(*(ix.xy[k] - ix.xy[i]))) / 50.0)
    Q, A, B = _common_aug(rng, [_spec(log, i), _spec(log, j), _spec(log, k)])
    return _swap(rng, Q, A, B, SAME, DIFFERENT, hard)


GENERATORS = {"mixing": triple_mixing, "rotation": triple_rotation,
              "injection": triple_injection, "real": triple_real,
              "identical": triple_identical, "subset": triple_subset, "revisit": triple_revisit}


def build_pool(logs, method: str, count: int, seed: int, embed_fn, batch: int = 256,
               log=print, ctxs=None):
    """Generate ``count`` triples of one method from ``logs`` (log chosen proportionally
    to its size), rasterize and embed them.  ``ctxs``: per log {"index": PlaceIndex,
    "bank": embeddings of its scans} for the v2 methods.  Returns dict of tensors q, a, b
    [count, 32], y, diff, la, lb [count], log [count] (index into ``logs``); None if the
    method finds no triple in these logs (e.g. no revisits)."""
    rng = np.random.default_rng(seed)
    gen = GENERATORS[method]
    ctxs = ctxs or [None] * len(logs)
    sizes = np.array([len(l) for l in logs], dtype=np.float64)
    probe = np.random.default_rng(0)
    ok = [k for k, l in enumerate(logs) if any(_as6(gen(probe, l, ctxs[k])) is not None for _ in range(3))]
    sizes = np.array([sizes[k] if k in ok else 0.0 for k in range(len(logs))])
    if sizes.sum() == 0:
        return None
    p = sizes / sizes.sum()
    Q, A, B, Y, D, LA, LB, LG = [], [], [], [], [], [], [], []
    buf = np.zeros((batch * 3, 1, bmp.SIZE, bmp.SIZE), dtype=np.float32)
    done = 0
    fails = 0
    while done < count:
        nb = min(batch, count - done)
        k = 0
        rows = []
        while k < nb:
            li = int(rng.choice(len(logs), p=p))
            t = _as6(gen(rng, logs[li], ctxs[li]))
            if t is None:
                fails += 1
                if fails > 100 * count + 1000:
                    raise RuntimeError(f"{method}: cannot generate triples")
                continue
            specs, y, d, la, lb = t
            for s_i, sp in enumerate(specs):
                sp.raster(buf[3 * k + s_i, 0])
            if np.array_equal(buf[3 * k + 1], buf[3 * k + 2]):
                continue        # A and B draw the same bitmap: no ranking to learn
            rows.append((y, d, la, lb, li))
            k += 1
        e = embed_fn(buf[:3 * nb]).reshape(nb, 3, -1)
        Q.append(e[:, 0]); A.append(e[:, 1]); B.append(e[:, 2])
        for y, d, la, lb, li in rows:
            Y.append(y); D.append(d); LA.append(la); LB.append(lb); LG.append(li)
        done += nb
    f = lambda v: torch.tensor(v, dtype=torch.float32)
    return {"q": torch.cat(Q), "a": torch.cat(A), "b": torch.cat(B), "y": f(Y), "diff": f(D),
            "la": f(LA), "lb": f(LB), "log": torch.tensor(LG, dtype=torch.int64)}


def _as6(t):
    """Generators return (specs, y, diff) or (specs, y, diff, la, lb); -> the 5-tuple."""
    if t is None:
        return None
    if len(t) == 3:
        return t[0], t[1], t[2], float("nan"), float("nan")
    return t


def merge_pools(pools: List[dict]) -> dict:
    pools = [p for p in pools if p is not None]
    return {k: torch.cat([p[k] for p in pools]) for k in pools[0]}


@torch.no_grad()
def ranking_accuracy(model, pool) -> float:
    model.eval()
    sa = model(pool["q"], pool["a"])
    sb = model(pool["q"], pool["b"])
    pred = torch.where(sa > sb, 1.0, torch.where(sa < sb, -1.0, 0.0))
    return float((pred == pool["y"]).float().mean())


def _std_floor(allv: torch.Tensor) -> float:
    """Smallest input scale: 5 % of the embeddings' RMS norm.  Only a collapsed encoder (all
    means nearly equal, e.g. smoke runs) reaches it; without it the folded first layer gets
    weights ~1/std and float32 evaluation cancels catastrophically."""
    return max(1e-6, 0.05 * float(allv.pow(2).sum(1).mean().sqrt()))


def init_distance_like(model: SimilarityMLP, pool: dict, seed: int) -> dict:
    """Start the MLP as a decreasing function of the distance between q and v, which the
    contrastive loss made meaningful, instead of at random: the input is centred and scaled
    by one global std (per-dimension scaling would distort the L2 geometry); the first layer
    is 64 pairs of units relu(w.(q-v)), relu(-w.(q-v)) (so h1 holds |w_k.(q-v)| for 64 random
    unit directions w_k), unit 0 of the second layer sums them (mean |w.(q-v)| is
    proportional to ||q-v||), and the output is sigmoid(alpha - beta * h2_0) with
    s(d=0) = IDENTICAL and s(median random pair) = DIFFERENT.  The other units of layer 2 start
    random with zero output weight.  Returns the constants."""
    g = torch.Generator().manual_seed(seed)
    allv = torch.cat([pool["q"], pool["a"], pool["b"]])
    dim = allv.shape[1]
    h1, h2 = model.l1.out_features, model.l2.out_features
    K = h1 // 2
    with torch.no_grad():
        model.mean.copy_(allv.mean(0))
        model.std.fill_(max(float(allv.std(0).pow(2).mean().sqrt()), _std_floor(allv)))
        W = torch.randn(K, dim, generator=g)
        W /= W.norm(dim=1, keepdim=True)
        model.l1.weight.copy_(torch.cat([torch.cat([W, -W], 1), torch.cat([-W, W], 1)], 0))
        model.l1.bias.zero_()
        model.l2.weight[0].fill_(1.0 / K)
        model.l2.bias[0] = 0.0
        model.l3.weight.zero_()
        # distance feature of random pairs (q against a shuffled row)
        n = allv.shape[0]
        perm = torch.randperm(n, generator=g)
        zq = (allv - model.mean) / model.std
        zv = zq[perm]
        feat = (torch.relu(torch.cat([zq, zv], 1) @ model.l1.weight.T) @ model.l2.weight[0])
        # random pairs of healthy embeddings give ~1.1 (E|N(0, 2)|); the floor only binds for a
        # collapsed encoder (smoke runs), where a huge beta would make float32 evaluation noisy
        med = max(float(feat.median()), 0.5)
        alpha = math.log(IDENTICAL / (1 - IDENTICAL))
        beta = (alpha - math.log(DIFFERENT / (1 - DIFFERENT))) / med
        model.l3.weight[0, 0] = -beta
        model.l3.bias.fill_(alpha)
    return {"directions": K, "alpha": alpha, "beta": beta, "median_random_feature": med}


def init_l2_like(model: SimilarityMLP, pool: dict, seed: int) -> dict:
    """Start the MLP as (a piecewise-linear approximation of) a decreasing function of the
    squared L2 distance, the metric the VAE's contrastive loss trained (v2's MLP lost to it,
    partly because ``init_distance_like``'s sum of |w.(q-v)| over 64 random directions is a
    poor stand-in for it).  Input centred and scaled by one global std (keeps the geometry);
    layer 1 = for each of the D coordinate directions, both signs and M = h1 / (2 D)
    thresholds 0 = t_0 < t_1 < ... of that difference: relu(+-(x_q - x_v)_i - t_m) (bias
    -t_m <= 0, so h1 = 0 at q = v); unit 0 of layer 2 sums them with the weights of the
    piecewise-linear interpolation of x^2 at the knots t_0..t_M (so it is ~ ||x_q - x_v||^2);
    the output is sigmoid(alpha - beta h2_0) with s(q, q) = IDENTICAL and s(median random
    pair) = DIFFERENT.  Needs h1 a multiple of 2 D; keep it with ``project_monotone(paired=False)``."""
    g = torch.Generator().manual_seed(seed)
    allv = torch.cat([pool["q"], pool["a"], pool["b"]])
    D = allv.shape[1]
    h1 = model.l1.out_features
    if h1 % (2 * D):
        raise ValueError(f"init_l2_like needs h1 a multiple of {2 * D} (got {h1})")
    M = h1 // (2 * D)
    with torch.no_grad():
        model.mean.copy_(allv.mean(0))
        model.std.fill_(max(float(allv.std(0).pow(2).mean().sqrt()), _std_floor(allv)))
        z = (allv - model.mean) / model.std
        perm = torch.randperm(z.shape[0], generator=g)
        diff = (z - z[perm]).abs().flatten()
        # knots t_1..t_M at quantiles (m / (M + 1))^2 of |difference| of random pairs (denser
        # where near pairs are), t_0 = 0; the thresholds are t_0..t_(M-1), t_M sets the last slope
        probs = (torch.arange(1, M + 1, dtype=torch.float32) / (M + 1)) ** 2
        tq = torch.quantile(diff[torch.randperm(diff.numel(), generator=g)[:1_000_000]], probs)
        t = torch.cat([torch.zeros(1), tq[:-1]])
        slope = t + tq                                     # x^2's interpolation on [t_m, t_m+1]
        c = torch.cat([slope[:1], slope[1:] - slope[:-1]])  # weight of relu(x - t_m)
        W = torch.zeros(h1, 2 * D)
        b = torch.zeros(h1)
        w2 = torch.zeros(h1)
        k = 0
        for i in range(D):
            for sgn in (1.0, -1.0):
                for m in range(M):
                    W[k, i], W[k, D + i] = sgn, -sgn
                    b[k] = -t[m]
                    w2[k] = c[m]
                    k += 1
        model.l1.weight.copy_(W)
        model.l1.bias.copy_(b)
        model.l2.weight.copy_(torch.rand(model.l2.weight.shape, generator=g) * 1e-3)
        model.l2.weight[0] = w2
        model.l2.bias.zero_()
        model.l3.weight.zero_()
        feat = torch.relu(torch.cat([z, z[perm]], 1) @ W.T + b) @ w2
        med = max(float(feat.median()), 0.5)
        alpha = math.log(IDENTICAL / (1 - IDENTICAL))
        beta = (alpha - math.log(DIFFERENT / (1 - DIFFERENT))) / med
        model.l3.weight[0, 0] = -beta
        model.l3.bias.fill_(alpha)
    return {"thresholds_per_direction": M, "knots": [float(v) for v in t], "alpha": alpha, "beta": beta,
            "median_random_feature": med}


@torch.no_grad()
def project_monotone(model: SimilarityMLP, paired: bool = True) -> None:
    """Keep the MLP a non-increasing function of the projected differences of its inputs:
    layer 1 = pairs of units relu(w.(x_q - x_v)), relu(-w.(x_q - x_v)) without bias (as set by
    ``init_distance_like``), layer 2 weights >= 0, layer 3 weights <= 0.  Then h1 = 0 exactly
    when q = v and every other v gives h1 >= 0 componentwise, so s(q, q) >= s(q, v) for all v:
    a scan is always its own best match (measured on v1: 0.405 vs 0.350 median for pairs
    > 10 m apart; unconstrained v2 MLPs lost it too).  Called after every optimizer step
    (projected gradient descent); the exported file is the same plain 3-layer MLP."""
    K = model.l1.out_features // 2
    D = model.l1.in_features // 2
    W1 = model.l1.weight
    if paired:
        w = 0.25 * (W1[:K, :D] - W1[:K, D:] - W1[K:, :D] + W1[K:, D:])    # nearest such layer
        W1[:K, :D] = w; W1[:K, D:] = -w; W1[K:, :D] = -w; W1[K:, D:] = w
        model.l1.bias.zero_()
    else:
        # v3 (``init_l2_like``): any unit relu(w.(x_q - x_v) - t) with t >= 0 is 0 at q = v
        # and >= 0 elsewhere, which is all the argument above needs
        w = 0.5 * (W1[:, :D] - W1[:, D:])
        W1[:, :D] = w; W1[:, D:] = -w
        model.l1.bias.clamp_(max=0.0)
    model.l2.weight.clamp_(min=0.0)
    model.l3.weight.clamp_(max=0.0)


def l2_like_partners(h1: int, dim: int) -> torch.Tensor:
    """The mirror unit of each first-layer unit of ``init_l2_like``: unit (i, sign, m) at
    ``(2 i + sign) M + m`` and (i, -sign, m) have the same threshold and layer-2 weight."""
    M = h1 // (2 * dim)
    k = torch.arange(h1)
    i, s, m = k // (2 * M), (k // M) % 2, k % M
    return (2 * i + (1 - s)) * M + m


def mirrored_head(model: SimilarityMLP):
    """A monotone difference head (v3: units relu(w.(q - v) + b), b <= 0) as a query-gated one
    of twice the width: each unit and its mirror relu(-w.(q - v) + b), each with half the
    layer-2 weight (the same function for pairs where s(q, v) = s(v, q)); the partner map."""
    h1, D = model.l1.out_features, model.l1.in_features // 2
    out = SimilarityMLP(D, 2 * h1, model.l2.out_features)
    with torch.no_grad():
        W, b = model.l1.weight, model.l1.bias
        out.l1.weight.copy_(torch.cat([W, torch.cat([W[:, D:], W[:, :D]], 1)]))
        out.l1.bias.copy_(torch.cat([b, b]))
        out.l2.weight.copy_(0.5 * torch.cat([model.l2.weight, model.l2.weight], 1))
        out.l2.bias.copy_(model.l2.bias)
        out.l3.load_state_dict(model.l3.state_dict())
        out.mean.copy_(model.mean)
        out.std.copy_(model.std)
    return out, torch.cat([torch.arange(h1, 2 * h1), torch.arange(h1)])


@torch.no_grad()
def project_query_gated(model: SimilarityMLP, partner: torch.Tensor) -> None:
    """A head whose first layer also sees the query, still self-best and still monotone in
    the cascade's sense (layer 2 >= 0, layer 3 <= 0: crates/l2v-core/src/cascade.rs).  Write a
    first-layer row on (x_q, x_v) as w.(x_q - x_v) + u.x_q + b: ``u`` moves the unit's
    threshold with what the query holds (a partial scan can open a dead zone where it has no
    returns), which v3's units relu(w.(x_q - x_v) - t) cannot.  Units come in pairs (``partner``)
    with opposite ``w``, the same ``u`` and ``b`` and the same layer-2 weights, so each pair
    adds relu(x + c) + relu(-x + c) (x = w.(x_q - x_v), c = u.x_q + b): even and convex in x,
    smallest at x_q = x_v.  Layer 2 >= 0 and layer 3 <= 0 then make s(q, q) >= s(q, v) for
    every v, whatever c.  Nearest such weights (least squares in (w, u, b)), after every step."""
    D = model.l1.in_features // 2
    W1, b1, W2 = model.l1.weight, model.l1.bias, model.l2.weight
    j = torch.arange(W1.shape[0])
    j, jp = j[j < partner], partner[j < partner]
    w, u = -W1[:, D:], W1[:, :D] + W1[:, D:]
    wb = 0.5 * (w[j] - w[jp])
    ub = 0.5 * (u[j] + u[jp])
    bb = 0.5 * (b1[j] + b1[jp])
    for rows, sign in ((j, 1.0), (jp, -1.0)):
        W1[rows, :D] = sign * wb + ub
        W1[rows, D:] = -sign * wb
        b1[rows] = bb
    w2 = 0.5 * (W2[:, j] + W2[:, jp])
    W2[:, j] = w2
    W2[:, jp] = w2
    W2.clamp_(min=0.0)
    model.l3.weight.clamp_(max=0.0)


def _calibration_pairs(pool, idx, g):
    """(q, v, target) of the batch's triples with an absolute target, plus each q against
    the A of a triple from another log (DIFFERENT)."""
    q, a, b = pool["q"][idx], pool["a"][idx], pool["b"][idx]
    la, lb, lg = pool["la"][idx], pool["lb"][idx], pool["log"][idx]
    perm = torch.randperm(idx.numel(), generator=g)
    other = lg[perm] != lg
    qs = [q[~torch.isnan(la)], q[~torch.isnan(lb)], q[other]]
    vs = [a[~torch.isnan(la)], b[~torch.isnan(lb)], a[perm][other]]
    ts = [la[~torch.isnan(la)], lb[~torch.isnan(lb)], torch.full((int(other.sum()),), DIFFERENT)]
    return torch.cat(qs), torch.cat(vs), torch.cat(ts)


def train_similarity(pool: dict, seconds: float, seed: int, lr: float = 1e-3,
                     batch: int = 256, max_epochs: int = 200, log=print,
                     val_fn=None, bce_weight: float = 0.0, distance_init: bool = False,
                     monotone: bool = False, stop=None):
    """Siamese training with MarginRankingLoss(0.01) and a difficulty curriculum: in
    epoch e (of E planned) only triples whose difficulty is below the q(e) quantile are
    used, q rising linearly from 0.4 to 1.0 over the first half of training.  With
    ``bce_weight`` > 0 a binary cross-entropy on the pairs with an absolute target is added
    (``_calibration_pairs``); ``distance_init`` starts from ``init_distance_like``;
    ``monotone`` (needs ``distance_init``) keeps ``project_monotone`` after every step.
    ``stop``: a flag object polled between epochs (``checkpoint.StopFlag``)."""
    import time
    from .checkpoint import Interrupted
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = SimilarityMLP()
    init = None
    if distance_init:
        init = init_distance_like(model, pool, seed)
        if monotone:
            project_monotone(model)
    else:
        allv = torch.cat([pool["q"], pool["a"], pool["b"]])
        model.mean.copy_(allv.mean(0))
        model.std.copy_(allv.std(0).clamp(min=_std_floor(allv)))
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    loss_fn = nn.MarginRankingLoss(margin=0.01)
    N = pool["y"].shape[0]
    order = torch.argsort(pool["diff"])            # easy -> hard
    t0 = time.time()
    # estimate the epoch time with one epoch, then plan the number of epochs
    epoch = 0
    planned = max_epochs
    hist = []
    while epoch < planned:
        if stop is not None and stop.set:
            raise Interrupted("similarity")
        frac = min(1.0, 0.4 + 0.6 * epoch / max(1, planned // 2))
        allowed = order[: max(batch, int(frac * N))]
        perm = allowed[torch.randperm(allowed.numel(), generator=g)]
        model.train()
        tot, tot_bce, nb = 0.0, 0.0, 0
        for s in range(0, perm.numel(), batch):
            idx = perm[s:s + batch]
            sa = model(pool["q"][idx], pool["a"][idx])
            sb = model(pool["q"][idx], pool["b"][idx])
            loss = loss_fn(sa, sb, pool["y"][idx])
            if bce_weight > 0:
                cq, cv, ct = _calibration_pairs(pool, idx, g)
                if ct.numel():
                    bce = nn.functional.binary_cross_entropy(model(cq, cv).clamp(1e-6, 1 - 1e-6), ct)
                    loss = loss + bce_weight * bce
                    tot_bce += float(bce.detach())
            opt.zero_grad()
            loss.backward()
            opt.step()
            if monotone:
                project_monotone(model)
            tot += float(loss.detach()); nb += 1
        epoch += 1
        el = time.time() - t0
        if epoch == 1:
            planned = int(max(2, min(max_epochs, seconds / max(el, 1e-3))))
        hist.append(tot / nb)
        if epoch % max(1, planned // 10) == 0 or epoch == planned:
            msg = f"  sim epoch {epoch}/{planned} curriculum {frac:.2f} loss {tot / nb:.5f} " \
                  f"(bce {tot_bce / nb:.4f}; {perm.numel() * epoch / el:.0f} triples/s)"
            if val_fn is not None:
                msg += " " + val_fn(model)
            log(msg)
        if el > seconds:
            break
    model.eval()
    return model, {"epochs": epoch, "seconds": time.time() - t0, "final_loss": hist[-1],
                   "bce_weight": bce_weight, "distance_init": init, "monotone": monotone}


def save_json(model, path):
    with open(path, "w") as fh:
        json.dump(to_json(model), fh, separators=(",", ":"))


# --------------------------------------------------- v3: retrieval head and logit calibration

def multi_positive_nce(z: torch.Tensor, pos: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Listwise retrieval loss on logits z [B, C]: -log(sum over positives of softmax(z)),
    candidates where ``valid`` is False ignored; rows without a positive are skipped."""
    neg_inf = torch.finfo(z.dtype).min
    z = torch.where(valid, z, torch.full_like(z, neg_inf))
    zp = torch.where(pos & valid, z, torch.full_like(z, neg_inf))
    has = (pos & valid).any(1)
    if not bool(has.any()):
        return z.sum() * 0.0
    return (torch.logsumexp(z[has], 1) - torch.logsumexp(zp[has], 1)).mean()


@torch.no_grad()
def fold_logit_calibration(model: SimilarityMLP, a: float, c: float) -> None:
    """s' = sigmoid(a * logit + c), a > 0, folded into layer 3: the same ranking for every
    query (and self-best stays exact), other score levels.  Layer 3's weights stay <= 0."""
    if not (a > 0 and math.isfinite(a) and math.isfinite(c)):
        raise ValueError(f"logit calibration needs a > 0 and a finite c (got a={a}, c={c})")
    model.l3.weight.mul_(a)
    model.l3.bias.mul_(a).add_(c)


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def fit_logit_calibration(z: np.ndarray, y: np.ndarray, z_self: float, z_far: float,
                          self_min: float = 0.96, far_max: float = 0.04, grid: int = 400):
    """(a, c) of ``fold_logit_calibration``: Platt scaling, maximum likelihood of the
    same-place labels y (0/1) of validation pairs with logits z, so that the score is the
    probability of the same place (the reliability curve), subject to the medians issue 11
    asks for: sigmoid(a z_self + c) >= self_min and sigmoid(a z_far + c) <= far_max, where
    z_self / z_far are the median logits of identical pairs / pairs > 10 m apart (a median
    commutes with a monotone map, so these are linear constraints in (a, c)).  The problem
    is convex; solved exactly in c for each a of a log grid.  Returns (a, c, info)."""
    z = np.asarray(z, np.float64)
    y = np.asarray(y, np.float64)
    if z.size == 0 or not (0 < y.sum() < y.size):
        raise ValueError("logit calibration needs pairs of both labels")
    if not z_self > z_far:
        raise ValueError(f"median identical logit {z_self} is not above the far one {z_far}")
    lo_gap = _logit(self_min) - _logit(far_max)
    a_min = lo_gap / (z_self - z_far)            # smallest a that can meet both medians
    spread = max(float(np.std(z)), 1e-6)
    best = None
    for a in np.exp(np.linspace(math.log(a_min), math.log(max(a_min, 1.0 / spread) * 50.0), grid)):
        c_lo = _logit(self_min) - a * z_self
        c_hi = _logit(far_max) - a * z_far
        if c_lo > c_hi:
            continue
        c = float(np.clip(-np.log(1 / max(y.mean(), 1e-12) - 1) - a * float(np.mean(z)), c_lo, c_hi))
        for _ in range(50):                       # Newton on c (convex), clipped to [c_lo, c_hi]
            p = 1 / (1 + np.exp(-(a * z + c)))
            g, h = float((p - y).sum()), float((p * (1 - p)).sum()) + 1e-12
            c_new = float(np.clip(c - g / h, c_lo, c_hi))
            if abs(c_new - c) < 1e-9:
                c = c_new
                break
            c = c_new
        t = a * z + c
        nll = float(np.mean(np.logaddexp(0, t) - y * t))
        if best is None or nll < best[2]:
            best = (float(a), c, nll)
    a, c, nll = best
    return a, c, {"nll": nll, "a_min": a_min, "self": 1 / (1 + math.exp(-(a * z_self + c))),
                  "far": 1 / (1 + math.exp(-(a * z_far + c))), "pairs": int(z.size),
                  "positives": int(y.sum())}


def reliability(s: np.ndarray, y: np.ndarray, bins: int = 10):
    """Per score bin [k/bins, (k+1)/bins): (pairs, fraction with y = 1)."""
    k = np.clip((np.asarray(s) * bins).astype(np.int64), 0, bins - 1)
    n = np.bincount(k, minlength=bins)
    p = np.bincount(k, weights=np.asarray(y, np.float64), minlength=bins)
    return [(int(n[b]), float(p[b] / n[b]) if n[b] else None) for b in range(bins)]
