"""Derives a second, distinct model bundle from models/ for the side-by-side model tests
(tests/regress/sql/10_models.sql, tests/upgrade): the encoder's mean head and the
similarity MLP's weights get deterministic multiplicative noise, so embeddings and scores
differ from the built-in model's while staying sane. The manifest gets the new sha256s and
model_id (training/l2v_training/export.py's rule), so the extension loads it like any
trained bundle. Usage: python3 tests/models/derive_bundle.py SRC_BUNDLE OUT_DIR [SEED]
"""
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main(src, out, seed=7):
    src, out = Path(src), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    enc = onnx.load(str(src / "encoder.onnx"))
    for init in enc.graph.initializer:
        if init.name.startswith("mean."):
            w = numpy_helper.to_array(init).astype(np.float32)
            w = (w * (1 + 0.3 * rng.standard_normal(w.shape))).astype(np.float32)
            init.CopyFrom(numpy_helper.from_array(w, init.name))
    onnx.save(enc, str(out / "encoder.onnx"))
    sim = json.loads((src / "similarity.json").read_text())

    def perturb(v):
        if isinstance(v, list):
            return [perturb(x) for x in v]
        if isinstance(v, float):
            return float(np.float32(v * (1 + 0.3 * rng.standard_normal())))
        return v

    for layer in sim["layers"]:
        for key in ("weight", "bias"):
            if key in layer:
                layer[key] = perturb(layer[key])
    (out / "similarity.json").write_text(json.dumps(sim))
    man = json.loads((src / "manifest.json").read_text())
    man["files"]["encoder"]["sha256"] = sha256(out / "encoder.onnx")
    man["files"]["similarity"]["sha256"] = sha256(out / "similarity.json")
    man["files"].pop("reference", None)  # no PyTorch reference outputs for a derived bundle
    enc_sha, sim_sha = man["files"]["encoder"]["sha256"], man["files"]["similarity"]["sha256"]
    man["model_id"] = hashlib.sha256((enc_sha + sim_sha).encode()).hexdigest()[:16]
    man["derived_from"] = {"model_id": json.loads((src / "manifest.json").read_text())["model_id"],
                           "by": "tests/models/derive_bundle.py", "seed": seed}
    (out / "manifest.json").write_text(json.dumps(man, indent=1) + "\n")
    print(man["model_id"])


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 7)
