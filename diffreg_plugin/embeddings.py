"""Match-to-warp embeddings: turn the projected noisy matrix into per-token information.

An embedding is registered in ``EMBEDDINGS`` as a class built with ``cls(d_model, **options)``
whose forward is ``(p_t, cond, tokens) -> Tokens``: it receives the projected noisy matrix
``p_t (B, M, N)``, the condition and the denoiser's base tokens, and returns tokens enriched with
what ``p_t`` implies (a warp), optionally with positional codes for the attention layers.

This module holds the contract's helpers; the concrete embeddings live with their heads in
:mod:`diffreg_plugin.heads` (``soft_warp`` and ``none`` in ``generic``).
"""

from __future__ import annotations

import inspect
import math
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from diffreg_plugin.registry import EMBEDDINGS


def build_embedding(
    name: str, d_model: int, options: Mapping[str, Any], defaults: Mapping[str, Any]
) -> nn.Module:
    """Build the registered embedding ``name`` as ``cls(d_model, **options)``.

    ``defaults`` (head-wide settings such as ``voxel_size``) fill in the options the class
    accepts and ``options`` does not set; a third-party embedding without them still builds.
    """
    cls = EMBEDDINGS.get(name)
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        params = ()
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params)
    accepted = {p.name for p in params}
    kwargs = dict(options)
    for key, value in defaults.items():
        if takes_any or key in accepted:
            kwargs.setdefault(key, value)
    return cls(d_model, **kwargs)


def fourier_features(x: Tensor, n_freqs: int) -> Tensor:
    """NeRF-style [sin(2^k pi x), cos(2^k pi x)] for k < n_freqs: (..., D) -> (..., 2 D n_freqs)."""
    freqs = math.pi * 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)
    angles = (x[..., None] * freqs).flatten(-2)
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)
