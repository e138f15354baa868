"""Focal loss and BCE against hand-computed values; stability at extreme logits."""

from __future__ import annotations

import math

import pytest
import torch

from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.losses import binary_cross_entropy, focal_loss


def test_focal_loss_by_hand() -> None:
    logits = torch.tensor([0.0, math.log(3.0)], dtype=torch.float64)
    targets = torch.tensor([1.0, 0.0], dtype=torch.float64)
    # logit 0, crack: p_t = 0.5; logit log 3, no crack: p = 0.75, p_t = 0.25
    expected = [0.25 * 0.5**2 * math.log(2.0), 0.75 * 0.75**2 * -math.log(0.25)]
    out = focal_loss(logits, targets, gamma=2.0, alpha=0.25, reduction="none")
    torch.testing.assert_close(out, torch.tensor(expected, dtype=torch.float64))
    mean = focal_loss(logits, targets, gamma=2.0, alpha=0.25)
    assert mean.item() == pytest.approx(sum(expected) / 2, rel=1e-12)
    total = focal_loss(logits, targets, gamma=2.0, alpha=0.25, reduction="sum")
    assert total.item() == pytest.approx(sum(expected), rel=1e-12)


def test_focal_loss_defaults_are_the_papers() -> None:
    logits = torch.tensor([-1.0], dtype=torch.float64)
    p = 1 / (1 + math.e)
    expected = 0.75 * (1 - p) ** 4 * -math.log(p)
    assert focal_loss(logits, torch.ones(1, dtype=torch.float64)).item() == pytest.approx(expected)


def test_focal_loss_with_gamma_zero_is_weighted_bce() -> None:
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(200, generator=g, dtype=torch.float64) * 4
    targets = (torch.rand(200, generator=g) < 0.3).double()
    bce = binary_cross_entropy(logits, targets, reduction="none")
    torch.testing.assert_close(focal_loss(logits, targets, gamma=0.0, alpha=0.5), 0.5 * bce.mean())
    weighted = torch.where(targets > 0, 0.9 * bce, 0.1 * bce)
    torch.testing.assert_close(
        focal_loss(logits, targets, gamma=0.0, alpha=0.9, reduction="none"), weighted
    )


def test_focal_loss_down_weights_easy_examples() -> None:
    targets = torch.ones(2)
    out = focal_loss(torch.tensor([3.0, -3.0]), targets, reduction="none")
    bce = binary_cross_entropy(torch.tensor([3.0, -3.0]), targets, reduction="none")
    assert out[0] / bce[0] < 1e-4 < out[1] / bce[1]


def test_bce_by_hand() -> None:
    out = binary_cross_entropy(torch.tensor([0.0, 2.0]), torch.tensor([1.0, 0.0]), "none")
    torch.testing.assert_close(out, torch.tensor([math.log(2.0), math.log1p(math.exp(2.0))]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_losses_stay_finite_at_extreme_logits(dtype: torch.dtype) -> None:
    logits = torch.tensor([-200.0, 200.0, -200.0, 200.0], dtype=dtype, requires_grad=True)
    targets = torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=dtype)
    out = focal_loss(logits, targets, gamma=4.0, alpha=0.75, reduction="none")
    # wrong and sure: full cross-entropy (200) times alpha_t; right and sure: ~0
    torch.testing.assert_close(out.detach(), torch.tensor([150.0, 0, 0, 50.0], dtype=dtype))
    out.sum().backward()
    assert torch.isfinite(logits.grad).all()
    assert torch.isfinite(binary_cross_entropy(logits, targets)).all()
    for gamma in (0.0, 0.5):
        logits.grad = None
        focal_loss(logits, targets, gamma=gamma).backward()
        assert torch.isfinite(logits.grad).all()


def test_losses_reject_bad_arguments() -> None:
    x = torch.zeros(3)
    with pytest.raises(BadInputError, match="differ in shape"):
        focal_loss(x, torch.zeros(4))
    with pytest.raises(ConfigError, match="reduction"):
        binary_cross_entropy(x, x, reduction="max")
    with pytest.raises(ConfigError, match="gamma"):
        focal_loss(x, x, gamma=-1.0)
    with pytest.raises(ConfigError, match="alpha"):
        focal_loss(x, x, alpha=1.5)
