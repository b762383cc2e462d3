"""Losses on the predicted clean matching matrix E0, registered in ``LOSSES``.

Every loss is called as ``fn(pred, target, mask0, mask1, **kwargs)`` with ``pred (B, M, N)`` the
projected prediction (probabilities), ``target (B, M, N)`` the 0/1 ground truth and the validity
masks ``mask0 (B, M)``, ``mask1 (B, N)``; it returns a scalar that stays connected to ``pred``'s
graph even when it has no entries to average (so every parameter still gets a gradient).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from diffreg_plugin._checks import check_mask, check_tensor
from diffreg_plugin.registry import LOSSES


def _prepare(
    pred: Tensor, target: Tensor, mask0: Optional[Tensor], mask1: Optional[Tensor]
) -> tuple[Tensor, Tensor, Tensor]:
    """Validate the inputs; return (pred in >= fp32, positive mask, negative mask), (B, M, N)."""
    sizes: dict = {}
    check_tensor("pred", pred, ("B", "M", "N"), sizes=sizes, floating=True)
    check_tensor("target", target, ("B", "M", "N"), sizes=sizes)
    if not (target.dtype == torch.bool or target.is_floating_point()):
        raise ValueError(f"target: expected a bool or float 0/1 matrix, got dtype {target.dtype}")
    if target.device != pred.device:
        raise ValueError(
            f"target: expected device {pred.device} (that of pred), got {target.device}"
        )
    if pred.numel() and bool(torch.isnan(pred).any()):
        raise ValueError("pred: contains NaN values")
    if target.dtype != torch.bool and target.numel():
        if bool(((target != 0) & (target != 1)).any()):
            raise ValueError("target: expected only 0 and 1 values")
    B, M, N = pred.shape
    mask0 = check_mask("mask0", mask0, B, M, pred.device)
    mask1 = check_mask("mask1", mask1, B, N, pred.device)
    valid = mask0[:, :, None] & mask1[:, None, :]
    is_pos = target.bool() if target.dtype == torch.bool else target == 1
    # Half precision loses log(1 - p) near p = 1 and the focal weights; compute in fp32 at least.
    p = pred if pred.dtype == torch.float64 else pred.float()
    return p, valid & is_pos, valid & ~is_pos


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over ``mask``; 0 (still in the graph) when the mask is empty."""
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / mask.sum().clamp(min=1).to(values.dtype)


@LOSSES.register("focal")
def focal_loss(
    pred: Tensor,
    target: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    *,
    alpha: float = 0.25,
    gamma: float = 2.0,
    eps: float = 1e-6,
) -> Tensor:
    """Focal loss of LoFTR / the official Diff-Reg code on a predicted matching matrix.

    Positives contribute -alpha (1 - p)^gamma log p, negatives -alpha p^gamma log(1 - p); the
    loss is the mean over valid positives plus the mean over valid negatives.

    Args:
        pred: predicted matrix of probabilities, (B, M, N).
        target: ground-truth matrix, (B, M, N), 0/1 float or bool.
        mask0: side-0 validity, (B, M) bool; None = all valid.
        mask1: side-1 validity, (B, N) bool; None = all valid.
        alpha: weight of both terms (the official code uses the same alpha for both).
        gamma: focusing exponent.
        eps: p is clamped to [eps, 1 - eps] before the logarithms.

    Returns:
        scalar loss, float32 (float64 for float64 ``pred``). Entries outside mask0 x mask1 are
        ignored; a term with no entries contributes 0.
    """
    p, pos, neg = _prepare(pred, target, mask0, mask1)
    p = p.clamp(eps, 1.0 - eps)
    loss_pos = -alpha * (1.0 - p).pow(gamma) * p.log()
    loss_neg = -alpha * p.pow(gamma) * (1.0 - p).log()
    return _masked_mean(loss_pos, pos) + _masked_mean(loss_neg, neg)


@LOSSES.register("nll")
def nll_loss(
    pred: Tensor,
    target: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    *,
    eps: float = 1e-6,
) -> Tensor:
    """The paper's L_simple on E0 as a negative log-likelihood: mean -log p over true matches.

    Args:
        pred: predicted matrix of probabilities, (B, M, N).
        target: ground-truth matrix, (B, M, N), 0/1 float or bool.
        mask0: side-0 validity, (B, M) bool; None = all valid.
        mask1: side-1 validity, (B, N) bool; None = all valid.
        eps: p is clamped to [eps, 1] before the logarithm.

    Returns:
        scalar loss, float32 (float64 for float64 ``pred``); 0 when there is no valid positive.
    """
    p, pos, _ = _prepare(pred, target, mask0, mask1)
    return _masked_mean(-p.clamp(eps, 1.0).log(), pos)


def matchability_loss(
    pred: Tensor,
    target: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    eps: float = 1e-6,
) -> Tensor:
    """Binary cross-entropy of each row's and column's mass against "has a match".

    A projection with a dustbin (Sinkhorn) or a dual softmax leaves ``1 - mass`` for "no
    match"; the entry-wise losses barely penalise a row that spreads its mass thinly over
    wrong columns, so without this term the head rarely uses the dustbin and matches every row.
    The mass of a valid row ``sum_j pred_ij`` is pushed to 1 when the row has a ground-truth
    match and to 0 when it has none (columns alike); the two sides' means are averaged.

    Args: as the registered losses (``pred`` (B, M, N) probabilities, ``target`` 0/1).

    Returns:
        scalar, connected to ``pred`` (0 when no row and no column is valid).
    """
    p, pos, _ = _prepare(pred, target, mask0, mask1)
    B, M, N = p.shape
    mask0 = check_mask("mask0", mask0, B, M, p.device)
    mask1 = check_mask("mask1", mask1, B, N, p.device)
    terms = []
    for dim, mask in ((2, mask0), (1, mask1)):
        mass = p.sum(dim).clamp(eps, 1.0 - eps)
        matched = pos.any(dim).to(p.dtype)
        bce = -(matched * mass.log() + (1.0 - matched) * (1.0 - mass).log())
        terms.append(_masked_mean(bce, mask))
    return 0.5 * (terms[0] + terms[1])
