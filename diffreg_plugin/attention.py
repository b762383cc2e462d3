"""Self/cross attention blocks on top of ``scaled_dot_product_attention`` with boolean masks."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from diffreg_plugin._checks import is_tracing


def rotate_half(x: Tensor) -> Tensor:
    """Rotate interleaved pairs: (x0, x1) -> (-x1, x0) along the last dim (even size)."""
    x = rearrange(x, "... (d two) -> ... d two", two=2)
    return rearrange(torch.stack((-x[..., 1], x[..., 0]), dim=-1), "... d two -> ... (d two)")


def apply_rotary(x: Tensor, pe: Tensor) -> Tensor:
    """Apply a rotary code.

    Args:
        x: (B, H, L, dh) queries or keys.
        pe: (B, L, H * dh, 2) with [..., 0] = cos and [..., 1] = sin of each angle (the angle of an
            interleaved pair repeated on both of its entries).

    Returns:
        (B, H, L, dh).
    """
    cos = rearrange(pe[..., 0], "b l (h d) -> b h l d", h=x.shape[1])
    sin = rearrange(pe[..., 1], "b l (h d) -> b h l d", h=x.shape[1])
    return x * cos + rotate_half(x) * sin


def _key_mask(key_mask: Optional[Tensor]) -> Optional[Tensor]:
    """(B, S) -> (B, 1, 1, S) for SDPA, or None when every key is valid (the fast path).

    An item without any valid key attends to all keys instead: SDPA would return NaN for it;
    its outputs are never used because every matrix entry of such an item is masked.
    While torch.export/compile trace, the mask is always kept (the all-valid test reads data).
    """
    if key_mask is None or (not is_tracing() and bool(key_mask.all())):
        return None
    key_mask = key_mask | ~key_mask.any(dim=1, keepdim=True)
    return key_mask[:, None, None, :]


class AttentionLayer(nn.Module):
    """One LoFTR-style layer: ``x + LN(MLP([x, LN(attention(x, source))]))``.

    Bias-free q/k/v projections; optional rotary codes on queries and keys; post-norm.
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model={d_model} must be divisible by n_heads={n_heads}")
        self.n_heads = n_heads
        self.dropout = dropout
        self.q = nn.Linear(d_model, d_model, bias=False)
        self.k = nn.Linear(d_model, d_model, bias=False)
        self.v = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.norm1 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False),
            nn.GELU(),
            nn.Linear(2 * d_model, d_model, bias=False),
        )
        self.norm2 = nn.LayerNorm(d_model)

    def forward(
        self,
        x: Tensor,
        source: Tensor,
        source_mask: Optional[Tensor] = None,
        x_pe: Optional[Tensor] = None,
        source_pe: Optional[Tensor] = None,
    ) -> Tensor:
        """Attend from ``x`` (B, L, d) to ``source`` (B, S, d).

        Args:
            x: queries' tokens, (B, L, d).
            source: keys' and values' tokens, (B, S, d).
            source_mask: (B, S) bool, True = valid key; None = all valid.
            x_pe, source_pe: rotary codes (B, L, d, 2) / (B, S, d, 2), applied only when both given.

        Returns:
            Updated tokens, (B, L, d).
        """
        h = self.n_heads
        q = rearrange(self.q(x), "b l (h d) -> b h l d", h=h)
        k = rearrange(self.k(source), "b s (h d) -> b h s d", h=h)
        v = rearrange(self.v(source), "b s (h d) -> b h s d", h=h)
        if x_pe is not None and source_pe is not None:
            q, k = apply_rotary(q, x_pe), apply_rotary(k, source_pe)
        message = F.scaled_dot_product_attention(
            q, k, v, attn_mask=_key_mask(source_mask),
            dropout_p=self.dropout if self.training else 0.0,
        )  # fmt: skip
        message = self.norm1(self.merge(rearrange(message, "b h l d -> b l (h d)")))
        return x + self.norm2(self.mlp(torch.cat([x, message], dim=-1)))


class InterleavedTransformer(nn.Module):
    """Alternating self and cross attention layers over two token sets (shared across sides).

    A self layer updates each side from itself; a cross layer updates both sides from each other
    simultaneously (the update is symmetric in the two sides). ``cross_positions=False`` applies
    the rotary codes in the self layers only (for codes computed in two unrelated frames).
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        n_layers: int,
        dropout: float = 0.0,
        cross_positions: bool = True,
    ) -> None:
        super().__init__()
        self.cross_positions = cross_positions
        self.kinds = tuple("self" if i % 2 == 0 else "cross" for i in range(n_layers))
        self.layers = nn.ModuleList(AttentionLayer(d_model, n_heads, dropout) for _ in self.kinds)

    def forward(
        self,
        tok0: Tensor,
        tok1: Tensor,
        mask0: Optional[Tensor] = None,
        mask1: Optional[Tensor] = None,
        pe0: Optional[Tensor] = None,
        pe1: Optional[Tensor] = None,
    ) -> tuple[Tensor, Tensor]:
        """tok0 (B, M, d), tok1 (B, N, d), masks (B, M)/(B, N), rotary codes optional."""
        for kind, layer in zip(self.kinds, self.layers):
            if kind == "self":
                tok0, tok1 = layer(tok0, tok0, mask0, pe0, pe0), layer(tok1, tok1, mask1, pe1, pe1)
            elif self.cross_positions:
                tok0, tok1 = layer(tok0, tok1, mask1, pe0, pe1), layer(tok1, tok0, mask0, pe1, pe0)
            else:
                tok0, tok1 = layer(tok0, tok1, mask1), layer(tok1, tok0, mask0)
        return tok0, tok1
