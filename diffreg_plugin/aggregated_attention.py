"""Efficient LoFTR's aggregated attention on image grids, with padding masks and 2D RoPE.

Tokens are flattened row-major grids: a tensor (B, L, d) with its grid size ``(h, w)``,
``L = h * w``, cell ``i`` at column ``i % w`` and row ``i // w``; masks are (B, L) bool with
True = valid (ELoFTR pads images at the bottom and right).

One layer (:class:`AggregatedAttentionLayer`) does what ELoFTR's ``AG_RoPE_EncoderLayer`` does:
queries are aggregated by a depthwise ``s x s`` convolution with stride ``s`` (no bias), keys
and values by an ``s x s`` max-pool, both are layer-normed, attention runs on the reduced grids
(RoPE on queries and keys in self layers), the merged message is upsampled ``x s`` bilinearly
and the update is ``x + LN(MLP([x, m]))``. ``s = 1`` is plain full attention (no aggregation).

What this implementation adds, so that a padded item gives the same result as the item alone:

- Grids whose sides are not multiples of ``s`` are padded internally (bottom/right).
- Invalid cells enter the query convolution as zeros and the key/value max-pool as ``-inf``
  (a reduced cell is valid when any of its cells is); ELoFTR instead crops to multiples of
  ``s`` for batch size 1 and otherwise pools over padding.
- The upsampling is a normalised bilinear interpolation over valid reduced cells only; where
  every reduced cell is valid it equals ELoFTR's ``interpolate(..., align_corners=False)``, and
  at the border of the valid region it equals that interpolation's own edge clamping. So the
  output in the valid region does not depend on what lies in the padding, nor on how much
  padding there is, as long as the valid region starts on the block raster (the top-left
  corner, as ELoFTR pads).

RoPE: each head gets the full 2D code (x and y frequencies ``base^(-k / (head_dim / 4))``,
:func:`diffreg_plugin.positional.rope_2d` over the head width), repeated across heads, in units
of reduced cells (as ELoFTR, whose code lives on the reduced grid). ELoFTR instead spreads one
code over all channels, which gives later heads only the slowest frequencies.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from diffreg_plugin.attention import _key_mask, apply_rotary
from diffreg_plugin.positional import rope_2d

__all__ = ["AggregatedAttentionLayer", "AggregatedTransformer", "grid_rope", "check_grid"]


def check_grid(name: str, tokens: Tensor, hw: Sequence[int]) -> tuple[int, int]:
    """Check that ``tokens`` (B, L, d) is a flattened ``h x w`` grid; return ``(h, w)``."""
    if len(hw) != 2:
        raise ValueError(f"{name}: expected a grid size (h, w), got {hw!r}")
    h, w = int(hw[0]), int(hw[1])
    if not isinstance(tokens, Tensor) or tokens.dim() != 3:
        got = tuple(tokens.shape) if isinstance(tokens, Tensor) else type(tokens).__name__
        raise ValueError(f"{name}: expected tokens of shape (B, L, d), got {got}")
    if h < 0 or w < 0 or h * w != tokens.shape[1]:
        raise ValueError(
            f"{name}: grid size (h, w) = ({h}, {w}) has {h * w} cells but the tokens have "
            f"L = {tokens.shape[1]} (shape {tuple(tokens.shape)})"
        )
    return h, w


def grid_rope(
    h: int,
    w: int,
    head_dim: int,
    n_heads: int,
    *,
    base: float = 100.0,
    offset: Sequence[float] = (0.0, 0.0),
    device: Optional[torch.device] = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Rotary code of the cells of an ``h x w`` grid, the same full 2D code in every head.

    Args:
        h, w: grid size; cell ``i`` sits at ``(x, y) = (i % w, i // w) + offset`` (cell units).
        head_dim: width of one head, divisible by 4 (x and y pairs).
        n_heads: number of heads H; the code is repeated across them.
        base: frequency base; the fastest pair turns 1 radian per cell, the slowest
            ``base^(-(head_dim / 4 - 1) / (head_dim / 4))``.
        offset: added to every position (the code is relative, so only rounding changes).
        device, dtype: of the result.

    Returns:
        (1, h * w, H * head_dim, 2) ``[cos, sin]``, the layout of
        :func:`diffreg_plugin.attention.apply_rotary`.
    """
    cdtype = torch.promote_types(dtype, torch.float32)  # no float64 on devices without it
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=cdtype),
        torch.arange(w, device=device, dtype=cdtype),
        indexing="ij",
    )
    xy = torch.stack((xs.reshape(-1) + offset[0], ys.reshape(-1) + offset[1]), dim=-1)
    code = rope_2d(xy, head_dim, base=base)  # (L, head_dim, 2)
    return code.repeat(1, n_heads, 1)[None].to(dtype)


def _to_grid(
    tokens: Tensor, mask: Optional[Tensor], hw: tuple[int, int], s: int, fill: float
) -> tuple[Tensor, Tensor]:
    """(B, L, d) tokens -> (B, d, H, W) grid padded to multiples of ``s``, invalid cells = fill.

    Returns the grid and the validity (B, 1, H, W) in the tokens' dtype (1 = valid).
    """
    B, _, d = tokens.shape
    h, w = hw
    grid = tokens.transpose(1, 2).reshape(B, d, h, w)
    if mask is None:
        valid = grid.new_ones(B, 1, h, w)
    else:
        valid = mask.reshape(B, 1, h, w).to(grid.dtype)
        grid = grid.masked_fill(~mask.reshape(B, 1, h, w), fill)
    pad_h, pad_w = (-h) % s, (-w) % s
    if pad_h or pad_w:
        grid = F.pad(grid, (0, pad_w, 0, pad_h), value=fill)
        valid = F.pad(valid, (0, pad_w, 0, pad_h), value=0.0)
    return grid, valid


class AggregatedAttentionLayer(nn.Module):
    """One ELoFTR aggregated attention layer over flattened grids (see the module docstring).

    Args:
        d_model: token width d.
        n_heads: number of heads H (ELoFTR: 8 heads of 32).
        agg_size: aggregation size s (ELoFTR: 4); 1 = full attention without aggregation.
        rope: apply 2D RoPE to queries and keys (ELoFTR: self layers only); needs
            ``d_model / n_heads`` divisible by 4.
        rope_base: RoPE frequency base (see :func:`grid_rope`; 100 gives a 16-channel head
            periods of about 6 to 200 reduced cells, the range of coarse grids).
        dropout: attention dropout (training only).
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        agg_size: int = 4,
        rope: bool = False,
        rope_base: float = 100.0,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model={d_model} must be divisible by n_heads={n_heads}")
        if isinstance(agg_size, bool) or not isinstance(agg_size, int) or agg_size < 1:
            raise ValueError(f"agg_size: expected an int >= 1, got {agg_size!r}")
        if rope and (d_model // n_heads) % 4:
            raise ValueError(
                f"rope: head width d_model / n_heads = {d_model // n_heads} must be divisible "
                "by 4 (x and y rotary pairs)"
            )
        if not rope_base > 0:
            raise ValueError(f"rope_base: expected > 0, got {rope_base}")
        self.n_heads = n_heads
        self.agg_size = agg_size
        self.rope = rope
        self.rope_base = float(rope_base)
        self.dropout = dropout
        # Depthwise s x s / stride s, no bias (ELoFTR); absent for s = 1 (nothing to aggregate).
        self.aggregate = (
            nn.Conv2d(d_model, d_model, agg_size, stride=agg_size, groups=d_model, bias=False)
            if agg_size > 1
            else None
        )
        self.norm1 = nn.LayerNorm(d_model)  # on the reduced queries and keys/values (ELoFTR)
        self.q = nn.Linear(d_model, d_model, bias=False)
        self.k = nn.Linear(d_model, d_model, bias=False)
        self.v = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False),
            nn.LeakyReLU(),
            nn.Linear(2 * d_model, d_model, bias=False),
        )
        self.norm2 = nn.LayerNorm(d_model)

    def extra_repr(self) -> str:
        return f"n_heads={self.n_heads}, agg_size={self.agg_size}, rope={self.rope}"

    def forward(
        self,
        x: Tensor,
        source: Tensor,
        x_hw: Sequence[int],
        source_hw: Sequence[int],
        x_mask: Optional[Tensor] = None,
        source_mask: Optional[Tensor] = None,
    ) -> Tensor:
        """Attend from the grid ``x`` to the grid ``source`` (the same tensor in self layers).

        Args:
            x: query tokens, (B, L, d), a flattened ``x_hw = (h, w)`` grid.
            source: key/value tokens, (B, S, d), a flattened ``source_hw = (hs, ws)`` grid.
            x_hw, source_hw: grid sizes.
            x_mask: (B, L) bool, True = valid cell; None = all valid.
            source_mask: (B, S) bool; None = all valid.

        Returns:
            Updated tokens, (B, L, d). Outputs at valid cells do not depend on the contents of
            invalid ones; outputs at invalid cells are unspecified (finite).
        """
        h, w = check_grid("x", x, x_hw)
        hs, ws = check_grid("source", source, source_hw)
        B, L, d = x.shape
        if L == 0:
            return x
        if source.shape[1] == 0:  # nothing to attend to: the message is zero
            return x + self.norm2(self.mlp(torch.cat([x, torch.zeros_like(x)], dim=-1)))
        s, H = self.agg_size, self.n_heads
        q_grid, q_valid = _to_grid(x, x_mask, (h, w), s, 0.0)
        kv_grid, kv_valid = _to_grid(source, source_mask, (hs, ws), s, float("-inf"))
        if s > 1:
            q_grid = self.aggregate(q_grid)
            q_valid = F.max_pool2d(q_valid, s)
            kv_grid = F.max_pool2d(kv_grid, s)
            kv_valid = F.max_pool2d(kv_valid, s)
        kv_grid = kv_grid.masked_fill(kv_valid == 0, 0.0)  # all-padding blocks: -inf -> 0
        hr, wr = q_grid.shape[-2:]
        hk, wk = kv_grid.shape[-2:]
        query = self.norm1(rearrange(q_grid, "b d h w -> b (h w) d"))
        kv = self.norm1(rearrange(kv_grid, "b d h w -> b (h w) d"))
        q = rearrange(self.q(query), "b l (h d) -> b h l d", h=H)
        k = rearrange(self.k(kv), "b s (h d) -> b h s d", h=H)
        v = rearrange(self.v(kv), "b s (h d) -> b h s d", h=H)
        if self.rope:
            dh = d // H
            kwargs = dict(base=self.rope_base, device=x.device, dtype=q.dtype)
            q = apply_rotary(q, grid_rope(hr, wr, dh, H, **kwargs))
            k = apply_rotary(k, grid_rope(hk, wk, dh, H, **kwargs))
        key_mask = None if source_mask is None else kv_valid.reshape(B, -1) > 0
        message = F.scaled_dot_product_attention(
            q, k, v, attn_mask=_key_mask(key_mask),
            dropout_p=self.dropout if self.training else 0.0,
        )  # fmt: skip
        message = self.merge(rearrange(message, "b h l d -> b l (h d)"))
        message = rearrange(message, "b (h w) d -> b d h w", h=hr, w=wr)
        if s > 1:
            # Normalised bilinear upsampling over valid reduced cells (see the module docstring).
            size = (hr * s, wr * s)
            num = F.interpolate(message * q_valid, size=size, mode="bilinear", align_corners=False)
            den = F.interpolate(q_valid, size=size, mode="bilinear", align_corners=False)
            message = num / den.clamp_min(1e-6)  # den = 0 only where num = 0 (no valid block)
        message = rearrange(message[:, :, :h, :w], "b d h w -> b (h w) d")
        return x + self.norm2(self.mlp(torch.cat([x, message], dim=-1)))


class AggregatedTransformer(nn.Module):
    """Alternating self and cross aggregated attention layers over two grids.

    Self layers carry 2D RoPE, cross layers none (ELoFTR). The layers are shared by both sides;
    a cross layer updates both sides from each other simultaneously (as
    :class:`diffreg_plugin.attention.InterleavedTransformer`; ELoFTR updates side 1 from the
    already updated side 0), so swapping the images swaps the outputs.

    Args:
        d_model, n_heads: token width and heads.
        n_layers: number of layers, ``self, cross, self, ...``.
        agg_size: aggregation size s of every layer (1 = full attention).
        rope_base: RoPE frequency base of the self layers.
        dropout: attention dropout.
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        n_layers: int,
        agg_size: int = 4,
        rope_base: float = 100.0,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.kinds = tuple("self" if i % 2 == 0 else "cross" for i in range(n_layers))
        self.layers = nn.ModuleList(
            AggregatedAttentionLayer(
                d_model,
                n_heads,
                agg_size,
                rope=kind == "self",
                rope_base=rope_base,
                dropout=dropout,
            )  # fmt: skip
            for kind in self.kinds
        )

    def forward(
        self,
        tok0: Tensor,
        tok1: Tensor,
        hw0: Sequence[int],
        hw1: Sequence[int],
        mask0: Optional[Tensor] = None,
        mask1: Optional[Tensor] = None,
    ) -> tuple[Tensor, Tensor]:
        """tok0 (B, M, d) on grid hw0, tok1 (B, N, d) on grid hw1, masks (B, M) / (B, N).

        Returns:
            The updated (tok0, tok1), same shapes.
        """
        for kind, layer in zip(self.kinds, self.layers):
            if kind == "self":
                tok0, tok1 = (
                    layer(tok0, tok0, hw0, hw0, mask0, mask0),
                    layer(tok1, tok1, hw1, hw1, mask1, mask1),
                )
            else:
                tok0, tok1 = (
                    layer(tok0, tok1, hw0, hw1, mask0, mask1),
                    layer(tok1, tok0, hw1, hw0, mask1, mask0),
                )
        return tok0, tok1
