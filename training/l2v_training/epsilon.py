"""Estimating the graph's edge radius epsilon (paper section VI).

The paper: the embedding space is continuous in an eps-ball around v if decoding the
interpolations between v and v + eps*u gives smoothly changing reconstructions for any
direction u.  Numerically (our definition):

* v = VAE mean of a real (validation) scan with K occupied pixels, u = a random unit vector
  in R^32; the path v + t*eps*u is decoded at 11 equally spaced t in [0, 1].
* Each decoding is summarised by its K most likely return pixels (top-K of the decoded
  occupancy p, K = the input scan's number of occupied pixels; threshold-free, so it also
  works while the decoder is still blurry).
* The path is **smooth** if (1) no step jumps: the Jaccard index of consecutive top-K sets
  is >= 0.6, (2) it drifts monotonically: the Jaccard index to the start never increases
  by more than 0.05, and (3) the end is still recognisably the same scene: Jaccard(start,
  end) >= 0.5 (an eps-neighbour should look like the scan, which is what the graph's edges
  are for).
* eps = the largest value on a geometric grid for which >= 90 % of the (v, u) pairs are
  smooth (stopping at the first grid value that fails).
"""
from __future__ import annotations

import numpy as np
import torch

STEPS = 10
STEP_JACCARD = 0.6
END_JACCARD = 0.5
MONO_TOL = 0.05
PASS_FRACTION = 0.9


def _topk_sets(p: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """p [M, P] -> bool [M, P]: the k[m] largest entries of each row."""
    kmax = int(k.max())
    idx = torch.topk(p, kmax, dim=1).indices
    keep = torch.arange(kmax)[None, :] < k[:, None]
    out = torch.zeros_like(p, dtype=torch.bool)
    out.scatter_(1, idx, keep)
    return out


def _jaccard(a, b):
    inter = (a & b).sum(1).float()
    union = (a | b).sum(1).float()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))


@torch.no_grad()
def smooth_fraction(vae, mu: torch.Tensor, k: torch.Tensor, eps: float, dirs: int, seed: int) -> float:
    g = torch.Generator().manual_seed(seed)
    ok, tot = 0, 0
    ts = torch.linspace(0, 1, STEPS + 1)
    M = mu.shape[0]
    for _ in range(dirs):
        u = torch.randn(mu.shape, generator=g)
        u = u / u.norm(dim=1, keepdim=True)
        sets = []
        for t in ts:
            p = vae.decode_prob(mu + float(t) * eps * u).reshape(M, -1)
            sets.append(_topk_sets(p, k))
        step_j = torch.stack([_jaccard(sets[i], sets[i + 1]) for i in range(STEPS)])
        start_j = torch.stack([_jaccard(sets[0], sets[i]) for i in range(STEPS + 1)])
        rises = (start_j[1:] - torch.cummin(start_j, 0).values[:-1]).max(0).values
        smooth = (step_j.min(0).values >= STEP_JACCARD) & (rises <= MONO_TOL) & \
                 (start_j[-1] >= END_JACCARD)
        ok += int(smooth.sum())
        tot += M
    return ok / tot


@torch.no_grad()
def estimate_epsilon(vae, mu: torch.Tensor, counts: torch.Tensor, dirs: int = 2, seed: int = 0,
                     grid=None, log=print) -> dict:
    vae.eval()
    k = counts.long().clamp(min=16)
    if grid is None:
        grid = [round(float(x), 4) for x in np.geomspace(0.02, 20.0, 21)]
    table = []
    eps = 0.0
    for e in grid:
        f = smooth_fraction(vae, mu, k, e, dirs, seed)
        table.append([e, f])
        log(f"  epsilon {e:.4f}: smooth fraction {f:.3f}")
        if f >= PASS_FRACTION:
            eps = e
        else:
            break
    d = torch.cdist(mu, mu)
    d.fill_diagonal_(float("inf"))
    nn = d.min(1).values
    deg = ((d <= eps).sum(1).float().mean()) if eps > 0 else torch.tensor(0.0)
    return {"epsilon": eps, "grid": table, "scans": int(mu.shape[0]), "directions": dirs,
            "rule": f"largest grid eps with >= {PASS_FRACTION:.0%} smooth paths; smooth = over "
                    f"{STEPS} steps the top-K decoded pixels (K = scan's occupied pixels) change "
                    f"by consecutive Jaccard >= {STEP_JACCARD}, Jaccard to start non-increasing "
                    f"within {MONO_TOL}, and Jaccard(start, end) >= {END_JACCARD}",
            "nn_distance_median": float(nn.median()),
            "pairwise_distance_median": float(d[torch.isfinite(d)].median()),
            "mean_degree_at_epsilon_in_sample": float(deg)}
