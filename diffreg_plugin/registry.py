"""Name -> object registries, filled by built-ins and by third-party entry points.

A third-party distribution registers a plug-in in its own ``pyproject.toml``::

    [project.entry-points."diffreg_plugin.projections"]
    my_proj = "my_package.module:my_projection"

and then ``create_denoiser("generic", projection="my_proj")`` works. Discovery is lazy (entry
points are listed on the first look-up and loaded only when their name is requested); a plug-in
that fails to load raises a clear error only when it is requested; a name that a built-in already
holds warns and the built-in wins.
"""

from __future__ import annotations

import difflib
import importlib
import warnings
from importlib import metadata
from typing import Any, Callable, Optional

BUILTIN = "diffreg-plugin"


class PluginError(RuntimeError):
    """A registered plug-in could not be loaded."""


class Registry:
    """A registry of one kind of plug-in.

    Args:
        kind: what it holds, for messages ("projection", "denoiser", ...).
        group: the entry-point group third parties register under.
        builtin_modules: modules imported before the first look-up; they register the built-ins.
    """

    def __init__(self, kind: str, group: str, builtin_modules: tuple = ()) -> None:
        self.kind = kind
        self.group = group
        self._builtin_modules = builtin_modules
        self._objects: dict[str, Any] = {}
        self._providers: dict[str, str] = {}
        self._entry_points: Optional[dict[str, metadata.EntryPoint]] = None
        self._loading_builtins = False

    def register(
        self, name: str, obj: Any = None, *, provider: str = BUILTIN
    ) -> Callable[[Any], Any] | Any:
        """Register ``obj`` under ``name``; usable as a decorator when ``obj`` is omitted."""

        def add(target: Any) -> Any:
            if name in self._objects and self._providers[name] != provider:
                raise ValueError(f"{self.kind} {name!r} is already registered")
            self._objects[name] = target
            self._providers[name] = provider
            return target

        return add if obj is None else add(obj)

    def get(self, name: str) -> Any:
        """Return the object registered as ``name``, loading an entry point if needed."""
        self._ensure_builtins()
        if name in self._objects:
            return self._objects[name]
        entry = self._discover().get(name)
        if entry is None:
            known = self.names()
            close = difflib.get_close_matches(name, known, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(
                f"unknown {self.kind} {name!r}.{hint} Registered: {', '.join(known) or 'none'}"
            )
        try:
            obj = entry.load()
        except Exception as exc:  # a broken plug-in must not look like a bug of ours
            raise PluginError(
                f"{self.kind} {name!r} from distribution {_dist_name(entry)!r} failed to load "
                f"({entry.value}): {type(exc).__name__}: {exc}"
            ) from exc
        return self.register(name, obj, provider=_dist_name(entry))

    def names(self) -> list[str]:
        """Every registered name, built-in and discovered, sorted."""
        self._ensure_builtins()
        return sorted(set(self._objects) | set(self._discover()))

    def providers(self) -> dict[str, str]:
        """Name -> distribution providing it (built-ins: ``diffreg-plugin``)."""
        self._ensure_builtins()
        found = {n: _dist_name(e) for n, e in self._discover().items()}
        found.update(self._providers)
        return dict(sorted(found.items()))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self.names()

    def refresh(self) -> None:
        """Forget the entry-point listing (after installing a plug-in in a running process)."""
        self._entry_points = None

    def _ensure_builtins(self) -> None:
        if self._loading_builtins:
            return
        self._loading_builtins = True
        for module in self._builtin_modules:
            importlib.import_module(module)

    def _discover(self) -> dict[str, metadata.EntryPoint]:
        if self._entry_points is None:
            found: dict[str, metadata.EntryPoint] = {}
            for entry in _entry_points(self.group):
                if entry.name in self._objects and self._providers[entry.name] == BUILTIN:
                    warnings.warn(
                        f"{self.kind} {entry.name!r} from distribution {_dist_name(entry)!r} "
                        "duplicates a built-in name; the built-in is used",
                        stacklevel=3,
                    )
                    continue
                found.setdefault(entry.name, entry)
            self._entry_points = found
        return {n: e for n, e in self._entry_points.items() if n not in self._objects}


def _entry_points(group: str) -> list[metadata.EntryPoint]:
    eps = metadata.entry_points()
    if hasattr(eps, "select"):
        return list(eps.select(group=group))
    return list(eps.get(group, []))  # Python 3.9


def _dist_name(entry: metadata.EntryPoint) -> str:
    dist = getattr(entry, "dist", None)
    return dist.metadata["Name"] if dist is not None else "unknown"


PROJECTIONS = Registry("projection", "diffreg_plugin.projections", ("diffreg_plugin.projections",))
EMBEDDINGS = Registry("embedding", "diffreg_plugin.embeddings", ("diffreg_plugin.embeddings",))
DENOISERS = Registry("denoiser", "diffreg_plugin.denoisers", ("diffreg_plugin.denoisers",))
ADAPTERS = Registry("adapter", "diffreg_plugin.adapters", ("diffreg_plugin.adapters",))
LOSSES = Registry("loss", "diffreg_plugin.losses", ("diffreg_plugin.losses",))

REGISTRIES = {
    "projections": PROJECTIONS,
    "embeddings": EMBEDDINGS,
    "denoisers": DENOISERS,
    "adapters": ADAPTERS,
    "losses": LOSSES,
}


def list_plugins() -> dict[str, dict[str, str]]:
    """Every registered name per registry, mapped to the distribution that provides it."""
    return {kind: registry.providers() for kind, registry in REGISTRIES.items()}
