"""Losses on per-point logits: the focal loss (Lin et al. 2017) and binary cross-entropy.

Both work from logits, never from probabilities, so they stay finite for any logit.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from pointcrack3d.errors import BadInputError, ConfigError

_REDUCTIONS = ("mean", "sum", "none")


def _check(logits: Tensor, targets: Tensor, reduction: str) -> Tensor:
    if reduction not in _REDUCTIONS:
        raise ConfigError(f"reduction {reduction!r} is not one of {list(_REDUCTIONS)}")
    if logits.shape != targets.shape:
        raise BadInputError(
            None,
            f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} differ in shape",
        )
    return targets.to(logits.dtype)


def _reduce(loss: Tensor, reduction: str) -> Tensor:
    if reduction == "mean":
        return loss.mean()
    if reduction == "sum":
        return loss.sum()
    return loss


def binary_cross_entropy(logits: Tensor, targets: Tensor, reduction: str = "mean") -> Tensor:
    """Binary cross-entropy ``-y log σ(x) - (1 - y) log(1 - σ(x))`` from logits.

    Args:
        logits: Any shape.
        targets: Same shape, values in [0, 1] (crack = 1).
        reduction: "mean", "sum" or "none".

    Returns:
        A scalar, or the per-element loss for "none".
    """
    targets = _check(logits, targets, reduction)
    return F.binary_cross_entropy_with_logits(logits, targets, reduction=reduction)


def focal_loss(
    logits: Tensor,
    targets: Tensor,
    gamma: float = 4.0,
    alpha: float = 0.75,
    reduction: str = "mean",
) -> Tensor:
    """α-balanced focal loss ``-α_t (1 - p_t)^γ log p_t`` (Lin et al. 2017, eq. 5).

    ``p_t = y σ(x) + (1 - y)(1 - σ(x))`` and ``α_t = α y + (1 - α)(1 - y)``; ``log p_t`` is the
    cross-entropy from logits and ``1 - p_t`` is built from ``σ(-x)`` and ``σ(x)``, so large
    logits neither overflow nor lose the loss. With γ = 0 it is α_t times the cross-entropy.
    The paper's choice is γ = 4, α = 0.75 (Table II).

    Args:
        logits: Any shape.
        targets: Same shape, values in [0, 1] (crack = 1).
        gamma: Focusing parameter γ >= 0.
        alpha: Weight α in [0, 1] of the positive class.
        reduction: "mean", "sum" or "none".

    Returns:
        A scalar, or the per-element loss for "none".
    """
    if not gamma >= 0:
        raise ConfigError(f"focal loss gamma must be >= 0, got {gamma}")
    if not 0 <= alpha <= 1:
        raise ConfigError(f"focal loss alpha must be in [0, 1], got {alpha}")
    targets = _check(logits, targets, reduction)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    loss = ce * (alpha * targets + (1.0 - alpha) * (1.0 - targets))
    if gamma != 0:
        one_minus_pt = targets * torch.sigmoid(-logits) + (1.0 - targets) * torch.sigmoid(logits)
        tiny = torch.finfo(logits.dtype).tiny
        loss = loss * one_minus_pt.clamp_min(tiny) ** gamma
    return _reduce(loss, reduction)
