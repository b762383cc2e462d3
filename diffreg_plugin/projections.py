"""Projections of matching logits onto (relaxations of) the set of matching matrices.

Every projection is registered in :data:`~diffreg_plugin.registry.PROJECTIONS` and called as
``fn(logits, mask0, mask1, **options)``:

- ``sinkhorn``: log-domain Sinkhorn (doubly stochastic up to the shorter side), optional dustbin.
- ``softmax``: row-wise softmax, each valid row a distribution over the valid columns.
- ``dual_softmax``: softmax over rows times softmax over columns (Efficient LoFTR).

Conventions (see ``api.py``): logits ``(B, M, N)``, masks ``mask0 (B, M)`` / ``mask1 (B, N)`` bool
with True = valid (None = all valid). Every result is exactly 0 at invalid entries, has no NaN
when rows, columns or whole items are masked, and a padded item equals the item alone.

Precision: the maths runs with autocast disabled in ``promote_types(logits.dtype, float32)``:
float16/bfloat16 inputs are upcast and the result is **float32**; float32 stays float32 and
float64 stays float64 (for gradcheck). The result dtype is this compute dtype.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from typing import ContextManager, Optional, Union

import torch
from torch import Tensor

from ._checks import check_mask, check_tensor
from .registry import PROJECTIONS

__all__ = ["sinkhorn", "softmax", "dual_softmax"]


def _autocast_off(device: torch.device) -> ContextManager:
    """Disable autocast for ``device``'s type (a no-op context where autocast does not exist)."""
    try:
        return torch.autocast(device_type=device.type, enabled=False)
    except RuntimeError:  # device types without autocast support (e.g. meta)
        return contextlib.nullcontext()


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """At least float32: half precision is too coarse for exp/log normalisations."""
    return torch.promote_types(dtype, torch.float32)


def _check_inputs(
    logits: Tensor, mask0: Optional[Tensor], mask1: Optional[Tensor]
) -> tuple[Tensor, Tensor]:
    check_tensor("logits", logits, (None, None, None), floating=True, finite=True)
    B, M, N = logits.shape
    return (
        check_mask("mask0", mask0, B, M, logits.device),
        check_mask("mask1", mask1, B, N, logits.device),
    )


_EXCLUDED = -1e30  # stands for -inf in Sinkhorn's log domain (see sinkhorn)


def _masked_softmax(x: Tensor, valid: Tensor, dim: int) -> Tensor:
    """Softmax over ``dim`` restricted to ``valid``; 0 at invalid entries and on empty slices."""
    x = x.masked_fill(~valid, float("-inf"))
    peak = x.detach().amax(dim, keepdim=True)
    peak = torch.where(torch.isfinite(peak), peak, torch.zeros_like(peak))
    e = torch.exp(x - peak)
    total = e.sum(dim, keepdim=True)
    return e / torch.where(total > 0, total, torch.ones_like(total))


def _check_iters(iters: object) -> int:
    if isinstance(iters, bool) or not isinstance(iters, numbers.Integral):
        raise TypeError(f"iters: expected an int >= 1, got {type(iters).__name__}")
    if iters < 1:
        raise ValueError(f"iters: expected an int >= 1, got {iters}")
    return int(iters)


def _check_temperature(temperature: object) -> float:
    if isinstance(temperature, bool) or not isinstance(temperature, numbers.Real):
        raise TypeError(f"temperature: expected a float > 0, got {type(temperature).__name__}")
    if not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"temperature: expected a finite float > 0, got {temperature}")
    return float(temperature)


def _dustbin_tensor(dustbin: object, like: Tensor) -> Tensor:
    """The dustbin score as a 0-dim tensor of ``like``'s dtype/device (gradient kept)."""
    if isinstance(dustbin, bool):
        raise TypeError("dustbin: expected a float or a 0-dim floating tensor, got bool")
    if isinstance(dustbin, numbers.Real):
        if not math.isfinite(dustbin):
            raise ValueError(f"dustbin: expected a finite score, got {dustbin}")
        return torch.tensor(float(dustbin), dtype=like.dtype, device=like.device)
    check_tensor("dustbin", dustbin, (), floating=True, finite=True)
    if dustbin.device != like.device:
        raise ValueError(f"dustbin: expected device {like.device}, got {dustbin.device}")
    return dustbin.to(like.dtype)


@PROJECTIONS.register("sinkhorn")
def sinkhorn(
    logits: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    iters: int = 20,
    dustbin: Union[float, Tensor, None] = None,
) -> Tensor:
    """Log-domain Sinkhorn normalisation with a fixed number of iterations (no early stop).

    Without a dustbin the marginals are uniform over the valid entries of each item, scaled so
    that the shorter side sums to 1: each valid row sums to ``min(m, n) / m`` and each valid
    column to ``min(m, n) / n`` (m, n = valid row/column counts of the item); a square item is
    doubly stochastic. The result equals ``min(m, n)`` times the entropic OT plan with
    ``a = 1/m``, ``b = 1/n``, cost ``-logits`` and regularisation 1.

    With a dustbin (SuperGlue-style), one dustbin row and column holding the ``dustbin`` score
    are appended; marginals are 1 for each valid real row/column, ``n`` for the dustbin row and
    ``m`` for the dustbin column (normalised by ``m + n`` during the iterations); the result is
    scaled back so that each valid real row sums to 1 over the real columns plus its dustbin
    entry, and only the real ``(B, M, N)`` part is returned.

    One iteration updates the column potentials, then the row potentials (the order of POT's
    ``sinkhorn_log``), starting from zero potentials; so the row marginals hold exactly after
    any number of iterations and the column marginals converge.

    Args:
        logits: (B, M, N) matching scores, floating, finite.
        mask0: (B, M) bool, True = valid row; None = all valid.
        mask1: (B, N) bool, True = valid column; None = all valid.
        iters: number of Sinkhorn iterations, int >= 1.
        dustbin: None (no dustbin), a float, or a 0-dim floating tensor (e.g. a learnable
            ``nn.Parameter``; the gradient flows into it).

    Returns:
        (B, M, N) transport plan in the compute dtype (float32 for float16/bfloat16/float32
        inputs, float64 for float64), exactly 0 at invalid entries; an item whose rows or
        columns are all masked is all zeros.
    """
    mask0, mask1 = _check_inputs(logits, mask0, mask1)
    iters = _check_iters(iters)
    cdtype = _compute_dtype(logits.dtype)
    with _autocast_off(logits.device):
        x = logits.to(cdtype)
        d = None if dustbin is None else _dustbin_tensor(dustbin, x)
        if x.numel() == 0:
            return x * 0.0  # empty, still attached to the graph
        B, M, N = x.shape
        m = mask0.sum(1).to(cdtype)
        n = mask1.sum(1).to(cdtype)
        if d is None:
            # A row can only be matched when the item has a valid column, and vice versa.
            rows = mask0 & (n > 0)[:, None]
            cols = mask1 & (m > 0)[:, None]
            log_k = torch.log(torch.minimum(m, n).clamp_min(1))
            log_mu = (log_k - torch.log(m.clamp_min(1)))[:, None].expand(B, M)
            log_nu = (log_k - torch.log(n.clamp_min(1)))[:, None].expand(B, N)
            Z = x
            log_scale = None
        else:
            rows = torch.cat([mask0, (n > 0)[:, None]], 1)
            cols = torch.cat([mask1, (m > 0)[:, None]], 1)
            log_total = torch.log((m + n).clamp_min(1))
            per_real = (-log_total)[:, None]  # each real row/column: 1 / (m + n)
            log_mu = torch.cat(
                [per_real.expand(B, M), (torch.log(n.clamp_min(1)) - log_total)[:, None]], 1
            )
            log_nu = torch.cat(
                [per_real.expand(B, N), (torch.log(m.clamp_min(1)) - log_total)[:, None]], 1
            )
            top = torch.cat([x, d.expand(B, M, 1)], 2)
            Z = torch.cat([top, d.expand(B, 1, N + 1)], 1)
            log_scale = log_total[:, None, None]
        # Invalid entries hold a huge finite negative instead of -inf: torch.logsumexp (fused,
        # several times faster than a masked one) then stays finite in value and gradient on
        # empty slices, and exp() of such an entry is exactly 0. Potentials of invalid rows and
        # columns are pinned to 0 so they never add to the valid ones.
        Z = Z.masked_fill(~(rows[:, :, None] & cols[:, None, :]), _EXCLUDED)
        zero = torch.zeros((), dtype=cdtype, device=x.device)
        u = torch.zeros(rows.shape, dtype=cdtype, device=x.device)
        v = torch.zeros(cols.shape, dtype=cdtype, device=x.device)
        for _ in range(iters):
            v = torch.where(cols, log_nu - torch.logsumexp(Z + u[:, :, None], dim=1), zero)
            u = torch.where(rows, log_mu - torch.logsumexp(Z + v[:, None, :], dim=2), zero)
        log_p = Z + u[:, :, None] + v[:, None, :]
        if log_scale is None:
            return torch.exp(log_p)
        return torch.exp(log_p[:, :M, :N] + log_scale)


@PROJECTIONS.register("softmax")
def softmax(
    logits: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    temperature: float = 1.0,
) -> Tensor:
    """Row-wise softmax of ``logits / temperature`` over the valid columns (the 2D projection).

    Args:
        logits: (B, M, N) matching scores, floating, finite.
        mask0: (B, M) bool, True = valid row; None = all valid.
        mask1: (B, N) bool, True = valid column; None = all valid.
        temperature: float > 0.

    Returns:
        (B, M, N) in the compute dtype (>= float32): each valid row sums to 1 over the valid
        columns; invalid entries, and rows of an item without a valid column, are 0.
    """
    mask0, mask1 = _check_inputs(logits, mask0, mask1)
    temperature = _check_temperature(temperature)
    with _autocast_off(logits.device):
        x = logits.to(_compute_dtype(logits.dtype)) / temperature
        if x.numel() == 0:
            return x * 0.0
        valid = mask0[:, :, None] & mask1[:, None, :]
        return _masked_softmax(x, valid, dim=2)


@PROJECTIONS.register("dual_softmax")
def dual_softmax(
    logits: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    temperature: float = 0.1,
) -> Tensor:
    """Efficient LoFTR's dual softmax: ``softmax(S, dim=1) * softmax(S, dim=2)``, S = logits / T.

    Both softmaxes run over the valid entries only.

    Args:
        logits: (B, M, N) matching scores, floating, finite.
        mask0: (B, M) bool, True = valid row; None = all valid.
        mask1: (B, N) bool, True = valid column; None = all valid.
        temperature: float > 0 (ELoFTR's default 0.1).

    Returns:
        (B, M, N) in [0, 1], in the compute dtype (>= float32), exactly 0 at invalid entries.
    """
    mask0, mask1 = _check_inputs(logits, mask0, mask1)
    temperature = _check_temperature(temperature)
    with _autocast_off(logits.device):
        x = logits.to(_compute_dtype(logits.dtype)) / temperature
        if x.numel() == 0:
            return x * 0.0
        valid = mask0[:, :, None] & mask1[:, None, :]
        return _masked_softmax(x, valid, dim=1) * _masked_softmax(x, valid, dim=2)
