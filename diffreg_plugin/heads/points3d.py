"""3D point cloud heads (Lepard-style hosts): ``rigid3d`` and ``deformable3d``.

embed: LayerNorm + Linear of each side's superpoint features, then the registered match-to-warp
embedding (``procrustes_rotary`` / ``flow_rotary``), which adds Lepard's rotary codes of the
warped source and of the target points. transformer: ``n_layers`` alternating self/cross layers
with the rotary codes on queries and keys of every layer; in a cross layer a source query (at its
warped position) meets target keys (at their own positions), so the scores see the offsets
across the warp. logits: ``<W0 f0, W1 f1> / sqrt(d)`` with separate projections (optionally with
the rotary codes applied, as Lepard's matching head does). project: Sinkhorn with a learnable
dustbin (3D pairs overlap partially).

Match-to-warp embeddings (``procrustes_rotary``, ``flow_rotary``): warp the source by the noisy
matrix, encode it.

Both embeddings read the projected noisy matrix ``p_t (B, M, N)``, move the source superpoints
``cond.pos0`` to where ``p_t`` says they belong, and return Lepard-style rotary codes
(:func:`~diffreg_plugin.positional.rotary_3d`) of the warped source points (``pe0``) and of the
target points (``pe1``). In the attention layers a cross-attention score between source i and
target j then depends on ``warped_i - pos1_j``: a correct warp puts partners at zero offset.

- ``procrustes_rotary`` (rigid): one soft-Procrustes motion per item.
- ``flow_rotary`` (deformable): every source point moves to its own expected partner.

Positions are in the host's units (metres for Lepard-style hosts); ``voxel_size`` is in the same
units. Lepard and the official Diff-Reg code use 0.08 m on 3DMatch and 0.04 m on 4DMatch (their
coarse ground-truth match radii are 0.06 m and 0.024 m); scale ``voxel_size`` with the host's
superpoint spacing when the units or the resolution differ.

The warp is computed without autograd (detached), as in the official code: ``p_t`` is the
projection of a noisy input, so no parameter sits upstream of it, and the SVD's backward is
unstable for near-degenerate clouds.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import ClassVar, Mapping, NamedTuple, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin._numerics import compute_dtype
from diffreg_plugin.attention import apply_rotary
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import Tokens
from diffreg_plugin.geometry import apply_transform, weighted_procrustes
from diffreg_plugin.heads.generic import GenericConfig, GenericDenoiser
from diffreg_plugin.positional import rotary_3d
from diffreg_plugin.registry import DENOISERS, EMBEDDINGS

__all__ = [
    "Deformable3DConfig",
    "Deformable3DDenoiser",
    "FlowRotaryEmbedding",
    "ProcrustesRotaryEmbedding",
    "Rigid3DConfig",
    "Rigid3DDenoiser",
    "soft_targets",
    "Warp",
]


# ----- warp embeddings -------------------------------------------------------------------------
class Warp(NamedTuple):
    """The warp implied by a matrix.

    warped0: the moved source points, (B, M, 3).
    mass0: row mass of ``p_t``, (B, M). mass1: column mass, (B, N).
    R: (B, 3, 3) and t: (B, 3): the rigid motion (identity for flow warps and degenerate items).
    degenerate: (B,) bool, True where the rigid fit fell back to identity (all False for flow).
    """

    warped0: Tensor
    mass0: Tensor
    mass1: Tensor
    R: Tensor
    t: Tensor
    degenerate: Tensor


def soft_targets(p: Tensor, pos1: Tensor) -> tuple[Tensor, Tensor]:
    """Expected partner position of each row and the row's mass.

    Args:
        p: non-negative matrix, (B, M, N).
        pos1: target points, (B, N, D).

    Returns:
        (B, M, D) ``(p @ pos1) / mass`` (0 for rows without mass) and the row mass (B, M).
    """
    mass = p.sum(dim=-1)
    # Exact division where there is mass (a permutation row gives its partner exactly).
    safe = torch.where(mass > 0, mass, torch.ones_like(mass))
    target = (p @ pos1) / safe[..., None]
    return torch.where((mass > 0)[..., None], target, torch.zeros_like(target)), mass


def _check_positions(name: str, cond: MatchingCondition) -> tuple[Tensor, Tensor]:
    if cond.pos0 is None or cond.pos1 is None:
        missing = " and ".join(n for n in ("pos0", "pos1") if getattr(cond, n) is None)
        raise ValueError(
            f"{name} needs 3D superpoint positions: cond.{missing} missing "
            "(pass MatchingCondition(..., pos0=(B, M, 3), pos1=(B, N, 3)))"
        )
    for side in ("pos0", "pos1"):
        pos = getattr(cond, side)
        if pos.shape[-1] != 3:
            raise ValueError(f"{name}: cond.{side} must be (B, L, 3), got {tuple(pos.shape)}")
    return cond.pos0, cond.pos1


def _check_voxel_size(voxel_size: object) -> float:
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, numbers.Real):
        raise TypeError(f"voxel_size: expected a float > 0, got {type(voxel_size).__name__}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size: expected a float > 0, got {voxel_size}")
    return float(voxel_size)


class _RotaryWarpEmbedding(nn.Module):
    """Shared part: rotary codes of (warped source, target), optional mass embedding."""

    def __init__(self, d_model: int, voxel_size: float = 0.08, mass_embedding: bool = True) -> None:
        super().__init__()
        if d_model % 6:
            raise ValueError(
                f"{type(self).__name__}: d_model={d_model} must be divisible by 6 (3D rotary codes)"
            )
        self.d_model = d_model
        self.voxel_size = _check_voxel_size(voxel_size)
        # The matchability a row's mass expresses (with a dustbin: 1 - P(unmatched)); one
        # Linear(1, d) per side keeps every parameter used in every step.
        self.mass0 = nn.Linear(1, d_model) if mass_embedding else None
        self.mass1 = nn.Linear(1, d_model) if mass_embedding else None

    def warp(self, p_t: Tensor, cond: MatchingCondition) -> Warp:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        """Add the rotary codes of the warp implied by ``p_t``.

        Args:
            p_t: projected noisy matrix, (B, M, N), exactly 0 at invalid entries.
            cond: the condition; needs ``pos0`` (B, M, 3) and ``pos1`` (B, N, 3).
            tokens: base tokens tok0 (B, M, d), tok1 (B, N, d).

        Returns:
            Tokens(tok0, tok1, pe0 (B, M, d, 2), pe1 (B, N, d, 2)); the tokens plus the mass
            embedding when enabled; codes in the tokens' dtype.
        """
        w = self.warp(p_t, cond)
        pos1 = cond.pos1.to(w.warped0.dtype)
        # A common per-item origin (the target centroid) keeps the angles small: the codes'
        # relative geometry is unchanged, fp32 keeps more digits.
        valid1 = cond.mask1[..., None].to(pos1.dtype)
        count = valid1.sum(1).clamp_min(1.0)
        origin = ((pos1 * valid1).sum(1) / count)[:, None, :]
        dtype = tokens.tok0.dtype
        pe0 = rotary_3d(w.warped0, self.d_model, self.voxel_size, origin).to(dtype)
        pe1 = rotary_3d(pos1, self.d_model, self.voxel_size, origin).to(dtype)
        tok0, tok1 = tokens.tok0, tokens.tok1
        if self.mass0 is not None:
            tok0 = tok0 + self.mass0(w.mass0[..., None].to(dtype))
            tok1 = tok1 + self.mass1(w.mass1[..., None].to(dtype))
        return Tokens(tok0, tok1, pe0, pe1)


@EMBEDDINGS.register("procrustes_rotary")
class ProcrustesRotaryEmbedding(_RotaryWarpEmbedding):
    """Rigid match-to-warp: soft Procrustes from ``p_t``, rotary codes of the warped source.

    Each source row i gets the soft target ``y_i = sum_j p_ij pos1_j / m_i`` and the weight
    ``m_i = sum_j p_ij`` (its mass). Weighted Procrustes on (pos0_i, y_i, m_i) minimises
    ``sum_ij p_ij ||R pos0_i + t - pos1_j||^2`` exactly (the spread of each row around y_i does
    not depend on R, t), i.e. the rigid motion that best explains the whole soft matrix.
    ``topk`` keeps only the k heaviest valid rows of each item (None = all valid rows).
    Items whose fit is degenerate (no mass, all soft targets equal, collinear points) keep the
    identity: the source is encoded where it is. No exception, no host synchronisation of our
    own (``weighted_procrustes`` validates its inputs once).

    Args:
        d_model: token width, divisible by 6.
        voxel_size: rotary voxel size in the units of the positions (default 0.08: Lepard's
            3DMatch value, metres).
        topk: None or an int >= 1.
        mass_embedding: add ``Linear(1, d)`` of the row / column mass to the tokens.
    """

    def __init__(
        self,
        d_model: int,
        voxel_size: float = 0.08,
        topk: Optional[int] = None,
        mass_embedding: bool = True,
    ) -> None:
        super().__init__(d_model, voxel_size, mass_embedding)
        if topk is not None and (
            isinstance(topk, bool) or not isinstance(topk, numbers.Integral) or topk < 1
        ):
            raise ValueError(f"topk: expected None or an int >= 1, got {topk!r}")
        self.topk = None if topk is None else int(topk)

    @torch.no_grad()
    def warp(self, p_t: Tensor, cond: MatchingCondition) -> Warp:
        """The soft-Procrustes warp of ``cond.pos0`` under ``p_t`` (B, M, N); no autograd."""
        pos0, pos1 = _check_positions("procrustes_rotary", cond)
        cdtype = compute_dtype(p_t, pos0, pos1)
        p = p_t.to(cdtype).masked_fill(~cond.pair_mask, 0.0)
        x, y = pos0.to(cdtype), pos1.to(cdtype)
        target, mass0 = soft_targets(p, y)
        mass1 = p.sum(dim=1)
        keep = cond.mask0
        M = p.shape[1]
        if self.topk is not None and self.topk < M:
            ranked = mass0.masked_fill(~keep, float("-inf"))
            best = ranked.topk(self.topk, dim=1).indices
            keep = keep & torch.zeros_like(keep).scatter_(1, best, True)
        R, t, degenerate = weighted_procrustes(x, target, mass0, keep)
        eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
        R = torch.where(degenerate[:, None, None], eye, R)
        t = torch.where(degenerate[:, None], torch.zeros_like(t), t)
        return Warp(apply_transform(x, R, t), mass0, mass1, R, t, degenerate)


@EMBEDDINGS.register("flow_rotary")
class FlowRotaryEmbedding(_RotaryWarpEmbedding):
    """Deformable match-to-warp: every source point moves to its expected partner.

    ``warped0_i = pos0_i + a_i (y_i - pos0_i)`` with the soft target ``y_i`` (row-normalised
    ``p_t @ pos1``) and ``a_i = clamp(m_i, 0, 1)`` the row mass: the expected position when an
    unmatched point stays where it is. A full row (mass 1) lands on its soft target, a row
    without mass stays. No rigidity is imposed (``R`` = identity, ``t`` = 0 in :meth:`warp`).

    Args:
        d_model: token width, divisible by 6.
        voxel_size: rotary voxel size in the units of the positions (Lepard's 4DMatch: 0.04 m).
        mass_embedding: add ``Linear(1, d)`` of the row / column mass to the tokens.
    """

    @torch.no_grad()
    def warp(self, p_t: Tensor, cond: MatchingCondition) -> Warp:
        """The soft flow of ``cond.pos0`` under ``p_t`` (B, M, N); no autograd."""
        pos0, pos1 = _check_positions("flow_rotary", cond)
        cdtype = compute_dtype(p_t, pos0, pos1)
        p = p_t.to(cdtype).masked_fill(~cond.pair_mask, 0.0)
        x, y = pos0.to(cdtype), pos1.to(cdtype)
        target, mass0 = soft_targets(p, y)
        # lerp is exact at weight 1 (a full row lands exactly on its soft target).
        warped = torch.lerp(x, target, mass0.clamp(0.0, 1.0)[..., None])
        B = p.shape[0]
        eye = torch.eye(3, dtype=cdtype, device=p.device).expand(B, 3, 3).clone()
        zeros = torch.zeros(B, 3, dtype=cdtype, device=p.device)
        no = torch.zeros(B, dtype=torch.bool, device=p.device)
        return Warp(warped, mass0, p.sum(dim=1), eye, zeros, no)


# ----- the heads -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Rigid3DConfig(GenericConfig):
    """Options of the ``rigid3d`` head (the shared ones are documented on ``DenoiserConfig``).

    feat_dim: width C of the host's superpoint features ``cond.feats0`` / ``cond.feats1``.
    voxel_size: rotary voxel size in the units of ``cond.pos0`` / ``pos1`` (Lepard: 0.08 m on
        3DMatch, 0.04 m on 4DMatch); handed to the embedding unless ``embedding_options`` sets it.
    rotary_logits: apply the rotary codes to the projected features before the logits' dot
        product (Lepard's and the official code's matching head); off = plain ``<W0 f0, W1 f1>``.
    mass_channel: add the row/column mass of the projected noisy matrix to the tokens (the
        embeddings' ``mass_embedding``). Off by default, as in the official code: for noised
        0/1 inputs at low t the mass tells exactly which rows match, so the head learns to copy
        it, and it reads "unmatched" on soft estimates.
    scorer: ``rigid_inliers`` (rigid3d) / ``isometry`` (deformable3d) pick the best of
        ``num_samples`` chains; their ``radius`` defaults to ``voxel_size``.
    matchability_weight: 0.25: without it the head kept about 90 % of every row's mass on
        real columns at any overlap and matched nearly every row (measured on the rigid
        benchmark: IR 0.35 -> 0.44 on 3DMatch-like pairs, 0.06 -> 0.14 on 3DLoMatch-like).

    Defaults: d_model 96 (divisible by 6 for the 3 rotary axes and by 4 heads with an even head
    width), 6 layers (the official denoiser: self/cross x 3), rigid noise, Sinkhorn with 10
    iterations and a learnable dustbin (initial score 1.0, as the official code), no timestep
    embedding (the official code has none; a feasibility run found it harmful).
    """

    d_model: int = 96
    n_layers: int = 6
    n_heads: int = 4
    noise: str = "rigid"
    embedding: str = "procrustes_rotary"
    projection: str = "sinkhorn"
    sinkhorn_iters: int = 10
    dustbin: bool = True
    feat_dim: int = 96
    voxel_size: float = 0.08
    rotary_logits: bool = False
    mass_channel: bool = False
    scorer: str = "rigid_inliers"
    matchability_weight: float = 0.25

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        **GenericConfig.BOUNDS, "voxel_size": ("> 0", None),
    }  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.d_model % 6:
            raise ValueError(f"d_model={self.d_model} must be divisible by 6 (3D rotary codes)")
        if (self.d_model // self.n_heads) % 2:
            raise ValueError(
                f"d_model / n_heads = {self.d_model // self.n_heads} must be even: a rotary pair "
                "must not straddle two heads"
            )
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")


@dataclasses.dataclass(frozen=True)
class Deformable3DConfig(Rigid3DConfig):
    """Options of the ``deformable3d`` head: Gaussian noise, per-point soft flow warp.

    voxel_size defaults to 0.04 (Lepard's and Diff-Reg's 4DMatch value, metres). The chain
    defaults to soft DDIM updates: measured on two trained heads (``bench.chains``), they beat
    hard estimates with fresh noise at 10 steps and for the warm start (4DMatch-like NFMR +0.02
    against +0.005 to +0.01 over 1 step) and tie at 4 steps; the rigid head is the other way.
    Timesteps default to the "quadratic" spacing (999, 561, 249, 61 at 4 steps): the flow warp
    reads each row on its own, and a row of 128 columns only shows its match once alpha bar
    is above about 0.8 (t < 250), so trailing's steps at t = 749 and 499 read noise (measured:
    4 steps +0.03 NFMR over 1 step against -0.002 with "trailing").
    """

    noise: str = "gaussian"
    embedding: str = "flow_rotary"
    voxel_size: float = 0.04
    scorer: str = "isometry"
    x0_update: str = "soft"
    renoise: str = "ddim"
    spacing: str = "quadratic"


@DENOISERS.register("rigid3d")
class Rigid3DDenoiser(GenericDenoiser):
    """Diff-Reg's 3D head for rigid registration (3DMatch-style hosts such as Lepard).

    The generic network with the 3D warp embeddings and their rotary codes. Needs
    ``cond.pos0`` (B, M, 3) and ``cond.pos1`` (B, N, 3) (with the built-in embeddings) and
    features of width ``feat_dim``. See the module docstring for the stages.
    """

    config_class = Rigid3DConfig

    def embedding_defaults(self) -> dict:
        return {"voxel_size": self.config.voxel_size, "mass_embedding": self.config.mass_channel}

    def example_condition(
        self, batch: int = 2, *, generator: Optional[torch.Generator] = None
    ) -> MatchingCondition:
        """The base example plus superpoint positions (B, L, 3) spread over a few voxels."""
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        cond = super().example_condition(batch, generator=g)
        (B, M, N), scale = cond.shape, 4 * self.config.voxel_size

        def points(length: int) -> Tensor:
            return (torch.randn(B, length, 3, generator=g) * scale).to(cond.feats0)

        return dataclasses.replace(cond, pos0=points(M), pos1=points(N))

    def scorer_defaults(self) -> dict:
        if self.config.scorer in ("rigid_inliers", "isometry"):
            return {"radius": self.config.voxel_size}
        return {}

    def logits(self, tokens: Tokens, cond: MatchingCondition) -> Tensor:
        """``<W0 f0, W1 f1> / sqrt(d)``, (B, M, N), optionally with the rotary codes applied."""
        f0, f1 = self.out0(tokens.tok0), self.out1(tokens.tok1)
        if self.config.rotary_logits and tokens.pe0 is not None and tokens.pe1 is not None:
            # One "head" spanning all channels: apply_rotary expects (B, H, L, dh).
            f0 = apply_rotary(f0[:, None], tokens.pe0)[:, 0]
            f1 = apply_rotary(f1[:, None], tokens.pe1)[:, 0]
        return (f0 @ f1.transpose(1, 2)) / math.sqrt(self.config.d_model)


@DENOISERS.register("deformable3d")
class Deformable3DDenoiser(Rigid3DDenoiser):
    """Diff-Reg's 3D head for deformable registration (4DMatch-style hosts).

    The same network as ``rigid3d`` with ``Deformable3DConfig``: Gaussian noise and the
    ``flow_rotary`` warp (every source point moves to its own expected partner).
    """

    config_class = Deformable3DConfig
