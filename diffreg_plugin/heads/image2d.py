"""The 2D image matching head ``image2d`` (Efficient-LoFTR-style hosts) and its grid warp.

The paper describes the 2D match-to-warp but its code was never released; this is our reading
of it. The condition holds the coarse features of two images laid on grids ``h0 x w0`` and
``h1 x w1`` (row-major: cell ``i`` at ``(x, y) = (i % w, i // w)``), given as
``cond.extras["hw0_c"] = (h0, w0)`` and ``cond.extras["hw1_c"] = (h1, w1)`` (ELoFTR's own
``data`` keys); masks (B, L) are the flattened padding masks (ELoFTR pads bottom/right).
``cond.pos0`` / ``pos1`` are not needed: the head works in grid cells.

Stages, for one denoise step from the noisy matrix ``E_t`` (B, M, N), M = h0 w0, N = h1 w1:

1. read: ``p_t``, each source cell a distribution over target cells. By default the exact
   posterior of the Gaussian forward process (:func:`noise_aware_read`): a row softmax of
   ``E_t / tau_t`` with ``tau_t = (1 - ab) / sqrt(ab)`` and a "no match" slot, which tells the
   network the noise level without a timestep input; or the paper's ``softmax(input_scale E_t)``.
2. forward flow (:func:`expected_flow`): the expected target position of each source cell, its
   displacement, the row's match mass and the spread of the distribution, (B, h0, w0, ...).
3. backward warp (:func:`backward_warp`): each target cell's expected source position from the
   column-normalised matrix, and ``F.grid_sample`` of the source feature map there: the source
   features warped into the target frame, plus the warped positions.
4. carry back (``C_theta``): source cells cross-attend (ELoFTR aggregated attention) to the
   warped map, whose tokens hold the warped features and where they came from, so each source
   cell learns where its features landed.
5. an interleaved self/cross transformer of aggregated attention layers, 2D RoPE in the self
   layers (``agg_size=1``: full attention, for small grids).
6. logits ``<W0 f0, W1 f1> / sqrt(d)`` times a learnable inverse temperature (init 1 / 0.5);
   with ``read_skip``, plus ``w_t`` times the per-entry log-likelihood ratio of ``E_t``
   (:func:`noise_aware_logits`, ``w_t`` learnable per noise level), so what the input says
   reaches the logits without passing through the flow's expectations.
7. projection: dual softmax by default (see :class:`Image2DConfig`).

Stages 2-4 are the registered embedding ``grid_warp`` (:class:`GridWarpEmbedding`, below).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Mapping, NamedTuple, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffreg_plugin._checks import check_tensor, is_tracing
from diffreg_plugin.aggregated_attention import AggregatedAttentionLayer, AggregatedTransformer
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import DenoiserConfig, MatchingMatrixDenoiser, Tokens
from diffreg_plugin.embeddings import build_embedding, fourier_features
from diffreg_plugin.registry import DENOISERS, EMBEDDINGS, PROJECTIONS

__all__ = [
    "backward_warp",
    "BackwardWarp",
    "expected_flow",
    "grid_positions",
    "diagonal_mean",
    "grid_sizes",
    "noise_aware_logits",
    "GridFlow",
    "GridWarpEmbedding",
    "Image2DConfig",
    "Image2DDenoiser",
    "noise_aware_read",
    "standardize",
]


# ----- warp embeddings -------------------------------------------------------------------------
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


def noise_aware_logits(x_t: Tensor, alpha_bar: Tensor, clamp: float = 50.0) -> Tensor:
    """Per-entry log-likelihood ratio of "E0 = 1" against "E0 = 0" given a Gaussian-noised entry.

    ``log N(x; sqrt(ab), 1 - ab) - log N(x; 0, 1 - ab) = (sqrt(ab) x - ab / 2) / (1 - ab)``: the
    logits of :func:`noise_aware_read` before its softmax, per entry instead of per row, so it
    keeps all of a row's evidence (several peaks stay several peaks). Exact for the "gaussian"
    noise model, an approximation for "rigid".

    Args:
        x_t: noisy matrix, (B, M, N).
        alpha_bar: alpha bar of each item's timestep, (B,).
        clamp: the ratio is clamped to ``[-clamp, clamp]`` (at t = 0 it reaches about 1e4;
            50 already saturates any softmax it enters, and stays finite in half precision).

    Returns:
        (B, M, N) in ``promote_types(x_t.dtype, float32)``.
    """
    cdtype = torch.promote_types(x_t.dtype, torch.float32)
    ab = alpha_bar.to(device=x_t.device, dtype=torch.float64)
    var = (1.0 - ab).clamp_min(1e-12)
    slope = (ab.sqrt() / var).to(cdtype)[:, None, None]
    offset = (ab / (2.0 * var)).to(cdtype)[:, None, None]
    return (x_t.to(cdtype) * slope - offset).clamp_(-clamp, clamp)


def diagonal_mean(
    s: Tensor,
    hw0: Sequence[int],
    hw1: Sequence[int],
    radius: int = 1,
    valid: Optional[Tensor] = None,
) -> Tensor:
    """Mean of a matrix over the neighbours that share each entry's displacement.

    ``out[i, j] = mean over offsets d in [-radius, radius]^2 of s[i + d, j + d]`` (cell ``i + d``
    of the source grid, ``j + d`` of the target grid; terms outside either grid or invalid are
    left out of the mean): under a locally constant flow the neighbours of a match are matches
    with the same displacement, so a per-entry log-likelihood averaged this way keeps its mean
    and loses noise (about ``2 radius + 1`` times less standard deviation).

    Args:
        s: (B, M, N), M = h0 w0, N = h1 w1 (row-major grids).
        hw0, hw1: the grid sizes.
        radius: half-width of the square neighbourhood (0 = ``s`` itself).
        valid: (B, M, N) bool, entries that count; None = all.

    Returns:
        (B, M, N), ``s``'s dtype; 0 where no term is valid.
    """
    h0, w0, h1, w1 = _check_matrix(s, hw0, hw1)
    B = s.shape[0]
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    w = s.new_ones(s.shape) if valid is None else valid.to(s.dtype)
    r = int(radius)
    pad = (r, r) * 4  # w1, h1, w0, h0
    sp = F.pad((s * w).reshape(B, h0, w0, h1, w1), pad)
    wp = F.pad(w.reshape(B, h0, w0, h1, w1), pad)
    total = s.new_zeros(B, h0, w0, h1, w1)
    count = s.new_zeros(B, h0, w0, h1, w1)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            y, x = r + dy, r + dx
            index = (slice(None), slice(y, y + h0), slice(x, x + w0), slice(y, y + h1),
                     slice(x, x + w1))  # fmt: skip
            total += sp[index]
            count += wp[index]
    return (total / count.clamp_min(1.0)).reshape(B, h0 * w0, h1 * w1)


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


# ----- the heads -------------------------------------------------------------------------------
INPUT_READS = ("noise_aware", "projection")
_TOKENS = "_image2d_feature_tokens"  # the extras key of the tokens cached by prepare()


# ----- the head -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Image2DConfig(DenoiserConfig):
    """Options of the ``image2d`` head (the shared ones are documented on ``DenoiserConfig``).

    feat_dim: width C of the host's coarse features (ELoFTR: 256), both images.
    agg_size: aggregation size s of every aggregated attention layer (ELoFTR: 4); 1 = full
        attention (fine for small grids; memory grows with (h w)^2).
    warp_layers: ``C_theta`` cross layers carrying the warp back to the source cells.
    rope_base: 2D RoPE frequency base of the self layers (100: periods of about 6 to 200
        reduced cells for the default 16-channel heads; 10000 would waste most of them).
    flow_freqs, flow_scale: Fourier encoding of the flow displacements (``GridWarpEmbedding``).
    logit_temperature: initial temperature of the logits (learnable; the 2D feasibility run
        found 0.5 to work, 0.1 not).
    standardize: per-image, per-channel standardisation of the host features (the feasibility
        runs learned nothing without standardised inputs).
    input_read: how ``E_t`` is read before the embedding: "noise_aware" (default; the exact
        Gaussian posterior with a no-match slot, :func:`noise_aware_read`, the noise level needs
        no timestep input) or "projection" (the paper's: ``input_projection`` of
        ``input_scale * E_t``).
    input_projection / input_projection_options: the registered projection of the
        "projection" read; "softmax" (each source cell a distribution over target cells).
    read_skip: add ``w_t *`` the per-entry log-likelihood ratio of ``E_t``
        (:func:`~noise_aware_logits`) to the output logits, ``w_t``
        a learnable weight for each of ``read_skip_bins`` equal bins of the timestep (init 1:
        the Bayes combination of the head's logits with the likelihood of its input). Without
        it the input reaches the logits only through the grid warp, whose expected flows are
        sharp only for one-hot rows, and the logits hold no position: on the image2d bench
        (seed 0) the head kept 35 of 175 ground-truth matches of a noise-free input (t = 0)
        and at t >= 300 returned what it returns from pure noise. Needs the "noise_aware"
        read. False (the default) keeps the shipped weights loadable.
    read_skip_bins: number of timestep bins of ``w_t`` (1 = one weight for every t).
    read_skip_radius: r; with ``read_skip`` and r > 0, also add ``v_t *`` the ratio averaged
        over the ``(2 r + 1)^2`` neighbours with the same displacement
        (:func:`~diagonal_mean`; ``v_t`` learnable per bin,
        init 1): a locally smooth flow's evidence pooled, readable at noise levels where one
        entry says little. 0 = off.

    The output projection defaults to "dual_softmax" at temperature 1 (the learnable logit
    temperature takes its role): it is ELoFTR's own coarse projection, so a refined matrix
    written back into ``conf_matrix`` meets the host's threshold and mutual-NN read-out as its
    own, and unlike a row softmax it lets occluded or out-of-view cells keep a low mass in
    every entry (a row softmax must spend 1 on every row, which the focal loss's negatives then
    fight). "softmax" is the paper's literal choice and stays available.

    Defaults otherwise: d_model 64, 4 layers (self, cross, self, cross), 4 heads (head width 16,
    divisible by 4 for the 2D RoPE), Gaussian noise.
    """

    d_model: int = 64
    n_layers: int = 4
    n_heads: int = 4
    noise: str = "gaussian"
    projection: str = "dual_softmax"
    embedding: str = "grid_warp"
    feat_dim: int = 256
    agg_size: int = 4
    warp_layers: int = 1
    rope_base: float = 100.0
    flow_freqs: int = 6
    flow_scale: float = 32.0
    logit_temperature: float = 0.5
    standardize: bool = True
    input_read: str = "noise_aware"
    input_projection: str = "softmax"
    input_projection_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    read_skip: bool = False
    read_skip_bins: int = 10
    read_skip_radius: int = 0

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        **DenoiserConfig.BOUNDS,
        "feat_dim": (1, None),
        "agg_size": (1, None),
        "warp_layers": (0, None),
        "rope_base": ("> 0", None),
        "flow_freqs": (1, None),
        "flow_scale": ("> 0", None),
        "logit_temperature": ("> 0", None),
        "read_skip_bins": (1, None),
        "read_skip_radius": (0, None),
    }

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.d_model // self.n_heads) % 4:
            raise ValueError(
                f"d_model / n_heads = {self.d_model // self.n_heads} must be divisible by 4: "
                "each head carries x and y rotary pairs"
            )
        if self.input_read not in INPUT_READS:
            raise ValueError(f"input_read: expected one of {INPUT_READS}, got {self.input_read!r}")
        if self.read_skip and self.input_read != "noise_aware":
            raise ValueError("read_skip needs input_read='noise_aware' (a per-entry likelihood)")


@DENOISERS.register("image2d")
class Image2DDenoiser(MatchingMatrixDenoiser):
    """Diff-Reg's 2D head for coarse image matchers (Efficient LoFTR and kin).

    Needs ``cond.extras["hw0_c"]`` / ``["hw1_c"]`` (the coarse grid sizes) and features of
    width ``feat_dim`` on both sides; see the module docstring for the stages.
    """

    config_class = Image2DConfig

    def __init__(self, config: Optional[Image2DConfig] = None, **overrides: Any) -> None:
        super().__init__(config, **overrides)
        cfg = self.config
        d = cfg.d_model
        self._input_projection = PROJECTIONS.get(cfg.input_projection)
        # One input projection for both images: the same backbone made both feature maps.
        self.input = nn.Sequential(nn.LayerNorm(cfg.feat_dim), nn.Linear(cfg.feat_dim, d))
        self.feature_dims = (cfg.feat_dim, cfg.feat_dim)
        head_wide = ("n_heads", "agg_size", "warp_layers", "flow_freqs", "flow_scale")
        self.warp = build_embedding(
            cfg.embedding, d, cfg.embedding_options, {k: getattr(cfg, k) for k in head_wide}
        )
        self.attention = AggregatedTransformer(
            d, cfg.n_heads, cfg.n_layers, agg_size=cfg.agg_size, rope_base=cfg.rope_base
        )
        self.out0 = nn.Linear(d, d, bias=False)
        self.out1 = nn.Linear(d, d, bias=False)
        # log of the inverse temperature: positive by construction.
        self.log_logit_scale = nn.Parameter(torch.tensor(-math.log(cfg.logit_temperature)))
        # weights of the likelihood skip per timestep bin (init 1); only with read_skip, so
        # checkpoints without it load unchanged
        self.read_weight = nn.Parameter(torch.ones(cfg.read_skip_bins)) if cfg.read_skip else None
        pooled = cfg.read_skip and cfg.read_skip_radius > 0
        self.vote_weight = nn.Parameter(torch.ones(cfg.read_skip_bins)) if pooled else None

    # ----- reading the noisy matrix -------------------------------------------------------------
    def project_noisy(
        self, x_t: Tensor, cond: MatchingCondition, t: Optional[Tensor] = None
    ) -> Tensor:
        """Read the noisy matrix (B, M, N) at timesteps ``t`` (B,) (see ``input_read``).

        Raises:
            ValueError: the "noise_aware" read without ``t``.
        """
        cfg = self.config
        if cfg.input_read == "noise_aware":
            if t is None:
                raise ValueError("image2d: the noise_aware read needs the timesteps t")
            return noise_aware_read(x_t, self.schedule.alpha_bar(t), cond.mask0, cond.mask1)
        kwargs = dict(cfg.input_projection_options)
        if cfg.input_projection in ("softmax", "dual_softmax"):
            kwargs.setdefault("temperature", 1.0)  # input_scale is the temperature
        elif cfg.input_projection == "sinkhorn":
            kwargs.setdefault("iters", cfg.sinkhorn_iters)
        return self._input_projection(x_t * cfg.input_scale, cond.mask0, cond.mask1, **kwargs)

    def logit_offset(self, x_t: Tensor, t: Tensor, cond: MatchingCondition) -> Optional[Tensor]:
        """With ``read_skip``: ``w_t`` times the log-likelihood ratio of ``x_t`` (B, M, N) at
        ``t`` (B,) (plus ``v_t`` times its neighbourhood mean with ``read_skip_radius``),
        (B, M, N); None without it."""
        if self.read_weight is None:
            return None
        bins = self.read_weight.shape[0]
        index = (t * bins).div(self.config.num_timesteps, rounding_mode="floor").clamp(0, bins - 1)
        llr = noise_aware_logits(x_t, self.schedule.alpha_bar(t))
        offset = llr * self.read_weight[index].to(llr.dtype)[:, None, None]
        if self.vote_weight is not None:
            hw0, hw1 = grid_sizes(cond)
            pooled = diagonal_mean(llr, hw0, hw1, self.config.read_skip_radius, cond.pair_mask)
            offset = offset + pooled * self.vote_weight[index].to(llr.dtype)[:, None, None]
        return offset

    def _projection_kwargs(self) -> dict:
        kwargs = super()._projection_kwargs()
        if self.config.projection in ("softmax", "dual_softmax"):
            kwargs.setdefault("temperature", 1.0)  # the learnable logit scale is the temperature
        return kwargs

    def check_condition(self, cond: MatchingCondition) -> None:
        """Feature widths and the grid sizes in ``cond.extras``."""
        super().check_condition(cond)
        grid_sizes(cond)

    def example_condition(
        self, batch: int = 2, *, generator: Optional[torch.Generator] = None
    ) -> MatchingCondition:
        """Features on a 4 x 4 and a 4 x 5 coarse grid (``extras["hw0_c"]`` / ``["hw1_c"]``)."""
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        weight = next(self.parameters())
        (h0, w0), (h1, w1) = (4, 4), (4, 5)
        c0, c1 = self.feature_dims

        def feats(length: int, width: int) -> Tensor:
            return torch.randn(batch, length, width, generator=g, dtype=weight.dtype).to(weight)

        return MatchingCondition(
            feats(h0 * w0, c0), feats(h1 * w1, c1), extras={"hw0_c": (h0, w0), "hw1_c": (h1, w1)}
        )

    def prepare(self, cond: MatchingCondition) -> MatchingCondition:
        """``cond`` with the feature tokens (standardised, projected) cached for sampling."""
        if torch.is_grad_enabled():
            return cond  # cached tokens would carry no gradient
        return dataclasses.replace(
            cond, extras={**cond.extras, _TOKENS: self._feature_tokens(cond)}
        )

    def _feature_tokens(self, cond: MatchingCondition) -> Tokens:
        f0, f1 = cond.feats0, cond.feats1
        if self.config.standardize:
            f0, f1 = standardize(f0, cond.mask0), standardize(f1, cond.mask1)
        return Tokens(self.input(f0), self.input(f1))

    # ----- the three stages -------------------------------------------------------------------
    def embed(self, p_t: Tensor, t: Tensor, cond: MatchingCondition) -> Tokens:
        """Feature tokens plus the grid warp of ``p_t`` (B, M, N); ``t`` (B,) is unused."""
        cached = cond.extras.get(_TOKENS)
        use_cache = cached is not None and not torch.is_grad_enabled()
        tokens = cached if use_cache else self._feature_tokens(cond)
        return self.warp(p_t, cond, tokens)

    def transformer(self, tokens: Tokens, cond: MatchingCondition) -> Tokens:
        """Interleaved aggregated self (2D RoPE) / cross attention over both grids."""
        hw0, hw1 = grid_sizes(cond)
        tok0, tok1 = self.attention(tokens.tok0, tokens.tok1, hw0, hw1, cond.mask0, cond.mask1)
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)

    def logits(self, tokens: Tokens, cond: MatchingCondition) -> Tensor:
        """``<W0 f0, W1 f1> / sqrt(d)`` times the learnable inverse temperature, (B, M, N)."""
        scale = self.log_logit_scale.exp() / math.sqrt(self.config.d_model)
        # the scale on the (M, d) side, not on the (M, N) product: one pass fewer
        return (self.out0(tokens.tok0) * scale) @ self.out1(tokens.tok1).transpose(1, 2)
