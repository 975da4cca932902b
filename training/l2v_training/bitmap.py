"""The bitmap of ``docs/model-bundle.md`` section 1 (format ``l2v-bitmap/1``).

``rasterize`` is the reference implementation that the Rust extension must match bit for
bit: every operation is IEEE float64, ``cos``/``sin`` are ``math.cos``/``math.sin`` (glibc),
evaluated per beam on ``a = angle_min + float(i) * angle_increment`` (multiply, then add),
and everything else (x, y, row, col, floor, masks) is vectorised with numpy float64, whose
elementwise ``*``, ``-``, ``/`` and ``floor`` are correctly rounded IEEE operations too.
"""
from __future__ import annotations

import hashlib
import math
from typing import Optional, Sequence

import numpy as np

SIZE = 256
RANGE_M = 10.0
PIXEL_M = 2.0 * RANGE_M / SIZE  # 0.078125, exact in binary
FORMAT = "l2v-bitmap/1"

_TRIG_CACHE: dict = {}
_TRIG_CACHE_MAX = 4096


def beam_trig(angle_min: float, angle_increment: float, n: int):
    """(cos, sin) float64 arrays of the n beam angles, computed with math.cos/math.sin on
    ``angle_min + i * angle_increment``; cached per (angle_min, angle_increment, n)."""
    key = (float(angle_min), float(angle_increment), int(n))
    hit = _TRIG_CACHE.get(key)
    if hit is not None:
        return hit
    am, inc = key[0], key[1]
    angles = [am + float(i) * inc for i in range(n)]
    c = np.array([math.cos(a) for a in angles], dtype=np.float64)
    s = np.array([math.sin(a) for a in angles], dtype=np.float64)
    if len(_TRIG_CACHE) >= _TRIG_CACHE_MAX:
        _TRIG_CACHE.clear()
    _TRIG_CACHE[key] = (c, s)
    return c, s


def pixels(ranges, angle_min: float, angle_increment: float, range_max: float,
           first: Optional[int] = None, last: Optional[int] = None):
    """(rows, cols) int arrays of the occupied pixels (with repeats), per the contract."""
    r = np.asarray(ranges, dtype=np.float32).astype(np.float64)
    if r.ndim != 1:
        raise ValueError("ranges must be 1-D")
    n = r.shape[0]
    first = 0 if first is None else int(first)
    last = n - 1 if last is None else int(last)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if not (0 <= first <= last < n):
        raise ValueError(f"bad window {first}..={last} for {n} beams")
    c, s = beam_trig(angle_min, angle_increment, n)
    rr = r[first:last + 1]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(rr) & (rr > 0.0) & (rr < float(range_max))
    rr = rr[ok]
    x = rr * c[first:last + 1][ok]
    y = rr * s[first:last + 1][ok]
    row = np.floor((RANGE_M - x) / PIXEL_M)
    col = np.floor((RANGE_M - y) / PIXEL_M)
    inside = (row >= 0) & (row < SIZE) & (col >= 0) & (col < SIZE)
    return row[inside].astype(np.int64), col[inside].astype(np.int64)


def rasterize(ranges: Sequence[float], angle_min: float, angle_increment: float,
              range_max: float, first: Optional[int] = None,
              last: Optional[int] = None) -> np.ndarray:
    """The contract bitmap: uint8 [256, 256], row-major, 1 = a laser return.

    ``ranges`` is converted to float32 first (the contract's input type), then to float64.
    ``first``/``last`` select the inclusive beam window (indices into the full scan)."""
    rows, cols = pixels(ranges, angle_min, angle_increment, range_max, first, last)
    bm = np.zeros((SIZE, SIZE), dtype=np.uint8)
    bm[rows, cols] = 1
    return bm


def rasterize_scan(scan, first=None, last=None) -> np.ndarray:
    """``rasterize`` for a :class:`l2v_training.data.Scan`."""
    return rasterize(scan.ranges, scan.angle_min, scan.angle_increment, scan.range_max,
                     first, last)


def bitmap_sha256(bm: np.ndarray) -> str:
    """sha256 (hex) of the 65536 row-major uint8 bytes."""
    bm = np.ascontiguousarray(bm, dtype=np.uint8)
    if bm.shape != (SIZE, SIZE):
        raise ValueError("bitmap must be 256x256")
    return hashlib.sha256(bm.tobytes()).hexdigest()


def rasterize_into(out: np.ndarray, ranges, angle_min, angle_increment, range_max,
                   first=None, last=None) -> None:
    """Rasterize into a preallocated float32 [256, 256] array (zeroed here)."""
    rows, cols = pixels(ranges, angle_min, angle_increment, range_max, first, last)
    out[...] = 0.0
    out[rows, cols] = 1.0
