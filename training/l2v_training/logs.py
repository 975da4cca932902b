"""``train --logs FILE...``: training data from any log ``l2v`` reads, and ``--from DIR``:
the weights of an existing bundle to fine-tune.

Logs are read through the ``l2v`` CLI (``l2v export``: JSON lines, one reader
implementation, the Rust one, for every format: CARMEN, full-rate, BreezySLAM, DP-SLAM,
ROS 1 bags 2.0/1.2, ROS 2 MCAP/sqlite3).  The binary is ``$L2V_CLI``, else
``<repo>/target/release/l2v``, built with cargo when missing.  CARMEN ``FLASER`` and full-rate
logs are read by :mod:`data` instead (same scans: the CLI's parity test; it also finds the
full-rate logs' derived corrected poses and keyframe times next to them).

Poses: a log's poses are used as "same place" ground truth (pose pairs, revisits) when they
are corrected poses (CARMEN ``*-corrected`` logs, full-rate logs with their
``derived_corrected_poses``) or, for ROS bags, come from ``/odom`` or ``/tf`` (``l2v``'s
``readers::poses``).  Other logs (no poses, or raw odometry in a text log) train on the
synthetic pairs only (subset windows, rotations/mirrors, the similarity MLP's synthetic
methods); the run's log says which, log by log.

Each log given is split in time: its first 80 % of scans train, the next 10 % validate
(model selection, epsilon), the last 10 % test (the bundle's metrics).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
from pathlib import Path
from typing import List, Optional

import numpy as np

from . import data as datamod

NATIVE = ("carmen", "fullrate")


class LogError(SystemExit):
    """A log that cannot be read (the message names the file and, from l2v, the byte)."""


def cli_binary(log=print) -> str:
    """``$L2V_CLI`` or ``<repo>/target/release/l2v``; built (``cargo build --release -p
    l2v-cli``) when missing."""
    env = os.environ.get("L2V_CLI")
    if env:
        if not Path(env).is_file():
            raise SystemExit(f"L2V_CLI={env}: no such file (the l2v binary, from cargo build --release -p l2v-cli)")
        return env
    path = datamod.REPO_ROOT / "target" / "release" / "l2v"
    if path.is_file():
        return str(path)
    if not shutil.which("cargo"):
        raise SystemExit(f"the l2v CLI is needed to read logs: {path} is missing and cargo is not installed; "
                         f"build it (cargo build --release -p l2v-cli) or set L2V_CLI to the binary")
    log(f"building the l2v CLI ({path} is missing; set L2V_CLI to use another): cargo build --release -p l2v-cli")
    r = subprocess.run(["cargo", "build", "--release", "-p", "l2v-cli"], cwd=datamod.REPO_ROOT)
    if r.returncode != 0 or not path.is_file():
        raise SystemExit(f"cargo build --release -p l2v-cli failed (exit {r.returncode}); set L2V_CLI to an l2v binary")
    return str(path)


def _export(cli, path, topics, limit=None):
    cmd = [cli, "export", "--log", str(path)]
    for t in topics or []:
        cmd += ["--topic", t]
    if limit is not None:
        cmd += ["--limit", str(limit)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        msg = r.stderr.strip().removeprefix("l2v: ")
        raise LogError(f"cannot read log {path}: {msg}")
    lines = r.stdout.splitlines()
    return json.loads(lines[0]), (json.loads(line) for line in lines[1:])


def _from_rows(path: Path, head: dict, rows, log) -> List[datamod.Log]:
    """One Log per (topic, beam count) of the CLI's rows."""
    groups = {}
    for r in rows:
        groups.setdefault((r["topic"], len(r["ranges"])), []).append(r)
    stem = path.name.split(".")[0] if path.is_file() else path.name
    out = []
    for (topic, n), rs in groups.items():
        name = f"{head['format']}/{stem}" + (f"{topic}" if topic and topic.startswith("/") else f"/{topic}" if topic else "")
        if len(rs) < 10:
            log(f"  {name}: {len(rs)} scans of {n} beams, too few: skipped")
            continue
        ranges = np.array([[math.inf if v is None else v for v in r["ranges"]] for r in rs], dtype=np.float32)
        amin, ainc = float(rs[0]["angle_min"]), float(rs[0]["angle_increment"])
        stamps = np.array([np.nan if r["stamp"] is None else r["stamp"] for r in rs], dtype=np.float64)
        posed = np.array([r["pose"] is not None for r in rs])
        rmax = max(float(r["range_max"]) for r in rs)
        if head["format"] in NATIVE or not np.isfinite(rmax) or rmax <= 0:
            rmax = datamod.detect_range_max(ranges)
        ros = head["format"] in ("rosbag1", "mcap", "rosbag2-sqlite3")
        # a CARMEN log read by the CLI (another kind than FLASER, or --topic): its poses are
        # corrected ones by the same name rule as data.py's
        corrected = head["format"] == "carmen" and "-corrected" in path.name and posed.all()
        truth = (ros and posed.mean() >= 0.5) or corrected
        keep = posed if truth else np.ones(len(rs), bool)
        poses = np.array([r["pose"] if r["pose"] is not None else [0.0, 0.0, 0.0] for r in rs], dtype=np.float64)
        lg = datamod.Log(name=name, building=name, path=str(path), ranges=ranges[keep], angle_min=amin,
                         angle_increment=ainc, range_max=float(rmax), poses=poses[keep] if truth else np.zeros((int(keep.sum()), 3)),
                         times=stamps[keep], time_valid=datamod._times_valid(stamps[keep]),
                         time_source="log stamps", file_index=np.array([r["seq"] for r in rs])[keep])
        if not lg.time_valid:
            lg.time_source = "none"
        lg.pose_truth = bool(truth)
        if truth and ros:
            lg.pose_source = head.get("pose_source") or "the bag's poses"
            if (~posed).any():
                log(f"  {name}: {int((~posed).sum())} scans without a pose (no /odom or /tf near their time) left out")
        elif corrected:
            lg.pose_source = "corrected poses (a *-corrected CARMEN log)"
        elif ros:
            lg.pose_source = "none: the bag has no /odom or /tf" if not head.get("pose_source") else \
                f"too few of these scans posed ({int(posed.sum())} of {len(rs)}; {head['pose_source']})"
        else:
            lg.pose_source = f"{head['format']} poses are odometry, not corrected"
        out.append(lg)
    return out


def read_logs(paths, topics=None, limit: Optional[int] = None, log=print) -> List[datamod.Log]:
    """Every log given, as :class:`data.Log` s (one per laser topic), saying for each whether
    its poses train pose pairs or it trains synthetic pairs only."""
    from . import places
    cli = None
    out = []
    for p in paths:
        path = Path(p)
        if not path.exists():
            raise LogError(f"cannot read log {path}: no such file or folder")
        cli = cli or cli_binary(log)
        head, rows = _export(cli, path, topics, limit=0)
        got = None
        if head["format"] in NATIVE and not topics:
            try:
                got = [datamod.read_log(path, limit)]
            except (ValueError, IndexError, OSError, EOFError):
                got = None          # e.g. a CARMEN log without FLASER lines: the CLI reads it
        if got is None:
            head, rows = _export(cli, path, topics, limit)
            got = _from_rows(path, head, rows, log)
        if head.get("stopped"):
            # a truncated bag or MCAP file: the CLI gave every complete scan before the cut
            log(f"log {path} is truncated: {head['stopped']}")
        if not got:
            raise LogError(f"cannot train on log {path}: no laser topic with at least 10 scans")
        for lg in got:
            ok = places.pose_ground_truth(lg)
            src = getattr(lg, "pose_source", None) or ("corrected poses" if ok else "not corrected")
            what = f"pose pairs from its poses ({src})" if ok else f"synthetic pairs only (poses: {src})"
            log(f"log {lg.name}: {len(lg)} scans, {lg.n_beams} beams, range_max {lg.range_max}; {what}")
        out += got
    return out


def _slice(lg: datamod.Log, a: int, b: int, part: str) -> datamod.Log:
    s = datamod.Log(name=f"{lg.name}#{part}", building=lg.building, path=lg.path, ranges=lg.ranges[a:b],
                    angle_min=lg.angle_min, angle_increment=lg.angle_increment, range_max=lg.range_max,
                    poses=lg.poses[a:b], times=lg.times[a:b], time_valid=lg.time_valid and b - a > 1,
                    time_source=lg.time_source, file_index=np.asarray(lg.file_index)[a:b])
    for k in ("pose_source", "pose_truth"):
        if hasattr(lg, k):
            setattr(s, k, getattr(lg, k))
    if s.time_valid:
        s.time_valid = datamod._times_valid(s.times)
    return s


def split_in_time(logs: List[datamod.Log], val: float = 0.1, test: float = 0.1) -> dict:
    """train / validation / test: each log's first 80 %, next 10 %, last 10 % of scans."""
    out = {"train": [], "validation": [], "test": []}
    for lg in logs:
        n = len(lg)
        a = int(round(n * (1 - val - test)))
        b = int(round(n * (1 - test)))
        if a < 8 or b - a < 2 or n - b < 2:
            raise LogError(f"log {lg.path}: {n} scans ({lg.name}) are too few to split into train/validation/test")
        out["train"].append(_slice(lg, 0, a, "train"))
        out["validation"].append(_slice(lg, a, b, "validation"))
        out["test"].append(_slice(lg, b, n, "test"))
    return out


# --------------------------------------------------------------------------- --from

WEIGHTS = "weights.pt"
LOGVAR_BIAS = -4.0


def bundle_weights(bundle) -> tuple:
    """(widths, VAE state dict (maybe partial), decoder_trained, what) of a bundle, or of a
    run snapshot whose VAE stage was done (``training/checkpoints/NAME``: its ``vae.pt``).

    A bundle written by this version keeps the whole VAE in ``weights.pt``.  Older bundles
    (``models/`` before it) hold only ``encoder.onnx``: its initializers are the encoder's
    convolutions, ``f1`` and the mean head (the first 32 rows of ``f2``); the log-variance rows
    start at weight 0, bias ``LOGVAR_BIAS`` and the decoder starts untrained (the training
    then keeps the encoder frozen while the decoder learns, see ``train_vae``)."""
    import torch
    from . import snapshot as snapmod, vae as vaemod
    bundle = Path(bundle)
    if (bundle / snapmod.SNAPSHOT_JSON).is_file():     # a run snapshot (training/checkpoints/)
        try:
            sd = snapmod.finished_vae(bundle)
        except snapmod.SnapshotError as e:
            raise SystemExit(f"--from {bundle}: {e}")
        return vaemod.widths_of(sd), sd, True, f"{bundle / 'vae.pt'} (a run snapshot's finished VAE: encoder and decoder)"
    if not (bundle / "manifest.json").is_file():
        raise SystemExit(f"--from {bundle}: no manifest.json, not a model bundle or a run snapshot")
    wp = bundle / WEIGHTS
    if wp.is_file():
        saved = torch.load(wp, map_location="cpu", weights_only=False)
        sd = saved["vae"]
        return vaemod.widths_of(sd), sd, True, f"{wp} (encoder and decoder)"
    import onnx
    from onnx import numpy_helper
    m = onnx.load(str(bundle / "encoder.onnx"))
    w = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in m.graph.initializer}
    need = [f"c{k}.{p}" for k in (1, 2, 3, 4) for p in ("weight", "bias")] + ["f1.weight", "f1.bias", "mean.weight", "mean.bias"]
    missing = [k for k in need if k not in w]
    if missing:
        raise SystemExit(f"--from {bundle}: encoder.onnx lacks {missing}: not a laser2vec encoder")
    widths = tuple(int(w[f"c{k}.weight"].shape[0]) for k in (1, 2, 3, 4))
    sd = {f"encoder.{k}": w[k] for k in need[:10]}
    L = vaemod.LATENT
    f2w = torch.zeros(2 * L, w["f1.weight"].shape[0])
    f2b = torch.full((2 * L,), LOGVAR_BIAS)
    f2w[:L], f2b[:L] = w["mean.weight"], w["mean.bias"]
    sd["encoder.f2.weight"], sd["encoder.f2.bias"] = f2w, f2b
    if "sphere" in w:                   # a mean on a sphere (``--mean-sphere``)
        sd["encoder.sphere"] = w["sphere"].reshape(())
    return widths, sd, False, f"{bundle / 'encoder.onnx'} (encoder only: the bundle has no {WEIGHTS}; decoder untrained)"
