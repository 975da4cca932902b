"""A training run that survives sessions: a compact snapshot of a run directory that can be
committed to the repository, and its restore on a fresh machine.

    python3 -m training snapshot RUN_DIR DEST      # e.g. DEST = training/checkpoints/v4-long
    python3 -m training restore DEST NEW_RUN_DIR   # on the next machine
    python3 -m training train --resume NEW_RUN_DIR

Every session starts on a new machine and only what is committed survives, so a long run's
directory (``checkpoint.py``) has to travel in git.  The snapshot keeps what cannot be
recomputed and drops what can:

* kept exactly: ``args.json``, ``state.json`` (stages, sittings), the log (gzip), the VAE
  weights and metric head of ``vae_ckpt.pt`` (float32 bit for bit, byte planes + zlib), its
  counters (step, samples, the budget's elapsed seconds), numpy / torch RNG states,
  validation history and best step; ``vae_best.pt`` (the model-selection candidate, stored
  as the XOR of its float32 bits with the current weights: lossless, smaller while they are
  close); once the VAE stage is done ``vae.pt`` and the similarity arms ``sim_<arm>.pt``.
* reduced: Adam's two moments, 8 bits an element on a logarithmic scale per tensor
  (``log8``; relative error <= half a step of (log2 range) / 254 octaves for the second
  moment, / 126 for the signed first moment).  ``snapshot --check-steps N`` measures what
  that does to the next N steps against the exact state (docs in training/README.md).
* left out, recomputed by ``train --resume``: the hard-negative memory bank (refreshed when
  the VAE stage starts), the triple pools ``pools.pt`` (rebuilt from ``vae.pt`` with the same
  seeds), head embeddings.

``snapshot.json`` lists every file with its sha256 and size; ``restore`` checks them all and
stops with an error naming the file when one is missing or damaged.
"""
from __future__ import annotations

import copy
import gzip
import hashlib
import io
import json
import math
import time
import zlib
from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt

FORMAT = "l2v-run-snapshot/1"
SNAPSHOT_JSON = "snapshot.json"
# files of a run directory that a snapshot leaves out (and why), for the manifest
RECOMPUTED = {"pools.pt": "triple pools: rebuilt from vae.pt with the run's seeds",
              "embeddings.pt": "head embeddings: recomputed from the bundle's encoder",
              "nohup.out": "console copy of log.txt"}


class SnapshotError(Exception):
    """A snapshot (or the run directory being snapshotted) is missing a file or is damaged."""


# ---------------------------------------------------------------------------- tensor codecs

def _planes_zlib(a: np.ndarray) -> bytes:
    """float32 bytes regrouped by byte position (sign/exponent bytes together compress)."""
    b = np.ascontiguousarray(a, dtype=np.float32).view(np.uint8).reshape(-1, 4).T
    return zlib.compress(np.ascontiguousarray(b).tobytes(), 9)


def _unplanes(data: bytes, n: int) -> np.ndarray:
    b = np.frombuffer(zlib.decompress(data), np.uint8)
    if b.size != 4 * n:
        raise ValueError(f"{b.size} bytes for {n} float32 values")
    return np.ascontiguousarray(b.reshape(4, n).T).view(np.float32).reshape(-1)


def encode_exact(t: torch.Tensor, ref: torch.Tensor = None) -> dict:
    """Lossless float32 (``ref``: XOR with those bits first; a tensor close to ``ref`` shares
    its sign, exponent and leading mantissa bits, which become zero bytes)."""
    a = t.detach().cpu().contiguous().float().numpy().reshape(-1)
    enc = {"codec": "f32", "shape": list(t.shape)}
    if ref is not None and tuple(ref.shape) == tuple(t.shape):
        r = ref.detach().cpu().contiguous().float().numpy().reshape(-1)
        a = (a.view(np.uint32) ^ r.view(np.uint32)).view(np.float32)
        enc["codec"] = "f32-xor"
    enc["data"] = _planes_zlib(a)
    return enc


def encode_log8(t: torch.Tensor, signed: bool) -> dict:
    """8 bits an element: code 0 = 0, else log2|x| quantised uniformly over [lo, hi] of the
    tensor (``signed``: 7 bits of magnitude and the sign bit).  Non-zero values below the
    range's floor (hi - 64 octaves) get the floor when unsigned (an Adam second moment must not
    become 0: the step would be m / eps) and 0 when signed (a first moment: a smaller step)."""
    a = t.detach().cpu().float().numpy().reshape(-1).astype(np.float64)
    if not np.isfinite(a).all():
        raise ValueError("non-finite optimizer state")
    mag = np.abs(a)
    nz = mag > 0
    levels = 127 if signed else 255
    code = np.zeros(a.size, np.uint8)
    lo = hi = 0.0
    if nz.any():
        lg = np.log2(mag[nz])
        hi = float(lg.max())
        lo = max(float(lg.min()), hi - 64.0)
        span = max(hi - lo, 1e-12)
        q = np.rint((lg - lo) / span * (levels - 1)) + 1
        keep = lg >= lo - 0.5 * span / (levels - 1) if signed else np.ones(lg.size, bool)
        q = np.clip(q, 1, levels).astype(np.uint8)
        c = np.where(keep, q, 0).astype(np.uint8)
        if signed:
            c = np.where((a[nz] < 0) & (c > 0), c | 0x80, c).astype(np.uint8)
        code[nz] = c
    return {"codec": "log8s" if signed else "log8", "shape": list(t.shape), "lo": lo, "hi": hi,
            "data": zlib.compress(code.tobytes(), 9)}


def decode(enc: dict, ref: torch.Tensor = None) -> torch.Tensor:
    shape = tuple(enc["shape"])
    n = int(np.prod(shape)) if shape else 1
    c = enc["codec"]
    if c in ("f32", "f32-xor"):
        a = _unplanes(enc["data"], n)
        if c == "f32-xor":
            if ref is None or tuple(ref.shape) != shape:
                raise ValueError("f32-xor needs the reference tensor")
            r = ref.detach().cpu().contiguous().float().numpy().reshape(-1)
            a = (a.view(np.uint32) ^ r.view(np.uint32)).view(np.float32)
        return torch.from_numpy(a.copy()).reshape(shape)
    if c in ("log8", "log8s"):
        code = np.frombuffer(zlib.decompress(enc["data"]), np.uint8)
        if code.size != n:
            raise ValueError(f"{code.size} codes for {n} values")
        signed = c == "log8s"
        levels = 127 if signed else 255
        mag_code = (code & 0x7F) if signed else code
        span = enc["hi"] - enc["lo"]
        val = np.exp2(enc["lo"] + (mag_code.astype(np.float64) - 1) / max(levels - 1, 1) * span)
        val[mag_code == 0] = 0.0
        if signed:
            val[(code & 0x80) != 0] *= -1
        return torch.from_numpy(val.astype(np.float32)).reshape(shape)
    raise ValueError(f"unknown codec {c!r}")


def _encode_state_dict(sd, ref=None):
    return {k: encode_exact(v, None if ref is None else ref.get(k)) if torch.is_tensor(v) and v.is_floating_point()
            else v for k, v in sd.items()}


def _decode_state_dict(esd, ref=None):
    return {k: decode(v, None if ref is None else ref.get(k)) if isinstance(v, dict) and "codec" in v else v
            for k, v in esd.items()}


def _encode_opt(opt_sd):
    """Adam state: the moments in log8, the step counters and hyper-parameters as they are."""
    state = {}
    for pid, st in opt_sd["state"].items():
        state[pid] = {k: encode_log8(v, signed=(k == "exp_avg")) if k in ("exp_avg", "exp_avg_sq")
                      else v for k, v in st.items()}
    return {"state": state, "param_groups": opt_sd["param_groups"]}


def _decode_opt(eopt):
    return {"state": {pid: {k: decode(v) if isinstance(v, dict) and "codec" in v else v for k, v in st.items()}
                      for pid, st in eopt["state"].items()},
            "param_groups": eopt["param_groups"]}


# ---------------------------------------------------------------------------- files

def _torch_bytes(obj) -> bytes:
    bio = io.BytesIO()
    torch.save(obj, bio, pickle_protocol=4)     # protocol 2 would store bytes as latin-1 text (+50 %)
    return bio.getvalue()


def _load_torch_file(path):
    try:
        return ckpt.load_torch(path)
    except Exception as e:
        raise SnapshotError(f"{path}: cannot be read ({type(e).__name__}: {e})") from e


def snapshot(run_dir, dest, log=print) -> dict:
    """Writes the snapshot of ``run_dir`` into ``dest`` (created; files already there are
    replaced, so a run can be snapshotted into the same place session after session)."""
    run_dir, dest = Path(run_dir), Path(dest)
    for name in ("args.json", "state.json"):
        if not (run_dir / name).is_file():
            raise SnapshotError(f"{run_dir / name}: missing, {run_dir} is not a run directory")
    dest.mkdir(parents=True, exist_ok=True)
    state = ckpt.read_json(run_dir / "state.json")
    files, progress = {}, {}

    def put(name, data: bytes, what):
        ckpt.atomic_write_bytes(dest / name, data)
        files[name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data), "what": what}

    put("args.json", (run_dir / "args.json").read_bytes(), "the run's options (as checkpoint.py keeps them)")
    put("state.json", (run_dir / "state.json").read_bytes(), "stages done and the sittings")
    if (run_dir / "log.txt").is_file():
        put("log.txt.gz", gzip.compress((run_dir / "log.txt").read_bytes(), 9, mtime=0), "log.txt, gzip")
    vae_done = bool(state.get("stages", {}).get("vae", {}).get("done")) and (run_dir / "vae.pt").is_file()
    if vae_done:
        sd = _load_torch_file(run_dir / "vae.pt")
        put("vae.pt", _torch_bytes({"format": FORMAT, "vae": _encode_state_dict(sd)}),
            "the finished VAE, float32 exact")
        for p in sorted(run_dir.glob("sim_*.pt")) + ([run_dir / "similarity.pt"] if (run_dir / "similarity.pt").is_file() else []):
            put(p.name, p.read_bytes(), "similarity arm (as written by the run)")
        progress = {"vae": "done", "steps": state["stages"]["vae"]["info"].get("steps")}
    elif (run_dir / "vae_ckpt.pt").is_file():
        ck = _load_torch_file(run_dir / "vae_ckpt.pt")
        enc = {k: v for k, v in ck.items() if k not in ("model", "head", "opt")}
        enc["model"] = _encode_state_dict(ck["model"])
        enc["head"] = _encode_state_dict(ck["head"])
        enc["opt"] = _encode_opt(ck["opt"])
        enc["format"] = FORMAT
        put("vae_ckpt.pt", _torch_bytes(enc), "VAE stage in progress: weights, head, counters, RNG exact; "
                                              "Adam moments log8")
        if (run_dir / "vae_best.pt").is_file():
            best = _load_torch_file(run_dir / "vae_best.pt")
            put("vae_best.pt", _torch_bytes({"format": FORMAT, "vae": _encode_state_dict(best, ck["model"])}),
                "best validation VAE so far, float32 exact (XOR with vae_ckpt.pt's weights)")
        args = ckpt.read_json(run_dir / "args.json")
        progress = {"vae": "in progress", "step": ck["step"], "samples": ck["seen"],
                    "elapsed_s": ck["elapsed"], "budget_s": float(args.get("vae_minutes", 0)) * 60.0,
                    "clock": args.get("vae_clock", "wall"), "best": ck.get("best"),
                    "checkpoint_reason": ck.get("reason"), "checkpoint_saved_at": ck.get("saved_at")}
    else:
        progress = {"vae": "not started"}
    left_out = {p.name: RECOMPUTED.get(p.name, "not needed to resume")
                for p in sorted(run_dir.iterdir()) if p.is_file() and p.name not in files
                and p.name not in ("log.txt",) and not p.name.endswith(".tmp")}
    for p in sorted(dest.iterdir()):         # an earlier snapshot's files that this one has not
        if p.is_file() and p.name not in files and p.name != SNAPSHOT_JSON:
            p.unlink()
    man = {"format": FORMAT, "source": str(run_dir), "created": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
           "sittings": len(state.get("sittings", [])), "progress": progress, "files": files,
           "left_out": left_out, "bytes": int(sum(f["bytes"] for f in files.values()))}
    ckpt.write_json(man, dest / SNAPSHOT_JSON)
    log(f"snapshot of {run_dir} in {dest}: {len(files)} files, {man['bytes'] / 1e6:.2f} MB ({progress})")
    return man


def _checked(snap: Path, man, name) -> bytes:
    path = snap / name
    if not path.is_file():
        raise SnapshotError(f"{path}: missing (listed in {snap / SNAPSHOT_JSON})")
    data = path.read_bytes()
    want = man["files"][name]
    if len(data) != want["bytes"] or hashlib.sha256(data).hexdigest() != want["sha256"]:
        raise SnapshotError(f"{path}: damaged ({len(data)} bytes, sha256 {hashlib.sha256(data).hexdigest()[:16]}…; "
                            f"{snap / SNAPSHOT_JSON} says {want['bytes']} bytes, {want['sha256'][:16]}…)")
    return data


def _torch_from(snap, name, data):
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    except Exception as e:
        raise SnapshotError(f"{snap / name}: cannot be read ({type(e).__name__}: {e})") from e


def read_manifest(snap) -> dict:
    snap = Path(snap)
    path = snap / SNAPSHOT_JSON
    if not path.is_file():
        raise SnapshotError(f"{path}: missing, {snap} is not a run snapshot")
    try:
        man = json.loads(path.read_text())
    except ValueError as e:
        raise SnapshotError(f"{path}: damaged ({e})") from e
    if man.get("format") != FORMAT:
        raise SnapshotError(f"{path}: format {man.get('format')!r}, expected {FORMAT!r}")
    return man


def finished_vae(snap) -> dict:
    """The finished VAE's state dict held by the snapshot ``snap`` (checked against its
    ``snapshot.json``), for ``train --from SNAPSHOT``: a run whose VAE stage was done."""
    snap = Path(snap)
    man = read_manifest(snap)
    if "vae.pt" not in man["files"]:
        raise SnapshotError(f"{snap}: its VAE stage was not done ({man.get('progress')}): "
                            f"restore it and resume the run instead (python3 -m training restore)")
    data = _checked(snap, man, "vae.pt")
    try:
        return _vae_of(snap, data)
    except SnapshotError:
        raise
    except Exception as e:
        raise SnapshotError(f"{snap}: a checkpoint does not decode ({type(e).__name__}: {e})") from e


def _vae_of(snap, data: bytes) -> dict:
    """The VAE state dict of a snapshot's ``vae.pt`` (its bytes, already checked)."""
    return _decode_state_dict(_torch_from(snap, "vae.pt", data)["vae"])


def restore(snap, run_dir, log=print) -> dict:
    """Re-creates a run directory from a snapshot (checks every file first); then
    ``python3 -m training train --resume RUN_DIR`` continues the run."""
    snap, run_dir = Path(snap), Path(run_dir)
    man = read_manifest(snap)
    blobs = {name: _checked(snap, man, name) for name in man["files"]}      # every file, before writing
    if (run_dir / "state.json").exists():
        raise SnapshotError(f"{run_dir / 'state.json'}: {run_dir} already holds a run; restore into a new directory")
    try:
        args = json.loads(blobs["args.json"])
        state = json.loads(blobs["state.json"])
    except (KeyError, ValueError) as e:
        raise SnapshotError(f"{snap}: args.json / state.json unreadable ({e})") from e
    decoded = {}
    try:
        if "vae_ckpt.pt" in blobs:
            e = _torch_from(snap, "vae_ckpt.pt", blobs["vae_ckpt.pt"])
            ck = {k: v for k, v in e.items() if k not in ("model", "head", "opt", "format")}
            ck["model"] = _decode_state_dict(e["model"])
            ck["head"] = _decode_state_dict(e["head"])
            ck["opt"] = _decode_opt(e["opt"])
            ck["reason"] = f"restored from {snap}"
            decoded["vae_ckpt.pt"] = ck
            if "vae_best.pt" in blobs:
                b = _torch_from(snap, "vae_best.pt", blobs["vae_best.pt"])
                decoded["vae_best.pt"] = _decode_state_dict(b["vae"], ck["model"])
        if "vae.pt" in blobs:
            decoded["vae.pt"] = _vae_of(snap, blobs["vae.pt"])
    except SnapshotError:
        raise
    except Exception as e:
        raise SnapshotError(f"{snap}: a checkpoint does not decode ({type(e).__name__}: {e})") from e
    run_dir.mkdir(parents=True, exist_ok=True)
    old = Path(args.get("run_dir") or man["source"])
    out = Path(args["out"]) if args.get("out") else None
    args["run_dir"] = str(run_dir)
    if out is not None and (out == old or old in out.parents):
        args["out"] = str(run_dir / out.relative_to(old))      # a bundle inside the run dir moves with it
    for name, obj in decoded.items():
        ckpt.save_torch(obj, run_dir / name)
    for name, data in blobs.items():
        if name.startswith("sim") and name.endswith(".pt"):
            ckpt.atomic_write_bytes(run_dir / name, data)
    text = gzip.decompress(blobs["log.txt.gz"]).decode() if "log.txt.gz" in blobs else ""
    text += (f"=== restored from snapshot {snap} ({man['created']}, {man['progress']}) into {run_dir} "
             f"at {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    ckpt.atomic_write_bytes(run_dir / "log.txt", text.encode())
    ckpt.write_json(args, run_dir / "args.json")
    ckpt.write_json(state, run_dir / "state.json")        # last: its presence marks a complete run dir
    log(f"restored {snap} into {run_dir} ({man['progress']}); continue with: "
        f"python3 -m training train --resume {run_dir}")
    return man


# ---------------------------------------------------------------------------- fidelity

def check_resume(run_dir, steps: int, limit: int = 300, log=print) -> dict:
    """What the reduced Adam moments change: from the run's ``vae_ckpt.pt``, ``steps`` VAE steps
    on the same batches (same RNG states) with the exact and with the log8 optimizer state, on
    the train logs read with at most ``limit`` scans each (no memory bank: far negatives).
    Returns the losses of both and the relative distance of their weights' updates."""
    from . import data as datamod
    from . import places
    from . import train as trainmod
    from . import vae as vaemod
    run_dir = Path(run_dir)
    args = ckpt.read_json(run_dir / "args.json")
    ck = _load_torch_file(run_dir / "vae_ckpt.pt")
    split = trainmod.load_split(False)
    logs = [datamod.read_log(datamod.data_dir() / p, limit) for p in split["train"]]
    sampler = places.PairSampler(logs, [places.PlaceIndex(l) for l in logs],
                                 weight_power=args["log_weight_power"], p_subset=args["p_subset"],
                                 p_revisit=args["p_revisit"], log=lambda *a: None)
    widths = tuple(ck["widths"])
    budget = args["vae_minutes"] * 60.0
    frac = min(1.0, ck["elapsed"] / budget)
    lr = args["vae_lr"] * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))
    beta = min(1.0, ck["elapsed"] / max(args["kl_warmup"] * budget, 1e-9)) if args["kl_warmup"] > 0 else 1.0
    reduced_opt = _decode_opt(_encode_opt(ck["opt"]))
    runs = {}
    for name, opt_sd in (("exact", ck["opt"]), ("log8", reduced_opt)):
        torch.manual_seed(0)
        model = vaemod.VAE(widths)
        if args["channels_last"]:
            model = model.to(memory_format=torch.channels_last)
        model.load_state_dict(ck["model"])
        model.decoder.raw_output = True
        head = vaemod.MetricHead(args["metric_tau"], args["metric_floor"])
        head.load_state_dict(ck["head"])
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        opt.load_state_dict(copy.deepcopy(opt_sd))     # Adam updates the loaded tensors in place
        for g in opt.param_groups:
            g["lr"] = lr
        rng = np.random.default_rng(int(ck["step"]))
        torch.manual_seed(int(ck["step"]))
        buf = np.zeros((args["vae_batch"], 1, 256, 256), np.float32)
        losses = []
        for _ in range(steps):
            loss = trainmod.vae_step(model, head, opt, sampler, rng, buf, torch.device("cpu"),
                                     args["channels_last"], args["precision"] == "bf16", beta,
                                     args["metric_weight"])[0]
            losses.append(float(loss.detach()))
        runs[name] = (losses, {k: v.detach().clone() for k, v in model.state_dict().items()})
    d_exact = torch.cat([(runs["exact"][1][k] - ck["model"][k]).reshape(-1).float() for k in ck["model"]])
    d_diff = torch.cat([(runs["log8"][1][k] - runs["exact"][1][k]).reshape(-1).float() for k in ck["model"]])
    res = {"steps": steps, "from_step": int(ck["step"]), "lr": lr, "beta": beta, "scans_per_log": limit,
           "loss_exact": runs["exact"][0], "loss_log8": runs["log8"][0],
           "update_norm": float(d_exact.norm()), "update_difference_norm": float(d_diff.norm()),
           "relative_update_difference": float(d_diff.norm() / d_exact.norm().clamp_min(1e-30))}
    log(f"resume check from step {res['from_step']}, {steps} steps: mean loss exact {np.mean(res['loss_exact']):.2f}, "
        f"log8 {np.mean(res['loss_log8']):.2f}; |update(log8) - update(exact)| / |update(exact)| = "
        f"{res['relative_update_difference']:.4f}")
    return res


def cmd_snapshot(args):
    try:
        man = snapshot(args.run_dir, args.dest)
        if args.check_steps:
            man["resume_check"] = check_resume(args.run_dir, args.check_steps)
            ckpt.write_json(man, Path(args.dest) / SNAPSHOT_JSON)
    except SnapshotError as e:
        raise SystemExit(f"snapshot: {e}")
    for name, f in man["files"].items():
        print(f"  {name:14s} {f['bytes'] / 1e6:7.3f} MB  {f['what']}")


def cmd_restore(args):
    try:
        restore(args.snapshot, args.run_dir)
    except SnapshotError as e:
        raise SystemExit(f"restore: {e}")


def add_args(ps, pr):
    ps.add_argument("run_dir", help="the run directory (train --run-dir)")
    ps.add_argument("dest", help="snapshot directory, e.g. training/checkpoints/<run>")
    ps.add_argument("--check-steps", type=int, default=0,
                    help="also measure N VAE steps from the checkpoint with exact vs log8 Adam moments")
    pr.add_argument("snapshot", help="a directory written by `snapshot`")
    pr.add_argument("run_dir", help="a new run directory; then: train --resume RUN_DIR")
