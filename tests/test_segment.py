"""Segmentation: focal loss, attention modules, a tiny training run, metrics, missing model /
torch, the geometric baseline, the CLI."""

import importlib.util
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

if importlib.util.find_spec("torch") is None:
    pytest.skip("torch is not installed", allow_module_level=True)

from peghole.errors import PerceptionError  # noqa: E402
from peghole.perception.segment import metrics  # noqa: E402


@pytest.fixture(scope="module")
def torch():
    """torch, imported by the tests that use it (not at collection: it takes seconds)."""
    import torch

    return torch


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from peghole.perception.segment.dataset import write_dataset

    return write_dataset(tmp_path_factory.mktemp("seg"), n=12, seed=3)


def test_focal_loss_matches_hand_computed_value(torch):
    from peghole.perception.segment.loss import focal_loss

    logits = torch.tensor([0.0, 2.0, -1.0])
    y = torch.tensor([1.0, 0.0, 1.0])
    a, g = 0.75, 2.0
    p = [0.5, 1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(1.0))]
    pt = [p[0], 1 - p[1], p[2]]
    at = [a, 1 - a, a]
    want = sum(-at[i] * (1 - pt[i]) ** g * math.log(pt[i]) for i in range(3)) / 3
    assert float(focal_loss(logits, y, a, g)) == pytest.approx(want, rel=1e-6)
    # gamma = 0: alpha-weighted binary cross entropy
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, y, weight=torch.tensor(at))
    assert float(focal_loss(logits, y, a, 0.0)) == pytest.approx(float(bce), rel=1e-6)


def test_attention_modules_keep_shapes_and_attend(torch):
    from peghole.perception.segment.models import (AttentionFusion, AttentionUNet, ChannelAttention, PlainUNet,
                                                   SpatialAttention)

    torch.manual_seed(0)
    x = torch.rand(2, 8, 16, 20)
    for m in (ChannelAttention(8), SpatialAttention(), AttentionFusion(8)):
        y = m(x, x) if isinstance(m, AttentionFusion) else m(x)
        assert y.shape == x.shape
    with torch.no_grad():
        cam, sam = ChannelAttention(8)(x), SpatialAttention()(x)
    # weights in (0, 1): the attended maps are smaller than the input but not zero, and differ per channel / pixel
    assert torch.all(cam < x + 1e-7) and torch.all(sam < x + 1e-7) and float(cam.sum()) > 0
    ratio_c = (cam / x)[:, :, 0, 0]
    assert float(ratio_c.std()) > 1e-4  # one weight per channel
    ratio_s = (sam / x)[:, 0]
    assert float(ratio_s.std()) > 1e-4  # one weight per pixel
    with pytest.raises(ValueError, match="one shape"):
        AttentionFusion(8)(x, torch.rand(2, 8, 8, 10))
    for net in (AttentionUNet(base=4), PlainUNet(base=4)):
        net.eval()
        assert net(torch.rand(1, 2, 128, 160)).shape == (1, 1, 128, 160)


@pytest.mark.slow  # 21 s: trains each net a few steps
def test_the_seeds_comparison_nets_gate_recur_and_learn(torch):
    """Oktay's gate scales the skip by a per-pixel weight in (0, 1); the recurrent layer unrolls t
    steps (t = 0 is one conv); every net of the registry maps 160x128 to logits of that size and a
    few Adam steps on one batch lower its loss (the graph is wired end to end)."""
    from peghole.perception.segment.baselines import AttentionGate, RecurrentConv
    from peghole.perception.segment.loss import focal_loss
    from peghole.perception.segment.models import ARCHITECTURES, build_model

    torch.manual_seed(0)
    g, x = torch.rand(2, 16, 8, 10), torch.rand(2, 8, 16, 20) + 0.1
    gate = AttentionGate(16, 8, 4).eval()
    with torch.no_grad():
        w = gate(g, x) / x
    assert torch.all(w > 0) and torch.all(w < 1)
    assert torch.allclose(w, w[:, :1].expand_as(w))  # one weight per pixel, shared by the channels
    assert float(w.std()) > 1e-4  # and it varies over the image
    rc = RecurrentConv(8, steps=2).eval()
    assert torch.allclose(rc(x), rc.f(x + rc.f(x + rc.f(x, 0), 1), 2))
    assert len(rc.bns) == 3  # a BN per step: one shared BN's running statistics mix the steps' inputs
    assert {"oktay_attention_unet", "r2unet", "deeplabv3plus"} <= set(ARCHITECTURES)
    from peghole.perception.segment.predict import NETS

    assert set(ARCHITECTURES) == set(NETS)  # every named net builds, every built net is named
    yb = torch.zeros(2, 1, 128, 160)
    yb[0, :, 30:80, 40:100] = 1
    yb[1, :, 60:120, 90:150] = 1
    ramp = torch.linspace(0, 1, 160).expand(2, 1, 128, 160)
    xb = torch.cat([0.3 + 0.3 * yb, ramp], 1)  # a raised box: learnable
    for arch in ARCHITECTURES:
        torch.manual_seed(0)
        net = build_model(arch, 2, 4)
        opt = torch.optim.Adam(net.parameters(), lr=1e-2)
        losses = []
        for _ in range(10):
            opt.zero_grad()
            loss = focal_loss(net(xb), yb, 0.75, 2.0)
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert net(xb).shape == (2, 1, 128, 160)
        assert min(losses[-3:]) < 0.85 * losses[0], (arch, losses)  # 0.05-0.58 over torch seeds 0-2


@pytest.mark.slow
def test_tiny_model_trains_and_its_loss_falls(tiny_data, tmp_path, torch):
    from peghole.perception.segment.predict import NetSegmenter
    from peghole.perception.segment.train import TrainConfig, train

    r = train(TrainConfig(base_channels=4, epochs=5, lr=3e-3, seed=0), tiny_data, tmp_path / "tiny.pt")
    losses = [h["train_loss"] for h in r["history"]]
    assert losses[-1] < 0.85 * losses[0] and all(b < a for a, b in zip(losses, losses[1:])), losses
    ckpt = torch.load(tmp_path / "tiny.pt", weights_only=False)
    assert ckpt["config"]["base_channels"] == 4 and "val" in ckpt["metrics"] and len(ckpt["history"]) == 5
    seg = NetSegmenter(tmp_path / "tiny.pt")
    assert seg.segment(np.full((128, 160), 0.45, np.float32)).shape == (128, 160)
    # float16 weights: half the file, loaded back into the float32 net
    train(TrainConfig(base_channels=4, epochs=1, seed=0), tiny_data, tmp_path / "half.pt", fp16_weights=True)
    half = torch.load(tmp_path / "half.pt", weights_only=False)
    assert half["weights_dtype"] == "float16" and half["state_dict"]["head.weight"].dtype == torch.float16
    assert (tmp_path / "half.pt").stat().st_size < 0.8 * (tmp_path / "tiny.pt").stat().st_size
    seg = NetSegmenter(tmp_path / "half.pt")
    assert next(seg.model.parameters()).dtype == torch.float32
    assert seg.segment(np.full((128, 160), 0.45, np.float32)).shape == (128, 160)


@pytest.mark.parametrize("kind", ["attention_unet", "unet", "oktay_attention_unet", "r2unet", "deeplabv3plus"])
def test_shipped_nets_segment_a_test_scene(kind):
    """Every shipped net — ours and the seed's comparison nets — trained 50 epochs as the seed
    trains, segments a held-out test scene (Dice > 0.9)."""
    from peghole.perception.segment.dataset import render_sample
    from peghole.perception.segment.predict import load_segmenter
    from peghole.perception.segment.scene import PlugSceneConfig

    depth, label, _, _ = render_sample(PlugSceneConfig(), 0, 451, 8)  # test split scene, net size
    seg = load_segmenter(kind)
    assert seg.checkpoint["config"]["epochs"] == 50 and seg.checkpoint["arch"] == kind
    mask = seg.segment(depth)
    assert metrics.dice(*metrics.confusion(mask, label > 0)) > 0.9
    # the loaded net (BN folded, NHWC) marks the pixels the checkpoint's own net marks
    import torch

    from peghole.perception.segment.dataset import net_input
    from peghole.perception.segment.models import build_model

    ck = seg.checkpoint
    plain = build_model(kind, ck["in_channels"], ck["base_channels"])
    plain.load_state_dict(ck["state_dict"])
    with torch.no_grad():
        ref = plain.eval()(torch.from_numpy(net_input(depth)[None])).numpy()[0, 0] >= 0.0
    assert (mask != ref).sum() <= 2  # a logit within float rounding of 0 may flip


def test_metrics_by_hand():
    t = np.zeros((4, 4), bool)
    t[:2, :2] = True
    p = np.zeros((4, 4), bool)
    p[:2, :3] = True  # 4 TP, 2 FP
    tp, tn, fp, fn = metrics.confusion(p, t)
    assert (tp, tn, fp, fn) == (4, 10, 2, 0)
    assert metrics.accuracy(tp, tn, fp, fn) == pytest.approx(14 / 16)
    assert metrics.dice(tp, tn, fp, fn) == pytest.approx(8 / 10)


def test_missing_model_is_a_clear_error(tmp_path):
    from peghole.perception.segment.predict import load_segmenter

    with pytest.raises(PerceptionError, match="peghole segment train"):
        load_segmenter("attention_unet", tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(PerceptionError, match="not a readable"):
        load_segmenter("attention_unet", tmp_path / "junk.pt")


@pytest.mark.slow
def test_without_torch_a_clear_message_and_geometric_still_works():
    code = """
import importlib.abc, sys
class NoTorch(importlib.abc.MetaPathFinder):  # torch not installed
    def find_spec(self, name, path, target=None):
        if name == 'torch' or name.startswith('torch.'):
            raise ImportError('No module named torch')
sys.meta_path.insert(0, NoTorch())
import numpy as np
from peghole.errors import PerceptionError
from peghole.perception.segment.predict import load_segmenter
from peghole.perception.segment.dataset import render_sample
from peghole.perception.segment.scene import PlugSceneConfig
from peghole.perception.segment.metrics import confusion, dice
try:
    load_segmenter('attention_unet')
except PerceptionError as e:
    print('ERR', e)
d, lab, _, _ = render_sample(PlugSceneConfig(), 0, 1)
m = load_segmenter('geometric').segment(d)
print('DICE', dice(*confusion(m, lab > 0)))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "'.[seg]'" in out and "geometric" in out
    assert float(out.split("DICE")[1]) > 0.7


@pytest.mark.slow
def test_dataset_format_and_cli_eval(tiny_data, tmp_path):
    from peghole.cli import app
    from peghole.perception.segment.dataset import load_meta, load_split

    meta = load_meta(tiny_data)
    assert meta["splits"] == {"train": 10, "val": 1, "test": 1} and meta["intrinsics"]["width"] == 160
    s = load_split(tiny_data, "train")
    assert s["depth"].shape == (10, 128, 160) and s["label"].dtype == np.uint8 and s["T_cam_part"].shape == (10, 4, 4)
    assert 100 < s["label"].sum(axis=(1, 2)).min()  # B is in every image
    out = tmp_path / "eval.json"
    r = CliRunner().invoke(app, ["segment", "eval", "--data", str(tiny_data), "--segmenter", "geometric",
                                 "--split", "train", "--json", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert {"accuracy", "dice", "ms_per_image"} <= set(rep) and rep["accuracy"] > 0.95
    r = CliRunner().invoke(app, ["segment", "eval", "--data", str(tmp_path / "none")])
    assert r.exit_code == 2 and "peghole dataset segmentation" in " ".join(r.output.split())  # wrapped to the terminal


def test_folding_batchnorm_into_the_convs_keeps_the_logits(torch):
    """The segmenter folds BN into the preceding conv at load (fewer layers per image): on every
    architecture, with trained-like BN statistics, the logits agree to float rounding."""
    import copy

    from peghole.perception.segment.models import ARCHITECTURES, build_model
    from peghole.perception.segment.predict import fuse_conv_bn

    torch.manual_seed(1)
    x = torch.rand(1, 2, 128, 160)
    for arch in ARCHITECTURES:
        net = build_model(arch, 2, 4)
        for m in net.modules():  # non-trivial running statistics and affine terms
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.data.uniform_(0.5, 1.5)
                m.bias.data.uniform_(-0.1, 0.1)
        net.eval()
        fused = fuse_conv_bn(copy.deepcopy(net))
        n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
        # every conv-BN pair folded; R2U-Net's per-step BNs follow one shared conv and stay
        assert n_bn == (9 * 2 * 3 if arch == "r2unet" else 0), (arch, n_bn)  # 9 blocks x 2 layers x 3 steps
        with torch.no_grad():
            a, b = net(x), fused(x)
        assert torch.allclose(a, b, atol=1e-4 * float(a.abs().max()) + 1e-5), (arch, float((a - b).abs().max()))
