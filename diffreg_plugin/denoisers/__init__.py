"""Concrete denoising heads, registered in ``DENOISERS`` on import."""

from .generic import GenericConfig, GenericDenoiser
from .rigid3d import Deformable3DConfig, Deformable3DDenoiser, Rigid3DConfig, Rigid3DDenoiser

__all__ = [
    "Deformable3DConfig",
    "Deformable3DDenoiser",
    "GenericConfig",
    "GenericDenoiser",
    "Rigid3DConfig",
    "Rigid3DDenoiser",
]
