"""Input validation shared by the public functions.

Every check raises ``ValueError`` (or ``TypeError`` for a wrong type) with a message that names the
argument and the expected shape/dtype, so a user never meets a crash deep inside torch.
"""

from __future__ import annotations

import math
import numbers
import sys
from typing import Optional, Sequence, Union

import torch

Dim = Union[int, str, None]  # an int fixes a size, a str names a size shared between arguments


def is_tracing() -> bool:
    """True while ``torch.compile`` or ``torch.export`` traces the code.

    Value checks that read tensor data on the host (``bool(x.all())``, ``int(t.min())``) are
    skipped then: they are data-dependent, which ``torch.export`` cannot trace and
    ``torch.compile`` splits the graph on. Eager calls always run them.
    """
    compiler = getattr(torch, "compiler", None)
    if compiler is not None and hasattr(compiler, "is_compiling"):
        return bool(compiler.is_compiling())
    dynamo = sys.modules.get("torch._dynamo")  # torch < 2.3; never imported here (slow)
    return bool(dynamo is not None and dynamo.is_compiling())


def check_tensor(
    name: str,
    x: object,
    shape: Sequence[Dim],
    *,
    sizes: Optional[dict] = None,
    floating: bool = False,
    dtype: Optional[torch.dtype] = None,
    finite: bool = False,
) -> torch.Tensor:
    """Check that ``x`` is a tensor of the given symbolic shape.

    Args:
        name: the argument's name, used in the error message.
        x: the value to check.
        shape: one entry per dimension: an int (exact size), a str (a named size, bound on first use
            in ``sizes`` and checked against later uses), or None (any size).
        sizes: dict of named sizes shared between several calls (updated in place).
        floating: require a floating point dtype.
        dtype: require exactly this dtype.
        finite: require all entries finite (no NaN/Inf); skipped while tracing (see
            :func:`is_tracing`).

    Returns:
        ``x`` unchanged.
    """
    spec = "(" + ", ".join("*" if d is None else str(d) for d in shape) + ")"
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape {spec}, got {type(x).__name__}")
    if x.dim() != len(shape):
        raise ValueError(f"{name}: expected shape {spec}, got {tuple(x.shape)}")
    sizes = {} if sizes is None else sizes
    for axis, (want, got) in enumerate(zip(shape, x.shape)):
        if isinstance(want, int) and want != got:
            raise ValueError(f"{name}: expected shape {spec}, got {tuple(x.shape)} (dim {axis})")
        if isinstance(want, str):
            bound = sizes.setdefault(want, got)
            if bound != got:
                raise ValueError(
                    f"{name}: expected shape {spec} with {want}={bound}, got {tuple(x.shape)}"
                )
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {x.dtype}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating point tensor, got dtype {x.dtype}")
    if finite and not is_tracing() and x.numel() > 0 and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: contains NaN or Inf values")
    return x


def check_mask(
    name: str, mask: Optional[torch.Tensor], batch: int, length: int, device: torch.device
) -> torch.Tensor:
    """Return a bool mask of shape (batch, length); None means all valid."""
    if mask is None:
        return torch.ones(batch, length, dtype=torch.bool, device=device)
    check_tensor(name, mask, (batch, length), dtype=torch.bool)
    if mask.device != device:
        raise ValueError(f"{name}: expected device {device}, got {mask.device}")
    return mask


def check_same_device(**tensors: Optional[torch.Tensor]) -> None:
    """Raise when the given tensors (None ignored) are not all on one device."""
    devices = {n: t.device for n, t in tensors.items() if t is not None}
    if len(set(devices.values())) > 1:
        listing = ", ".join(f"{n} on {d}" for n, d in devices.items())
        raise ValueError(f"all inputs must be on one device, got {listing}")


def check_int(name: str, value: object, low: int = 1) -> int:
    """``value`` as an int >= ``low`` (bool refused), else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")
    return int(value)


def check_int_pair(name: str, value: object, low: int = 1) -> tuple[int, int]:
    """``value`` as two ints >= ``low`` (such as a grid's ``(h, w)``), else a ValueError."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"{name}: expected two ints (h, w), got {value!r}")
    return check_int(name, value[0], low), check_int(name, value[1], low)


def check_real(
    name: str,
    value: object,
    low: float = -math.inf,
    high: float = math.inf,
    high_open: bool = False,
) -> float:
    """``value`` as a finite float in ``[low, high]`` (``[low, high)`` with ``high_open``; bool,
    NaN, inf refused), else a ValueError naming ``name``."""
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real)
    if ok:
        value = float(value)
        ok = (
            math.isfinite(value) and low <= value and (value < high if high_open else value <= high)
        )
    if not ok:
        if (low, high) == (-math.inf, math.inf):
            raise ValueError(f"{name}: expected a finite float, got {value!r}")
        bracket = ")" if high_open else "]"
        raise ValueError(
            f"{name}: expected a finite number in [{low}, {high}{bracket}, got {value!r}"
        )
    return value


def check_positive(name: str, value: object, allow_zero: bool = False) -> float:
    """``value`` as a finite float > 0 (>= 0 with ``allow_zero``; bool, NaN, inf refused), else
    a ValueError naming ``name``."""
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real)
    if not (ok and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected a finite float {bound}, got {value!r}")
    return float(value)


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise a ValueError naming ``name`` when ``x`` holds a NaN or an Inf.

    Cheap for large tensors: the sum of ``x`` (one read) is finite only when every entry is,
    since NaN and Inf propagate through a sum; only a non-finite sum (NaN/Inf, or an overflow
    of huge finite values) falls back to the exact elementwise test. Skipped while tracing,
    as ``check_tensor``'s own test.
    """
    if is_tracing() or x.numel() == 0:
        return
    acc = torch.float32 if x.dtype in (torch.float16, torch.bfloat16) else x.dtype
    if bool(torch.isfinite(x.sum(dtype=acc))):
        return
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: contains NaN or Inf values")
