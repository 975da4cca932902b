"""Writing the model bundle (``docs/model-bundle.md`` section 2).

``encoder.onnx`` is built directly with ``onnx.helper`` from the PyTorch state dict
(Conv / Relu / Flatten / Gemm, and for a mean on a sphere ReduceL2 / Max / Div / Mul; opset 17) instead of ``torch.onnx.export``: the graph is tiny,
this needs no exporter back end (torch >= 2.9 defaults to the dynamo exporter, which needs
onnxscript) and the result is byte-for-byte deterministic for given weights.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
import torch

from .vae import LATENT, Encoder

OPSET = 17


def encoder_onnx(enc: Encoder) -> onnx.ModelProto:
    sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in enc.state_dict().items()}
    inits, nodes = [], []

    def init(name, arr):
        inits.append(numpy_helper.from_array(np.ascontiguousarray(arr), name))
        return name

    x = "bitmap"
    convs = [("c1", 4, 0), ("c2", 2, 1), ("c3", 2, 1), ("c4", 2, 1)]
    for name, stride, pad in convs:
        w = init(f"{name}.weight", sd[f"{name}.weight"])
        b = init(f"{name}.bias", sd[f"{name}.bias"])
        nodes.append(helper.make_node("Conv", [x, w, b], [f"{name}_out"], name=name,
                                      kernel_shape=[4, 4], strides=[stride, stride],
                                      pads=[pad, pad, pad, pad]))
        nodes.append(helper.make_node("Relu", [f"{name}_out"], [f"{name}_relu"], name=f"{name}_relu"))
        x = f"{name}_relu"
    nodes.append(helper.make_node("Flatten", [x], ["flat"], name="flatten", axis=1))
    w = init("f1.weight", sd["f1.weight"])
    b = init("f1.bias", sd["f1.bias"])
    nodes.append(helper.make_node("Gemm", ["flat", w, b], ["f1_out"], name="f1", transB=1))
    nodes.append(helper.make_node("Relu", ["f1_out"], ["f1_relu"], name="f1_relu"))
    # mean head = the first LATENT rows of the last layer
    w = init("mean.weight", sd["f2.weight"][:LATENT])
    b = init("mean.bias", sd["f2.bias"][:LATENT])
    sphere = float(sd.get("sphere", 0.0))
    if sphere > 0:
        # the mean on the sphere of radius ``sphere`` (``Encoder.forward``: F.normalize, eps 1e-6)
        nodes.append(helper.make_node("Gemm", ["f1_relu", w, b], ["mean_raw"], name="mean", transB=1))
        nodes.append(helper.make_node("ReduceL2", ["mean_raw"], ["mean_norm"], name="norm", axes=[1], keepdims=1))
        eps = init("norm_eps", np.array(1e-6, np.float32))
        nodes.append(helper.make_node("Max", ["mean_norm", eps], ["mean_den"], name="norm_floor"))
        nodes.append(helper.make_node("Div", ["mean_raw", "mean_den"], ["mean_unit"], name="normalize"))
        r = init("sphere", np.array(sphere, np.float32))
        nodes.append(helper.make_node("Mul", ["mean_unit", r], ["embedding"], name="radius"))
    else:
        nodes.append(helper.make_node("Gemm", ["f1_relu", w, b], ["embedding"], name="mean", transB=1))
    graph = helper.make_graph(
        nodes, "laser2vec_encoder",
        [helper.make_tensor_value_info("bitmap", TensorProto.FLOAT, ["N", 1, 256, 256])],
        [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["N", LATENT])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="laser2vec-training")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def write_encoder(enc: Encoder, path) -> None:
    onnx.save(encoder_onnx(enc), str(path))


def ort_session(path, threads: int = 1):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class OnnxEncoder:
    """A bundle's encoder.onnx behind ``vae.VAE.embed`` (what the evaluation calls), for a
    bundle whose VAE state dict is not at hand: these are the embeddings the extension
    computes.  No decoder, so no reconstruction metrics."""

    def __init__(self, path, threads: int = 1):
        self.sess = ort_session(path, threads)

    def embed(self, x) -> torch.Tensor:
        x = x.numpy() if isinstance(x, torch.Tensor) else x
        x = np.ascontiguousarray(x, dtype=np.float32)
        return torch.from_numpy(self.sess.run(["embedding"], {"bitmap": x})[0])


def check_onnx_matches_torch(path, enc: Encoder, bitmaps: np.ndarray, tol: float = 1e-5) -> float:
    """Max |ONNX - PyTorch| on the given [N,1,256,256] float32 bitmaps; raises if > tol."""
    sess = ort_session(path)
    got = sess.run(["embedding"], {"bitmap": bitmaps.astype(np.float32)})[0]
    with torch.no_grad():
        want = enc(torch.from_numpy(bitmaps.astype(np.float32)))[0].numpy()
    err = float(np.abs(got - want).max())
    if not err <= tol:
        raise AssertionError(f"ONNX != PyTorch: max abs diff {err} > {tol}")
    return err


def latency_ms(path, repeats: int = 200) -> dict:
    """Per-scan latency of the encoder with onnxruntime on 1 intra-op thread (batch 1)."""
    import time
    sess = ort_session(path, threads=1)
    x = np.zeros((1, 1, 256, 256), dtype=np.float32)
    rng = np.random.default_rng(0)
    x[0, 0][rng.random((256, 256)) < 0.01] = 1.0
    for _ in range(20):
        sess.run(["embedding"], {"bitmap": x})
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(["embedding"], {"bitmap": x})
        ts.append((time.perf_counter() - t) * 1e3)
    ts = np.array(ts)
    return {"median_ms": float(np.median(ts)), "p90_ms": float(np.percentile(ts, 90)),
            "threads": 1, "batch": 1, "repeats": repeats}


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_id(enc_sha: str, sim_sha: str) -> str:
    return hashlib.sha256((enc_sha + sim_sha).encode()).hexdigest()[:16]


def f32(x) -> float:
    return float(str(np.float32(x)))


def write_json(obj, path, compact=False):
    with open(path, "w") as fh:
        if compact:
            json.dump(obj, fh, separators=(",", ":"))
        else:
            json.dump(obj, fh, indent=1)
        fh.write("\n")


def verify_bundle(out) -> dict:
    """Check manifest sha256s and model_id against the files; returns the manifest."""
    out = Path(out)
    man = json.loads((out / "manifest.json").read_text())
    for key, f in man["files"].items():
        got = sha256_file(out / f["path"])
        if got != f["sha256"]:
            raise AssertionError(f"{key}: sha256 {got} != manifest {f['sha256']}")
    want = model_id(man["files"]["encoder"]["sha256"], man["files"]["similarity"]["sha256"])
    if man["model_id"] != want:
        raise AssertionError(f"model_id {man['model_id']} != {want}")
    return man
