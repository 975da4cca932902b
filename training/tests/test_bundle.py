"""Self-consistency of a bundle (the shipped models/ and a freshly trained smoke bundle)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO
from l2v_training import bitmap as bmp
from l2v_training import export as ex
from l2v_training import similarity as simmod


def check_bundle(d: Path, max_parity_tolerance: float = float("inf")):
    man = ex.verify_bundle(d)                       # sha256s + model_id
    assert man["format_version"] == 1 and man["embedding_dim"] == 32
    assert man["bitmap"] == {"format": "l2v-bitmap/1", "size": 256, "range_m": 10.0, "pixel_m": 0.078125}
    assert man["epsilon"] > 0
    for k in ("command", "data", "split", "epochs", "seconds", "seed", "torch"):
        assert k in man["training"]
    ref = json.loads((d / "reference.json").read_text())
    bms = []
    for s in ref["scans"]:
        r = np.array(s["ranges"], dtype=np.float64).astype(np.float32)
        bm = bmp.rasterize(r, s["angle_min"], s["angle_increment"], s["range_max"],
                           s["first_beam"], s["last_beam"])
        assert bmp.bitmap_sha256(bm) == s["bitmap_sha256"]
        bms.append(bm)
    assert any(s["last_beam"] - s["first_beam"] + 1 < len(s["ranges"]) for s in ref["scans"])
    sess = ex.ort_session(d / "encoder.onnx")
    assert [i.name for i in sess.get_inputs()] == ["bitmap"]
    assert [o.name for o in sess.get_outputs()] == ["embedding"]
    x = np.stack(bms)[:, None].astype(np.float32)
    got = sess.run(["embedding"], {"bitmap": x})[0]
    want = np.array([s["embedding"] for s in ref["scans"]], dtype=np.float32)
    assert got.shape == (len(bms), 32)
    assert np.abs(got - want).max() <= 1e-5
    sim = json.loads((d / "similarity.json").read_text())
    assert sim["format"] == "l2v-similarity-mlp/1" and len(sim["layers"]) == 3
    assert np.array(sim["layers"][0]["weight"]).shape[1] == 64
    # the recorded scores are PyTorch's float32 forward of the same weights, numpy sums in
    # another order: the two agree within twice the certified float32 error of the network
    # (a fixed 1e-5 was below it on smoke models: up to 1.3e-5 was seen). The bound is a worst
    # case: ~2e-4 on the shipped network, up to a few 1e-2 on smoke models' large activations.
    a = want[[p["a"] for p in ref["pairs"]]]
    b = want[[p["b"] for p in ref["pairs"]]]
    recorded = np.array([p["similarity"] for p in ref["pairs"]])
    s = simmod.numpy_forward(sim, a, b).astype(np.float64)
    tol = 2 * simmod.forward_error_bound(sim, a, b)
    assert np.all(np.abs(s - recorded) <= tol), (s, recorded, tol)
    assert tol.max() < max_parity_tolerance, tol.max()
    # the JSON numbers are the shortest decimal of float32 values (f64 parse -> f32 cast is
    # exact, and printing that float32 shortest gives the same number back)
    for layer in sim["layers"]:
        for v in layer["weight"][0] + layer["bias"]:
            assert float(str(np.float32(v))) == v
    return man


def test_shipped_bundle():
    d = REPO / "models"
    if not (d / "manifest.json").exists():
        pytest.skip("models/manifest.json not present (run training/train.sh)")
    man = check_bundle(d, max_parity_tolerance=1e-3)    # the shipped network's bound says something
    assert not man["training"]["smoke"]


def test_smoke_training_end_to_end(data_dir, tmp_path):
    out = tmp_path / "bundle"
    subprocess.run([sys.executable, "-m", "training", "train", "--smoke", "--out", str(out),
                    "--run-dir", str(tmp_path / "run")], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL)
    for f in ("encoder.onnx", "similarity.json", "reference.json", "manifest.json", "README.md",
              "reconstructions.png"):
        assert (out / f).exists(), f
    man = check_bundle(out)
    assert man["training"]["smoke"]
    assert man["training"]["command"].startswith("python3 -m training train --smoke")
    # the validation report of the bundle (onnxruntime + similarity.json) on the first scans of aces
    res = subprocess.run([sys.executable, "-m", "training", "evaluate", "--bundle", str(out), "--limit", "150",
                          "--queries", "20", "--json", str(tmp_path / "eval.json")], cwd=REPO, check=True,
                         capture_output=True, text=True).stdout
    assert "fullrate/aces" in res and "self-match rate" in res
    ev = json.loads((tmp_path / "eval.json").read_text())["fullrate/aces"]
    assert ev["laser2vec"]["database"] == 150 and 0.0 <= ev["laser2vec"]["self_match_rate"] <= 1.0
    # ... and loads from Rust, reproducing PyTorch within 1e-4
    got = _rust_check_bundle(out)
    assert got["scans"] == 8 and got["pairs"] == 10 and got["model_id"] == man["model_id"]
    assert got["max_embedding_error"] <= 1e-4 and got["max_similarity_error"] <= 1e-4


def _rust_check_bundle(bundle: Path) -> dict:
    """`l2v check-bundle`: the bundle loaded from Rust as the extension loads it (manifest
    sha256s, ONNX Runtime), reproducing the PyTorch outputs of its reference.json within 1e-4."""
    import os
    l2v = Path(os.environ.get("L2V_BIN", REPO / "target" / "release" / "l2v"))
    ort = os.environ.get("L2V_ONNXRUNTIME", str(REPO / ".ort" / "libonnxruntime.so.1.32.0"))
    if not l2v.exists() or not Path(ort).exists():
        pytest.skip(f"needs {l2v} and {ort} (scripts/setup.sh builds and fetches them)")
    out = subprocess.run([str(l2v), "check-bundle", str(bundle), "--onnxruntime", ort],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_shipped_bundle_loads_from_rust():
    got = _rust_check_bundle(REPO / "models")
    assert got["model_id"] == json.loads((REPO / "models" / "manifest.json").read_text())["model_id"]
