"""Segmenters behind one interface, ``segment(depth (H, W) m) -> mask (H, W) bool``, on the
net's image size (the sensor image sampled by ``downsample``), and the way up to the sensor's
full resolution.

``load_segmenter(NAME | "geometric", path=None)`` (NAME one of ``NETS``): the nets load a
checkpoint (default: the model shipped in ``peghole/perception/segment/models/``); torch
missing or the file missing raise ``PerceptionError`` saying what to do, and the geometric
segmenter needs neither.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, get_args

import numpy as np

from peghole.errors import PerceptionError
from peghole.sensors.camera import Intrinsics

MODELS_DIR = Path(__file__).parent / "models"
DEFAULT_MODEL = MODELS_DIR / "attention_unet.pt"
# the nets by name, each shipped as models/NAME.pt: ours, the plain U-net, the seed's comparison nets
# (the one list: configs and the CLI take their choices from it; models.ARCHITECTURES builds them)
NetName = Literal["attention_unet", "unet", "oktay_attention_unet", "r2unet", "deeplabv3plus"]
NETS: tuple[str, ...] = get_args(NetName)
TRAIN_HINT = ("train one with `peghole dataset segmentation --n 500 --out data/seg && peghole segment train "
              "--data data/seg --out PATH`, or use --segmenter geometric")


def require_torch():
    try:
        import torch
    except ImportError as e:
        raise PerceptionError("the U-net segmenters need torch: pip install -e '.[seg]' (torch==2.13.0); "
                              "the geometric segmenter (--segmenter geometric) works without it") from e
    return torch


class NetSegmenter:
    """A trained net (checkpoint of ``train.train``); CPU, ``threads`` torch threads."""

    def __init__(self, path: str | Path | None = None, threads: int | None = 1) -> None:
        torch = require_torch()
        path = Path(path) if path is not None else DEFAULT_MODEL
        if not path.is_file():
            raise PerceptionError(f"no segmentation model at {path}; {TRAIN_HINT}")
        from peghole.perception.segment.models import build_model

        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001 - any unreadable file
            raise PerceptionError(f"{path} is not a readable segmentation checkpoint ({e}); {TRAIN_HINT}") from e
        if not isinstance(ckpt, dict) or ckpt.get("format") != "peghole-segment-net-1":
            raise PerceptionError(f"{path} is not a peghole segmentation checkpoint; {TRAIN_HINT}")
        if threads:
            torch.set_num_threads(threads)
        self._torch = torch
        self.path, self.checkpoint = path, ckpt
        self.name = ckpt["arch"]
        self.downsample = int(ckpt["downsample"])
        self.model = build_model(ckpt["arch"], ckpt["in_channels"], ckpt["base_channels"])
        self.model.load_state_dict(ckpt["state_dict"])
        # BN folded, NHWC memory: oneDNN runs every conv (NCHW sent the 7x7 and the 8-channel ones to
        # the slow path; 0.59-0.89x the time, the same masks: tests/test_segment.py)
        self.model = fuse_conv_bn(self.model.eval()).to(memory_format=torch.channels_last)

    def segment(self, depth: np.ndarray) -> np.ndarray:
        from peghole.perception.segment.dataset import net_input

        w, h = self.checkpoint["image_size"]
        if depth.shape != (h, w):
            raise PerceptionError(f"the net was trained on {w}x{h} images, got {depth.shape[1]}x{depth.shape[0]}; "
                                  f"sample the sensor image with downsample {self.downsample} first")
        with self._torch.inference_mode():
            x = self._torch.from_numpy(net_input(depth)[None])
            logit = self.model(x.contiguous(memory_format=self._torch.channels_last))
        return logit.numpy()[0, 0] >= 0.0


def fuse_conv_bn(model):
    """Fold every BatchNorm that follows a Conv2d in an ``nn.Sequential`` into the conv (eval mode:
    the same affine map, one layer fewer per pair; torch's ``fuse_conv_bn_eval``). The logits move
    by float rounding only (tests/test_segment.py)."""
    from torch import nn
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                seq[i], seq[i + 1] = fuse_conv_bn_eval(seq[i], seq[i + 1]), nn.Identity()
    return model


def load_segmenter(kind: str = "attention_unet", path: str | Path | None = None, K: Intrinsics | None = None,
                   threads: int | None = 1):
    """A segmenter by name; ``K`` (the net-size image's intrinsics) is needed by the geometric one."""
    if kind == "geometric":
        from peghole.perception.segment.geometric import GeometricSegmenter
        from peghole.sensors.structured_light import StructuredLightConfig

        return GeometricSegmenter(K or StructuredLightConfig().intrinsics(8))
    if kind not in NETS:
        raise PerceptionError(f"unknown segmenter {kind!r}; choose one of {', '.join(NETS)} or geometric")
    return NetSegmenter(path if path is not None else MODELS_DIR / f"{kind}.pt", threads)


def segment_full(segmenter, depth_full: np.ndarray, downsample: int) -> np.ndarray:
    """Segment a full-resolution image through the net-size image; the mask comes back at full
    resolution (each net pixel covers its downsample x downsample block) and only on returns."""
    from peghole.sensors.structured_light import downsample_depth

    small = segmenter.segment(downsample_depth(depth_full, downsample))
    big = np.kron(small, np.ones((downsample, downsample), bool))[: depth_full.shape[0], : depth_full.shape[1]]
    return big & (depth_full > 0)
