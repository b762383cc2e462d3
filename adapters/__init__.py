"""Adapters that attach a denoising head to a host matcher (``diffreg_plugin.adapters``).

Importing this package registers the built-in adapters in ``diffreg_plugin.registry.ADAPTERS``.
"""

from .base import Adapter, HostCheckError, TapData, bind_arguments
from .generic import GenericAdapter
from .lepard import LepardAdapter

__all__ = [
    "Adapter",
    "GenericAdapter",
    "HostCheckError",
    "LepardAdapter",
    "TapData",
    "bind_arguments",
]
