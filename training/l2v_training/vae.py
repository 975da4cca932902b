"""Convolutional VAE of the paper (section IV): 256x256 bitmap -> (mean, logvar) in R^32.

Encoder: 4 conv layers (ReLU) + 2 fully connected layers; the last one outputs 64 numbers
= mean | logvar.  Decoder: 2 fully connected + 4 transposed convolutions, HardTanh output.
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

LATENT = 32
# channel widths of the 4 conv layers (decoder mirrors them).  Half of the widths first
# suggested (16/32/64/64): ~1/4 of the FLOPs; on the 2 shared CPU cores a training batch of
# 128 took 0.9-1.35 s instead of 1.75 s (measured back to back).
C1, C2, C3, C4 = 8, 16, 32, 32
FLAT = C4 * 8 * 8

ARCH = {
    "input": [1, 256, 256],
    "encoder": [
        {"op": "conv", "in": 1, "out": C1, "kernel": 4, "stride": 4, "padding": 0},   # 64x64
        {"op": "conv", "in": C1, "out": C2, "kernel": 4, "stride": 2, "padding": 1},  # 32x32
        {"op": "conv", "in": C2, "out": C3, "kernel": 4, "stride": 2, "padding": 1},  # 16x16
        {"op": "conv", "in": C3, "out": C4, "kernel": 4, "stride": 2, "padding": 1},  # 8x8
        {"op": "fc", "in": FLAT, "out": 256},
        {"op": "fc", "in": 256, "out": 2 * LATENT, "note": "mean | logvar"},
    ],
    "decoder": [
        {"op": "fc", "in": LATENT, "out": 256},
        {"op": "fc", "in": 256, "out": FLAT},
        {"op": "convT", "in": C4, "out": C3, "kernel": 4, "stride": 2, "padding": 1},
        {"op": "convT", "in": C3, "out": C2, "kernel": 4, "stride": 2, "padding": 1},
        {"op": "convT", "in": C2, "out": C1, "kernel": 4, "stride": 2, "padding": 1},
        {"op": "convT", "in": C1, "out": 1, "kernel": 4, "stride": 4, "padding": 0},
        {"op": "hardtanh"},
    ],
    "activation": "relu",
    "latent_dim": LATENT,
}


class Encoder(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(1, C1, 4, 4, 0)
        self.c2 = nn.Conv2d(C1, C2, 4, 2, 1)
        self.c3 = nn.Conv2d(C2, C3, 4, 2, 1)
        self.c4 = nn.Conv2d(C3, C4, 4, 2, 1)
        self.f1 = nn.Linear(FLAT, 256)
        self.f2 = nn.Linear(256, 2 * LATENT)

    def forward(self, x):
        x = F.relu(self.c1(x))
        x = F.relu(self.c2(x))
        x = F.relu(self.c3(x))
        x = F.relu(self.c4(x))
        x = F.relu(self.f1(torch.flatten(x, 1)))
        h = self.f2(x)
        return h[:, :LATENT], h[:, LATENT:]


class Decoder(nn.Module):
    def __init__(self):
        super().__init__()
        self.f1 = nn.Linear(LATENT, 256)
        self.f2 = nn.Linear(256, FLAT)
        self.d1 = nn.ConvTranspose2d(C4, C3, 4, 2, 1)
        self.d2 = nn.ConvTranspose2d(C3, C2, 4, 2, 1)
        self.d3 = nn.ConvTranspose2d(C2, C1, 4, 2, 1)
        self.d4 = nn.ConvTranspose2d(C1, 1, 4, 4, 0)

    def forward(self, z):
        x = F.relu(self.f1(z))
        x = F.relu(self.f2(x)).view(-1, C4, 8, 8)
        x = F.relu(self.d1(x))
        x = F.relu(self.d2(x))
        x = F.relu(self.d3(x))
        z = self.d4(x)
        if self.training and torch.is_grad_enabled():
            # HardTanh in the forward pass, straight-through (identity) gradient in the
            # backward pass, so that saturated pixels on the wrong side still learn.
            return z + (F.hardtanh(z) - z).detach()
        return F.hardtanh(z)


class VAE(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = Encoder()
        self.decoder = Decoder()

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
