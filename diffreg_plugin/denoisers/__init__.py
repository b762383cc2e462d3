"""Concrete denoising heads, registered in ``DENOISERS`` on import."""

from .generic import GenericConfig, GenericDenoiser
from .image2d import Image2DConfig, Image2DDenoiser
from .rigid3d import Deformable3DConfig, Deformable3DDenoiser, Rigid3DConfig, Rigid3DDenoiser

__all__ = [
    "Deformable3DConfig",
    "Deformable3DDenoiser",
    "GenericConfig",
    "GenericDenoiser",
    "Image2DConfig",
    "Image2DDenoiser",
    "Rigid3DConfig",
    "Rigid3DDenoiser",
]
