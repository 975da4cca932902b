"""Convolutional VAE of the paper (section IV): 256x256 bitmap -> (mean, logvar) in R^32.

Encoder: 4 conv layers (ReLU) + 2 fully connected layers; the last one outputs 64 numbers
= mean | logvar.  Decoder: 2 fully connected + 4 transposed convolutions, HardTanh output.
"""
from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

LATENT = 32
# channel widths of the 4 conv layers (decoder mirrors them); ``--widths`` picks others (the
# manifest records them).  8/16/32/32 was v1's choice on fp32 (a quarter of the FLOPs of
# 16/32/64/64); with bf16 autocast the wider model costs about what the narrow one did.
WIDTHS = (8, 16, 32, 32)


def arch(widths=WIDTHS) -> dict:
    c1, c2, c3, c4 = widths
    flat = c4 * 8 * 8
    return {
        "input": [1, 256, 256],
        "encoder": [
            {"op": "conv", "in": 1, "out": c1, "kernel": 4, "stride": 4, "padding": 0},   # 64x64
            {"op": "conv", "in": c1, "out": c2, "kernel": 4, "stride": 2, "padding": 1},  # 32x32
            {"op": "conv", "in": c2, "out": c3, "kernel": 4, "stride": 2, "padding": 1},  # 16x16
            {"op": "conv", "in": c3, "out": c4, "kernel": 4, "stride": 2, "padding": 1},  # 8x8
            {"op": "fc", "in": flat, "out": 256},
            {"op": "fc", "in": 256, "out": 2 * LATENT, "note": "mean | logvar"},
        ],
        "decoder": [
            {"op": "fc", "in": LATENT, "out": 256},
            {"op": "fc", "in": 256, "out": flat},
            {"op": "convT", "in": c4, "out": c3, "kernel": 4, "stride": 2, "padding": 1},
            {"op": "convT", "in": c3, "out": c2, "kernel": 4, "stride": 2, "padding": 1},
            {"op": "convT", "in": c2, "out": c1, "kernel": 4, "stride": 2, "padding": 1},
            {"op": "convT", "in": c1, "out": 1, "kernel": 4, "stride": 4, "padding": 0},
            {"op": "hardtanh"},
        ],
        "activation": "relu",
        "latent_dim": LATENT,
        "widths": list(widths),
    }


ARCH = arch()


def widths_of(state_dict) -> tuple:
    """Conv widths of a saved VAE/encoder state dict (keys ``[encoder.]c1.weight`` ...)."""
    pre = "encoder." if "encoder.c1.weight" in state_dict else ""
    return tuple(int(state_dict[f"{pre}c{k}.weight"].shape[0]) for k in (1, 2, 3, 4))


def _full(t: torch.Tensor) -> torch.Tensor:
    """bf16 autocast outputs back to float32 (losses and the embedding are fp32)."""
    return t.float() if t.dtype in (torch.bfloat16, torch.float16) else t


class Encoder(nn.Module):
    """``sphere`` > 0: the mean is put on the sphere of that radius (``--mean-sphere``), so L2
    between embeddings ranks as cosine does and a contrastive loss cannot win by scaling the
    space; 0 (every bundle before it): the raw mean.  A buffer, so it travels with the state
    dict and the exported graph; state dicts without it load as 0."""

    def __init__(self, widths=WIDTHS, sphere: float = 0.0):
        super().__init__()
        c1, c2, c3, c4 = widths
        self.register_buffer("sphere", torch.tensor(float(sphere)))
        self.c1 = nn.Conv2d(1, c1, 4, 4, 0)
        self.c2 = nn.Conv2d(c1, c2, 4, 2, 1)
        self.c3 = nn.Conv2d(c2, c3, 4, 2, 1)
        self.c4 = nn.Conv2d(c3, c4, 4, 2, 1)
        self.f1 = nn.Linear(c4 * 8 * 8, 256)
        self.f2 = nn.Linear(256, 2 * LATENT)

    def forward(self, x):
        x = F.relu(self.c1(x))
        x = F.relu(self.c2(x))
        x = F.relu(self.c3(x))
        x = F.relu(self.c4(x))
        # flatten in NCHW order whatever the memory format (the ONNX graph flattens NCHW)
        x = F.relu(self.f1(torch.flatten(x.contiguous(), 1)))
        # the mean head in fp32 even under bf16 autocast (3 significant digits are too few
        # for distances between embeddings; the layer is tiny)
        with torch.autocast("cpu", enabled=False):
            h = self.f2(_full(x))
        mu = h[:, :LATENT]
        if float(self.sphere) > 0:
            mu = F.normalize(mu, dim=1, eps=1e-6) * self.sphere
        return mu, h[:, LATENT:]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        state_dict.setdefault(prefix + "sphere", torch.tensor(0.0))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class Decoder(nn.Module):
    def __init__(self, widths=WIDTHS):
        super().__init__()
        c1, c2, c3, c4 = widths
        self.c4 = c4
        self.f1 = nn.Linear(LATENT, 256)
        self.f2 = nn.Linear(256, c4 * 8 * 8)
        self.d1 = nn.ConvTranspose2d(c4, c3, 4, 2, 1)
        self.d2 = nn.ConvTranspose2d(c3, c2, 4, 2, 1)
        self.d3 = nn.ConvTranspose2d(c2, c1, 4, 2, 1)
        self.d4 = nn.ConvTranspose2d(c1, 1, 4, 4, 0)
        # True: forward returns the pre-HardTanh output (for ``fused_vae_loss``)
        self.raw_output = False

    def forward(self, z):
        x = F.relu(self.f1(z))
        x = F.relu(self.f2(x)).view(-1, self.c4, 8, 8)
        if self.d1.weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)
        x = F.relu(self.d1(x))
        x = F.relu(self.d2(x))
        x = F.relu(self.d3(x))
        z = _full(self.d4(x))
        if self.raw_output:
            return z
        if self.training and torch.is_grad_enabled():
            # HardTanh in the forward pass, straight-through (identity) gradient in the
            # backward pass, so that saturated pixels on the wrong side still learn.
            return z + (F.hardtanh(z) - z).detach()
        return F.hardtanh(z)


class VAE(nn.Module):
    def __init__(self, widths=WIDTHS, sphere: float = 0.0):
        super().__init__()
        self.widths = tuple(widths)
        self.encoder = Encoder(widths, sphere)
        self.decoder = Decoder(widths)

    def forward(self, x):
        mu, logvar = self.encoder(x)
        std = torch.exp(0.5 * logvar)
        z = mu + std * torch.randn_like(std)
        return self.decoder(z), mu, logvar

    @torch.no_grad()
    def embed(self, x):
        return self.encoder(x)[0]

    @torch.no_grad()
    def decode_prob(self, z):
        """Decoder output mapped from HardTanh [-1, 1] to occupancy in [0, 1]."""
        return (self.decoder(z) + 1.0) * 0.5


class MeanEncoder(nn.Module):
    """The exported graph: bitmap -> embedding (the VAE's mean head only)."""

    def __init__(self, enc: Encoder):
        super().__init__()
        self.enc = enc

    def forward(self, bitmap):
        return self.enc(bitmap)[0]


MISS_WEIGHT = 50.0   # missing a return (target 1, output 0)
FALSE_WEIGHT = 1.0   # false return (target 0, output 1)


def vae_loss(out, target, mu, logvar, kl_weight: float = 1.0):
    """Weighted squared error on p = (hardtanh + 1) / 2 in [0, 1] (weights 50 : 1 for
    occupied : empty target pixels), summed over pixels, plus the KL divergence to N(0, I)
    summed over the 32 latent dimensions; both averaged over the batch.

    Squared error (not BCE) because the HardTanh output reaches exactly 0 and 1, where BCE
    is infinite.  In training the decoder's HardTanh passes gradients straight through
    (see ``Decoder.forward``): a target-1 pixel saturated at 0 still gets pushed up.  Returns (total, reconstruction, kl) per sample."""
    p = (out + 1.0) * 0.5
    w = FALSE_WEIGHT + (MISS_WEIGHT - FALSE_WEIGHT) * target
    rec = (w * (p - target) ** 2).flatten(1).sum(1).mean()
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
    return rec + kl_weight * kl, rec, kl


class _FusedRecLoss(torch.autograd.Function):
    """Per-sample reconstruction loss of ``vae_loss`` from the decoder's pre-HardTanh output
    z, in a few passes over the [B, 65536] pixels instead of ~15 (the elementwise loss was a
    third of a bf16 training step).  Same values; gradient dL/dz = w (p - t), i.e. HardTanh
    passed straight through as in ``Decoder.forward``."""

    @staticmethod
    def forward(ctx, z, target):
        d = torch.clamp(z, -1.0, 1.0)
        d.add_(1.0).mul_(0.5).sub_(target)                     # p - t
        wd = torch.addcmul(d, d, target, value=MISS_WEIGHT - FALSE_WEIGHT)  # w (p - t), FALSE_WEIGHT = 1
        B = z.shape[0]
        per = torch.bmm(wd.reshape(B, 1, -1), d.reshape(B, -1, 1)).reshape(B)
        ctx.save_for_backward(wd)
        return per

    @staticmethod
    def backward(ctx, g):
        (wd,) = ctx.saved_tensors
        return wd * g.reshape(-1, *([1] * (wd.dim() - 1))), None


assert FALSE_WEIGHT == 1.0  # _FusedRecLoss writes w = 1 + (MISS - 1) t


def fused_vae_loss(zraw, target, mu, logvar, kl_weight: float = 1.0):
    """``vae_loss`` from the raw decoder output (``Decoder.raw_output = True``); also returns
    the per-sample reconstruction loss."""
    per = _FusedRecLoss.apply(zraw, target.to(zraw.dtype))
    rec = per.mean()
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
    return rec + kl_weight * kl, rec, kl


class MetricHead(nn.Module):
    """Temperature of the pair loss: logits = -||mu_a - mu_b||^2 / (tau * max(m, floor)),
    m = the batch's mean squared distance (no gradient).  Squared Euclidean distance, not
    cosine: the extension's epsilon-graph and the MLP see the raw mean, so L2 on it is what
    should carry "same place".  Relative to m, the loss does not depend on the scale of the
    embedding, which the VAE (KL against reconstruction) sets; but below ``floor`` it does:
    early in training the KL term collapses the posterior (all means equal, the decoder
    ignores z: measured, per-dimension std 1e-6 after 150 steps), and a purely relative loss
    would follow it into a space too small for bf16 and for the epsilon estimate.  The floor
    keeps mean squared distances >= ``floor`` (v1's embeddings: ~50).  tau is fixed (a
    learnable one could shrink instead of the embedding spreading)."""

    def __init__(self, tau: float = 0.1, floor: float = 8.0):
        super().__init__()
        self.register_buffer("tau_", torch.tensor(float(tau)))
        self.register_buffer("floor", torch.tensor(float(floor)))

    def tau(self):
        return self.tau_


def pair_nce_loss(mu, partner, neg_ok, head: MetricHead, sphere: float = 0.0):
    """InfoNCE over a batch: row r's positive is column partner[r] (rows with partner < 0,
    the hard negatives, only serve as negatives); columns with neg_ok[r, c] False (the row
    itself, scans of the same place or the same scan) are left out of the softmax.
    Returns (loss, accuracy of the positive being the row's nearest allowed column)."""
    mu = _full(mu)
    d2 = ((mu[:, None, :] - mu[None, :, :]) ** 2).sum(-1)
    B = mu.shape[0]
    if sphere > 0:
        # on the sphere of radius R, d2 = 2 R^2 (1 - cos): logits = cos / tau up to a constant
        scale = torch.tensor(2.0 * sphere * sphere)
    else:
        scale = torch.clamp(d2.detach().sum() / max(B * (B - 1), 1), min=float(head.floor))
    logits = -d2 / (head.tau() * scale)
    rows = partner >= 0
    pos = torch.zeros(B, B, dtype=torch.bool)
    pos[torch.arange(B)[rows], partner[rows]] = True
    logits = logits.masked_fill(~(neg_ok | pos), float("-inf"))
    lr, tgt = logits[rows], partner[rows]
    loss = F.cross_entropy(lr, tgt)
    acc = (lr.argmax(1) == tgt).float().mean()
    return loss, acc


def autocast(enabled: bool):
    """bf16 autocast on CPU for the training forward pass (convolutions and matmuls in
    bfloat16 on AVX512-BF16/AMX, master weights, losses and the exported model fp32)."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 matmuls natively (AVX512-BF16 or AMX, Linux flags).
    Without them bf16 autocast is emulated: measured on an AMD EPYC without either (session 7),
    a 16/32/64/64 step of 128 took ~12 CPU s in bf16 against 2.4 s in fp32."""
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return True        # not Linux: assume the documented machines
    return any(f in flags for f in ("avx512_bf16", "amx_bf16"))


def to_channels_last(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)
