"""Focal loss (seed 002 eq. 4): FL(p_t) = -alpha_t (1 - p_t)^gamma log(p_t), p_t = p for y = 1
and 1 - p for y = 0; alpha_t = alpha for the target class and 1 - alpha for the background
(the class weights sum to 1). gamma = 0 gives the alpha-weighted cross entropy."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.75, gamma: float = 2.0) -> torch.Tensor:
    """Mean focal loss over all pixels; ``logits`` before the sigmoid, ``target`` in {0, 1}."""
    target = target.to(logits.dtype)
    log_p = F.logsigmoid(logits)  # log p, stable
    log_1mp = F.logsigmoid(-logits)  # log (1 - p)
    log_pt = target * log_p + (1 - target) * log_1mp
    pt = log_pt.exp()
    alpha_t = target * alpha + (1 - target) * (1 - alpha)
    return (-alpha_t * (1 - pt) ** gamma * log_pt).mean()
