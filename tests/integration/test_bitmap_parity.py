"""The Rust rasterizer (the extension's, via `l2v bitmaps`) and the training rasterizer
(`python3 -m training bitmaps`) give identical bitmaps on real scans: same reader
conventions (docs/model-bundle.md §3), same bits (§1)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("L2V_DATA_DIR", ROOT.parent / "shared" / "data"))
L2V = Path(os.environ.get("L2V_BIN", ROOT / "target" / "release" / "l2v"))

LOGS = [
    ("carmen-corrected/intel-corrected.log.gz", 300, None),           # 180 beams
    ("carmen-corrected/freiburg-079-corrected.log.gz", 300, None),    # 360 beams
    ("carmen-corrected/csail-corrected.log.gz", 200, None),           # 361 beams
    ("carmen-corrected/aces-corrected.log.gz", 200, None),            # 50 m sensor
    ("carmen-corrected/freiburg-campus-corrected.log.gz", 200, None),  # outdoor
    ("fullrate/mit_csail.scans.txt.gz", 200, None),                   # full-rate format
    ("carmen-corrected/intel-corrected.log.gz", 100, (30, 120)),      # partial scans
    ("fullrate/fr079.scans.txt.gz", 100, (0, 90)),
]


def _lines(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return [json.loads(l) for l in out.splitlines() if l.strip()]


@pytest.mark.parametrize("rel,limit,window", LOGS, ids=[f"{r}{'-w' if w else ''}" for r, _, w in LOGS])
def test_rust_and_training_bitmaps_are_identical(rel, limit, window):
    log = DATA / rel
    if not log.exists():
        pytest.skip(f"shared data not found at {log} (set L2V_DATA_DIR)")
    assert L2V.exists(), f"{L2V} missing: build it with cargo build --release -p l2v-cli"
    extra = ["--window", str(window[0]), str(window[1])] if window else []
    rust = _lines([str(L2V), "bitmaps", "--log", str(log), "--limit", str(limit)] + extra)
    py = _lines([sys.executable, "-m", "training", "bitmaps", "--log", str(log), "--limit", str(limit)] + extra)
    assert len(rust) == len(py) == limit
    differ = [r["index"] for r, p in zip(rust, py) if r["sha256"] != p["sha256"] or r["index"] != p["index"]]
    assert not differ, f"{len(differ)} of {limit} bitmaps differ, first at scan {differ[:5]}"
    assert sum(r["pixels"] for r in rust) > 10 * limit, "bitmaps are not empty"
