"""The seed's improved U-net (Fig. 5-8), a plain U-net baseline, and the registry of every net (torch).

Improved U-net: layer 1 a standard block (two 3x3 conv, stride 1, padding 1, + BN + ReLU);
layers 2-5 max-pool then the block, two blocks at layers 3 and 5; channels double per layer
except layer 5 (unchanged), dropout 0.5 after layer 5. Layers 6-9: bilinear up-sampling x2,
the attention feature fusion module (AFFM) of the up-sampled deep map H and the shallow map L
of the same size, then a block that halves the channels. 1x1 conv to one channel and a sigmoid
(``forward`` returns logits; ``predict_proba`` the sigmoid; threshold 0.5).

AFFM (Fig. 6), as we read it: L' = L + SAM(L) (residual spatial attention), L'' = CAM(L'),
O = H * L'' + H + L'' (H multiplied by the attended shallow map, with the residual sums).
CAM (Fig. 7): global average pool, 1x1 conv, ReLU, 1x1 conv, sigmoid, times the input.
SAM (Fig. 8): channel max and mean, concatenated, 7x7 conv, sigmoid, times the input.

Plain U-net: the same encoder widths (one block per layer, channels doubling to layer 5),
up-sampling by bilinear interpolation and concatenation of the skip (Ronneberger et al.).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from peghole.perception.segment.baselines import DeepLabV3Plus, OktayAttentionUNet, R2UNet
from peghole.perception.segment.layers import UNetWiring, block, up as _up


class ChannelAttention(nn.Module):
    """CAM: GAP -> 1x1 conv -> ReLU -> 1x1 conv -> sigmoid, multiplied with the input."""

    def __init__(self, channels: int, reduction: int = 4) -> None:
        super().__init__()
        mid = max(channels // reduction, 1)
        self.fc = nn.Sequential(nn.Conv2d(channels, mid, 1), nn.ReLU(inplace=True), nn.Conv2d(mid, channels, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(self.fc(F.adaptive_avg_pool2d(x, 1)))


class SpatialAttention(nn.Module):
    """SAM: channel max and mean -> concat -> 7x7 conv -> sigmoid, multiplied with the input."""

    def __init__(self, kernel: int = 7) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = torch.cat([x.amax(dim=1, keepdim=True), x.mean(dim=1, keepdim=True)], dim=1)
        return x * torch.sigmoid(self.conv(d))


class AttentionFusion(nn.Module):
    """AFFM: O = H * CAM(L + SAM(L)) + H + CAM(L + SAM(L)); H and L have the same shape."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.sam = SpatialAttention()
        self.cam = ChannelAttention(channels)

    def forward(self, high: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
        if high.shape != low.shape:
            raise ValueError(f"AFFM needs H and L of one shape, got {tuple(high.shape)} and {tuple(low.shape)}")
        low = self.cam(low + self.sam(low))
        return high * low + high + low


class AttentionUNet(nn.Module):
    """The improved U-net (module docstring); input (B, in_channels, H, W), H and W divisible by 16."""

    def __init__(self, in_channels: int = 2, base: int = 8, dropout: float = 0.5) -> None:
        super().__init__()
        c = [base, 2 * base, 4 * base, 8 * base]
        self.enc1 = block(in_channels, c[0])
        self.enc2 = block(c[0], c[1])
        self.enc3 = nn.Sequential(block(c[1], c[2]), block(c[2], c[2]))
        self.enc4 = block(c[2], c[3])
        self.enc5 = nn.Sequential(block(c[3], c[3]), block(c[3], c[3]))
        self.drop = nn.Dropout2d(dropout)
        self.fuse = nn.ModuleList([AttentionFusion(c[3]), AttentionFusion(c[2]), AttentionFusion(c[1]),
                                   AttentionFusion(c[0])])
        self.dec = nn.ModuleList([block(c[3], c[2]), block(c[2], c[1]), block(c[1], c[0]), block(c[0], c[0])])
        self.head = nn.Conv2d(c[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s1 = self.enc1(x)
        s2 = self.enc2(F.max_pool2d(s1, 2))
        s3 = self.enc3(F.max_pool2d(s2, 2))
        s4 = self.enc4(F.max_pool2d(s3, 2))
        h = self.drop(self.enc5(F.max_pool2d(s4, 2)))
        for fuse, dec, skip in zip(self.fuse, self.dec, (s4, s3, s2, s1)):
            h = dec(fuse(_up(h, skip), skip))
        return self.head(h)


class PlainUNet(UNetWiring):
    """The baseline U-net with concatenated skips (module docstring)."""

    def __init__(self, in_channels: int = 2, base: int = 8, dropout: float = 0.5) -> None:
        super().__init__(block, in_channels, base, dropout)


# ours, then the seed's comparison networks (Table 1 of seed 002; baselines.py)
ARCHITECTURES = {"attention_unet": AttentionUNet, "unet": PlainUNet, "oktay_attention_unet": OktayAttentionUNet,
                 "r2unet": R2UNet, "deeplabv3plus": DeepLabV3Plus}


def build_model(arch: str, in_channels: int = 2, base: int = 8) -> nn.Module:
    if arch not in ARCHITECTURES:
        from peghole.errors import ConfigError

        raise ConfigError(f"unknown architecture {arch!r}; choose one of {sorted(ARCHITECTURES)}")
    return ARCHITECTURES[arch](in_channels=in_channels, base=base)
