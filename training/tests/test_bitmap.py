import hashlib
import math

import numpy as np
import pytest

from l2v_training import bitmap as bmp


def occupied(bm):
    return [tuple(int(v) for v in rc) for rc in np.argwhere(bm)]


def test_constants():
    assert bmp.PIXEL_M == 0.078125 and bmp.SIZE == 256 and bmp.RANGE_M == 10.0


def test_one_metre_straight_ahead():
    # x = 1, y = 0: row = floor((10-1)/0.078125) = floor(115.2) = 115, col = floor(10/0.078125) = 128
    bm = bmp.rasterize([1.0], 0.0, 0.01, 80.0)
    assert bm.dtype == np.uint8 and bm.shape == (256, 256)
    assert occupied(bm) == [(115, 128)]


def test_one_metre_left_and_right():
    # a = +pi/2: y = 1 -> col = floor(9/0.078125) = 115; x = cos(pi/2) = 6e-17 -> row 128
    assert occupied(bmp.rasterize([1.0], math.pi / 2, 0.0, 80.0)) == [(128, 115)]
    # a = -pi/2: y = -1 -> col = floor(11/0.078125) = floor(140.8) = 140
    assert occupied(bmp.rasterize([1.0], -math.pi / 2, 0.0, 80.0)) == [(128, 140)]


def test_angle_is_min_plus_index_times_increment():
    # beam 1 of angle_min=-pi/2, inc=pi/2: a = -pi/2 + 1.0*(pi/2) = 0 (forward); beams 0, 2
    # have r = 0 (no return)
    bm = bmp.rasterize([0.0, 2.0, 0.0], -math.pi / 2, math.pi / 2, 80.0)
    a = -math.pi / 2 + 1.0 * (math.pi / 2)
    x, y = 2.0 * math.cos(a), 2.0 * math.sin(a)
    assert occupied(bm) == [(math.floor((10 - x) / 0.078125), math.floor((10 - y) / 0.078125))]
    assert occupied(bm) == [(102, 128)]


@pytest.mark.parametrize("r", [0.0, -1.0, float("nan"), float("inf"), -float("inf"), 30.0, 31.0])
def test_no_return_rules(r):
    # r must be finite, > 0 and < range_max (30 here)
    assert not bmp.rasterize([r], 0.0, 0.1, 30.0).any()


def test_below_range_max_is_a_return():
    assert occupied(bmp.rasterize([4.99], 0.0, 0.1, 5.0)) == [(math.floor((10 - 4.99) / 0.078125), 128)]
    assert not bmp.rasterize([5.0], 0.0, 0.1, 5.0).any()


def test_edges_of_the_image():
    # x = 10 exactly -> row 0 (inside); behind at 10 m -> row 256 (outside)
    assert occupied(bmp.rasterize([10.0], 0.0, 0.1, 80.0)) == [(0, 128)]
    assert not bmp.rasterize([10.0], math.pi, 0.1, 80.0).any()
    # beyond 10 m ahead -> row < 0
    assert not bmp.rasterize([10.01], 0.0, 0.1, 80.0).any()
    # corner: 45 deg, 14.1 m -> x = y = 9.97 -> row = col = 0
    assert occupied(bmp.rasterize([14.1], math.pi / 4, 0.1, 80.0)) == [(0, 0)]


def test_ranges_are_rounded_to_float32_first():
    # 1.015625 is exact; +1e-12 in float64 would give row 114, float32 rounding gives 115
    r64 = 1.015625 + 1e-12
    assert math.floor((10 - r64) / 0.078125) == 114
    assert occupied(bmp.rasterize(np.array([r64]), 0.0, 0.1, 80.0)) == [(115, 128)]


def test_window_keeps_angles_and_is_inclusive():
    n = 5
    inc = math.pi / 4
    r = [1.0] * n          # beams at -90, -45, 0, 45, 90 deg
    full = bmp.rasterize(r, -math.pi / 2, inc, 80.0)
    assert len(occupied(full)) == 5
    w = bmp.rasterize(r, -math.pi / 2, inc, 80.0, first=2, last=2)
    assert occupied(w) == [(115, 128)]            # beam 2 is straight ahead
    w = bmp.rasterize(r, -math.pi / 2, inc, 80.0, first=3, last=4)
    assert len(occupied(w)) == 2
    assert np.array_equal(bmp.rasterize(r, -math.pi / 2, inc, 80.0, 0, n - 1), full)
    for bad in [(-1, 2), (3, 2), (0, 5)]:
        with pytest.raises(ValueError):
            bmp.rasterize(r, -math.pi / 2, inc, 80.0, *bad)


def test_matches_scalar_reference_on_random_scans():
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(10, 400))
        r = (rng.random(n) * 15).astype(np.float32)
        r[rng.random(n) < 0.1] = 81.91
        am, inc = float(rng.uniform(-4, 4)), float(rng.uniform(0.001, 0.03))
        want = np.zeros((256, 256), np.uint8)
        for i in range(n):
            rr = float(r[i])
            if not (math.isfinite(rr) and rr > 0 and rr < 81.0):
                continue
            a = am + float(i) * inc
            row = math.floor((10.0 - rr * math.cos(a)) / 0.078125)
            col = math.floor((10.0 - rr * math.sin(a)) / 0.078125)
            if 0 <= row < 256 and 0 <= col < 256:
                want[row, col] = 1
        assert np.array_equal(bmp.rasterize(r, am, inc, 81.0), want)


def test_sha256_of_row_major_bytes():
    bm = np.zeros((256, 256), np.uint8)
    assert bmp.bitmap_sha256(bm) == hashlib.sha256(bytes(65536)).hexdigest()
    bm[115, 128] = 1
    b = bytearray(65536)
    b[115 * 256 + 128] = 1
    assert bmp.bitmap_sha256(bm) == hashlib.sha256(bytes(b)).hexdigest()
