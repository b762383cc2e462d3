"""Adapters that attach a denoising head to a host matcher (``diffreg_plugin.adapters``).

Importing this package registers the built-in adapters in ``diffreg_plugin.registry.ADAPTERS``.
"""

from .base import Adapter, HostCheckError, TapData, bind_arguments
from .eloftr import ELoFTRAdapter
from .generic import GenericAdapter
from .kornia_loftr import KorniaLoFTRAdapter, set_train_mode
from .lepard import LepardAdapter
from .matr2d3d import Matr2D3DAdapter

__all__ = [
    "Adapter",
    "ELoFTRAdapter",
    "GenericAdapter",
    "HostCheckError",
    "KorniaLoFTRAdapter",
    "LepardAdapter",
    "Matr2D3DAdapter",
    "TapData",
    "bind_arguments",
    "set_train_mode",
]
