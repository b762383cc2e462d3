"""Tests of diffreg_plugin.losses: focal and NLL losses on a predicted matching matrix."""

from __future__ import annotations

import math

import pytest
import torch

from diffreg_plugin.losses import focal_loss, nll_loss
from diffreg_plugin.registry import LOSSES

PRED = [[0.9, 0.2, 0.1], [0.3, 0.6, 0.05]]
TARGET = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]


def example(dtype=torch.float32):
    pred = torch.tensor([PRED], dtype=dtype, requires_grad=True)
    return pred, torch.tensor([TARGET])


def hand_focal(alpha=0.25, gamma=2.0):
    """The focal loss of the 2x3 example, term by term."""
    pos = [-alpha * (1 - 0.9) ** gamma * math.log(0.9), -alpha * (1 - 0.6) ** gamma * math.log(0.6)]
    neg = [-alpha * p**gamma * math.log(1 - p) for p in (0.2, 0.1, 0.3, 0.05)]
    return sum(pos) / 2 + sum(neg) / 4


def test_registered():
    assert LOSSES.get("focal") is focal_loss
    assert LOSSES.get("nll") is nll_loss


def test_focal_hand_value():
    pred, target = example()
    loss = focal_loss(pred, target)
    assert loss.shape == () and loss.dtype == torch.float32
    assert loss.item() == pytest.approx(hand_focal(), rel=1e-5)
    loss.backward()
    assert torch.isfinite(pred.grad).all()


@pytest.mark.parametrize("alpha,gamma", [(0.25, 2.0), (1.0, 0.0), (0.5, 1.0), (0.25, 3.5)])
def test_focal_alpha_gamma(alpha, gamma):
    pred, target = example(torch.float64)
    loss = focal_loss(pred, target, alpha=alpha, gamma=gamma)
    assert loss.dtype == torch.float64
    assert loss.item() == pytest.approx(hand_focal(alpha, gamma), rel=1e-10)


def test_focal_gamma0_is_balanced_bce():
    pred, target = example(torch.float64)
    p, y = pred.detach(), target.bool()
    bce = -p[y].log().mean() - (1 - p[~y]).log().mean()
    assert focal_loss(pred, target, alpha=1.0, gamma=0.0).item() == pytest.approx(bce.item())


def test_focal_masks_ignore_entries():
    pred, target = example(torch.float64)
    # Pad a row and a column with values that would change the loss if counted.
    big = torch.full((1, 3, 4), 0.5, dtype=torch.float64)
    big[:, :2, :3] = pred.detach()
    big_t = torch.ones(1, 3, 4)
    big_t[:, :2, :3] = target
    mask0 = torch.tensor([[True, True, False]])
    mask1 = torch.tensor([[True, True, True, False]])
    want = focal_loss(pred, target)
    assert focal_loss(big, big_t, mask0, mask1).item() == pytest.approx(want.item(), rel=1e-12)
    assert nll_loss(big, big_t, mask0, mask1).item() == pytest.approx(
        nll_loss(pred, target).item(), rel=1e-12
    )
    # Masking the positive column 1 leaves one positive and three negatives.
    m1 = torch.tensor([[True, False, True]])
    pos = -0.25 * 0.1**2 * math.log(0.9)
    neg = sum(-0.25 * p**2 * math.log(1 - p) for p in (0.1, 0.3, 0.05)) / 3
    assert focal_loss(pred, target, None, m1).item() == pytest.approx(pos + neg, rel=1e-12)


def test_focal_bool_target_equals_float():
    pred, target = example()
    assert torch.equal(focal_loss(pred, target.bool()), focal_loss(pred, target))


@pytest.mark.parametrize("fill", [0.0, 1.0])
def test_one_sided_targets_finite_with_gradient(fill):
    pred = torch.rand(2, 4, 5, generator=torch.Generator().manual_seed(0)).requires_grad_()
    target = torch.full((2, 4, 5), fill)
    for fn in (focal_loss, nll_loss):
        loss = fn(pred, target)
        assert torch.isfinite(loss)
        (grad,) = torch.autograd.grad(loss, pred)
        assert torch.isfinite(grad).all()
    # No positive at all: the NLL is 0, still in the graph.
    if fill == 0.0:
        loss = nll_loss(pred, target)
        assert loss.item() == 0.0 and loss.requires_grad


def test_all_masked_and_empty_give_connected_zero():
    pred = torch.rand(1, 3, 3, requires_grad=True)
    target = torch.eye(3)[None]
    mask0 = torch.zeros(1, 3, dtype=torch.bool)
    for fn in (focal_loss, nll_loss):
        loss = fn(pred, target, mask0)
        assert loss.item() == 0.0
        (grad,) = torch.autograd.grad(loss, pred)
        assert torch.equal(grad, torch.zeros_like(pred))
    empty = torch.zeros(2, 0, 4, requires_grad=True)
    loss = focal_loss(empty, torch.zeros(2, 0, 4))
    assert loss.item() == 0.0 and loss.requires_grad


def test_extreme_probabilities_clamped():
    pred = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]], requires_grad=True)
    target = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    for fn in (focal_loss, nll_loss):
        loss = fn(pred, target)
        assert torch.isfinite(loss)
        (grad,) = torch.autograd.grad(loss, pred)
        assert torch.isfinite(grad).all()


def test_bf16_input_computed_in_fp32():
    pred = torch.rand(2, 5, 6, generator=torch.Generator().manual_seed(1)).bfloat16()
    pred.requires_grad_()
    target = (torch.rand(2, 5, 6, generator=torch.Generator().manual_seed(2)) > 0.7).float()
    for fn in (focal_loss, nll_loss):
        loss = fn(pred, target)
        assert loss.dtype == torch.float32
        ref = fn(pred.detach().float(), target)
        assert torch.equal(loss.detach(), ref)
        (grad,) = torch.autograd.grad(loss, pred)
        assert grad.dtype == torch.bfloat16


def test_nll_hand_value():
    pred, target = example()
    loss = nll_loss(pred, target)
    assert loss.item() == pytest.approx(-(math.log(0.9) + math.log(0.6)) / 2, rel=1e-6)


def test_focal_gradcheck():
    pred = torch.tensor([PRED], dtype=torch.float64, requires_grad=True)
    target = torch.tensor([TARGET])
    assert torch.autograd.gradcheck(lambda p: focal_loss(p, target), (pred,))
    assert torch.autograd.gradcheck(lambda p: nll_loss(p, target), (pred,))


@pytest.mark.parametrize("fn", [focal_loss, nll_loss])
def test_bad_inputs_name_the_argument(fn):
    pred, target = example()
    with pytest.raises(ValueError, match="target"):
        fn(pred, torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="target"):
        fn(pred, target * 0.5)
    with pytest.raises(ValueError, match="target"):
        fn(pred, target.long())
    with pytest.raises(ValueError, match="pred"):
        fn(pred.detach().long(), target)
    with pytest.raises(ValueError, match="pred"):
        fn(pred.detach()[0], target[0])
    nan = pred.detach().clone()
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="pred"):
        fn(nan, target)
    with pytest.raises(ValueError, match="mask0"):
        fn(pred, target, torch.ones(1, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask1"):
        fn(pred, target, None, torch.ones(1, 3))


def test_matchability_loss_rewards_mass_only_on_matched_rows_and_columns():
    from diffreg_plugin.losses import matchability_loss

    target = torch.zeros(1, 3, 3)
    target[0, 0, 0] = 1.0  # row 0 / column 0 matched, the others not
    right = torch.zeros(1, 3, 3)
    right[0, 0, 0] = 0.95
    spread = torch.full((1, 3, 3), 0.3, requires_grad=True)  # every row "matched" a bit
    assert matchability_loss(right, target) < 0.1 < matchability_loss(spread, target)
    matchability_loss(spread, target).backward()
    assert spread.grad[0, 1].sum() > 0  # unmatched row 1: lower its mass
    # invalid rows and columns do not count: mass there changes nothing
    mask0 = torch.tensor([[True, True, False]])
    mask1 = torch.tensor([[True, True, False]])
    wrong = right.clone()
    wrong[0, 2, 2] = 0.9
    assert matchability_loss(wrong, target) > matchability_loss(right, target)
    assert matchability_loss(wrong, target, mask0, mask1) == matchability_loss(
        right, target, mask0, mask1
    )
    with pytest.raises(ValueError, match="target"):
        matchability_loss(right, torch.full((1, 3, 3), 0.5))


def test_matchability_weight_adds_the_term_to_the_training_loss():
    from diffreg_plugin.api import MatchingCondition, create_denoiser

    cond = MatchingCondition(torch.randn(1, 4, 8), torch.randn(1, 5, 8))
    target = torch.zeros(1, 4, 5)
    target[0, 0, 1] = 1.0
    losses = []
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        head = create_denoiser("generic", feat_dim=8, d_model=16, n_layers=2, n_heads=2,
                               dustbin=True, matchability_weight=weight)  # fmt: skip
        g = torch.Generator().manual_seed(1)
        losses.append(float(head.training_loss(cond, target, generator=g).loss.detach()))
    assert losses[1] > losses[0]
    with pytest.raises(ValueError, match="matchability_weight"):
        create_denoiser("generic", matchability_weight=-1.0)
