"""Checkpoints of a training run (``RUN_DIR``), so that a run can go on across sittings:
``python3 -m training train --resume RUN_DIR``.

* ``args.json`` — the options of the run (a resume starts from them; options given with
  ``--resume`` override them, e.g. a longer ``--vae-minutes``).
* ``state.json`` — the stages done, and the sittings (start time, seconds, command).
* ``vae_ckpt.pt`` — the VAE stage in progress: model, metric head and optimizer state,
  step / sample / epoch counters, the stage's elapsed seconds, the numpy and torch RNG
  states, the sampler position, validation history and the best model so far.  Written every
  ``--checkpoint-minutes`` and on SIGINT/SIGTERM.
* ``vae.pt`` (final VAE), ``pools.pt`` (embedded triples), ``sim_<arm>.pt`` — finished stages.

Every file is written to a temporary name in the same directory and renamed over the old
one (``os.replace`` is atomic on POSIX), so a run killed at any moment leaves the previous
checkpoint intact.
"""
from __future__ import annotations

import json
import os
import signal
import tempfile
from pathlib import Path

import torch


def atomic_write_bytes(path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)        # mkstemp makes 0600; these are ordinary run files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_torch(obj, path) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(obj, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_torch(path):
    # our own files: they hold numpy RNG states and plain containers, not only tensors
    return torch.load(path, map_location="cpu", weights_only=False)


def write_json(obj, path) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1) + "\n").encode())


def read_json(path):
    return json.loads(Path(path).read_text())


class Interrupted(Exception):
    """Raised at a safe point after SIGINT / SIGTERM (a checkpoint has been written)."""


class StopFlag:
    """SIGINT / SIGTERM set a flag that the training loops poll (checkpoint, then stop)."""

    def __init__(self):
        self.set = False
        self.signal = None

    def install(self):
        def handler(signum, frame):
            self.set = True
            self.signal = signum
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, handler)
        return self
