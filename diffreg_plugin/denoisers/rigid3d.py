"""3D point cloud heads (Lepard-style hosts): ``rigid3d`` and ``deformable3d``.

embed: LayerNorm + Linear of each side's superpoint features, then the registered match-to-warp
embedding (``procrustes_rotary`` / ``flow_rotary``), which adds Lepard's rotary codes of the
warped source and of the target points. transformer: ``n_layers`` alternating self/cross layers
with the rotary codes on queries and keys of every layer; in a cross layer a source query (at its
warped position) meets target keys (at their own positions), so the scores see the offsets
across the warp. logits: ``<W0 f0, W1 f1> / sqrt(d)`` with separate projections (optionally with
the rotary codes applied, as Lepard's matching head does). project: Sinkhorn with a learnable
dustbin (3D pairs overlap partially).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import torch
from torch import Tensor

from ..api import MatchingCondition, Tokens
from ..attention import apply_rotary
from ..registry import DENOISERS
from .generic import GenericConfig, GenericDenoiser

__all__ = ["Rigid3DConfig", "Deformable3DConfig", "Rigid3DDenoiser", "Deformable3DDenoiser"]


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
    """

    noise: str = "gaussian"
    embedding: str = "flow_rotary"
    voxel_size: float = 0.04
    scorer: str = "isometry"
    x0_update: str = "soft"
    renoise: str = "ddim"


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
