"""The layers every segmentation net shares."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def block(c_in: int, c_out: int) -> nn.Sequential:
    """Two 3x3 conv (padding 1) + BN + ReLU."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
                         nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


def up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Bilinear resampling of x to like's height and width."""
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


class UNetWiring(nn.Module):
    """The U-net of Ronneberger et al. as wiring: five levels of ``make_block(c_in, c_out)`` with
    channels doubling from ``base`` and max-pooling between them, dropout on the deepest map, then
    level by level bilinear up-sampling, the skip (through ``gates[i](deep, skip)`` when gated)
    concatenated, and a block back to the level's width; 1x1 conv to one logit."""

    def __init__(self, make_block, in_channels: int = 2, base: int = 8, dropout: float = 0.5,
                 make_gate=None) -> None:
        super().__init__()
        c = [base, 2 * base, 4 * base, 8 * base, 16 * base]
        self.enc = nn.ModuleList([make_block(in_channels, c[0])] + [make_block(c[i], c[i + 1]) for i in range(4)])
        self.drop = nn.Dropout2d(dropout)
        if make_gate is not None:
            self.gates = nn.ModuleList([make_gate(c[i + 1], c[i]) for i in (3, 2, 1, 0)])
        self.dec = nn.ModuleList([make_block(c[i + 1] + c[i], c[i]) for i in (3, 2, 1, 0)])
        self.head = nn.Conv2d(c[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        h = x
        for i, enc in enumerate(self.enc):
            h = enc(h if i == 0 else F.max_pool2d(h, 2))
            skips.append(h)
        h = self.drop(skips.pop())
        gates = getattr(self, "gates", [None] * len(self.dec))
        for gate, dec in zip(gates, self.dec):
            s = skips.pop()
            h = dec(torch.cat([up(h, s), s if gate is None else gate(h, s)], dim=1))
        return self.head(h)
