"""The built-in denoising heads, one module per family; importing registers them.

Each module holds a family's config, network and match-to-warp embeddings: ``generic``
(``generic`` head; ``soft_warp``, ``none``), ``points3d`` (``rigid3d``, ``deformable3d``;
``procrustes_rotary``, ``flow_rotary``), ``image2d`` (``image2d``; ``grid_warp``), ``cross2d3d``
(``cross2d3d``; ``lifted_procrustes_fourier``, ``pnp_fourier``).
"""

from diffreg_plugin.heads.cross2d3d import Cross2D3DConfig, Cross2D3DDenoiser
from diffreg_plugin.heads.generic import GenericConfig, GenericDenoiser
from diffreg_plugin.heads.image2d import Image2DConfig, Image2DDenoiser
from diffreg_plugin.heads.points3d import (
    Deformable3DConfig,
    Deformable3DDenoiser,
    Rigid3DConfig,
    Rigid3DDenoiser,
)

__all__ = [
    "Cross2D3DConfig",
    "Cross2D3DDenoiser",
    "Deformable3DConfig",
    "Deformable3DDenoiser",
    "GenericConfig",
    "GenericDenoiser",
    "Image2DConfig",
    "Image2DDenoiser",
    "Rigid3DConfig",
    "Rigid3DDenoiser",
]
