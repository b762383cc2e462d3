"""The shipped pretrained models, by name, in the manner of timm's ``create_model(pretrained=)``.

Every file lives in :data:`WEIGHTS_DIR` inside the installed package (nothing is downloaded);
each holds the modules a pipeline needs and the metadata it was trained with:

============== ===================================================== =========================
name           modules                                               used by
============== ===================================================== =========================
rigid3d        ``host_alone``, ``host`` (Lepard-style), ``head``     ``diffreg register``
nonrigid3d     ``host_alone``, ``host`` (Lepard-style), ``head``     ``register --nonrigid``
image2d        ``host`` (ELoFTR-style), ``head`` (image2d)           ``diffreg match``
lightglue_disk ``head`` (generic, for a frozen DISK + LightGlue)     ``match --refine``
============== ===================================================== =========================
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

from torch import nn

__all__ = ["PRETRAINED", "WEIGHTS_DIR", "load_head", "load_host", "load_pretrained", "weights_path"]

#: The folder of the shipped weights.
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"

#: name -> the modules its file holds.
PRETRAINED: Dict[str, Tuple[str, ...]] = {
    "rigid3d": ("host_alone", "host", "head"),
    "nonrigid3d": ("host_alone", "host", "head"),
    "image2d": ("host", "head"),
    "lightglue_disk": ("head",),
}


def weights_path(name: str) -> Path:
    """The file of the shipped model ``name`` (one of :data:`PRETRAINED`)."""
    if name not in PRETRAINED:
        raise ValueError(f"name: expected one of {sorted(PRETRAINED)}, got {name!r}")
    return WEIGHTS_DIR / f"{name}.pt"


def load_pretrained(
    name: str, path: Optional[Union[str, Path]] = None, map_location: Any = "cpu"
) -> Tuple[Dict[str, nn.Module], Dict[str, Any]]:
    """The modules and metadata of a shipped model (or of a local file in the same format).

    Args:
        name: one of :data:`PRETRAINED`; names the modules the file must hold.
        path: a local checkpoint to read instead of the shipped file (``save_modules``'s
            format); None = the shipped one.
        map_location: where tensors are loaded (``torch.load``'s argument).

    Returns:
        ``(modules, metadata)``: name -> module (in eval mode), and the file's metadata.

    Raises:
        ValueError: an unknown name, a missing or invalid file, or a file without the modules
            the name needs.
    """
    from diffreg_plugin.checkpoint import load_modules

    file = weights_path(name) if path is None else Path(path)
    if path is None and not file.is_file():
        raise ValueError(
            f"no shipped weights at {file}; train them with "
            "python -m diffreg_plugin.bench.runners.train_demo_weights, or pass a checkpoint"
        )
    modules, metadata = load_modules(file, map_location=map_location)
    needed = [key for key in PRETRAINED[name] if key != "host_alone"]
    missing = [key for key in needed if key not in modules]
    if missing:
        wanted = " and ".join(repr(key) for key in needed)
        raise ValueError(f"{file}: needs modules {wanted}, found {sorted(modules)}")
    return modules, metadata


def load_host(name: str, path: Optional[Union[str, Path]] = None) -> nn.Module:
    """The host of a shipped model (``rigid3d``, ``nonrigid3d``, ``image2d``)."""
    if name in PRETRAINED and "host" not in PRETRAINED[name]:
        raise ValueError(f"name: {name!r} ships no host (it holds {PRETRAINED[name]})")
    return load_pretrained(name, path)[0]["host"]


def load_head(name: str, path: Optional[Union[str, Path]] = None) -> nn.Module:
    """The Diff-Reg head of a shipped model (any name of :data:`PRETRAINED`)."""
    return load_pretrained(name, path)[0]["head"]
