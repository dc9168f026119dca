"""The seed's comparison networks (seed 002 Table 1), built small for its 160x128 depth images and
trained exactly as ours (``train.py``): same data, loss, optimiser, epochs.

* **Attention U-Net** (Oktay et al. 2018, "Attention U-Net: learning where to look for the
  pancreas"): a U-net whose skip connections pass through additive attention gates,
  ``a = sigmoid(psi(relu(W_g g + W_x x)))``, ``x' = a x`` (their eq. 1-2), where g is the gating
  signal from the coarser decoder level; the gated skip is concatenated with the up-sampled map.
* **R2U-Net** (Alom et al. 2018, "Recurrent residual convolutional neural network based on U-Net"):
  every block is a recurrent residual unit, a 1x1 conv to the block width then two recurrent
  convolutional layers, each ``h(t) = relu(bn(conv(x + h(t-1))))`` unrolled t = 2 steps (their
  eq. 1-3), and the block's input added back (the residual).
* **DeepLabV3+** (Chen et al. 2018, "Encoder-decoder with atrous separable convolution"): a small
  residual backbone at output stride 8, atrous spatial pyramid pooling (1x1, three 3x3 at
  dilations 2/4/6 — the paper's 6/12/18 scaled to a 20x16 feature map — and image pooling), and
  the decoder that up-samples 2x, concatenates the stride-4 low-level features reduced by a 1x1
  conv, refines with two 3x3 convs and up-samples 4x to the input. torchvision's DeepLabV3 is not
  the "+" variant and needs a ResNet-50; this keeps the design at the size of the other nets.

All take (B, in_channels, H, W) with H and W divisible by 16 and return logits (B, 1, H, W).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from peghole.perception.segment.layers import UNetWiring, block, up as _up


class AttentionGate(nn.Module):
    """Oktay's additive attention gate: x' = x * sigmoid(psi(relu(W_g g + W_x x))), g resampled to x."""

    def __init__(self, c_gate: int, c_skip: int, c_mid: int) -> None:
        super().__init__()
        self.w_g = nn.Sequential(nn.Conv2d(c_gate, c_mid, 1, bias=False), nn.BatchNorm2d(c_mid))
        self.w_x = nn.Sequential(nn.Conv2d(c_skip, c_mid, 1, bias=False), nn.BatchNorm2d(c_mid))
        self.psi = nn.Sequential(nn.Conv2d(c_mid, 1, 1), nn.BatchNorm2d(1))

    def forward(self, g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        a = torch.sigmoid(self.psi(F.relu(self.w_g(_up(g, x)) + self.w_x(x))))  # eq. 1-2 of Oktay et al.
        return x * a


class OktayAttentionUNet(UNetWiring):
    """U-net (plain U-net's widths) with an attention gate on every skip connection; the gating
    signal is the coarser decoder map."""

    def __init__(self, in_channels: int = 2, base: int = 8, dropout: float = 0.5) -> None:
        super().__init__(block, in_channels, base, dropout,
                         make_gate=lambda c_gate, c_skip: AttentionGate(c_gate, c_skip, max(c_skip // 2, 1)))


class RecurrentConv(nn.Module):
    """Alom's recurrent convolutional layer: h(0) = f_0(x), h(t) = f_t(x + h(t-1)), f_t = ReLU(BN_t(conv));
    the feed-forward and recurrent weights tied in one conv (as the common open implementations do;
    eq. 1-3 writes them apart), one BatchNorm per unrolled step: a BN shared by the steps keeps
    running statistics of three different inputs, and the net trained with it scored Dice 0 in
    eval mode (train loss 2.4e-4, val loss 0.065, 50 epochs)."""

    def __init__(self, channels: int, steps: int = 2) -> None:
        super().__init__()
        self.steps = steps
        self.conv = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
        self.bns = nn.ModuleList([nn.BatchNorm2d(channels) for _ in range(steps + 1)])

    def f(self, x: torch.Tensor, t: int = 0) -> torch.Tensor:
        return F.relu(self.bns[min(t, len(self.bns) - 1)](self.conv(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.f(x, 0)
        for t in range(1, self.steps + 1):
            h = self.f(x + h, t)  # eq. 1-3 of Alom et al., unrolled
        return h


class RecurrentResidualBlock(nn.Module):
    """RRCNN block: 1x1 conv to the width, two recurrent conv layers, the 1x1 output added back."""

    def __init__(self, c_in: int, c_out: int, steps: int = 2) -> None:
        super().__init__()
        self.proj = nn.Conv2d(c_in, c_out, 1)
        self.rcnn = nn.Sequential(RecurrentConv(c_out, steps), RecurrentConv(c_out, steps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.proj(x)
        return x + self.rcnn(x)


class R2UNet(UNetWiring):
    """U-net of recurrent residual blocks (t = 2), concatenated skips, the plain U-net's widths."""

    def __init__(self, in_channels: int = 2, base: int = 8, dropout: float = 0.5, steps: int = 2) -> None:
        super().__init__(lambda c_in, c_out: RecurrentResidualBlock(c_in, c_out, steps), in_channels, base, dropout)


def _conv_bn(c_in: int, c_out: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, dilation * (k // 2), dilation, bias=False),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class ResidualStage(nn.Module):
    """A basic residual block (two 3x3 convs) that may stride or dilate; 1x1 shortcut on a change."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(_conv_bn(c_in, c_out, 3, stride, dilation),
                                  nn.Conv2d(c_out, c_out, 3, 1, dilation, dilation, bias=False), nn.BatchNorm2d(c_out))
        self.short = (nn.Identity() if stride == 1 and c_in == c_out else
                      nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.short(x))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1x1, three dilated 3x3 and image pooling, concatenated, 1x1."""

    def __init__(self, c_in: int, c_out: int, rates: tuple[int, ...] = (2, 4, 6)) -> None:
        super().__init__()
        self.branches = nn.ModuleList([_conv_bn(c_in, c_out, 1)] + [_conv_bn(c_in, c_out, 3, 1, r) for r in rates])
        # image pooling without BN: a 1x1 map's batch statistics fail at batch 1
        self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(c_in, c_out, 1, bias=False), nn.ReLU(inplace=True))
        self.project = _conv_bn(c_out * (len(rates) + 2), c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = F.interpolate(self.pool(x), size=x.shape[-2:], mode="nearest")  # image pooling, broadcast
        return self.project(torch.cat([b(x) for b in self.branches] + [pooled], dim=1))


class DeepLabV3Plus(nn.Module):
    """DeepLabV3+ with a small residual backbone at output stride 8 (module docstring)."""

    def __init__(self, in_channels: int = 2, base: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        c = [2 * base, 4 * base, 8 * base, 16 * base]
        self.stem = nn.Sequential(_conv_bn(in_channels, c[0], 3, 2), _conv_bn(c[0], c[0]))    # stride 2
        self.layer1 = ResidualStage(c[0], c[1], stride=2)                                       # stride 4: low level
        self.layer2 = ResidualStage(c[1], c[2], stride=2)                                       # stride 8
        self.layer3 = nn.Sequential(ResidualStage(c[2], c[3], dilation=2), ResidualStage(c[3], c[3], dilation=4))
        self.aspp = ASPP(c[3], c[2])
        self.drop = nn.Dropout2d(dropout)
        self.low = _conv_bn(c[1], base, 1)  # the paper reduces low-level features to few channels
        self.decoder = nn.Sequential(_conv_bn(c[2] + base, c[1]), _conv_bn(c[1], c[1]))
        self.head = nn.Conv2d(c[1], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        low = self.layer1(self.stem(x))
        h = self.drop(self.aspp(self.layer3(self.layer2(low))))
        h = self.decoder(torch.cat([_up(h, low), self.low(low)], dim=1))
        return _up(self.head(h), x)
