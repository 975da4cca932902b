"""Partial-scan queries (Table III) for the head: the injection port of templates.rs, the
Table III-like precision, and the query-gated first layer (self-best, cascade-monotone)."""
import json
import math

import numpy as np
import torch

from conftest import REPO
from l2v_training import partial as partialmod
from l2v_training import similarity as simmod

INC = math.pi / 180.0
AMIN = -math.pi / 2


def scan(f):
    """templates.rs test_util::scan: 181 beams over 180 deg, range_max 30."""
    return np.array([f(AMIN + i * INC) for i in range(181)], np.float32)


def _inject(target, src, first, last, rot, sigma, seed=1):
    return partialmod.inject(target, AMIN, INC, 30.0, src, AMIN, INC, 30.0, first, last, rot, sigma,
                             np.random.default_rng(seed))


def test_identical_injection_copies_the_window():
    target = scan(lambda a: 2.0)
    src = scan(lambda a: 5.0 if a > 0 else 1.0)
    got = _inject(target, src, 80, 120, 0.0, 0.0)
    want = np.where((np.arange(181) >= 80) & (np.arange(181) <= 120), src, target)
    assert np.array_equal(got, want)


def test_rotation_moves_it_and_no_return_stays_no_return():
    target = scan(lambda a: 2.0)
    src = scan(lambda a: np.inf if a > 0 else 1.0)
    got = _inject(target, src, 80, 100, math.radians(10.0), 0.0)      # beam i lands on i + 10
    assert got[89] == 2.0 and got[90] == 1.0 and got[100] == 1.0
    assert np.isinf(got[101]) and got[111] == 2.0
    noisy = _inject(target, src, 80, 100, 0.0, 0.05)
    assert (np.abs(noisy[80:91] - 1.0) < 0.3).all() and (noisy[80:91] != 1.0).any()


def test_table3_precision_counts_injected_rows_in_the_top_k():
    # 2-d "embeddings": the injected rows sit at the query, the rest far away
    db = torch.tensor([[5.0, 5.0]] * 20)
    tset = [{"variant": v, "template": "t", "q": torch.zeros(2), "at": torch.arange(4),
             "inj": torch.zeros(4, 2)} for v in partialmod.NOISED]
    r = partialmod.table3_precision(partialmod.l2_score, db, tset, k=8)
    assert r["mean"] == {"identical": 0.5, "noised": 0.5}        # 4 of the top 8
    r = partialmod.table3_precision(partialmod.l2_score, db, tset, k=4)
    assert r["mean"]["identical"] == 1.0


def _monotone_in_cascade_sense(m):
    return bool((m.l2.weight >= 0).all()) and bool((m.l3.weight <= 0).all())


def test_query_gated_head_is_self_best_for_any_weights():
    torch.manual_seed(3)
    for h1 in (128, 256):
        m = simmod.SimilarityMLP(h1=h1)
        for p in m.parameters():
            p.data.normal_(0, 1)
        partner = simmod.l2_like_partners(h1, 32)
        assert torch.equal(partner[partner], torch.arange(h1))
        simmod.project_query_gated(m, partner)
        assert _monotone_in_cascade_sense(m)
        # the first layer does see q: not a function of q - v alone
        D = 32
        W1 = m.l1.weight.detach()
        assert float((W1[:, :D] + W1[:, D:]).abs().max()) > 0.1
        q = torch.randn(256, D)
        with torch.no_grad():
            sq = m.logit(q, q)
            for _ in range(20):
                v = q + torch.randn(256, D) * float(torch.rand(1)) * 3
                assert bool((sq >= m.logit(q, v) - 1e-4 * sq.abs().clamp_min(1)).all())
        # the projection is idempotent (the nearest such weights)
        before = {k: v.clone() for k, v in m.state_dict().items()}
        simmod.project_query_gated(m, partner)
        assert all(torch.allclose(before[k], v, atol=1e-6) for k, v in m.state_dict().items())


def test_mirrored_head_symmetrises_the_shipped_head():
    v3 = simmod.from_json(json.loads((REPO / "models" / "similarity.json").read_text()))
    m, partner = simmod.mirrored_head(v3)
    assert m.l1.out_features == 2 * v3.l1.out_features
    before = {k: v.clone() for k, v in m.state_dict().items()}
    simmod.project_query_gated(m, partner)          # v3 is already of that form
    assert all(torch.allclose(before[k], v, atol=1e-6) for k, v in m.state_dict().items())
    assert _monotone_in_cascade_sense(m)
    g = torch.Generator().manual_seed(0)
    q, v = torch.randn(500, 32, generator=g), torch.randn(500, 32, generator=g)
    with torch.no_grad():
        # layer 2 sees the mean of v3's layer-2 inputs for (q, v) and (v, q)
        h = lambda mm, a, b: mm.l2(torch.relu(mm.l1(torch.cat([a, b], 1))))
        assert torch.allclose(h(m, q, v), 0.5 * (h(v3, q, v) + h(v3, v, q)), atol=1e-4)
