"""Example diffreg_plugin plug-in: a sharpened masked row softmax projection.

It depends on torch only (not on diffreg_plugin): a projection is any callable
``fn(logits, mask0, mask1, **options) -> (B, M, N)``.
"""

from __future__ import annotations

import torch

__all__ = ["sharpened_softmax"]
__version__ = "0.1"


def sharpened_softmax(
    logits: torch.Tensor,
    mask0: torch.Tensor,
    mask1: torch.Tensor,
    *,
    temperature: float = 0.5,
    **options: object,
) -> torch.Tensor:
    """Row softmax of ``logits / temperature`` over the valid columns.

    Args:
        logits: matching logits, (B, M, N).
        mask0: row validity, (B, M) bool, True = valid.
        mask1: column validity, (B, N) bool, True = valid.
        temperature: softmax temperature; below 1 sharpens the rows.
        **options: must be empty; an unknown option is an error rather than silently ignored.

    Returns:
        (B, M, N): each valid row with at least one valid column sums to 1; every entry in an
        invalid row or column is exactly 0.
    """
    if options:
        raise TypeError(f"sharpened_softmax: unexpected options {sorted(options)}")
    if not temperature > 0:
        raise ValueError(f"sharpened_softmax: temperature must be > 0, got {temperature}")
    valid = mask0[:, :, None] & mask1[:, None, :]
    scores = (logits / temperature).masked_fill(~valid, float("-inf"))
    # A row without a valid column would be all -inf (NaN after softmax): zero it first.
    scores = scores.masked_fill(~valid.any(dim=-1, keepdim=True), 0.0)
    return torch.softmax(scores, dim=-1).masked_fill(~valid, 0.0)
