"""``python3 -m training bench``: time one VAE training step (forward + backward + Adam) and
one similarity-MLP step, fp32 vs bf16 autocast (+ channels_last), on real bitmaps.

The numbers in training/README.md come from this command.  Runs are interleaved
(fp32, bf16, fp32, bf16, ...) and the median is reported, because the cores are shared.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from . import bitmap as bmp
from . import data as datamod
from . import similarity as simmod
from . import vae as vaemod


def _real_bitmaps(n: int, seed: int = 0) -> np.ndarray:
    lg = datamod.read_log(datamod.data_dir() / "fullrate/intel.scans.txt.gz", limit=2000)
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 1, bmp.SIZE, bmp.SIZE), np.float32)
    for t, i in enumerate(rng.integers(len(lg), size=n)):
        bmp.rasterize_into(x[t, 0], lg.ranges[i], lg.angle_min, lg.angle_increment, lg.range_max)
    return x


def vae_step_fn(widths, bf16: bool, channels_last: bool, x: torch.Tensor, fused: bool = False):
    torch.manual_seed(0)
    model = vaemod.VAE(widths)
    model.decoder.raw_output = fused
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
        x = vaemod.to_channels_last(x)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step():
        with vaemod.autocast(bf16):
            out, mu, lv = model(x)
            loss_fn = vaemod.fused_vae_loss if fused else vaemod.vae_loss
            loss, _, _ = loss_fn(out, x, mu, lv)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def mlp_step_fn(bf16: bool, batch: int):
    torch.manual_seed(0)
    model = simmod.SimilarityMLP()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    q, a, b = (torch.randn(batch, 32) for _ in range(3))
    y = torch.ones(batch)
    loss_fn = torch.nn.MarginRankingLoss(0.01)

    def step():
        with vaemod.autocast(bf16):
            loss = loss_fn(model(q, a).float(), model(q, b).float(), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def _time(step, repeats):
    step()  # warm-up (oneDNN primitive creation)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        step()
        ts.append(time.perf_counter() - t)
    return ts


def run(args):
    torch.set_num_threads(args.threads)
    x = torch.from_numpy(_real_bitmaps(args.batch))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), batch {args.batch}, "
          f"{args.repeats} timed steps per round, {args.rounds} interleaved rounds")
    for widths in args.widths:
        w = tuple(int(v) for v in widths.split("/"))
        fns = {"fp32": vae_step_fn(w, False, False, x),
               "bf16+channels_last": vae_step_fn(w, True, True, x),
               "bf16+channels_last+fused loss": vae_step_fn(w, True, True, x, fused=True)}
        res = {k: [] for k in fns}
        for _ in range(args.rounds):
            for k, f in fns.items():
                res[k] += _time(f, args.repeats)
        med = {k: float(np.median(v)) for k, v in res.items()}
        print(f"VAE widths {widths}: " + ", ".join(f"{k} {v:.3f} s" for k, v in med.items()) +
              f" per batch of {args.batch} (x{med['fp32'] / med['bf16+channels_last+fused loss']:.2f})")
    res = {"fp32": [], "bf16": []}
    fns = {"fp32": mlp_step_fn(False, 256), "bf16": mlp_step_fn(True, 256)}
    for _ in range(args.rounds):
        for k, f in fns.items():
            res[k] += _time(f, args.repeats * 20)
    med = {k: float(np.median(v)) * 1e3 for k, v in res.items()}
    print("similarity MLP, batch of 256 triples: " + ", ".join(f"{k} {v:.2f} ms" for k, v in med.items()))


def add_args(p):
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--widths", nargs="+", default=["8/16/32/32", "16/32/64/64"])
