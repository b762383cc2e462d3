"""Rotary positional codes for attention over point sets and image grids.

The codes have the layout that :func:`diffreg_plugin.attention.apply_rotary` consumes:
``(B, L, d_model, 2)`` with ``[..., 0] = cos`` and ``[..., 1] = sin`` of one angle per
interleaved channel pair (the angle repeated on both channels of its pair), so that the rotation
``(x0, x1) -> (x0 cos - x1 sin, x1 cos + x0 sin)`` acts on each pair.

Rotary codes make attention scores depend only on relative positions: for a query at ``x`` and a
key at ``y``, ``<rot(x) q, rot(y) k> = <q, rot(y - x) k>``. Translating both point sets by the same
vector therefore leaves every score unchanged, and the choice of ``origin`` only affects
floating-point precision (large angles lose fp32 digits), not the result.
"""

from __future__ import annotations

import math
import numbers
from typing import Sequence, Union

import torch
from torch import Tensor

from diffreg_plugin._checks import check_positive

__all__ = ["rotary_3d", "rope_2d", "axis_rotary"]

Origin = Union[Tensor, Sequence[float], None]


def axis_rotary(
    coords: Tensor,
    d_model: int,
    voxel_size: float = 1.0,
    origin: Origin = None,
    base: float = 10000.0,
) -> Tensor:
    """Per-axis rotary code of D-dimensional coordinates (Lepard's volumetric construction).

    The coordinates are voxelised as ``(coords - origin) / voxel_size`` (no rounding: the code is
    a smooth function of the position, exactly as in Lepard, whose ``voxelize`` only divides).
    Each axis gets ``d_model / (2 D)`` frequencies ``base^(-2k / (d_model / D))``,
    k = 0 .. d_model / (2 D) - 1, so the lowest-index pair of every axis turns one radian per
    voxel. Channels are laid out in axis blocks ``[axis 0 | axis 1 | ...]``; inside a block the
    angle of frequency k sits on channels 2k and 2k + 1.

    Args:
        coords: positions, (B, L, D), floating (any leading dims are accepted).
        d_model: code width; must be divisible by 2 D.
        voxel_size: length of one voxel in the units of ``coords``, > 0.
        origin: subtracted before voxelising: None (= 0), a (D,) sequence or tensor, or a tensor
            broadcastable to ``coords`` such as (B, 1, D); a (B, D) tensor is read per item.
        base: the frequency base (10000 as in Lepard and RoFormer).

    Returns:
        (B, L, d_model, 2) rotary code ``[cos, sin]``, computed and returned in
        ``promote_types(coords.dtype, float32)`` (float32 for half inputs, float64 stays).

    Raises:
        ValueError: ``d_model`` not divisible by 2 D, or a bad ``voxel_size`` / ``base``.
    """
    if not isinstance(coords, Tensor) or coords.dim() < 1 or not coords.is_floating_point():
        raise ValueError("coords: expected a floating point tensor of shape (B, L, D)")
    D = coords.shape[-1]
    if isinstance(d_model, bool) or not isinstance(d_model, numbers.Integral) or d_model <= 0:
        raise ValueError(f"d_model: expected a positive int, got {d_model!r}")
    if D < 1 or d_model % (2 * D):
        raise ValueError(
            f"d_model={d_model} must be divisible by {2 * D} (2 channels x {D} axes) for a "
            f"rotary code of {D}-D positions"
        )
    voxel_size = check_positive("voxel_size", voxel_size)
    base = check_positive("base", base)
    cdtype = torch.promote_types(coords.dtype, torch.float32)
    x = coords.to(cdtype)
    if origin is not None:
        o = torch.as_tensor(origin, dtype=cdtype, device=coords.device)
        if o.dim() == 2 and x.dim() == 3 and o.shape == (x.shape[0], D):
            o = o[:, None, :]  # (B, D): one origin per item
        x = x - o
    x = x / voxel_size
    n_freq = d_model // (2 * D)
    k = torch.arange(n_freq, dtype=cdtype, device=coords.device)
    inv_freq = torch.exp(k * (-2.0 * math.log(base) / (d_model / D)))
    angles = x[..., :, None] * inv_freq  # (..., D, n_freq)
    # Each angle on both channels of its pair, then axis blocks side by side.
    angles = angles.repeat_interleave(2, dim=-1).flatten(-2)  # (..., d_model)
    return torch.stack((torch.cos(angles), torch.sin(angles)), dim=-1)


def rotary_3d(
    xyz: Tensor,
    d_model: int,
    voxel_size: float,
    origin: Origin = None,
    base: float = 10000.0,
) -> Tensor:
    """Lepard's rotary volumetric position encoding of 3D points.

    ``(xyz - origin) / voxel_size`` voxelised (not rounded), ``d_model / 6`` frequencies
    ``10000^(-2k / (d_model / 3))`` per axis, channel blocks ``[x | y | z]``, each angle
    duplicated over an interleaved pair, ``[cos, sin]`` stacked in the last dim.

    Args:
        xyz: points, (B, L, 3), floating, in the host's units (e.g. metres).
        d_model: code width, divisible by 6.
        voxel_size: voxel edge in the units of ``xyz`` (Lepard: 0.08 m on 3DMatch,
            0.04 m on 4DMatch); the fastest frequency turns one radian per voxel.
        origin: subtracted first; None = 0, else (3,), (B, 3) or broadcastable to ``xyz``.
        base: frequency base.

    Returns:
        (B, L, d_model, 2) rotary code, in ``promote_types(xyz.dtype, float32)``.

    Raises:
        ValueError: ``xyz`` is not (..., 3) or ``d_model % 6 != 0``.
    """
    if not isinstance(xyz, Tensor) or xyz.dim() < 1 or xyz.shape[-1] != 3:
        shape = tuple(xyz.shape) if isinstance(xyz, Tensor) else type(xyz).__name__
        raise ValueError(f"xyz: expected shape (B, L, 3), got {shape}")
    if isinstance(d_model, numbers.Integral) and not isinstance(d_model, bool) and d_model % 6:
        raise ValueError(f"rotary_3d: d_model={d_model} must be divisible by 6 (3 axes x pairs)")
    return axis_rotary(xyz, d_model, voxel_size, origin, base)


def rope_2d(
    xy: Tensor,
    d_model: int,
    voxel_size: float = 1.0,
    origin: Origin = None,
    base: float = 10000.0,
) -> Tensor:
    """The same construction on 2D positions (pixels or grid cells).

    ``d_model / 4`` frequencies ``base^(-2k / (d_model / 2))`` per axis, blocks ``[x | y]``.

    Args:
        xy: positions, (B, L, 2), floating (e.g. pixels; ``voxel_size`` = the cell size).
        d_model: code width, divisible by 4.
        voxel_size: one cell in the units of ``xy``.
        origin: subtracted first; None = 0, else (2,), (B, 2) or broadcastable to ``xy``.
        base: frequency base.

    Returns:
        (B, L, d_model, 2) rotary code, in ``promote_types(xy.dtype, float32)``.

    Raises:
        ValueError: ``xy`` is not (..., 2) or ``d_model % 4 != 0``.
    """
    if not isinstance(xy, Tensor) or xy.dim() < 1 or xy.shape[-1] != 2:
        shape = tuple(xy.shape) if isinstance(xy, Tensor) else type(xy).__name__
        raise ValueError(f"xy: expected shape (B, L, 2), got {shape}")
    if isinstance(d_model, numbers.Integral) and not isinstance(d_model, bool) and d_model % 4:
        raise ValueError(f"rope_2d: d_model={d_model} must be divisible by 4 (2 axes x pairs)")
    return axis_rotary(xy, d_model, voxel_size, origin, base)
