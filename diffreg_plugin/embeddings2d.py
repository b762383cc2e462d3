"""2D match-to-warp on coarse image grids: flows, the backward feature warp, `grid_warp`.

Used by the ``image2d`` head (see :mod:`diffreg_plugin.denoisers.image2d` for the stages). Grids
are row-major: cell ``i`` of an ``h x w`` grid sits at ``(x, y) = (i % w, i // w)``; the grid sizes
come from ``cond.extras["hw0_c"]`` / ``["hw1_c"]``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._checks import check_tensor, is_tracing
from .aggregated_attention import AggregatedAttentionLayer
from .api import MatchingCondition, Tokens
from .embeddings import fourier_features
from .registry import EMBEDDINGS

__all__ = [
    "BackwardWarp",
    "GridFlow",
    "GridWarpEmbedding",
    "backward_warp",
    "expected_flow",
    "grid_positions",
    "grid_sizes",
    "noise_aware_read",
    "standardize",
]


# ----- grids -------------------------------------------------------------------------------------
def _grid_size(value: Any, key: str, side: int, length: int) -> tuple[int, int]:
    if isinstance(value, Tensor):
        value = value.tolist()
    try:
        h, w = (int(v) for v in value)
        ok = all(float(v) == int(v) for v in value)
    except (TypeError, ValueError):
        ok = False
    if not ok or h < 0 or w < 0:
        raise ValueError(
            f"extras[{key!r}]: expected the coarse grid size (h{side}, w{side}) as two "
            f"non-negative ints, got {value!r}"
        )
    if h * w != length:
        raise ValueError(
            f"extras[{key!r}] = ({h}, {w}) gives {h * w} cells but feats{side} has "
            f"{length} tokens (L{side} must equal h{side} * w{side})"
        )
    return h, w


def grid_sizes(cond: MatchingCondition) -> tuple[tuple[int, int], tuple[int, int]]:
    """The grid sizes ``((h0, w0), (h1, w1))`` from ``cond.extras["hw0_c"]`` / ``["hw1_c"]``.

    Raises:
        ValueError: a key is missing, is not two ints, or disagrees with L0 / L1.
    """
    _, M, N = cond.shape
    sizes = []
    for side, key, length in ((0, "hw0_c", M), (1, "hw1_c", N)):
        if key not in cond.extras:
            raise ValueError(
                f"image2d needs the coarse grid size of image {side} in cond.extras[{key!r}] = "
                f"(h{side}, w{side}) (ELoFTR's data[{key!r}]); extras has "
                f"{sorted(cond.extras)}"
            )
        sizes.append(_grid_size(cond.extras[key], key, side, length))
    return sizes[0], sizes[1]


def grid_positions(
    hw: Sequence[int], device: Optional[torch.device] = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Cell positions ``(x, y) = (i % w, i // w)`` in cell units, (h * w, 2)."""
    h, w = int(hw[0]), int(hw[1])
    index = torch.arange(h * w, device=device)
    return torch.stack((index % max(w, 1), index // max(w, 1)), dim=-1).to(dtype)


class GridFlow(NamedTuple):
    """Forward flow of a matrix over the source grid (cell units).

    position: expected target position (x, y) of each source cell, (B, h0, w0, 2).
    displacement: ``position - `` the cell's own position, (B, h0, w0, 2).
    confidence: the row's match mass ``sum_j p_ij`` (1 for a row-stochastic matrix; below 1
        for dual softmax or the noise-aware read), (B, h0, w0).
    spread: root mean squared distance of the row's distribution to ``position``, (B, h0, w0).
    """

    position: Tensor
    displacement: Tensor
    confidence: Tensor
    spread: Tensor


class BackwardWarp(NamedTuple):
    """Source features warped into the target frame (target grid, cell units).

    features: ``F.grid_sample`` of the source feature map at each target cell's expected source
        position, (B, h1, w1, C); 0 where nothing valid is sampled.
    position: the expected source position (x, y) of each target cell, (B, h1, w1, 2).
    displacement: the target cell's own position minus ``position`` (the motion of the content
        that lands there, the same sign as :attr:`GridFlow.displacement`), (B, h1, w1, 2).
    mass: the column's mass ``sum_i p_ij``, (B, h1, w1).
    """

    features: Tensor
    position: Tensor
    displacement: Tensor
    mass: Tensor


def _check_matrix(p: Tensor, hw0: Sequence[int], hw1: Sequence[int]) -> tuple[int, ...]:
    check_tensor("p", p, (None, None, None), floating=True)
    h0, w0, h1, w1 = int(hw0[0]), int(hw0[1]), int(hw1[0]), int(hw1[1])
    if p.shape[1] != h0 * w0 or p.shape[2] != h1 * w1:
        raise ValueError(
            f"p: expected shape (B, {h0 * w0}, {h1 * w1}) for grids {tuple(hw0)} and "
            f"{tuple(hw1)}, got {tuple(p.shape)}"
        )
    return h0, w0, h1, w1


def expected_flow(p: Tensor, hw0: Sequence[int], hw1: Sequence[int], eps: float = 1e-6) -> GridFlow:
    """The flow field a matching matrix implies over the source grid.

    Args:
        p: non-negative matrix, (B, M, N), M = h0 w0, N = h1 w1, rows = source cells; 0 at
            invalid entries (as every projection returns).
        hw0, hw1: source and target grid sizes.
        eps: a row with mass far below ``eps`` falls back to its own position (zero flow).

    Returns:
        GridFlow(position, displacement, confidence, spread), see :class:`GridFlow`.
    """
    h0, w0, h1, w1 = _check_matrix(p, hw0, hw1)
    B = p.shape[0]
    pos0 = grid_positions((h0, w0), p.device, p.dtype)
    pos1 = grid_positions((h1, w1), p.device, p.dtype)
    # One product reads p once for all three moments: sum p y, sum p |y|^2 and sum p.
    basis = torch.cat([pos1, (pos1 * pos1).sum(-1, keepdim=True), torch.ones_like(pos1[:, :1])], 1)
    moments = p @ basis  # (B, M, 4)
    mass = moments[..., 3]
    # The eps prior on the own position keeps empty rows finite and barely moves real ones.
    position = (moments[..., :2] + eps * pos0) / (mass + eps)[..., None]
    var = (moments[..., 2] + eps * (pos0 * pos0).sum(-1)) / (mass + eps) - (position**2).sum(-1)
    spread = var.clamp_min(0.0).sqrt()
    return GridFlow(
        position.reshape(B, h0, w0, 2),
        (position - pos0).reshape(B, h0, w0, 2),
        mass.reshape(B, h0, w0),
        spread.reshape(B, h0, w0),
    )


def backward_warp(
    p: Tensor,
    feats0: Tensor,
    hw0: Sequence[int],
    hw1: Sequence[int],
    mask0: Optional[Tensor] = None,
    eps: float = 1e-6,
) -> BackwardWarp:
    """Warp the source feature map into the target frame with the transposed matrix.

    Each target cell ``j`` gets its expected source position
    ``q_j = sum_i p_ij pos0_i / sum_i p_ij`` (the column-normalised matrix; a column with mass
    far below ``eps`` falls back to ``j``'s own position), and ``F.grid_sample`` (bilinear,
    ``align_corners=True``: cell centres sit at integer positions ``0 .. w0 - 1``, mapped to
    -1 .. 1) reads the source map there. The sampling is normalised by the sampled validity
    (``mask0``), so padded cells never leak into the result.

    Args:
        p: non-negative matrix, (B, M, N), 0 at invalid entries.
        feats0: source features, (B, M, C), a flattened ``hw0`` grid.
        hw0, hw1: source and target grid sizes.
        mask0: (B, M) bool, True = valid source cell; None = all valid.
        eps: see above.

    Returns:
        BackwardWarp(features (B, h1, w1, C), position, displacement, mass), see
        :class:`BackwardWarp`; features in ``feats0``'s dtype.
    """
    h0, w0, h1, w1 = _check_matrix(p, hw0, hw1)
    B, M, C = feats0.shape
    if M != p.shape[1] or B != p.shape[0]:
        raise ValueError(f"feats0: expected shape ({p.shape[0]}, {p.shape[1]}, C), got {(B, M, C)}")
    pos0 = grid_positions((h0, w0), p.device, p.dtype)
    pos1 = grid_positions((h1, w1), p.device, p.dtype)
    # [x, 1]^T p reads p once in its memory order (p^T @ [x, 1] is about 2x slower on the CPU).
    moments = (torch.cat([pos0, torch.ones_like(pos0[:, :1])], 1).t() @ p).transpose(1, 2)
    mass = moments[..., 2]  # (B, N)
    position = (moments[..., :2] + eps * pos1) / (mass + eps)[..., None]  # (B, N, 2)
    # align_corners=True: cell k of n sits at 2 k / (n - 1) - 1 (n = 1: the only cell).
    scale = position.new_tensor([2.0 / max(w0 - 1, 1), 2.0 / max(h0 - 1, 1)])
    grid = (position * scale - 1.0).reshape(B, h1, w1, 2).to(feats0.dtype)
    valid = feats0.new_ones(B, M, 1) if mask0 is None else mask0[..., None].to(feats0.dtype)
    source = torch.cat([feats0 * valid, valid], dim=-1).transpose(1, 2).reshape(B, C + 1, h0, w0)
    sampled = F.grid_sample(source, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    sampled = sampled.permute(0, 2, 3, 1)  # (B, h1, w1, C + 1)
    weight = sampled[..., C:]
    features = sampled[..., :C] / weight.clamp_min(1e-6)  # weight = 0 only where features = 0
    return BackwardWarp(
        features,
        position.reshape(B, h1, w1, 2),
        (pos1 - position).reshape(B, h1, w1, 2),
        mass.reshape(B, h1, w1),
    )


# ----- the noisy matrix and the features ------------------------------------------------------
def noise_aware_read(
    x_t: Tensor,
    alpha_bar: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
) -> Tensor:
    """Per-row posterior of a Gaussian-noised 0/1 matching matrix.

    With ``x_t = sqrt(ab) E0 + sqrt(1 - ab) eps``, each row holding at most one 1, prior 1/2 of
    a match spread uniformly over the n valid columns, the posterior is a softmax over the
    columns plus a "no match" slot, with logits ``(sqrt(ab) x - ab / 2) / (1 - ab)`` (so the
    temperature ``tau_t = (1 - ab) / sqrt(ab)``; REFERENCES.md quotes half of it, the value for
    a matrix coded in {-1, 1}) and ``log n`` for the slot. Exact for the "gaussian" noise
    model; an approximation for "rigid".

    Args:
        x_t: noisy matrix, (B, M, N).
        alpha_bar: alpha bar of each item's timestep, (B,).
        mask0, mask1: (B, M) / (B, N) bool, True = valid; None = all valid.

    Returns:
        (B, M, N) in ``promote_types(x_t.dtype, float32)``: each valid row sums to its match
        probability (< 1); 0 at invalid entries.
    """
    B, M, N = x_t.shape
    cdtype = torch.promote_types(x_t.dtype, torch.float32)
    ab = alpha_bar.to(device=x_t.device, dtype=torch.float64)
    var = (1.0 - ab).clamp_min(1e-12)
    slope = (ab.sqrt() / var).to(cdtype)[:, None, None]
    offset = (ab / (2.0 * var)).to(cdtype)[:, None, None]
    # One working matrix, built in place: p = exp(l - peak) / (sum exp(l - peak) + exp(slot -
    # peak)), the same posterior as exp(l - logsumexp) with one exp and about half the passes.
    p = torch.mul(x_t.to(cdtype), slope)  # l + offset, a new matrix: x_t is not touched
    valid1 = torch.ones(B, N, dtype=torch.bool, device=x_t.device) if mask1 is None else mask1
    if is_tracing() or not bool(valid1.all()):  # no data-dependent branch while tracing
        p.masked_fill_(~valid1[:, None, :], float("-inf"))
    slot = torch.log(valid1.sum(1).clamp_min(1).to(cdtype))[:, None, None]
    # finite (the slot is); detached: p does not depend on it, and amax must not save p
    peak = torch.maximum(p.detach().amax(2, keepdim=True) - offset, slot)
    p = p.sub_(offset + peak).exp_()
    denom = p.sum(2, keepdim=True) + torch.exp(slot - peak)
    grad = p.requires_grad  # in-place ops on a tensor autograd saved would break backward
    p = p / denom if grad else p.div_(denom)
    if mask0 is not None and (is_tracing() or not bool(mask0.all())):
        p = (
            p.masked_fill(~mask0[:, :, None], 0.0)
            if grad
            else p.masked_fill_(~mask0[:, :, None], 0.0)
        )
    return p


def standardize(feats: Tensor, mask: Optional[Tensor] = None, eps: float = 1e-5) -> Tensor:
    """Per-image, per-channel standardisation over the valid cells: (B, L, C) -> (B, L, C).

    Invalid cells are excluded from the statistics (a padded item equals the item alone).
    """
    if mask is None:
        valid = feats.new_ones(feats.shape[:2] + (1,))
    else:
        valid = mask[..., None].to(feats.dtype)
    count = valid.sum(1, keepdim=True).clamp_min(1.0)
    mean = (feats * valid).sum(1, keepdim=True) / count
    centred = (feats - mean) * valid
    var = (centred * centred).sum(1, keepdim=True) / count
    return centred * torch.rsqrt(var + eps)


# ----- the embedding ------------------------------------------------------------------------------
@EMBEDDINGS.register("grid_warp")
class GridWarpEmbedding(nn.Module):
    """The 2D match-to-warp: forward flow, backward warp and ``C_theta`` (stages 2-4).

    Needs ``cond.extras["hw0_c"]`` and ``["hw1_c"]``. For tokens ``tok0`` / ``tok1`` (B, L, d):

    - ``tok0 += Linear([fourier(flow displacement / flow_scale), confidence, log1p(spread)])``;
    - the warped map ``w = Linear(warped tok0) + Linear([fourier(back displacement /
      flow_scale), log1p(column mass)])`` on the target grid;
    - ``C_theta``: ``warp_layers`` aggregated cross attention layers from the source grid to the
      warped map (each source cell finds where its features landed and reads the motion);
    - ``tok1 += w`` (a target cell knows what lands on it).

    Args:
        d_model: token width.
        n_heads: heads of the ``C_theta`` layers.
        agg_size: their aggregation size (1 = full attention).
        warp_layers: number of ``C_theta`` layers (0: only the additive flow embeddings).
        flow_freqs: Fourier frequencies of the displacements.
        flow_scale: displacement scale in cells; the Fourier periods are
            ``2 flow_scale / 2^k`` cells, k < flow_freqs (32 and 6: 64 down to 2 cells).
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int = 4,
        agg_size: int = 4,
        warp_layers: int = 1,
        flow_freqs: int = 6,
        flow_scale: float = 32.0,
    ) -> None:
        super().__init__()
        if flow_freqs < 1 or not flow_scale > 0:
            raise ValueError(
                f"flow_freqs must be >= 1 and flow_scale > 0, got {flow_freqs}, {flow_scale}"
            )
        self.flow_freqs = flow_freqs
        self.flow_scale = float(flow_scale)
        n_fourier = 2 * 2 * flow_freqs
        self.flow0 = nn.Linear(n_fourier + 2, d_model)
        self.flow1 = nn.Linear(n_fourier + 1, d_model)
        self.warped = nn.Linear(d_model, d_model)
        self.carry = nn.ModuleList(
            AggregatedAttentionLayer(d_model, n_heads, agg_size, rope=False)
            for _ in range(warp_layers)
        )

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        """Add the warp that ``p_t`` implies to the tokens.

        Args:
            p_t: the read of the noisy matrix, (B, M, N), 0 at invalid entries.
            cond: the condition, with the grid sizes in ``extras``.
            tokens: base tokens tok0 (B, M, d), tok1 (B, N, d).

        Returns:
            Tokens(tok0, tok1) of the same shapes (no positional codes: the attention layers
            build their RoPE from the grids).
        """
        hw0, hw1 = grid_sizes(cond)
        tok0, tok1 = tokens.tok0, tokens.tok1
        dtype = tok0.dtype
        p = p_t.to(dtype)
        B, M, N = p.shape
        flow = expected_flow(p, hw0, hw1)
        fe0 = torch.cat(
            [
                fourier_features(flow.displacement / self.flow_scale, self.flow_freqs),
                flow.confidence[..., None],
                torch.log1p(flow.spread)[..., None],
            ],
            dim=-1,
        ).reshape(B, M, -1)
        tok0 = tok0 + self.flow0(fe0)
        # Warp the appearance tokens (not tok0 with its flow code): C_theta matches by appearance.
        back = backward_warp(p, tokens.tok0, hw0, hw1, cond.mask0)
        fe1 = torch.cat(
            [
                fourier_features(back.displacement / self.flow_scale, self.flow_freqs),
                torch.log1p(back.mass)[..., None],
            ],
            dim=-1,
        ).reshape(B, N, -1)
        warp_map = self.warped(back.features.reshape(B, N, -1)) + self.flow1(fe1)
        for layer in self.carry:
            tok0 = layer(tok0, warp_map, hw0, hw1, cond.mask0, cond.mask1)
        return Tokens(tok0, tok1 + warp_map, tokens.pe0, tokens.pe1)
