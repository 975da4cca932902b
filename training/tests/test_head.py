"""Model v3's similarity head (training/l2v_training/head.py) on synthetic data: the listwise
loss, the ranking-preserving logit calibration, the head's training on a loop log."""
import argparse
import json
import math
import warnings

import numpy as np
import pytest
import torch

from conftest import REPO
from l2v_training import export as ex
from l2v_training import head as headmod
from l2v_training import similarity as simmod

from test_v2 import loop_log


def test_multi_positive_nce_values():
    z = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 5.0]])
    pos = torch.tensor([[True, False, False], [False, False, False]])
    valid = torch.tensor([[True, True, False], [True, True, True]])
    # row 0: candidates 0, 1 only (2 is invalid); row 1 has no positive and is skipped
    want = math.log(math.exp(2.0) + 1.0) - 2.0
    assert simmod.multi_positive_nce(z, pos, valid).item() == pytest.approx(want, rel=1e-6)
    assert simmod.multi_positive_nce(z, pos & False, valid).item() == 0.0


def test_fit_logit_calibration_meets_medians_and_keeps_ranking():
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.normal(-3, 1, 5000), rng.normal(1, 1, 500)])
    y = np.concatenate([np.zeros(5000), np.ones(500)])
    a, c, info = simmod.fit_logit_calibration(z, y, z_self=2.5, z_far=-3.0, self_min=0.96, far_max=0.04)
    assert a > 0
    sig = lambda t: 1 / (1 + math.exp(-t))
    assert sig(a * 2.5 + c) >= 0.96 - 1e-9 and sig(a * -3.0 + c) <= 0.04 + 1e-9
    assert info["self"] == pytest.approx(sig(a * 2.5 + c))
    # an unconstrained-feasible case is plain Platt scaling: the reliability is calibrated
    s = 1 / (1 + np.exp(-(a * z + c)))
    rel = simmod.reliability(s, y)
    assert sum(n for n, _ in rel) == z.size
    hi = [f for n, f in rel[7:] if n > 50]
    lo = [f for n, f in rel[:2] if n > 50]
    assert min(hi) > max(lo)
    with pytest.raises(ValueError):
        simmod.fit_logit_calibration(z, np.zeros_like(y), 2.5, -3.0)
    with pytest.raises(ValueError):
        simmod.fit_logit_calibration(z, y, -3.0, 2.5)


def test_fold_logit_calibration_is_ranking_preserving():
    torch.manual_seed(0)
    m = simmod.SimilarityMLP(h1=128)
    allv = torch.randn(200, 32)
    simmod.init_distance_like(m, {"q": allv, "a": allv, "b": allv}, 0)
    simmod.project_monotone(m)
    q = allv[:1].expand(200, -1)
    z0 = m.logit(q, allv).detach()
    simmod.fold_logit_calibration(m, 2.0, 1.5)
    z1 = m.logit(q, allv).detach()
    assert torch.allclose(z1, 2.0 * z0 + 1.5, atol=1e-4)
    assert torch.equal(torch.argsort(z0, descending=True), torch.argsort(z1, descending=True))
    assert float(m.l3.weight.detach().max()) <= 0.0
    with pytest.raises(ValueError):
        simmod.fold_logit_calibration(m, 0.0, 1.0)


def test_parse_variants_wants_multiples_of_64():
    assert headmod.parse_variants("128:0.5,256:0") == [(128, 0.5), (256, 0.0)]
    for bad in ("100:0.5", "0:1", "128:-1"):
        with pytest.raises(ValueError):
            headmod.parse_variants(bad)


def _args(**kw):
    a = dict(queries=8, pairs=8, pair_weight=1.0, init="l2", positives=2, hard=6, random=4, lr=1e-2, val_every=0.0, seed=0,
             steps=0, val_steps=0, first_layer="difference", partial_weight=0.0, partial_batch=8,
             recall_floor=None)
    a.update(kw)
    return argparse.Namespace(**a)


@pytest.mark.parametrize("first_layer", ["difference", "query"])
def test_train_head_on_a_loop_log_keeps_self_best_and_learns_revisits(first_layer):
    lg = loop_log()
    # embeddings: the position along the loop (both laps agree) plus noise, so a revisit
    # is near in embedding space; the head must rank it above far scans
    rng = np.random.default_rng(1)
    n = len(lg)
    ang = 2 * np.pi * (np.arange(n) % (n // 2)) / (n // 2)
    base = np.stack([np.cos(ang), np.sin(ang)], 1) * 3.0
    emb = torch.from_numpy(np.concatenate([base, rng.normal(0, 0.3, (n, 30))], 1).astype(np.float32))
    d = headmod.LogData(lg, emb)
    assert len(d.queries) > 0 and d.hard.shape == (len(d.queries), min(headmod.HARD_POOL, n))
    # hard negatives are never within NEG_M of their query
    xy = d.ix.xy
    for t in range(0, len(d.queries), 25):
        i = d.queries[t]
        assert (np.hypot(*(xy[d.hard[t].numpy()] - xy[i]).T) > headmod.NEG_M).all()
    q, c, pos, valid, tgt = headmod.sample_batch(np.random.default_rng(0), [d], np.ones(1), _args())
    assert q.shape == (8, 32) and c.shape == (8, 12, 32) and pos[:, :2].any() and not pos[:, 2:].any()
    pool = {"q": emb[:50] + 0.01, "a": emb[:50], "b": emb[50:100],
            "la": torch.full((50,), simmod.SAME), "lb": torch.full((50,), float("nan"))}
    qidx = list(d.queries[:40])
    with warnings.catch_warnings(record=True) as caught:    # the logged losses are detached
        warnings.simplefilter("always")
        # query: + the partial-scan term on pairs (q = a noised part of a scan, pos = that scan)
        partial = {"q": emb[:50] * 0.5, "pos": emb[:50], "neg": emb[50:100]}
        model, info = headmod.train_head([d], {"subset": pool}, 64, 0.5, 1.0,
                                         _args(first_layer=first_layer, partial_weight=1.0),
                                         (lg, emb, qidx), log=lambda *a: None,
                                         partial=partial if first_layer == "query" else None)
    assert not [w for w in caught if "requires_grad" in str(w.message)]
    assert info["steps"] > 0 and info["best"]["recall@10"] >= info["history"][0]["recall@10"] - 1.0
    with torch.no_grad():
        for i in (0, 77, 250):
            s = model(emb[i][None].expand(n, -1), emb)
            assert float(s[i]) >= float(s.max())
    assert info["best"]["recall@10"] > 0.5
    assert bool((model.l2.weight >= 0).all()) and bool((model.l3.weight <= 0).all())   # the cascade's condition


def test_init_l2_like_ranks_like_l2_and_unpaired_projection_keeps_self_best():
    torch.manual_seed(0)
    allv = torch.randn(2000, 32) * 2.0 + 1.0
    m = simmod.SimilarityMLP(h1=256)
    info = simmod.init_l2_like(m, {"q": allv, "a": allv, "b": allv}, 0)
    assert info["thresholds_per_direction"] == 4
    simmod.project_monotone(m, paired=False)
    overlap = []
    for i in range(20):
        with torch.no_grad():
            s = m(allv[i][None].expand(2000, -1), allv).numpy()
        l2 = -(allv - allv[i]).norm(dim=1).numpy()
        overlap.append(len(set(np.argsort(-s)[:20]) & set(np.argsort(-l2)[:20])))
        assert s[i] == pytest.approx(simmod.IDENTICAL, abs=1e-4) and s[i] >= s.max()
    # 32 i.i.d. dimensions are the hard case (neighbours at nearly equal distances): 14.7 of
    # L2's top 20 on average with 4 knots per direction
    assert np.mean(overlap) >= 13
    # any weights, projected, keep s(q, q) the maximum
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p))
    simmod.project_monotone(m, paired=False)
    assert float(m.l1.bias.detach().max()) <= 0.0
    with torch.no_grad():
        for i in (0, 5, 17):
            s = m(allv[i][None].expand(2000, -1), allv)
            assert float(s[i]) >= float(s.max())
    with pytest.raises(ValueError):
        simmod.init_l2_like(simmod.SimilarityMLP(h1=96), {"q": allv, "a": allv, "b": allv}, 0)


def test_choose_variant_prefers_the_cheaper_head_when_alike():
    r = lambda h1, r10, r1: {"h1": h1, "best": {"recall@10": r10, "recall@1": r1}}
    assert headmod.choose_variant([r(256, 0.767, 0.58), r(512, 0.770, 0.59)], 0.01) == 0
    assert headmod.choose_variant([r(256, 0.740, 0.58), r(512, 0.770, 0.59)], 0.01) == 1
    assert headmod.choose_variant([r(256, 0.760, 0.50), r(256, 0.765, 0.40)], 0.01) == 1


def test_onnx_encoder_gives_the_reference_embeddings():
    """export.OnnxEncoder (head.py's embeddings, and --evaluate's without --vae) is the
    bundle's encoder: the shipped reference bitmaps give the reference embeddings."""
    from l2v_training import bitmap as bmp
    d = REPO / "models"
    ref = json.loads((d / "reference.json").read_text())
    x = np.stack([bmp.rasterize(np.array(s["ranges"], np.float64).astype(np.float32), s["angle_min"],
                                s["angle_increment"], s["range_max"], s["first_beam"], s["last_beam"])
                  for s in ref["scans"]])[:, None].astype(np.float32)
    enc = ex.OnnxEncoder(d / "encoder.onnx")
    want = np.array([s["embedding"] for s in ref["scans"]], np.float32)
    for got in (enc.embed(x), enc.embed(torch.from_numpy(x))):
        assert isinstance(got, torch.Tensor) and got.shape == (len(ref["scans"]), 32)
        assert float((got - torch.from_numpy(want)).abs().max()) <= 1e-5


def test_test_metrics_without_the_vae(data_dir):
    """`head --evaluate` without --vae: the test metrics are computed with the bundle's
    encoder.onnx (export.OnnxEncoder); no decoder, so no reconstruction numbers (the
    bundle's own stay in its manifest)."""
    from l2v_training.train import load_split
    split = load_split(True)
    args = argparse.Namespace(vae=None, smoke=True, seed=0, threads=1)
    enc = ex.OnnxEncoder(REPO / "models" / "encoder.onnx")
    f = headmod._test_metrics(args, split, split.get("limit"), enc, log=lambda *a: None)
    sim = simmod.from_json(json.loads((REPO / "models" / "similarity.json").read_text())).eval()
    m = f(sim)
    assert "reconstruction" not in m and m["eval_config"]["recon_scans"] == 0
    pr = m["place_retrieval"]
    assert set(pr) == {"fullrate/fr079", "fullrate/mit_csail"}
    assert all(0 < r["database"] <= split["limit"] for r in pr.values())
    assert {"mixing", "rotation", "injection"} <= set(m["triples"])
    for t in m["triples"].values():
        assert t["triples"] > 0 and 0 <= t["laser2vec"] <= 1
    assert set(m["mnss"]) == {"laser2vec", "embedding_l2", "raw_scan"}
