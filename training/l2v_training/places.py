""""Same place" from the pose ground truth of a log, and the pairs the v2 training uses.

* :func:`pose_ground_truth` — whether a log's poses are corrected (SLAM-quality) poses:
  CARMEN ``*-corrected`` logs, full-rate logs with ``NAME.derived_corrected_poses``.  Raw
  odometry drifts, so a log without them gets synthetic pairs only (and the log says so).
* :class:`PlaceIndex` — for every scan, the scans of the same log within ``radius`` metres
  whose heading differs by less than ``heading_deg`` (a 180-degree scan turned around sees
  other things), split into *revisits* (separated in time: ``Log.separated``, > 30 s or
  > 150 scans without a clock) and *near* ones (the robot passing by).
* :class:`PixelCache` — occupied pixels of the unaugmented contract bitmap of every scan
  (the memory bank and the validation embed every scan many times).
* :class:`PairSampler` — VAE training batches: P (anchor, positive) pairs + H hard negatives.
  Positive = a pose neighbour (a revisit with probability ``p_revisit`` when there is one),
  or, with probability ``p_subset``, a *subset pair*: the anchor is a contiguous beam window
  (5-50 % of the field of view: the paper's Table III templates span 10-91 of 180 beams) of
  a scan with range noise, the positive is the whole scan, turned by up to 30 degrees half of
  the time (the noised Table III protocol turns the injected template by U(-30, 30) deg).
  With probability ``p_inject``, an *injection pair* (Table III itself): the anchor is a
  10-91 deg window of a scan, the positive another train scan with that window injected
  (``partial.inject``, identical or noised half each), and that scan without it is the
  pair's hard negative: "the scan that contains this part" against "the same scan without".
  Hard negative = a scan of the same building more than ``far_m`` away that is among the
  ``hard_k`` closest to the anchor in the memory bank (current embeddings); random far scan
  while there is no bank.  Each pair shares one random rotation / mirror (which keeps the
  relation); its hard negative gets the anchor's.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import List, Optional

import numpy as np

from . import bitmap as bmp
from .data import Log
from .similarity import ScanSpec

RADIUS_M = 1.5
HEADING_DEG = 45.0
FAR_M = 8.0
# in-batch items of the anchor's log closer than this to it are not used as negatives
MASK_M = 3.0
# Table III template widths, as a fraction of the field of view (10/180 .. 91/180 beams)
SUBSET_FRAC = (0.05, 0.5)
# --p-moved pairs: the viewpoint moves up to this far (the same-place radius)
MOVED_M = RADIUS_M


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def pose_ground_truth(log: Log) -> bool:
    """True if the log's poses are corrected poses usable as place ground truth."""
    P = np.asarray(log.poses)
    if P.ndim != 2 or P.shape[0] < 2 or not np.all(np.isfinite(P)):
        return False
    if np.ptp(P[:, 0]) + np.ptp(P[:, 1]) < 1e-6:       # constant / missing poses
        return False
    truth = getattr(log, "pose_truth", None)
    if truth is not None:                              # train --logs: logs.read_logs decided
        return bool(truth)
    src = getattr(log, "pose_source", None)
    if src is not None:                                # full-rate: the file's pose is odometry
        return "derived_corrected" in src
    return "-corrected" in Path(log.path).name


class PlaceIndex:
    """Pose neighbours of every scan of one log (CSR), see the module docstring."""

    def __init__(self, log: Log, radius: float = RADIUS_M, heading_deg: float = HEADING_DEG,
                 far_m: float = FAR_M, chunk: int = 1024):
        self.log = log
        self.ok = pose_ground_truth(log)
        self.radius, self.heading, self.far_m = radius, math.radians(heading_deg), far_m
        N = len(log)
        self.xy = np.asarray(log.poses[:, :2], dtype=np.float64)
        ptr = np.zeros(N + 1, np.int64)
        idx_parts, sep_parts = [], []
        if self.ok:
            th = log.poses[:, 2]
            allidx = np.arange(N)
            for s in range(0, N, chunk):
                rows = allidx[s:s + chunk]
                d = np.hypot(self.xy[rows, None, 0] - self.xy[None, :, 0],
                             self.xy[rows, None, 1] - self.xy[None, :, 1])
                dh = np.abs(wrap(th[rows, None] - th[None, :]))
                m = (d < radius) & (dh < self.heading)
                m[np.arange(len(rows)), rows] = False
                r, c = np.nonzero(m)
                ptr[rows + 1] = np.bincount(r, minlength=len(rows))
                idx_parts.append(c.astype(np.int32))
                sep_parts.append(log.separated(rows[r], c))
        self.ptr = np.cumsum(ptr)
        self.idx = np.concatenate(idx_parts) if idx_parts else np.zeros(0, np.int32)
        self.sep = np.concatenate(sep_parts) if sep_parts else np.zeros(0, bool)
        self.has_revisit = np.zeros(N, bool)
        if self.ok and self.idx.size:
            owner = np.repeat(np.arange(N), np.diff(self.ptr))
            self.has_revisit[np.unique(owner[self.sep])] = True

    def neighbours(self, i: int):
        a, b = self.ptr[i], self.ptr[i + 1]
        return self.idx[a:b], self.sep[a:b]

    def revisits(self, i: int) -> np.ndarray:
        n, s = self.neighbours(i)
        return n[s]

    def near(self, i: int) -> np.ndarray:
        n, s = self.neighbours(i)
        return n[~s]

    def distances(self, i: int) -> np.ndarray:
        return np.hypot(self.xy[:, 0] - self.xy[i, 0], self.xy[:, 1] - self.xy[i, 1])

    def far(self, i: int) -> np.ndarray:
        return np.flatnonzero(self.distances(i) > self.far_m)

    def summary(self) -> dict:
        return {"pose_ground_truth": self.ok, "pairs": int(self.idx.size),
                "revisit_pairs": int(self.sep.sum()),
                "scans_with_revisit": int(self.has_revisit.sum()), "scans": len(self.log)}


class PixelCache:
    """Flat occupied-pixel indices of the unaugmented bitmap of every scan of a log."""

    def __init__(self, log: Log):
        parts, ptr = [], [0]
        for i in range(len(log)):
            r, c = bmp.pixels(log.ranges[i], log.angle_min, log.angle_increment, log.range_max)
            f = np.unique(r * bmp.SIZE + c).astype(np.int32)
            parts.append(f)
            ptr.append(ptr[-1] + f.size)
        self.flat = np.concatenate(parts) if parts else np.zeros(0, np.int32)
        self.ptr = np.array(ptr, np.int64)

    def fill(self, out: np.ndarray, idx) -> None:
        """out: float32 [len(idx), 1, 256, 256] <- the contract bitmaps of scans idx."""
        out[...] = 0.0
        flat = out.reshape(out.shape[0], -1)
        for t, i in enumerate(idx):
            flat[t, self.flat[self.ptr[i]:self.ptr[i + 1]]] = 1.0


def noisy(spec: ScanSpec, rng, sigma: float) -> ScanSpec:
    """Gaussian range noise on the returns (no-returns stay no-returns)."""
    r = np.array(spec.ranges, dtype=np.float32, copy=True)
    ok = np.isfinite(r) & (r > 0) & (r < spec.rmax)
    r[ok] = np.maximum(r[ok] + rng.normal(0.0, sigma, int(ok.sum())).astype(np.float32), 1e-3)
    return ScanSpec(r, spec.angle_min, spec.inc, spec.rmax, spec.first, spec.last)


def window(spec: ScanSpec, rng, lo: float, hi: float, log_uniform: bool = False) -> ScanSpec:
    n = len(spec.ranges)
    f = math.exp(rng.uniform(math.log(lo), math.log(hi))) if log_uniform else rng.uniform(lo, hi)
    L = int(min(n, max(2, round(f * n))))
    first = int(rng.integers(0, n - L + 1))
    return ScanSpec(spec.ranges, spec.angle_min, spec.inc, spec.rmax, first, first + L - 1)


def moved(spec: ScanSpec, dx: float, dy: float, dtheta: float) -> ScanSpec:
    """The scan a robot would have written ``(dx, dy)`` metres away (in the scan's frame) and
    turned by ``dtheta``, from this scan's points: each return re-projected into the new
    frame and binned to the nearest beam of the same angular grid, the nearest return of a
    beam kept (a crude occlusion); beams that no point falls on, and points outside the field
    of view, are no return. It sees nothing the original did not (no newly visible walls),
    but its geometry is exact: a positive pair for "same place", offset and turned as a
    revisit can be (``--p-moved``)."""
    r = np.asarray(spec.ranges, np.float64)
    n = r.size
    a = spec.angle_min + np.arange(n) * spec.inc
    ok = np.isfinite(r) & (r > 0) & (r < spec.rmax)
    if spec.first is not None:
        w = np.zeros(n, bool)
        w[spec.first:spec.last + 1] = True
        ok &= w
    x, y = r[ok] * np.cos(a[ok]) - dx, r[ok] * np.sin(a[ok]) - dy
    rr = np.hypot(x, y)
    k = np.rint((np.arctan2(y, x) - dtheta - spec.angle_min) / spec.inc).astype(np.int64)
    keep = (k >= 0) & (k < n) & (rr > 0) & (rr < spec.rmax)
    out = np.full(n, np.inf)
    np.minimum.at(out, k[keep], rr[keep])
    return ScanSpec(out.astype(np.float32), spec.angle_min, spec.inc, spec.rmax)


def spec_of(log: Log, i: int) -> ScanSpec:
    return ScanSpec(log.ranges[i], log.angle_min, log.angle_increment, log.range_max)


def draw_aug(rng, p_rot=0.5, p_mirror=0.5):
    """(theta, flip): a random rotation (added to angle_min) and mirror, as in v1's VAE
    augmentation."""
    theta = float(rng.uniform(-math.pi, math.pi)) if rng.random() < p_rot else 0.0
    return theta, bool(rng.random() < p_mirror)


def apply_aug(spec: ScanSpec, theta: float, flip: bool) -> ScanSpec:
    s = spec.rotated(theta) if theta else spec
    return s.mirrored() if flip else s


def hard_negative(rng, index: PlaceIndex, i: int, bank: Optional[np.ndarray], k: int) -> Optional[int]:
    """A scan > far_m away from scan i that looks like it (among the k nearest in the bank),
    a random far scan without a bank, None if the log has no such scan or no poses."""
    if not index.ok:
        return None
    far = index.far(i)
    if far.size == 0:
        return None
    if bank is None:
        return int(rng.choice(far))
    d = ((bank[far] - bank[i]) ** 2).sum(1)
    kk = min(k, far.size)
    top = np.argpartition(d, kk - 1)[:kk]
    return int(far[int(rng.choice(top))])


class PairSampler:
    def __init__(self, logs: List[Log], indexes: List[PlaceIndex], weight_power: float = 0.5,
                 p_subset: float = 0.2, p_revisit: float = 0.7, hard_k: int = 10, p_inject: float = 0.0,
                 p_moved: float = 0.0, log=print):
        self.logs, self.indexes = logs, indexes
        self.p_inject, self.p_moved = p_inject, p_moved
        w = np.array([len(l) for l in logs], dtype=np.float64) ** weight_power
        self.p = w / w.sum()
        self.p_subset, self.p_revisit, self.hard_k = p_subset, p_revisit, hard_k
        self.banks: Optional[List[np.ndarray]] = None
        for l, ix in zip(logs, indexes):
            if ix.ok:
                log(f"  {l.name}: pose ground truth, {ix.summary()}")
            else:
                log(f"  {l.name}: NO pose ground truth -> synthetic positive pairs only (noise, "
                    f"small turns, beam windows), no hard negatives")

    @staticmethod
    def layout(B: int):
        """(P pairs, H hard negatives) for a batch of B bitmaps: 3/8 of B pairs."""
        P = max(1, int(round(B * 3 / 8)))
        return P, B - 2 * P

    def _positive(self, rng, k, i):
        lg, ix = self.logs[k], self.indexes[k]
        a = spec_of(lg, i)
        if self.p_moved > 0 and rng.random() < self.p_moved:
            # a viewpoint up to 1.5 m away (uniform over the disc) turned by up to 45 deg: the
            # revisits the model misses most are the offset and turned ones
            rad, phi = MOVED_M * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
            p = moved(a, rad * math.cos(phi), rad * math.sin(phi),
                      math.radians(rng.uniform(-HEADING_DEG, HEADING_DEG)))
            return a, noisy(p, rng, float(rng.uniform(0, 0.03))), i, "moved"
        if rng.random() < self.p_subset:
            q = noisy(window(a, rng, *SUBSET_FRAC, log_uniform=True), rng, float(rng.uniform(0, 0.1)))
            p = a.rotated(float(rng.uniform(-math.pi / 6, math.pi / 6))) if rng.random() < 0.5 else a
            return q, p, i, "subset"
        if ix.ok:
            rv = ix.revisits(i)
            cand = rv if (rv.size and rng.random() < self.p_revisit) else ix.near(i)
            if cand.size == 0:
                cand = rv
            if cand.size:
                j = int(rng.choice(cand))
                if rng.random() < 0.15:
                    a = window(a, rng, 0.15, 1.0)
                return a, spec_of(lg, j), j, "revisit" if cand is rv else "near"
        # no pose ground truth (or no neighbour): the same scan, noised and turned a little
        p = noisy(a.rotated(float(rng.uniform(-math.pi / 18, math.pi / 18))), rng, float(rng.uniform(0, 0.05)))
        if rng.random() < 0.3:
            p = window(p, rng, 0.5, 1.0)
        return a, p, i, "synthetic"

    def _injection(self, rng, k, i):
        """(window of scan i of log k, log kb, scan j, scan j with the window injected)."""
        from . import partial
        a = self.logs[k]
        first, last = partial.random_window(rng, a)
        kb = int(rng.choice(len(self.logs), p=self.p))
        b = self.logs[kb]
        j = int(rng.integers(len(b)))
        max_rot, sigma = partial.NOISED["noised"] if rng.random() < 0.5 else partial.NOISED["identical"]
        rot = max_rot * (2.0 * rng.random() - 1.0)
        inj = partial.inject(b.ranges[j], b.angle_min, b.angle_increment, b.range_max,
                             a.ranges[i], a.angle_min, a.angle_increment, a.range_max, first, last, rot, sigma, rng)
        q = ScanSpec(a.ranges[i], a.angle_min, a.angle_increment, a.range_max, first, last)
        return q, kb, j, ScanSpec(inj, b.angle_min, b.angle_increment, b.range_max)

    def sample(self, rng, B: int):
        """specs [B], and per item: log id, scan index, partner (batch index of its positive,
        -1 for hard negatives), kind counts."""
        P, H = self.layout(B)
        specs, logk, scan, partner = [None] * B, np.zeros(B, np.int64), np.zeros(B, np.int64), np.full(B, -1)
        kinds = {}
        anchors = []
        for t in range(P):
            k = int(rng.choice(len(self.logs), p=self.p))
            i = int(rng.integers(len(self.logs[k])))
            aug = draw_aug(rng)
            if self.p_inject > 0 and rng.random() < self.p_inject:
                q, kb, j, p = self._injection(rng, k, i)
                kind, pk, forced = "inject", kb, (kb, j)
            else:
                q, p, j, kind = self._positive(rng, k, i)
                pk, forced = k, None
            q, p = apply_aug(q, *aug), apply_aug(p, *aug)
            specs[2 * t], specs[2 * t + 1] = q, p
            logk[2 * t], logk[2 * t + 1] = k, pk
            scan[2 * t], scan[2 * t + 1] = i, j
            partner[2 * t], partner[2 * t + 1] = 2 * t + 1, 2 * t
            kinds[kind] = kinds.get(kind, 0) + 1
            anchors.append((k, i, aug, forced))
        # injection pairs' negatives (the scan without the window) come first: they are the point
        anchors.sort(key=lambda a: a[3] is None)
        for h in range(H):
            k, i, aug, forced = anchors[h % P]
            if forced is not None:
                k, j = forced
                specs[2 * P + h] = apply_aug(spec_of(self.logs[k], j), *aug)
                logk[2 * P + h], scan[2 * P + h] = k, j
                kinds["inject_negative"] = kinds.get("inject_negative", 0) + 1
                continue
            ix = self.indexes[k]
            bank = self.banks[k] if self.banks is not None else None
            j = hard_negative(rng, ix, i, bank, self.hard_k)
            if j is None:       # no poses: another random scan of the log (masked by index gap)
                j = int(rng.integers(len(self.logs[k])))
                kinds["random_negative"] = kinds.get("random_negative", 0) + 1
            else:
                kinds["hard_negative" if bank is not None else "far_negative"] = \
                    kinds.get("hard_negative" if bank is not None else "far_negative", 0) + 1
            # in the anchor's rotation / mirror: it must look like the anchor to be hard
            s = apply_aug(spec_of(self.logs[k], j), *aug)
            if rng.random() < 0.15:
                s = window(s, rng, 0.15, 1.0)
            specs[2 * P + h] = s
            logk[2 * P + h], scan[2 * P + h] = k, j
        return specs, logk, scan, partner, kinds

    def negative_mask(self, logk, scan, partner) -> np.ndarray:
        """bool [B, B]: True where column c may serve as a negative for row r."""
        B = len(logk)
        ok = np.ones((B, B), bool)
        np.fill_diagonal(ok, False)
        same = logk[:, None] == logk[None, :]
        for k in np.unique(logk):
            rows = np.flatnonzero(logk == k)
            ix = self.indexes[int(k)]
            s = scan[rows]
            if ix.ok:
                xy = ix.xy[s]
                close = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1]) < MASK_M
            else:
                close = np.abs(s[:, None] - s[None, :]) <= 150
            sub = ok[np.ix_(rows, rows)]
            sub &= ~close
            ok[np.ix_(rows, rows)] = sub
        ok &= ~(same & (scan[:, None] == scan[None, :]))
        return ok

