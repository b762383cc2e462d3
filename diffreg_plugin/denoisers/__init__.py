"""Concrete denoising heads, registered in ``DENOISERS`` on import."""

from .generic import GenericConfig, GenericDenoiser

__all__ = ["GenericConfig", "GenericDenoiser"]
