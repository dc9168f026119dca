"""Acc (eq. 9) and Dice (eq. 10) of binary masks; numpy only."""

from __future__ import annotations

import numpy as np


def confusion(pred: np.ndarray, truth: np.ndarray) -> tuple[int, int, int, int]:
    """(TP, TN, FP, FN) pixel counts of boolean masks of one shape."""
    p, t = np.asarray(pred, bool), np.asarray(truth, bool)
    if p.shape != t.shape:
        raise ValueError(f"prediction {p.shape} and truth {t.shape} differ in shape")
    tp = int(np.sum(p & t))
    tn = int(np.sum(~p & ~t))
    fp = int(np.sum(p & ~t))
    fn = int(np.sum(~p & t))
    return tp, tn, fp, fn


def accuracy(tp: int, tn: int, fp: int, fn: int) -> float:
    return (tp + tn) / max(tp + tn + fp + fn, 1)


def dice(tp: int, tn: int, fp: int, fn: int) -> float:
    return 2 * tp / max(2 * tp + fp + fn, 1)


def scores(preds: np.ndarray, truths: np.ndarray) -> dict:
    """Acc and Dice over all pixels of a split (``accuracy``, ``dice``), and the per-image mean
    and minimum Dice (``dice_mean_per_image``, ``dice_min``); (N, H, W) masks."""
    per = [confusion(p, t) for p, t in zip(preds, truths)]
    tot = tuple(int(sum(c[i] for c in per)) for i in range(4))
    d = np.array([dice(*c) for c in per])
    return {"accuracy": accuracy(*tot), "dice": dice(*tot), "dice_mean_per_image": float(d.mean()),
            "dice_min": float(d.min()), "images": len(per)}
