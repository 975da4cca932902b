"""`--mean-sphere`: the VAE mean on a sphere (L2 ranks as cosine), its export and loading."""
import numpy as np
import torch

from l2v_training import export as ex
from l2v_training import vae as vaemod


def _bitmaps(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((n, 1, 256, 256)) < 0.01).astype(np.float32)


def test_the_mean_lies_on_the_sphere_and_the_onnx_graph_agrees(tmp_path):
    torch.manual_seed(0)
    enc = vaemod.Encoder((4, 8, 8, 8), sphere=5.0).eval()
    x = _bitmaps(6)
    with torch.no_grad():
        mu = enc(torch.from_numpy(x))[0].numpy()
    assert np.allclose(np.linalg.norm(mu, axis=1), 5.0, rtol=1e-5)
    p = tmp_path / "encoder.onnx"
    ex.write_encoder(enc, p)
    assert ex.check_onnx_matches_torch(p, enc, x) <= 1e-5
    got = ex.OnnxEncoder(p).embed(x).numpy()
    assert np.allclose(np.linalg.norm(got, axis=1), 5.0, rtol=1e-5)


def test_the_sphere_travels_with_the_state_dict_and_old_ones_load_as_raw_means():
    torch.manual_seed(1)
    a = vaemod.VAE((4, 8, 8, 8), sphere=3.0)
    b = vaemod.VAE((4, 8, 8, 8))
    b.load_state_dict(a.state_dict())
    assert float(b.encoder.sphere) == 3.0
    old = {k: v for k, v in a.state_dict().items() if k != "encoder.sphere"}
    c = vaemod.VAE((4, 8, 8, 8), sphere=3.0)
    c.load_state_dict(old)                      # a bundle from before the option
    assert float(c.encoder.sphere) == 0.0
    x = torch.from_numpy(_bitmaps(3, 2))
    with torch.no_grad():
        raw = c.encoder(x)[0]
        # the raw mean is the unnormalised one of the same weights
        assert torch.allclose(raw / raw.norm(dim=1, keepdim=True) * 3.0, a.encoder(x)[0], atol=1e-5)


def test_pair_logits_on_the_sphere_are_cosines_over_tau():
    mu = torch.nn.functional.normalize(torch.randn(6, vaemod.LATENT), dim=1) * 5.0
    partner = torch.tensor([1, 0, 3, 2, -1, -1])
    ok = ~torch.eye(6, dtype=torch.bool)
    head = vaemod.MetricHead(tau=0.1)
    loss, _ = vaemod.pair_nce_loss(mu, partner, ok, head, sphere=5.0)
    cos = (mu @ mu.T) / 25.0
    logits = (cos / 0.1).masked_fill(~ok, float("-inf"))[:4]
    want = torch.nn.functional.cross_entropy(logits, partner[:4])
    assert torch.allclose(loss, want, atol=1e-5)
