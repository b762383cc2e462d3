"""The public contract in one import: the condition, the denoiser contract, sampling.

Tensor conventions (used by every module of the library):

- Matching matrices are ``(B, M, N)``: rows are side 0 (the source: image 0, the source cloud,
  or the point cloud in 2D-3D), columns are side 1. Dustbin rows/columns exist only inside
  projections.
- Masks ``mask0 (B, M)`` and ``mask1 (B, N)`` are bool, True = valid. Every matrix the library
  returns is exactly 0 at invalid entries; a padded item gives the same result as the item alone.
- Timesteps ``t (B,)`` are int64, one per item, in ``[0, T)``.
- Positions ``pos0 (B, M, D0)`` and ``pos1 (B, N, D1)`` with D in {2, 3}.
- Names: feats0/feats1, mask0/mask1, x_t (noisy matrix), x0 (clean matrix), t, eps (noise).
- Views ``Views(source, target)``: per item one (P_b, 3) / (Q_b, 3) cloud per side, in
  the frame and unit of ``pos0`` / ``pos1``.

The names live in :mod:`~diffreg_plugin.condition` (``MatchingCondition``),
:mod:`~diffreg_plugin.denoiser` (``DenoiserConfig``, ``MatchingMatrixDenoiser``, its stage and
step outputs, ``create_denoiser``) and :mod:`~diffreg_plugin.sampling` (``SampleOutput``, the
reverse chain, the combination of K chains); this module re-exports them.
"""

from diffreg_plugin.condition import MatchingCondition, Views
from diffreg_plugin.denoiser import (
    DenoiseOutput,
    DenoiserConfig,
    LossOutput,
    MatchingMatrixDenoiser,
    Tokens,
    create_denoiser,
)
from diffreg_plugin.sampling import COMBINE, SampleOutput

__all__ = [
    "COMBINE",
    "DenoiseOutput",
    "DenoiserConfig",
    "LossOutput",
    "MatchingCondition",
    "MatchingMatrixDenoiser",
    "SampleOutput",
    "Tokens",
    "Views",
    "create_denoiser",
]
