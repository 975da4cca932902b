import gzip
import json
import math
import subprocess
import sys

import numpy as np

from conftest import REPO
from l2v_training import bitmap as bmp
from l2v_training import data as datamod


def first_flaser(path):
    with gzip.open(path, "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                return line.split()


def test_carmen_intel(data_dir):
    p = data_dir / "carmen-corrected" / "intel-corrected.log.gz"
    lg = datamod.read_log(p)
    assert lg.name == "carmen/intel" and lg.building == "intel"
    assert len(lg) == 910 and lg.n_beams == 180
    assert lg.angle_min == -math.pi / 2 and lg.angle_increment == math.pi / 180
    assert lg.range_max == 81.73       # sensor maximum 81.83 -> readings >= 81.73 are no return
    assert lg.ranges.dtype == np.float32
    t = first_flaser(p)
    n = int(t[1])
    want = np.array([float(v) for v in t[2:2 + n]]).astype(np.float32)
    assert np.array_equal(lg.ranges[0], want)
    assert lg.poses[0].tolist() == [float(v) for v in t[2 + n:5 + n]]
    assert lg.time_valid and lg.times[0] == float(t[8 + n])
    s = lg.scan(0)
    assert s.building == "intel" and s.index == 0 and s.pose == tuple(lg.poses[0])


def test_carmen_beam_conventions(data_dir):
    for name, n, inc in [("freiburg-079", 360, math.pi / 360), ("csail", 361, math.pi / 360),
                         ("orebro", 181, math.pi / 180)]:
        lg = datamod.read_log(data_dir / "carmen-corrected" / f"{name}-corrected.log.gz", limit=5)
        assert lg.n_beams == n and lg.angle_increment == inc and len(lg) == 5


def test_fullrate_intel_matches_carmen_keyframe(data_dir):
    fr = datamod.read_log(data_dir / "fullrate" / "intel.scans.txt.gz", limit=400)
    assert fr.name == "fullrate/intel" and fr.building == "intel"
    assert fr.n_beams == 180 and fr.angle_increment == math.pi / 179
    kf = np.loadtxt(data_dir / "fullrate" / "intel.ple_corrected_keyframes.txt", comments="#")
    k0 = int(kf[0, 0])
    cm = datamod.read_log(data_dir / "carmen-corrected" / "intel-corrected.log.gz", limit=1)
    assert np.array_equal(fr.ranges[k0], cm.ranges[0])           # exact range match
    assert np.allclose(fr.poses[k0], cm.poses[0], atol=1e-4)     # derived = corrected pose
    assert fr.time_valid and abs(fr.times[k0] - cm.times[0]) < 1e-6


def test_fullrate_csail_has_no_clock(data_dir):
    fr = datamod.read_log(data_dir / "fullrate" / "mit_csail.scans.txt.gz", limit=10)
    assert fr.n_beams == 361 and not fr.time_valid
    assert fr.separated(np.array([0]), np.array([200]))[0]
    assert not fr.separated(np.array([0]), np.array([100]))[0]


def test_bitmaps_subcommand(data_dir, tmp_path):
    log = data_dir / "carmen-corrected" / "orebro-corrected.log.gz"
    out = tmp_path / "b.jsonl"
    subprocess.run([sys.executable, "-m", "training", "bitmaps", "--log", str(log), "--limit", "3",
                    "--out", str(out)], cwd=REPO, check=True)
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    assert [l["index"] for l in lines] == [0, 1, 2]
    lg = datamod.read_log(log, limit=3)
    for l in lines:
        r = np.array(l["ranges"], dtype=np.float64).astype(np.float32)
        assert np.array_equal(r, lg.ranges[l["index"]])
        bm = bmp.rasterize(r, l["angle_min"], l["angle_increment"], l["range_max"])
        assert l["sha256"] == bmp.bitmap_sha256(bm)
    subprocess.run([sys.executable, "-m", "training", "bitmaps", "--log", str(log), "--limit", "1",
                    "--window", "10", "50", "--out", str(out)], cwd=REPO, check=True)
    l = json.loads(out.read_text())
    bm = bmp.rasterize(lg.ranges[0], lg.angle_min, lg.angle_increment, lg.range_max, 10, 50)
    assert (l["first_beam"], l["last_beam"]) == (10, 50) and l["sha256"] == bmp.bitmap_sha256(bm)
