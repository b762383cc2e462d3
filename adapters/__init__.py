"""Adapters that attach a denoising head to a host matcher (``diffreg_plugin.adapters``).

Importing this package registers the built-in adapters in ``diffreg_plugin.registry.ADAPTERS``.
"""

from diffreg_plugin.adapters.eloftr import ELoFTRAdapter
from diffreg_plugin.adapters.generic import GenericAdapter
from diffreg_plugin.adapters.kornia_loftr import KorniaLoFTRAdapter, set_train_mode
from diffreg_plugin.adapters.lepard import LepardAdapter
from diffreg_plugin.adapters.lightglue import LightGlueAdapter
from diffreg_plugin.adapters.matr2d3d import Matr2D3DAdapter

from diffreg_plugin.adapter import Adapter, HostCheckError, TapData, bind_arguments

__all__ = [
    "Adapter",
    "ELoFTRAdapter",
    "GenericAdapter",
    "HostCheckError",
    "KorniaLoFTRAdapter",
    "LepardAdapter",
    "LightGlueAdapter",
    "Matr2D3DAdapter",
    "TapData",
    "bind_arguments",
    "set_train_mode",
]
