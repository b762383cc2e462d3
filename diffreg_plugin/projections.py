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

import math
import numbers
from typing import NamedTuple, Optional, Union

import torch
from torch import Tensor

from diffreg_plugin._checks import check_finite, check_mask, check_tensor, is_tracing
from diffreg_plugin._numerics import autocast_off, compute_dtype
from diffreg_plugin.registry import PROJECTIONS

__all__ = ["sinkhorn", "softmax", "dual_softmax"]


def _check_inputs(
    logits: Tensor, mask0: Optional[Tensor], mask1: Optional[Tensor]
) -> tuple[Tensor, Tensor]:
    check_tensor("logits", logits, (None, None, None), floating=True)
    check_finite("logits", logits)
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


SINKHORN_IMPLS = ("auto", "log", "exp")

_EXP_MIN_ENTRIES = 1 << 14
"""``impl="auto"`` takes the exp-domain path from this many matrix entries per item (128 x 128)
on; below it the per-iteration kernel launches, not the passes over the matrix, dominate."""

_CHECK_EVERY = 4
"""Iterations between the exp-domain path's health checks (each reads one bool on the host)."""

_ABSORB_FRACTION = 0.25
"""The exp path absorbs its scalings into the kernel beyond ``e^(this * |log(tiny / eps)|)``."""


def _passed(ok: Tensor, iteration: int) -> bool:
    """Read the accumulated health checks on the host (a seam: tests force a fallback here)."""
    return bool(ok)


def _log_iterations(
    Z: Tensor, rows: Tensor, cols: Tensor, log_mu: Tensor, log_nu: Tensor, u: Tensor, iters: int
) -> tuple[Tensor, Tensor]:
    """``iters`` log-domain iterations (columns, then rows) from the row potentials ``u``."""
    zero = torch.zeros((), dtype=Z.dtype, device=Z.device)
    v = torch.zeros(cols.shape, dtype=Z.dtype, device=Z.device)
    for _ in range(iters):
        v = torch.where(cols, log_nu - torch.logsumexp(Z + u[:, :, None], dim=1), zero)
        u = torch.where(rows, log_mu - torch.logsumexp(Z + v[:, None, :], dim=2), zero)
    return u, v


class _ExpResult(NamedTuple):
    """Outcome of :func:`_exp_iterations`: the plan is ``a[:, :, None] * K * b[:, None, :]``.

    On a failed health check ``K`` is None, ``u`` holds the row potentials of the last good
    iteration and ``remaining`` the iterations still to run (in the log domain).
    """

    K: Optional[Tensor]
    a: Optional[Tensor]
    b: Optional[Tensor]
    u: Optional[Tensor] = None
    remaining: int = 0


def _exp_iterations(
    Z: Tensor,
    rows: Tensor,
    cols: Tensor,
    log_mu: Tensor,
    log_nu: Tensor,
    iters: int,
    *,
    own: bool,
    in_place: bool,
) -> _ExpResult:
    """Stabilised exp-domain Sinkhorn, the same iterates as :func:`_log_iterations` from u = 0.

    The kernel ``K = exp(Z - colmax)`` is built once (every valid column holds a 1, so the
    first column update cannot underflow); each half-iteration is then one matrix-vector
    product and a division by the marginal: 2 reads of the matrix per iteration instead of the
    log domain's logsumexp passes. Checks, on every half-iteration, accumulated on the device
    and read every ``_CHECK_EVERY`` iterations:

    - accuracy: each valid denominator (a row or column sum of the scaled kernel) must be at
      least ``L * tiny / eps * max(scaling)`` (L = the summed length). An entry of K that
      underflowed lost less than ``tiny`` (times its scaling), so above that bound the
      denominator's relative error from underflow is below eps and the iterates equal the
      log domain's up to rounding. Each denominator must also stay below ``marginal * eps /
      tiny`` so that the new scaling is a normal number. NaN and Inf fail both tests.
    - range: when a scaling leaves ``[e^-A, e^A]`` (A = a quarter of the exponent range) it is
      absorbed into the kernel (``K *= a b``, one pass) and reset to 1.

    Args:
        Z: (B, M, N) masked logits (``_EXCLUDED`` at invalid entries).
        rows, cols: (B, M) / (B, N) bool, the rows/columns taking part.
        log_mu, log_nu: (B, M) / (B, N) log marginals.
        iters: iterations, >= 1.
        own: Z is a temporary of ours: the kernel may be built in its memory.
        in_place: no autograd: scale the kernel in place.
    """
    dtype = Z.dtype
    info = torch.finfo(dtype)
    floor = info.tiny / info.eps  # float32 ~1e-31, float64 ~1e-292
    absorb_at = _ABSORB_FRACTION * -math.log(floor)  # float32 ~18, float64 ~168
    _, M, N = Z.shape
    zero = torch.zeros((), dtype=dtype, device=Z.device)
    full = bool(rows.all()) and bool(cols.all())  # no masking: fewer small ops per iteration
    mu = log_mu.exp() if full else torch.where(rows, log_mu.exp(), zero)
    nu = log_nu.exp() if full else torch.where(cols, log_nu.exp(), zero)
    mu_cap, nu_cap = mu / floor, nu / floor  # denominators above these give subnormal scalings
    # The plan does not depend on this column shift (the first column update absorbs it
    # exactly), so it carries no gradient.
    with torch.no_grad():
        shift = Z.amax(dim=1)
        shift = (shift if full else torch.where(cols, shift, zero))[:, None, :]
    K = Z.sub_(shift).exp_() if own and in_place else (Z - shift).exp_()

    def valid(ok: Tensor, off: Tensor) -> Tensor:
        return ok if full else ok | off

    def safe(den: Tensor, on: Tensor) -> Tensor:
        return den if full else torch.where(on, den, 1.0)

    f = torch.zeros(rows.shape, dtype=dtype, device=Z.device)  # row potentials absorbed in K
    a = rows.to(dtype)
    b = cols.to(dtype)
    good_u, good_it = f, 0  # row potentials u = f + log a at the last checked iteration
    ok = torch.ones((), dtype=torch.bool, device=Z.device)
    row_off, col_off = ~rows, ~cols
    for it in range(1, iters + 1):
        den = torch.bmm(a[:, None, :], K)[:, 0]  # (B, N) column sums of diag(a) K
        ok = ok & valid((den >= (M * floor) * a.amax()) & (den <= nu_cap), col_off).all()
        b = nu / safe(den, cols)
        den = torch.bmm(K, b[:, :, None])[:, :, 0]  # (B, M) row sums of K diag(b)
        ok = ok & valid((den >= (N * floor) * b.amax()) & (den <= mu_cap), row_off).all()
        a = mu / safe(den, rows)
        if it % _CHECK_EVERY and it != iters:
            continue
        if not _passed(ok, it):
            return _ExpResult(None, None, None, good_u, iters - good_it)
        log_a = torch.log(safe(a, rows))
        good_u, good_it = f + log_a, it
        if it != iters:
            log_b = torch.log(safe(b, cols))
            if bool((log_a.abs().amax() > absorb_at) | (log_b.abs().amax() > absorb_at)):
                # The same plan with the scalings moved into the kernel.
                sa, sb = safe(a, rows)[:, :, None], safe(b, cols)[:, None, :]
                K = K.mul_(sa).mul_(sb) if in_place else K * sa * sb
                f, a = good_u, rows.to(dtype)
    return _ExpResult(K, a, b)


def _use_exp(impl: str, entries: int) -> bool:
    if is_tracing():  # the exp path's checks read the device; tracing needs a static graph
        return False
    if impl == "auto":
        return entries >= _EXP_MIN_ENTRIES
    return impl == "exp"


@PROJECTIONS.register("sinkhorn")
def sinkhorn(
    logits: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    iters: int = 20,
    dustbin: Union[float, Tensor, None] = None,
    *,
    impl: str = "auto",
) -> Tensor:
    """Sinkhorn normalisation with a fixed number of iterations (no early stop).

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

    Two implementations compute the same iterates (equal up to rounding, tested):

    - ``"log"``: log domain, two fused ``torch.logsumexp`` per iteration; the reference.
    - ``"exp"``: stabilised exp domain (see ``_exp_iterations``): the kernel
      ``exp(logits - colmax)`` is built once, then each half-iteration is one matrix-vector
      product, so an iteration reads the matrix twice (several times faster than the log
      domain at 1024 x 1024 and above). Checks on every half-iteration detect a loss of
      accuracy from underflow (very large logit ranges, e.g. 1e4); the remaining iterations
      then run in the log domain from the last good iterate, so the result is still the log
      domain's. Differentiable (autograd through the matrix-vector products; it keeps one
      matrix for the backward pass instead of one per iteration); without autograd the kernel
      is built and scaled in place (peak: the input and one working matrix).
    - ``"auto"`` (default): ``"exp"`` from 128 x 128 entries per item on, else ``"log"``;
      ``"log"`` while ``torch.compile`` / ``torch.export`` trace (the checks read the device).

    Args:
        logits: (B, M, N) matching scores, floating, finite.
        mask0: (B, M) bool, True = valid row; None = all valid.
        mask1: (B, N) bool, True = valid column; None = all valid.
        iters: number of Sinkhorn iterations, int >= 1.
        dustbin: None (no dustbin), a float, or a 0-dim floating tensor (e.g. a learnable
            ``nn.Parameter``; the gradient flows into it).
        impl: "auto", "log" or "exp" (see above).

    Returns:
        (B, M, N) transport plan in the compute dtype (float32 for float16/bfloat16/float32
        inputs, float64 for float64), exactly 0 at invalid entries; an item whose rows or
        columns are all masked is all zeros.
    """
    mask0, mask1 = _check_inputs(logits, mask0, mask1)
    iters = _check_iters(iters)
    if impl not in SINKHORN_IMPLS:
        raise ValueError(f"impl: expected one of {SINKHORN_IMPLS}, got {impl!r}")
    cdtype = compute_dtype(logits)
    with autocast_off(logits.device):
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
            log_scale = log_total[:, None, None]

        use_exp = _use_exp(impl, (M + (d is not None)) * (N + (d is not None)))

        def masked_scores() -> Tensor:
            if d is None:
                Z = x
            else:
                top = torch.cat([x, d.expand(B, M, 1)], 2)
                Z = torch.cat([top, d.expand(B, 1, N + 1)], 1)
            if use_exp and bool(rows.all()) and bool(cols.all()):
                return Z  # nothing to exclude (the exp path may read the data: no tracing)
            # Invalid entries hold a huge finite negative instead of -inf: torch.logsumexp
            # (fused, several times faster than a masked one) then stays finite in value and
            # gradient on empty slices, and exp() of such an entry is exactly 0. Potentials of
            # invalid rows and columns are pinned to 0 so they never add to the valid ones.
            return Z.masked_fill(~(rows[:, :, None] & cols[:, None, :]), _EXCLUDED)

        Z = masked_scores()
        u = torch.zeros(rows.shape, dtype=cdtype, device=x.device)
        remaining = iters
        if use_exp:
            grad = torch.is_grad_enabled() and (
                x.requires_grad or (d is not None and d.requires_grad)
            )
            out = _exp_iterations(
                Z, rows, cols, log_mu, log_nu, iters, own=Z is not x, in_place=not grad
            )
            if out.K is not None:
                K, a, b = out.K, out.a, out.b
                if log_scale is not None:
                    K, a, b = K[:, :M, :N], a[:, :M] * log_scale[:, :, 0].exp(), b[:, :N]
                if grad or log_scale is not None:  # (a slice of the dustbin kernel: a copy)
                    return K * a[:, :, None] * b[:, None, :]
                return K.mul_(a[:, :, None]).mul_(b[:, None, :])
            u, remaining = out.u, out.remaining
            if Z is not x and not grad:
                Z = masked_scores()  # the kernel overwrote it
        u, v = _log_iterations(Z, rows, cols, log_mu, log_nu, u, remaining)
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
    with autocast_off(logits.device):
        x = _scaled(logits, temperature)
        if x.numel() == 0:
            return x * 0.0
        z, invalid = _exclude_invalid(x, mask0, mask1)
        out = torch.softmax(z, dim=2)  # fused; an all-excluded row comes out uniform
        if invalid is not None:
            # softmax's backward reads its output: zero it in place only without autograd
            out = (
                out.masked_fill(invalid, 0.0) if _needs_grad(x) else out.masked_fill_(invalid, 0.0)
            )
        return out.to(compute_dtype(logits))


@PROJECTIONS.register("dual_softmax")
def dual_softmax(
    logits: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    temperature: float = 0.1,
) -> Tensor:
    """Efficient LoFTR's dual softmax: ``softmax(S, dim=1) * softmax(S, dim=2)``, S = logits / T.

    Both softmaxes run over the valid entries only. With autograd the two fused softmaxes are
    multiplied; without it the column softmax is built from the column maxima and sums in the
    memory of one working matrix and folded into the row softmax in place (the fused softmax
    over a non-last dimension is several times slower than over the last one on the CPU).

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
    with autocast_off(logits.device):
        x = _scaled(logits, temperature)
        if x.numel() == 0:
            return x * 0.0
        z, invalid = _exclude_invalid(x, mask0, mask1)
        out = None if _needs_grad(x) or is_tracing() else _dual_softmax_rows(z, mask1)
        if out is None:
            out = torch.softmax(z, dim=1) * torch.softmax(z, dim=2)
        # the product's backward reads its inputs, not its output: in place is safe
        out = out if invalid is None else out.masked_fill_(invalid, 0.0)
        return out.to(compute_dtype(logits))


def _dual_softmax_rows(z: Tensor, mask1: Tensor) -> Optional[Tensor]:
    """Dual softmax without autograd from row-wise passes only; None when unsafe.

    With ``e = exp(z - rowmax)`` (the row softmax's numerator, rows summing to ``r``) and
    ``w = exp(rowmax - max rowmax)``, the column sums of ``exp(z - max rowmax)`` are the
    matrix-vector product ``c = e^T w``, and ``softmax(z, 1) * softmax(z, 2) = e^2 w / (r c)``:
    no reduction over the strided dimension (several times slower on the CPU), one exp, one
    working matrix. A row whose ``w`` underflows drops out of the column sums; each such term
    is below ``tiny``, so when every valid column sum is at least ``M * tiny / eps`` the sums
    are exact to rounding (and the dropped row's entries are below ``eps / M``). Otherwise
    None: the caller takes the two-softmax path.
    """
    _, M, _ = z.shape
    info = torch.finfo(z.dtype)
    row_max = z.amax(dim=2, keepdim=True)  # (B, M, 1)
    e = torch.sub(z, row_max).exp_()
    r = e.sum(dim=2, keepdim=True)
    w = torch.exp(row_max - row_max.amax(dim=1, keepdim=True))  # (B, M, 1), max 1
    c = torch.bmm(w.transpose(1, 2), e)  # (B, 1, N)
    low = c.amin() if bool(mask1.all()) else c.masked_fill(~mask1[:, None, :], math.inf).amin()
    if not bool(low >= M * info.tiny / info.eps):
        return None
    # empty columns (c = 0) give NaN here; they are invalid entries, zeroed by the caller
    return e.square_().mul_(w / r).div_(c)


def _needs_grad(x: Tensor) -> bool:
    return torch.is_grad_enabled() and x.requires_grad


def _scaled(logits: Tensor, temperature: float) -> Tensor:
    """``logits / temperature`` in the compute dtype (no pass over the data for T = 1).

    A finite input that overflows when divided (3e38 / 0.1) is divided in float64 instead, so
    the projections stay finite for every finite input; they cast their result back.
    """
    x = logits.to(compute_dtype(logits))
    if temperature == 1.0:
        return x
    y = x / temperature
    if not is_tracing() and y.dtype != torch.float64 and not bool(torch.isfinite(y.sum())):
        if not bool(torch.isfinite(y).all()):  # the sum alone may overflow: test exactly
            y = x.double() / temperature
    return y


def _exclude_invalid(x: Tensor, mask0: Tensor, mask1: Tensor) -> tuple[Tensor, Optional[Tensor]]:
    """``x`` with ``_EXCLUDED`` at invalid entries, and the (B, M, N) invalid mask.

    ``exp`` of an excluded entry minus a valid maximum is exactly 0, so a slice with a valid
    entry normalises as if the excluded ones were -inf; an all-excluded slice comes out
    uniform, finite, and is zeroed by the caller. Without invalid entries ``x`` itself and
    None are returned (read-only: the callers never write into it). While tracing the masked
    form is always taken (no data-dependent branch).
    """
    if not is_tracing() and bool(mask0.all()) and bool(mask1.all()):
        return x, None
    invalid = ~(mask0[:, :, None] & mask1[:, None, :])
    return x.masked_fill(invalid, _EXCLUDED), invalid
