"""Save and load denoising heads (and the reference hosts they ship with) as local files.

A checkpoint is one ``torch.save`` file holding plain data only (read back with
``torch.load(weights_only=True)``, so loading never runs code from the file)::

    {"format": "diffreg_plugin.checkpoint", "version": 1,
     "modules": {"head": {"kind": "denoiser", "name": "rigid3d", "config": "<JSON>",
                          "stored_dtype": "float32", "state_dict": {...}},
                 "host": {"kind": "host", "name": "lepard_host", "config": "<JSON>", ...}},
     "metadata": {...}}

- :func:`save_head` / :func:`load_head`: one head. Its registry name (``DENOISERS``) and its
  frozen config (JSON) rebuild it; the state dict loads with ``strict=True``.
- :func:`save_host_and_head` / :func:`load_host_and_head`: a host and its head (the demo's
  pair); :func:`save_modules` / :func:`load_modules`: any named set of heads and known hosts
  (the demo ships a host trained alone next to the jointly trained pair).

Hosts are rebuilt only from a fixed table of known classes (:data:`HOSTS`), never from a class
path stored in the file. Weights are read only from a local path: a URL is refused (download the
file yourself). An unknown head name, a config key this version does not know, a missing or
unexpected parameter, or a file written by a newer format version raise a ``ValueError`` that
names the file and the problem. ``dtype=torch.float16`` stores floating tensors in half
precision (half the size; loading casts them back to the module's dtype).
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch
from torch import nn

from diffreg_plugin._io import atomic_path
from diffreg_plugin.denoiser import MatchingMatrixDenoiser
from diffreg_plugin.registry import DENOISERS

__all__ = [
    "FORMAT",
    "HOSTS",
    "VERSION",
    "load_head",
    "load_host_and_head",
    "load_modules",
    "save_head",
    "save_host_and_head",
    "save_modules",
]

FORMAT = "diffreg_plugin.checkpoint"
VERSION = 1

#: Host classes a checkpoint may rebuild: name -> (module, class, config class).
HOSTS: Dict[str, Tuple[str, str, str]] = {
    "lepard_host": ("diffreg_plugin.hosts.lepard", "LepardHost", "LepardHostConfig"),
    "eloftr_host": ("diffreg_plugin.hosts.eloftr", "ELoFTRHost", "ELoFTRHostConfig"),
}

PathLike = Union[str, Path]


# ----- saving ------------------------------------------------------------------------------------
def _registry_name(head: nn.Module) -> str:
    for name in DENOISERS.names():
        try:
            if DENOISERS.get(name) is type(head):
                return name
        except Exception:  # a broken third-party plug-in cannot be the head's class
            continue
    raise ValueError(
        f"head: {type(head).__name__} is not registered in DENOISERS; register it (or pass "
        "name=) so that load_head can rebuild it"
    )


def _host_name(host: nn.Module) -> str:
    for name, (module, cls, _) in HOSTS.items():
        if type(host).__name__ == cls and type(host).__module__ == module:
            return name
    raise ValueError(
        f"host: {type(host).__name__} is not a known host class ({', '.join(HOSTS)}); save its "
        "state_dict with torch.save and the head with save_head"
    )


def _state(module: nn.Module, dtype: Optional[torch.dtype]) -> Dict[str, torch.Tensor]:
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        raise ValueError(
            f"dtype: expected a floating dtype (torch.float16, torch.bfloat16, ...) or None, got "
            f"{dtype!r}: an integer or bool dtype would destroy the weights"
        )
    out = {}
    for key, value in module.state_dict().items():
        value = value.detach().to("cpu").clone()
        if dtype is not None and value.is_floating_point():
            value = value.to(dtype)
        out[key] = value
    return out


def _entry(module: nn.Module, dtype: Optional[torch.dtype], name: Optional[str]) -> dict:
    from diffreg_plugin.wrap import is_wrapped

    if is_wrapped(module):
        raise ValueError(
            f"{type(module).__name__} is wrapped: save the plain host (diffreg_plugin.unwrap "
            "returns the head) and the head as separate modules"
        )
    if isinstance(module, MatchingMatrixDenoiser):
        kind, name = "denoiser", name or _registry_name(module)
    else:
        kind, name = "host", name or _host_name(module)
    config = getattr(module, "config", None)
    if config is None or not hasattr(config, "to_json"):
        raise ValueError(f"{type(module).__name__}: has no Config to save (module.config)")
    return {
        "kind": kind,
        "name": name,
        "config": config.to_json(),
        "stored_dtype": str(dtype or "native").replace("torch.", ""),
        "state_dict": _state(module, dtype),
    }


def save_modules(
    modules: Mapping[str, nn.Module],
    path: PathLike,
    *,
    metadata: Optional[Mapping[str, Any]] = None,
    dtype: Optional[torch.dtype] = None,
) -> Path:
    """Save named heads and known hosts to one file.

    Args:
        modules: name -> a registered denoiser or a host of :data:`HOSTS` (not wrapped).
        path: the file to write (folders are created).
        metadata: JSON-serialisable notes (training recipe, results, ...).
        dtype: store floating tensors in this dtype (e.g. ``torch.float16``); None = as they are.

    Returns:
        The path.
    """
    if not modules:
        raise ValueError("modules: expected at least one module")
    meta = dict(metadata or {})
    json.dumps(meta)  # fail now, not at load time, on non-JSON metadata
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "modules": {str(k): _entry(m, dtype, None) for k, m in modules.items()},
        "metadata": json.dumps(meta),
    }
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def save_head(
    head: MatchingMatrixDenoiser,
    path: PathLike,
    *,
    metadata: Optional[Mapping[str, Any]] = None,
    dtype: Optional[torch.dtype] = None,
) -> Path:
    """Save one head: its registry name, its config (JSON) and its state dict.

    Args:
        head: a registered denoiser (not attached to a host: pass ``unwrap(host)``'s result or
            ``host.diffreg_head``).
        path: the file to write.
        metadata: JSON-serialisable notes.
        dtype: storage dtype of floating tensors; None = as they are.

    Returns:
        The path.
    """
    if not isinstance(head, MatchingMatrixDenoiser):
        raise TypeError(f"head: expected a MatchingMatrixDenoiser, got {type(head).__name__}")
    return save_modules({"head": head}, path, metadata=metadata, dtype=dtype)


def save_host_and_head(
    host: nn.Module,
    head: MatchingMatrixDenoiser,
    path: PathLike,
    *,
    metadata: Optional[Mapping[str, Any]] = None,
    dtype: Optional[torch.dtype] = None,
) -> Path:
    """Save a (plain, unwrapped) host of :data:`HOSTS` and its head to one file."""
    return save_modules({"host": host, "head": head}, path, metadata=metadata, dtype=dtype)


# ----- loading -----------------------------------------------------------------------------------
def _read(path: PathLike, map_location: Any) -> dict:
    if not isinstance(path, (str, Path)):
        raise TypeError(f"path: expected a local file path, got {type(path).__name__}")
    text = str(path)
    if "://" in text:
        raise ValueError(
            f"path: {text!r} looks like a URL; weights are loaded only from a local file "
            "(download it yourself, then pass its path)"
        )
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: no such checkpoint file: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise ValueError(f"{path}: not a readable diffreg_plugin checkpoint ({err})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a diffreg_plugin checkpoint (no format {FORMAT!r})")
    if not isinstance(payload.get("modules"), dict) or not payload["modules"]:
        raise ValueError(f"{path}: not a valid checkpoint: 'modules' must be a non-empty dict")
    try:
        metadata = json.loads(payload.get("metadata") or "{}")
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{path}: not a valid checkpoint: 'metadata' is not JSON ({err})"
        ) from None
    if not isinstance(metadata, dict):
        raise ValueError(f"{path}: not a valid checkpoint: 'metadata' must be a JSON object")
    version = payload.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise ValueError(
            f"{path}: checkpoint format version {version!r}; this diffreg_plugin reads versions "
            f"up to {VERSION} (upgrade the package)"
        )
    return payload


def _build(path: Path, key: str, entry: dict) -> nn.Module:
    where = f"{path}: module {key!r}"
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: not a valid checkpoint: the entry must be a dict")
    for field, kind_of in (("config", str), ("state_dict", dict)):
        if not isinstance(entry.get(field), kind_of):
            raise ValueError(
                f"{where}: not a valid checkpoint: {field!r} must be a {kind_of.__name__}"
            )
    bad = [k for k, v in entry["state_dict"].items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise ValueError(f"{where}: not a valid checkpoint: {bad[0]!r} is not a tensor")
    broken = [k for k, v in entry["state_dict"].items()
              if v.is_floating_point() and not bool(torch.isfinite(v).all())]  # fmt: skip
    if broken:
        raise ValueError(
            f"{where}: not a valid checkpoint: {len(broken)} tensor(s) hold NaN or Inf, e.g. "
            f"{broken[0]!r} (the training diverged before the save?)"
        )
    kind, name = entry.get("kind"), entry.get("name")
    if kind == "denoiser":
        try:
            cls = DENOISERS.get(name)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        config_class = cls.config_class
    elif kind == "host":
        if name not in HOSTS:
            raise ValueError(f"{where}: unknown host {name!r}; known: {', '.join(HOSTS)}")
        module_name, cls_name, config_name = HOSTS[name]
        module = importlib.import_module(module_name)
        cls, config_class = getattr(module, cls_name), getattr(module, config_name)
    else:
        raise ValueError(f"{where}: unknown module kind {kind!r}")
    try:
        config = config_class.from_json(entry["config"])
    except (ValueError, TypeError) as err:
        raise ValueError(
            f"{where}: not a valid checkpoint: its {config_class.__name__} does not fit this "
            f"version of {name!r}: {err}"
        ) from None
    module = cls(config)
    try:
        module.load_state_dict(entry["state_dict"], strict=True)
    except RuntimeError as err:
        raise ValueError(f"{where}: parameters do not match {name!r} ({err})") from None
    return module.eval()


def load_modules(
    path: PathLike, map_location: Any = None
) -> Tuple[Dict[str, nn.Module], Dict[str, Any]]:
    """Load every module of a checkpoint file (in evaluation mode) and its metadata.

    Args:
        path: a local file written by :func:`save_modules` (or the other savers).
        map_location: ``torch.load``'s map_location (e.g. ``"cpu"``).

    Returns:
        (name -> module, metadata dict).

    Raises:
        ValueError: a URL, a missing or foreign file, a newer format version, an unknown head
            or host name, a config key mismatch or a state dict that does not fit.
    """
    payload = _read(path, map_location)
    modules = {key: _build(Path(path), key, entry) for key, entry in payload["modules"].items()}
    return modules, json.loads(payload.get("metadata") or "{}")


def load_head(path: PathLike, map_location: Any = None) -> MatchingMatrixDenoiser:
    """Load the head of a checkpoint (the module ``"head"``, or the only denoiser in the file)."""
    modules, _ = load_modules(path, map_location)
    if "head" in modules:
        return modules["head"]  # type: ignore[return-value]
    heads = [m for m in modules.values() if isinstance(m, MatchingMatrixDenoiser)]
    if len(heads) != 1:
        raise ValueError(f"{path}: expected one head, found {len(heads)}")
    return heads[0]


def load_host_and_head(
    path: PathLike, map_location: Any = None
) -> Tuple[nn.Module, MatchingMatrixDenoiser, Dict[str, Any]]:
    """Load ``(host, head, metadata)`` written by :func:`save_host_and_head`."""
    modules, metadata = load_modules(path, map_location)
    for key in ("host", "head"):
        if key not in modules:
            raise ValueError(f"{path}: no module {key!r} (found {', '.join(modules)})")
    return modules["host"], modules["head"], metadata  # type: ignore[return-value]
