"""Model v2 pieces on synthetic logs (no data needed): pose pairs, the pair sampler's
fallback without poses, the losses, the MLP's distance-like start, the revisit metrics."""
import math

import numpy as np
import torch

from l2v_training import evaluate as ev
from l2v_training import places
from l2v_training import similarity as simmod
from l2v_training import vae as vaemod
from l2v_training.data import Log


def loop_log(n=400, path="loop-corrected.log", times=True):
    """A robot driving twice around a 20 m x 10 m rectangle (1 scan per 0.5 s), heading
    along the path; the second lap is a revisit of the first.  Ranges: a noisy room."""
    rng = np.random.default_rng(0)
    per = n // 2
    t = np.linspace(0, 1, per, endpoint=False)
    perim = 60.0
    s = t * perim
    xy = np.where(s[:, None] < 20, np.stack([s, 0 * s], 1),
         np.where(s[:, None] < 30, np.stack([20 + 0 * s, s - 20], 1),
         np.where(s[:, None] < 50, np.stack([20 - (s - 30), 10 + 0 * s], 1),
                  np.stack([0 * s, 10 - (s - 50)], 1))))
    th = np.where(s < 20, 0.0, np.where(s < 30, math.pi / 2, np.where(s < 50, math.pi, -math.pi / 2)))
    poses = np.concatenate([np.c_[xy, th]] * 2)
    poses[per:, :2] += rng.normal(0, 0.05, (n - per, 2))
    ranges = (2 + rng.random((n, 181)) * 5).astype(np.float32)
    lg = Log("carmen/loop", "loop", path, ranges, -math.pi / 2, math.pi / 180, 50.0, poses,
             np.arange(n) * 0.5, times)
    return lg


def test_place_index_revisits_and_heading():
    lg = loop_log()
    ix = places.PlaceIndex(lg)
    assert ix.ok
    i = 10                                    # first lap, on the first side
    rv = ix.revisits(i)
    assert rv.size and np.all(rv >= 200)      # the second lap, > 30 s later
    d = np.hypot(*(lg.poses[rv, :2] - lg.poses[i, :2]).T)
    assert np.all(d < places.RADIUS_M)
    near = ix.near(i)
    assert near.size and np.all(np.abs(near - i) * 0.5 <= 30)
    # the corner scans of side 1 and side 4 are within 1.5 m of scan 0 but face 90 deg away
    assert not np.isin(ix.neighbours(0)[0], np.arange(180, 200)).any()
    assert ix.has_revisit[i] and ix.far(i).size and np.all(ix.distances(i)[ix.far(i)] > places.FAR_M)


def test_narrower_train_positives():
    """train --pos-radius / --pos-heading: PlaceIndex keeps only the pairs within both, a
    subset of the default pairs; the command line carries them."""
    from l2v_training import train as trainmod
    import argparse
    lg = loop_log()
    wide, narrow = places.PlaceIndex(lg), places.PlaceIndex(lg, radius=0.5, heading_deg=10.0)
    fewer = 0
    for i in range(len(lg)):
        n, w = narrow.neighbours(i)[0], wide.neighbours(i)[0]
        assert np.isin(n, w).all()
        d = np.hypot(*(lg.poses[n, :2] - lg.poses[i, :2]).T)
        assert np.all(d < 0.5)
        assert np.all(np.abs(places.wrap(lg.poses[n, 2] - lg.poses[i, 2])) < math.radians(10.0))
        fewer += int(n.size < w.size)
    assert fewer > 0
    p = argparse.ArgumentParser()
    trainmod.add_args(p)
    a = p.parse_args(["--pos-radius", "0.75", "--pos-heading", "25"])
    assert (a.pos_radius, a.pos_heading) == (0.75, 25.0)
    d = p.parse_args([])
    assert (d.pos_radius, d.pos_heading) == (places.RADIUS_M, places.HEADING_DEG)


def test_no_pose_ground_truth_falls_back_to_synthetic_pairs():
    lg = loop_log(path="odometry.log")        # neither *-corrected nor derived poses
    msgs = []
    ix = places.PlaceIndex(lg)
    assert not ix.ok and ix.idx.size == 0
    sampler = places.PairSampler([lg], [ix], log=msgs.append)
    assert any("NO pose ground truth" in m and "synthetic" in m for m in msgs)
    specs, logk, scan, partner, kinds = sampler.sample(np.random.default_rng(1), 64)
    assert set(kinds) <= {"synthetic", "subset", "random_negative"} and kinds.get("synthetic", 0) > 0
    P, H = sampler.layout(64)
    assert np.all(scan[0:2 * P:2] == scan[1:2 * P:2])      # positives are the same scan
    ok = sampler.negative_mask(logk, scan, partner)
    # without poses, scans within 150 of each other in the log are never negatives
    close = np.abs(scan[:, None] - scan[None, :]) <= 150
    assert not (ok & close).any()


def _sampled(seed, **options):
    """A pair sampler over the loop log with ``options``, and one batch of 32 from it:
    (log, sampler, (specs, logk, scan, partner, kinds), (P, H))."""
    lg = loop_log()
    sampler = places.PairSampler([lg], [places.PlaceIndex(lg)], log=lambda *a: None, **options)
    return lg, sampler, sampler.sample(np.random.default_rng(seed), 32), sampler.layout(32)


def test_sampler_pairs_and_mask_with_poses():
    lg, sampler, (specs, logk, scan, partner, kinds), (P, H) = _sampled(2, p_subset=0.0)
    assert len(specs) == 32 and H == 32 - 2 * P
    for t in range(P):
        a, b = scan[2 * t], scan[2 * t + 1]
        assert np.hypot(*(lg.poses[a, :2] - lg.poses[b, :2])) < places.RADIUS_M
        assert partner[2 * t] == 2 * t + 1 and partner[2 * t + 1] == 2 * t
    assert np.all(partner[2 * P:] == -1)
    for h in range(H):                        # hard negatives: far from their anchor
        a, j = scan[2 * (h % P)], scan[2 * P + h]
        assert np.hypot(*(lg.poses[a, :2] - lg.poses[j, :2])) > places.FAR_M
    ok = sampler.negative_mask(logk, scan, partner)
    d = np.hypot(*(lg.poses[scan][:, None, :2] - lg.poses[scan][None, :, :2]).transpose(2, 0, 1))
    assert not (ok & (d < places.MASK_M)).any() and not ok.diagonal().any()


def test_injection_pairs_and_their_negative():
    # p_inject = 1: every pair is (a window of a scan, another scan with that window injected),
    # and the hard negatives are those scans without it, ahead of any bank negative
    lg, sampler, (specs, logk, scan, partner, kinds), (P, H) = _sampled(3, p_inject=1.0)
    assert kinds["inject"] == P and kinds["inject_negative"] == H
    injected = {2 * t + 1: scan[2 * t + 1] for t in range(P)}
    for t in range(P):
        q, p = specs[2 * t], specs[2 * t + 1]
        assert q.first is not None and p.first is None           # a window against a whole scan
        assert 9.0 <= math.degrees((q.last - q.first + 1) * q.inc) <= 92.0
    for h in range(H):                        # each negative is some pair's positive scan
        assert scan[2 * P + h] in injected.values()
    # before the pair's shared rotation / mirror: the positive is the scan it names, changed
    # over the window's beams only (turned by at most 30 deg, so shifted by <= 30 beams)
    rng = np.random.default_rng(4)
    for _ in range(20):
        q, kb, j, p = sampler._injection(rng, 0, int(rng.integers(len(lg))))
        assert p.first is None and kb == 0
        changed = np.flatnonzero(p.ranges != lg.ranges[j])
        assert changed.size <= q.last - q.first + 2       # a half-beam either side
        if changed.size:
            assert changed.min() >= q.first - 31 and changed.max() <= q.last + 31
    ok = sampler.negative_mask(logk, scan, partner)
    for r, j in injected.items():             # a positive is never pushed from its own scan
        same = np.flatnonzero(scan[2 * P:] == j) + 2 * P
        assert not ok[r, same].any()


def test_moved_viewpoint():
    lg = loop_log()
    a = places.spec_of(lg, 5)
    same = places.moved(a, 0.0, 0.0, 0.0)
    assert np.array_equal(np.isfinite(same.ranges), np.isfinite(a.ranges))
    assert np.allclose(same.ranges, a.ranges, atol=1e-5)
    # turned by exactly 3 beams: the ranges shift by 3 beams
    t = places.moved(a, 0.0, 0.0, 3 * a.inc)
    assert np.allclose(t.ranges[:-3], a.ranges[3:], atol=1e-4) and np.all(np.isinf(t.ranges[-3:]))
    # 1 m forward: the return straight ahead is 1 m closer
    f = places.moved(a, 1.0, 0.0, 0.0)
    mid = len(a.ranges) // 2
    assert abs(f.ranges[mid] - (a.ranges[mid] - 1.0)) < 1e-4
    # the sampler's moved pairs: the scan against itself seen from elsewhere
    _, _, (specs, logk, scan, partner, kinds), (P, _) = _sampled(5, p_moved=1.0)
    assert kinds["moved"] == P and np.all(scan[0:2 * P:2] == scan[1:2 * P:2])


def test_fused_loss_matches_paper_loss():
    # float64, so that only the formulas are compared (not float32 summation orders)
    torch.manual_seed(0)
    m = vaemod.VAE((4, 8, 8, 8)).double().train()
    x = (torch.rand(3, 1, 256, 256) < 0.01).double()
    grads = []
    for fused in (False, True):
        m.zero_grad()
        m.decoder.raw_output = fused
        torch.manual_seed(1)
        out, mu, lv = m(x)
        f = vaemod.fused_vae_loss if fused else vaemod.vae_loss
        loss, rec, kl = f(out, x, mu, lv, kl_weight=0.5)
        loss.backward()
        grads.append(([float(loss), float(rec), float(kl)], [p.grad.clone() for p in m.parameters()]))
    (l0, g0), (l1, g1) = grads
    assert np.allclose(l0, l1, rtol=1e-12)
    for a, b in zip(g0, g1):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)


def test_pair_nce_loss():
    head = vaemod.MetricHead(0.1)
    pairs = torch.tensor([[0.0, 0.0], [0.01, 0.0], [5.0, 5.0], [5.0, 5.01]])
    partner = torch.tensor([1, 0, 3, 2])
    ok = ~torch.eye(4, dtype=torch.bool)
    loss, acc = vaemod.pair_nce_loss(pairs, partner, ok, head)
    assert float(acc) == 1.0 and float(loss) < 0.01      # positives far closer than negatives
    # a hard negative (partner -1) right next to pair (0, 1) makes the loss high ...
    mu = torch.cat([pairs, torch.tensor([[0.0, 0.012]])])
    partner5 = torch.tensor([1, 0, 3, 2, -1])
    ok5 = ~torch.eye(5, dtype=torch.bool)
    hard, _ = vaemod.pair_nce_loss(mu, partner5, ok5, head)
    assert float(hard) > 0.2
    # ... unless the mask says it is the same place (then it is no negative)
    ok5[:2, 4] = False
    masked, _ = vaemod.pair_nce_loss(mu, partner5, ok5, head)
    assert float(masked) < 0.01


def test_distance_like_init_scores_self_highest():
    g = torch.Generator().manual_seed(0)
    emb = torch.randn(600, 32, generator=g) * 2 + 1
    pool = {"q": emb[:200], "a": emb[200:400], "b": emb[400:]}
    m = simmod.SimilarityMLP()
    info = simmod.init_distance_like(m, pool, 0)
    with torch.no_grad():
        q = emb[:50]
        s_self = m(q, q)
        assert torch.allclose(s_self, torch.full((50,), simmod.IDENTICAL), atol=1e-5)
        # decreasing in the distance along a ray
        d = torch.randn(1, 32, generator=g)
        d /= d.norm()
        steps = torch.tensor([0.0, 0.5, 1.0, 2.0, 4.0, 8.0])[:, None]
        s = m(q[:1].expand(6, -1), q[:1] + steps * d)
        assert torch.all(s[1:] < s[:-1])
        s_rand = m(emb[:200], emb[200:400])
        assert abs(float(s_rand.median()) - simmod.DIFFERENT) < 0.05
        # the exported JSON computes the same function
        j = simmod.to_json(m)
        got = simmod.numpy_forward(j, q[:5].numpy(), emb[300:305].numpy())
        assert np.allclose(got, m(q[:5], emb[300:305]).numpy(), atol=1e-5)
    assert info["beta"] > 0


def test_revisit_recall_and_self_match():
    lg = loop_log()
    # an oracle embedding: the pose itself -> every revisit query finds the other lap
    emb = torch.from_numpy(np.c_[lg.poses[:, :2], 3 * np.cos(lg.poses[:, 2]), 3 * np.sin(lg.poses[:, 2])]).float()
    q = ev.revisit_queries(lg, 50, 0)
    assert len(q) == 50
    r = ev.revisit_recall(lg, ev.l2_scorer(emb), q)
    assert r["recall@1"] == 1.0 and r["recall@10"] == 1.0
    # a scorer blind to place finds (almost) nothing
    rnd = np.random.default_rng(0)
    r0 = ev.revisit_recall(lg, lambda i: rnd.random(len(lg)), q)
    assert r0["recall@1"] < 0.2
    sm = ev.self_match(lg, ev.l2_scorer(emb), 40, 0)
    assert sm["self_match_rate"] == 1.0 and sm["median_self"] == 0.0 and sm["median_far10m"] < -10
    # a scorer that prefers the next scan over the scan itself fails self-match
    bad = lambda i: -np.abs(np.arange(len(lg)) - (i + 1)).astype(float)
    assert ev.self_match(lg, bad, 40, 0)["self_match_rate"] < 0.1
    # the breakdown bins every query once, by turn and by offset, with the same hits
    b = ev.revisit_breakdown(lg, ev.l2_scorer(emb), q)
    for what in ("turn", "offset"):
        assert sum(v["queries"] for v in b[what].values()) == len(q)
        assert all(v["recall@10"] in (None, 1.0) for v in b[what].values())
    # the laps are 0.05 m apart (sigma) and face alike: the easiest revisit is close and straight
    assert b["turn"]["0-10 deg"]["queries"] == len(q) and b["offset"]["0.0-0.3 m"]["queries"] > 0.9 * len(q)


def test_monotone_mlp_scores_self_highest_after_training():
    g = torch.Generator().manual_seed(0)
    emb = torch.randn(900, 32, generator=g)
    # triples that reward an asymmetric, non-metric preference: the projection must still
    # leave s(q, q) the maximum
    pool = {"q": emb[:300], "a": emb[300:600] + 3.0, "b": emb[600:], "y": torch.ones(300),
            "diff": torch.rand(300, generator=g), "la": torch.full((300,), float("nan")),
            "lb": torch.full((300,), float("nan")), "log": torch.zeros(300, dtype=torch.int64)}
    m, info = simmod.train_similarity(pool, 2.0, 0, max_epochs=20, log=lambda *a: None,
                                      distance_init=True, monotone=True)
    assert info["monotone"]
    W = m.l1.weight
    assert torch.equal(W[:64, :32], -W[:64, 32:]) and torch.equal(W[:64, :32], -W[64:, :32])
    assert float(m.l2.weight.min()) >= 0 and float(m.l3.weight.max()) <= 0
    with torch.no_grad():
        q = emb[:50]
        s_self = m(q, q)
        for k in range(50):
            s_all = m(q[k:k + 1].expand(900, -1), emb)
            assert float(s_self[k]) >= float(s_all.max()) - 1e-6
    # the exported JSON keeps it (float32, standardisation folded)
    j = simmod.to_json(m)
    sq = simmod.numpy_forward(j, q[:5].numpy(), q[:5].numpy())
    for k in range(5):
        sv = simmod.numpy_forward(j, np.repeat(q[k:k + 1].numpy(), 900, 0), emb.numpy())
        assert sq[k] >= sv.max() - 1e-6


def test_forward_error_bound_covers_any_float32_order():
    # a random network of the shipped shape with logits of a few units, evaluated in
    # float32 by numpy and by a sequential sum in reverse order: both within the certified
    # bound of the float64 value
    rng = np.random.default_rng(3)
    sizes = [(256, 64), (64, 256), (1, 64)]
    d = {"format": "l2v-similarity-mlp/1", "embedding_dim": 32,
         "layers": [{"weight": (rng.standard_normal(s) * 2 / np.sqrt(s[1])).astype(np.float32).tolist(),
                     "bias": (rng.standard_normal(s[0]) * 0.5).astype(np.float32).tolist()}
                    for s in sizes]}
    q = (rng.standard_normal((200, 32)) * 4).astype(np.float32)
    v = (rng.standard_normal((200, 32)) * 4).astype(np.float32)

    def forward(x, dot, dtype):
        for k, layer in enumerate(d["layers"]):
            W = np.array(layer["weight"], dtype=np.float32).astype(dtype)
            b = np.array(layer["bias"], dtype=np.float32).astype(dtype)
            x = dot(x.astype(dtype), W) + b
            x = np.maximum(x, 0) if k < 2 else 1 / (1 + np.exp(-x))
        return x[:, 0]

    def reversed_sum(x, W):          # float32, one term at a time, last input first
        acc = np.zeros((x.shape[0], W.shape[0]), dtype=np.float32)
        for i in reversed(range(W.shape[1])):
            acc = acc + x[:, i:i + 1] * W[None, :, i]
        return acc

    x = np.concatenate([q, v], 1)
    exact = forward(x.astype(np.float64), lambda a, W: a @ W.T, np.float64)
    bound = simmod.forward_error_bound(d, q, v)
    for got in (simmod.numpy_forward(d, q, v).astype(np.float64),
                forward(x, reversed_sum, np.float32).astype(np.float64)):
        assert np.all(np.abs(got - exact) <= bound)
    # a worst case (every rounding error aligned through three layers), far below the
    # scores' range: ~0.02 on this network, 1-2e-4 on the shipped one (models/)
    assert 0 < float(bound.max()) < 0.05
