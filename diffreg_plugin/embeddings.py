"""Match-to-warp embeddings: turn the projected noisy matrix into per-token information.

An embedding is registered in ``EMBEDDINGS`` as a class built with ``cls(d_model, **options)``
whose forward is ``(p_t, cond, tokens) -> Tokens``: it receives the projected noisy matrix
``p_t (B, M, N)``, the condition and the denoiser's base tokens, and returns tokens enriched with
what ``p_t`` implies (a warp), optionally with positional codes for the attention layers.
"""

from __future__ import annotations

import inspect
import math
from typing import Any, Mapping, Optional

import torch
from torch import Tensor, nn

from .api import MatchingCondition, Tokens
from .registry import EMBEDDINGS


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


def soft_partners(p: Tensor, values1: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Expected partner values of each row under ``p`` and the row's match mass.

    Args:
        p: (B, M, N) non-negative matrix.
        values1: (B, N, C) values of the columns.

    Returns:
        (B, M, C) mass-normalised average of ``values1`` per row, and the row mass (B, M, 1).
    """
    mass = p.sum(dim=-1, keepdim=True)
    return (p @ values1) / (mass + eps), mass


@EMBEDDINGS.register("soft_warp")
class SoftWarpEmbedding(nn.Module):
    """Generic match-to-warp: each token learns where the matrix sends it.

    For every row token, the soft partner under ``p_t`` (the row-normalised average of the other
    side's tokens and, when the condition has positions, of their positions) and the row's match
    mass; symmetrically for the columns with ``p_t`` transposed. The result is added to the tokens.

    Args:
        d_model: token width.
        n_freqs: Fourier frequencies for warped positions (positions are expected in unit scale).
        use_positions: also encode warped positions; the condition must then carry ``pos0`` and
            ``pos1`` (off by default so that every parameter is used in every step).
    """

    def __init__(self, d_model: int, n_freqs: int = 6, use_positions: bool = False) -> None:
        super().__init__()
        self.n_freqs = n_freqs
        self.use_positions = use_positions
        self.partner = nn.Linear(d_model, d_model)
        self.mass = nn.Linear(1, d_model)
        self.position = nn.Linear(3 * 2 * n_freqs, d_model) if use_positions else None

    def _side(
        self, p: Tensor, other_tokens: Tensor, other_pos: Optional[Tensor], tokens: Tensor
    ) -> Tensor:
        partner, mass = soft_partners(p, other_tokens)
        out = tokens + self.partner(partner) + self.mass(mass)
        if self.position is not None and other_pos is not None:
            pos = nn.functional.pad(other_pos, (0, 3 - other_pos.shape[-1])).to(p.dtype)
            warped, _ = soft_partners(p, pos)
            out = out + self.position(fourier_features(warped, self.n_freqs))
        return out

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        if self.position is not None and (cond.pos0 is None or cond.pos1 is None):
            raise ValueError("soft_warp with use_positions=True needs cond.pos0 and cond.pos1")
        p_t = p_t.to(tokens.tok0.dtype)
        tok0 = self._side(p_t, tokens.tok1, cond.pos1, tokens.tok0)
        tok1 = self._side(p_t.transpose(1, 2), tokens.tok0, cond.pos0, tokens.tok1)
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)


@EMBEDDINGS.register("none")
class NoEmbedding(nn.Module):
    """Ignores the noisy matrix (an ablation: the head becomes a plain matcher)."""

    def __init__(self, d_model: int) -> None:
        super().__init__()

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        return tokens
