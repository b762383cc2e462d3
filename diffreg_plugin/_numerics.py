"""Precision helpers shared by the fragile maths (projections, Procrustes, PnP, 3D warps)."""

from __future__ import annotations

import contextlib
from typing import ContextManager, Optional

import torch
from torch import Tensor


def autocast_off(device: torch.device) -> ContextManager:
    """Disable autocast for ``device``'s type (a no-op context where autocast does not exist)."""
    try:
        return torch.autocast(device_type=device.type, enabled=False)
    except RuntimeError:  # device types without autocast support (e.g. meta)
        return contextlib.nullcontext()


def compute_dtype(*tensors: Optional[Tensor]) -> torch.dtype:
    """The promoted dtype of the floating ``tensors`` (None and integer ones are skipped), at
    least float32: half precision is too coarse for exp/log normalisations, SVDs and solves."""
    dtype = torch.float32
    for x in tensors:
        if x is not None and x.is_floating_point():
            dtype = torch.promote_types(dtype, x.dtype)
    return dtype
