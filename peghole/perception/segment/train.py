"""Training and evaluation of the segmentation nets (seed 002 section 4.2): Adam (lr 1e-3),
batch 4, focal loss, ReduceLROnPlateau on the validation loss; the checkpoint with the best
validation Dice is kept, with its config, metrics and history."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.perception.segment.dataset import load_meta, load_split, net_input
from peghole.perception.segment.metrics import scores
from peghole.perception.segment.predict import NetName


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    arch: NetName = "attention_unet"
    base_channels: int = Field(8, ge=2, le=64)
    epochs: int = Field(50, ge=1, description="the seed trains 50 epochs")
    batch_size: int = Field(4, ge=1)
    lr: float = Field(1e-3, gt=0)
    alpha: float = Field(0.75, gt=0, lt=1, description="focal loss weight of the target class")
    gamma: float = Field(2.0, ge=0)
    plateau_patience: int = Field(2, ge=0)
    plateau_factor: float = Field(0.5, gt=0, lt=1)
    seed: int = 0
    threads: int = Field(1, ge=1, description="torch CPU threads (the machine is shared)")
    max_train: int | None = Field(None, ge=1, description="use only the first N training images (tests)")


def _tensors(split: dict, limit: int | None = None):
    import torch

    d, lab = split["depth"], split["label"]
    if limit is not None:
        d, lab = d[:limit], lab[:limit]
    x = torch.from_numpy(np.stack([net_input(z) for z in d]))
    y = torch.from_numpy(lab[:, None].astype(np.float32))
    return x, y


def predict_masks(model, x, batch: int = 8) -> np.ndarray:
    """(N, H, W) bool masks (sigmoid >= 0.5) of an (N, C, H, W) input."""
    import torch

    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            out.append((model(x[i:i + batch]) >= 0.0).numpy()[:, 0])  # logit 0 = probability 0.5
    return np.concatenate(out)


def train(cfg: TrainConfig, data: str | Path, out: str | Path,
          progress: Callable[[int, int, dict], None] | None = None, fp16_weights: bool = False) -> dict:
    """Train on ``data``'s train split, select on val, save the best checkpoint at ``out``;
    returns the checkpoint's metrics (val and test Acc / Dice) and history. ``fp16_weights``
    stores the floating-point weights as float16 (half the file; they load back into the float32
    net, and the stored metrics are those of the loaded weights)."""
    import torch

    from peghole.perception.segment.loss import focal_loss
    from peghole.perception.segment.models import build_model

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    meta = load_meta(data)
    xtr, ytr = _tensors(load_split(data, "train"), cfg.max_train)
    xva, yva = _tensors(load_split(data, "val"))
    model = build_model(cfg.arch, xtr.shape[1], cfg.base_channels)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.plateau_factor,
                                                       patience=cfg.plateau_patience)
    g = torch.Generator().manual_seed(cfg.seed)
    history, best, best_state = [], -1.0, None
    t0 = time.perf_counter()
    steps = (len(xtr) + cfg.batch_size - 1) // cfg.batch_size
    for epoch in range(cfg.epochs):
        model.train()
        perm = torch.randperm(len(xtr), generator=g)
        losses = []
        for s in range(steps):
            idx = perm[s * cfg.batch_size:(s + 1) * cfg.batch_size]
            opt.zero_grad()
            loss = focal_loss(model(xtr[idx]), ytr[idx], cfg.alpha, cfg.gamma)
            loss.backward()
            opt.step()
            losses.append(loss.item())
        model.eval()
        with torch.no_grad():
            val_loss = float(np.mean([float(focal_loss(model(xva[i:i + 8]), yva[i:i + 8], cfg.alpha, cfg.gamma))
                                      for i in range(0, len(xva), 8)]))
        sched.step(val_loss)
        val = scores(predict_masks(model, xva), yva.numpy()[:, 0] > 0.5)
        rec = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "val_loss": val_loss,
               "val_accuracy": val["accuracy"], "val_dice": val["dice"], "lr": opt.param_groups[0]["lr"],
               "elapsed_s": time.perf_counter() - t0}
        history.append(rec)
        if val["dice"] > best:
            best = val["dice"]
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if progress:
            progress(epoch + 1, cfg.epochs, rec)
    if fp16_weights:
        best_state = {k: v.half() if v.is_floating_point() else v for k, v in best_state.items()}
    model.load_state_dict(best_state)  # float16 values are copied into the float32 parameters
    metrics = {"val": scores(predict_masks(model, xva), yva.numpy()[:, 0] > 0.5)}
    try:
        metrics["test"] = evaluate_model(model, data)
    except Exception:  # noqa: BLE001 - a data set without a test split still gives a model
        pass
    ckpt = {"format": "peghole-segment-net-1", "arch": cfg.arch, "base_channels": cfg.base_channels,
            "in_channels": int(xtr.shape[1]), "image_size": [int(xtr.shape[3]), int(xtr.shape[2])],
            "downsample": meta["downsample"], "config": cfg.model_dump(), "metrics": metrics, "history": history,
            "train_s": time.perf_counter() - t0,
            "weights_dtype": "float16" if fp16_weights else "float32", "state_dict": best_state}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, out)
    return {"metrics": metrics, "history": history, "path": str(out)}


def evaluate_model(model, data: str | Path, split: str = "test") -> dict:
    """Acc / Dice on a split and the CPU time per image (batch 1, input preparation included)."""
    import torch

    s = load_split(data, split)
    x, y = _tensors(s)
    pred = predict_masks(model, x)
    model.eval()
    with torch.no_grad():
        model(x[:1])
        t0 = time.perf_counter()
        for z in s["depth"]:
            model(torch.from_numpy(net_input(z)[None])) >= 0.0
        ms = (time.perf_counter() - t0) / len(s["depth"]) * 1e3
    out = scores(pred, y.numpy()[:, 0] > 0.5)
    out["ms_per_image"] = ms
    out["threads"] = torch.get_num_threads()
    return out
