"""Concrete denoising heads, registered in ``DENOISERS`` on import."""

from .cross2d3d import Cross2D3DConfig, Cross2D3DDenoiser
from .generic import GenericConfig, GenericDenoiser
from .image2d import Image2DConfig, Image2DDenoiser
from .rigid3d import Deformable3DConfig, Deformable3DDenoiser, Rigid3DConfig, Rigid3DDenoiser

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
