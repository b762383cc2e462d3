"""The 2D-3D head ``cross2d3d`` (image to point cloud registration, 2D3D-MATR-style hosts).

Rows are the point cloud's superpoints (the source, as in the paper), columns the image's
superpixels. The condition: ``feats0`` (B, M, C0) point features, ``feats1`` (B, N, C1) image
features, ``pos0`` (B, M, 3) superpoints in the point cloud's frame, ``pos1`` (B, N, 2)
superpixel centres in pixels, ``extras["K"]`` the intrinsics, ``extras["depth1"]`` (B, N) the
superpixel depths (lifted variant), optional ``extras["image_size"] = (h, w)``; see
:mod:`diffreg_plugin.embeddings2d3d`.

Stages: embed = LayerNorm + Linear of each modality's features, then the registered 2D-3D
match-to-warp embedding (``lifted_procrustes_fourier``: soft Procrustes onto depth-lifted
superpixels; ``pnp_fourier``: weighted PnP from soft 2D-3D pairs), which adds Fourier codes of
the warped superpoints and of the superpixels; transformer = interleaved self/cross layers with
standard attention (no rotary codes: the two sides live in different spaces; their shared
codes are in the tokens); logits = ``<W0 f0, W1 f1> / sqrt(d)``, bias-free; projection =
Sinkhorn with a learnable dustbin (the official code's ``log_optimal_transport`` with a bin
score: many superpoints fall outside the image).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import torch

from ..api import MatchingCondition
from ..embeddings2d3d import image_size, intrinsics
from ..registry import DENOISERS
from .generic import GenericConfig, GenericDenoiser

__all__ = ["Cross2D3DConfig", "Cross2D3DDenoiser"]


@dataclasses.dataclass(frozen=True)
class Cross2D3DConfig(GenericConfig):
    """Options of the ``cross2d3d`` head (the shared ones are documented on ``DenoiserConfig``).

    feat_dim: width C0 of the point features ``cond.feats0``; feat_dim1: width C1 of the image
        features ``cond.feats1``. 2D3D-MATR's coarse features are 256 wide on both sides; the
        two may differ.
    n_freqs: Fourier frequencies of the embeddings' codes (official code: 10).
    position_scale: units of ``pos0`` (metres) per unit of the lifted 3D code (see
        ``LiftedProcrustesFourierEmbedding``).
    pnp_refine_steps: Levenberg-Marquardt steps after the DLT of ``pnp_fourier``.
    The three are handed to the embedding unless ``embedding_options`` sets them.

    Defaults: d_model 96, 6 layers (self/cross x 3, as the official denoiser), 4 heads,
    Gaussian noise (the official RGB-D config), Sinkhorn with 10 iterations and a learnable
    dustbin (initial score 1.0; the official code: 3 iterations, bin score 1.0), the lifted
    embedding, no timestep embedding (the official code has none).
    """

    d_model: int = 96
    n_layers: int = 6
    n_heads: int = 4
    noise: str = "gaussian"
    projection: str = "sinkhorn"
    sinkhorn_iters: int = 10
    dustbin: bool = True
    embedding: str = "lifted_procrustes_fourier"
    feat_dim: int = 256
    feat_dim1: Optional[int] = 256
    n_freqs: int = 10
    position_scale: float = 4.0
    pnp_refine_steps: int = 3

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_freqs < 1 or self.pnp_refine_steps < 0:
            raise ValueError(
                f"n_freqs must be >= 1 and pnp_refine_steps >= 0, got {self.n_freqs}, "
                f"{self.pnp_refine_steps}"
            )
        if not self.position_scale > 0:
            raise ValueError(f"position_scale must be > 0, got {self.position_scale}")


@DENOISERS.register("cross2d3d")
class Cross2D3DDenoiser(GenericDenoiser):
    """Diff-Reg's 2D-3D head: point cloud superpoints (rows) against image superpixels (columns).

    The generic network with the 2D-3D warp embeddings. Needs features of widths ``feat_dim`` /
    ``feat_dim1`` and, with the built-in embeddings, ``cond.pos0`` (B, M, 3), ``cond.pos1``
    (B, N, 2), ``cond.extras["K"]`` and, for the lifted variant, ``cond.extras["depth1"]``.
    See the module docstring for the stages.
    """

    config_class = Cross2D3DConfig

    def embedding_defaults(self) -> dict:
        cfg = self.config
        return {
            "n_freqs": cfg.n_freqs,
            "position_scale": cfg.position_scale,
            "refine_steps": cfg.pnp_refine_steps,
        }

    def repeat_condition(self, cond: MatchingCondition, k: int) -> MatchingCondition:
        """Repeat each item ``k`` times; a shared (3, 3) ``K`` or ``(h, w)`` image size is first
        expanded to one row per item, so that it is not mistaken for per-item values."""
        extras = dict(cond.extras)
        if "K" in extras:
            K = intrinsics(cond)
            extras["K"] = K
            if "image_size" in extras:
                extras["image_size"] = image_size(cond, K).flip(-1)
        return dataclasses.replace(cond, extras=extras).repeat_items(k)

    def example_condition(
        self, batch: int = 2, *, generator: Optional[torch.Generator] = None
    ) -> MatchingCondition:
        """6 points 1-3 m in front of an 80 x 60 px camera (identity pose), seen at 5 of 5
        superpixels with their depths; ``K``, ``depth1`` and ``image_size`` in the extras."""
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        cond = super().example_condition(batch, generator=g)
        B, M, N = cond.shape
        dtype, device = cond.dtype, cond.device
        K = torch.tensor([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]], dtype=dtype)
        pixels = torch.rand(B, max(M, N), 2, generator=g, dtype=dtype) * torch.tensor(
            [80.0, 60.0], dtype=dtype
        )
        depth = 1.0 + 2.0 * torch.rand(B, max(M, N), generator=g, dtype=dtype)
        points = torch.cat([(pixels - K[:2, 2]) / 100.0 * depth[..., None], depth[..., None]], -1)
        return dataclasses.replace(
            cond,
            pos0=points[:, :M].to(device),
            pos1=pixels[:, :N].to(device),
            extras={"K": K.to(device), "depth1": depth[:, :N].to(device), "image_size": (60, 80)},
        )
