"""Estimating the graph's edge radius epsilon (paper section VI).

The paper: the embedding space is continuous in an eps-ball around v if decoding the
interpolations between v and v + eps*u gives smoothly changing reconstructions for any
direction u.  Numerically (our definition):

* v = VAE mean of a real scan, u = a random unit vector in R^32; the path v + t*eps*u is
  decoded at K + 1 = 11 equally spaced t in [0, 1] and binarised (p > 0.5).
* The path is **smooth** if (1) every step changes little: the Jaccard index of occupied
  pixels between consecutive decodings is >= 0.5, and (2) it drifts monotonically away:
  the Jaccard index to the start decoding never increases by more than 0.05 along the path.
* eps = the largest value on a geometric grid for which >= 90 % of the (v, u) pairs are
  smooth (and all smaller grid values pass too).
"""
from __future__ import annotations

import numpy as np
import torch

STEPS = 10
STEP_JACCARD = 0.5
MONO_TOL = 0.05
PASS_FRACTION = 0.9


def _jaccard(a, b):
    inter = (a & b).flatten(1).sum(1).float()
    union = (a | b).flatten(1).sum(1).float()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))


@torch.no_grad()
def smooth_fraction(vae, mu: torch.Tensor, eps: float, dirs: int, seed: int) -> float:
    g = torch.Generator().manual_seed(seed)
    ok, tot = 0, 0
    ts = torch.linspace(0, 1, STEPS + 1)
    for _ in range(dirs):
        u = torch.randn(mu.shape, generator=g)
        u = u / u.norm(dim=1, keepdim=True)
        path = mu[None] + ts[:, None, None] * eps * u[None]          # [K+1, M, 32]
        dec = vae.decode_prob(path.reshape(-1, mu.shape[1])) > 0.5
        dec = dec.reshape(STEPS + 1, mu.shape[0], -1)
        step_j = torch.stack([_jaccard(dec[k], dec[k + 1]) for k in range(STEPS)])  # [K, M]
        start_j = torch.stack([_jaccard(dec[0], dec[k]) for k in range(STEPS + 1)])  # [K+1, M]
        rises = (start_j[1:] - torch.cummin(start_j, 0).values[:-1]).max(0).values
        smooth = (step_j.min(0).values >= STEP_JACCARD) & (rises <= MONO_TOL)
        ok += int(smooth.sum())
        tot += mu.shape[0]
    return ok / tot


@torch.no_grad()
def estimate_epsilon(vae, mu: torch.Tensor, dirs: int = 4, seed: int = 0,
                     grid=None, log=print) -> dict:
    vae.eval()
    if grid is None:
        grid = [round(float(x), 4) for x in np.geomspace(0.05, 20.0, 18)]
    table = []
    eps = 0.0
    for e in grid:
        f = smooth_fraction(vae, mu, e, dirs, seed)
        table.append([e, f])
        log(f"  epsilon {e:.4f}: smooth fraction {f:.3f}")
        if f >= PASS_FRACTION:
            eps = e
        else:
            break
    # context for the graph: nearest-neighbour distances between real embeddings
    d = torch.cdist(mu, mu)
    d.fill_diagonal_(float("inf"))
    nn = d.min(1).values
    deg = ((d <= eps).sum(1).float().mean()) if eps > 0 else torch.tensor(0.0)
    return {"epsilon": eps, "grid": table, "scans": int(mu.shape[0]), "directions": dirs,
            "rule": f"largest grid eps with >= {PASS_FRACTION:.0%} smooth paths; smooth = "
                    f"{STEPS} steps, consecutive Jaccard >= {STEP_JACCARD}, Jaccard to start "
                    f"non-increasing within {MONO_TOL}",
            "nn_distance_median": float(nn.median()),
            "mean_degree_at_epsilon_in_sample": float(deg)}
