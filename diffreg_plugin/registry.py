"""Name -> object registries, filled by built-ins and by third-party entry points.

A third-party distribution registers a plug-in in its own ``pyproject.toml``::

    [project.entry-points."diffreg_plugin.projections"]
    my_proj = "my_package.module:my_projection"

and then ``create_denoiser("generic", projection="my_proj")`` works. Discovery is lazy: importing
this module touches no entry point; they are listed on the first look-up and a plug-in's module is
imported only when its name is requested. A plug-in that fails to load raises a ``PluginError``
only when it is requested (listing still shows it). A name that a built-in already holds warns
and the built-in wins.
"""

from __future__ import annotations

import difflib
import importlib
import re
import warnings
from importlib import metadata
from typing import Any, Callable, Optional

BUILTIN = "diffreg-plugin"

# States of a registry's built-in modules.
_PENDING, _IMPORTING, _DONE = "pending", "importing", "done"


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
        self._builtin_modules = tuple(builtin_modules)
        self._objects: dict[str, Any] = {}
        self._providers: dict[str, str] = {}
        # Names whose object came from an entry point; refresh() forgets them.
        self._loaded: set[str] = set()
        # The entry-point listing, None until the first look-up (keeps imports free of I/O).
        self._entry_points: Optional[dict[str, metadata.EntryPoint]] = None
        self._warned: set[str] = set()
        self._builtins_state = _PENDING

    def __repr__(self) -> str:
        return f"Registry(kind={self.kind!r}, group={self.group!r})"

    def register(
        self, name: str, obj: Any = None, *, provider: Optional[str] = None
    ) -> Callable[[Any], Any] | Any:
        """Register ``obj`` under ``name``; usable as a decorator when ``obj`` is omitted.

        Args:
            name: the name users pass (``projection="name"``).
            obj: the object; omitted, a decorator is returned.
            provider: who provides it, as ``list_plugins`` reports it. None: ``diffreg-plugin``
                for objects defined in this package or in the registry's built-in modules, else
                the top-level package of the object's module (``__main__`` for a script).

        Returns:
            ``obj`` (or the decorator).

        Raises:
            TypeError: ``name`` is not a non-empty str.
            ValueError: ``name`` already holds a different object. Registering the same object
                again, or the same definition re-executed (a module reload, a retried import),
                is allowed.
        """
        if not isinstance(name, str) or not name:
            raise TypeError(f"{self.kind} name must be a non-empty str, got {name!r}")

        def add(target: Any) -> Any:
            source = provider if provider is not None else self._default_provider(target)
            if name in self._objects:
                old = self._objects[name]
                if self._providers[name] != source or not _same_definition(old, target):
                    raise ValueError(
                        f"{self.kind} {name!r} is already registered by {self._providers[name]!r} "
                        f"({_qualname(old)}); cannot register {_qualname(target)} "
                        f"from {source!r} under the same name"
                    )
            self._objects[name] = target
            self._providers[name] = source
            self._loaded.discard(name)
            return target

        return add if obj is None else add(obj)

    def _default_provider(self, obj: Any) -> str:
        module = getattr(obj, "__module__", None)
        if not isinstance(module, str):
            return "unknown"
        top = module.partition(".")[0]
        builtin = any(module == m or module.startswith(m + ".") for m in self._builtin_modules)
        return BUILTIN if builtin or top == "diffreg_plugin" else top

    def get(self, name: str) -> Any:
        """Return the object registered as ``name``, loading an entry point if needed.

        Raises:
            ValueError: no such name; the message suggests the closest one and lists all.
            PluginError: the name belongs to a plug-in whose entry point fails to load.
        """
        if not isinstance(name, str):
            raise TypeError(f"{self.kind} name must be a str, got {type(name).__name__}")
        self._ensure_builtins()
        if name in self._objects:
            return self._objects[name]
        entry = self._discover().get(name)
        if entry is None:
            known = self.names()
            close = difflib.get_close_matches(name, known, n=1)
            if not close:  # "Sinkhorn" -> "sinkhorn"
                close = [k for k in known if k.lower() == name.lower()][:1]
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(
                f"unknown {self.kind} {name!r}.{hint} Registered: {', '.join(known) or 'none'}"
            )
        dist = _dist_name(entry)
        try:
            obj = entry.load()
        except Exception as exc:  # a broken plug-in must not look like a bug of ours
            raise PluginError(
                f"{self.kind} {name!r} from distribution {dist!r} failed to load "
                f"(entry point {entry.value!r} in group {self.group!r}): "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        if name in self._objects:  # the plug-in's module registered the name itself on import
            return self._objects[name]
        self._objects[name] = obj
        self._providers[name] = dist
        self._loaded.add(name)
        return obj

    def names(self) -> list[str]:
        """Every registered name, built-in and discovered (loaded or not), sorted."""
        self._ensure_builtins()
        return sorted(set(self._objects) | set(self._discover()))

    def providers(self) -> dict[str, str]:
        """Name -> distribution providing it (built-ins: ``diffreg-plugin``), sorted by name."""
        self._ensure_builtins()
        found = {n: _dist_name(e) for n, e in self._discover().items()}
        found.update(self._providers)
        return dict(sorted(found.items()))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self.names()

    def refresh(self) -> None:
        """Forget the entry-point listing and every plug-in loaded from it.

        Call it after installing or removing a plug-in in a running process; the next look-up
        lists entry points again. Built-ins and objects passed to ``register`` are kept.
        """
        for name in self._loaded:
            self._objects.pop(name, None)
            self._providers.pop(name, None)
        self._loaded.clear()
        self._entry_points = None
        self._warned.clear()
        importlib.invalidate_caches()  # also clears importlib.metadata's path caches

    def _ensure_builtins(self) -> None:
        # _IMPORTING makes a look-up made while a built-in module is being imported (by that
        # module itself) return early instead of recursing.
        if self._builtins_state != _PENDING:
            return
        self._builtins_state = _IMPORTING
        try:
            for module in self._builtin_modules:
                importlib.import_module(module)
        except BaseException:
            # Not done: the next look-up imports again and raises the real error again, rather
            # than quietly serving a registry without its built-ins.
            self._builtins_state = _PENDING
            raise
        self._builtins_state = _DONE

    def _discover(self) -> dict[str, metadata.EntryPoint]:
        """Entry points not shadowed by a registered object (built-ins win, with a warning)."""
        if self._entry_points is None:
            self._entry_points = self._list_entry_points()
        found = {}
        for name, entry in self._entry_points.items():
            if name not in self._objects:
                found[name] = entry
            elif (
                self._providers[name] == BUILTIN
                and name not in self._loaded
                and name not in self._warned
                and _normalize(_dist_name(entry)) != _normalize(BUILTIN)
            ):
                # Warn once per listing; checked here rather than when listing so a built-in
                # registered after the listing is still reported.
                self._warned.add(name)
                warnings.warn(
                    f"{self.kind} {name!r} from distribution {_dist_name(entry)!r} "
                    f"({entry.value}) duplicates the built-in {self.kind} {name!r} "
                    f"of {BUILTIN!r} ({_qualname(self._objects[name])}); the built-in is used",
                    UserWarning,
                    stacklevel=3,
                )
        return found

    def _list_entry_points(self) -> dict[str, metadata.EntryPoint]:
        try:
            entries = _entry_points(self.group)
        except Exception as exc:  # a corrupt installed distribution must not break built-ins
            warnings.warn(
                f"listing entry points of group {self.group!r} failed "
                f"({type(exc).__name__}: {exc}); third-party {self.kind}s are unavailable",
                UserWarning,
                stacklevel=4,
            )
            return {}
        listing: dict[str, metadata.EntryPoint] = {}
        for entry in entries:
            first = listing.get(entry.name)
            if first is None:
                listing[entry.name] = entry
                continue
            same_dist = _normalize(_dist_name(first)) == _normalize(_dist_name(entry))
            if same_dist and first.value == entry.value:
                continue  # one distribution seen twice on sys.path
            warnings.warn(
                f"{self.kind} {entry.name!r} is provided by both {_dist_name(first)!r} "
                f"({first.value}) and {_dist_name(entry)!r} ({entry.value}); "
                f"using {_dist_name(first)!r}",
                UserWarning,
                stacklevel=4,
            )
        return listing


def _entry_points(group: str) -> list[metadata.EntryPoint]:
    """Every installed entry point of ``group`` (tests replace this function)."""
    try:
        return list(metadata.entry_points(group=group))
    except TypeError:  # Python 3.9: no selection arguments, a dict of groups
        return list(metadata.entry_points().get(group, []))


def _dist_name(entry: metadata.EntryPoint) -> str:
    """The name of the distribution declaring ``entry``, or "unknown"."""
    dist = getattr(entry, "dist", None)  # None for hand-made entry points; absent on 3.9
    if dist is None:
        return "unknown"
    try:
        name = dist.metadata["Name"]
    except Exception:  # unreadable METADATA
        name = None
    return name or "unknown"


def _normalize(dist_name: str) -> str:
    """PEP 503 normalized distribution name (``Diffreg_Plugin`` -> ``diffreg-plugin``)."""
    return re.sub(r"[-_.]+", "-", dist_name).lower()


def _qualname(obj: Any) -> str:
    module = getattr(obj, "__module__", None)
    qualname = getattr(obj, "__qualname__", None) or type(obj).__qualname__
    return f"{module}.{qualname}" if module else qualname


def _same_definition(old: Any, new: Any) -> bool:
    """Same object, or the same named definition executed again (reload / retried import)."""
    if old is new:
        return True
    names = (getattr(old, "__module__", None), getattr(old, "__qualname__", None))
    if None in names or "<" in names[1]:  # lambdas and closures share qualnames; never merge them
        return False
    return names == (getattr(new, "__module__", None), getattr(new, "__qualname__", None))


PROJECTIONS = Registry("projection", "diffreg_plugin.projections", ("diffreg_plugin.projections",))
# Concrete embeddings live with their heads: importing the heads registers both.
EMBEDDINGS = Registry("embedding", "diffreg_plugin.embeddings", ("diffreg_plugin.heads",))
DENOISERS = Registry("denoiser", "diffreg_plugin.denoisers", ("diffreg_plugin.heads",))
# The one reference from the core to adapters/: a module name, imported on the first look-up.
ADAPTERS = Registry("adapter", "diffreg_plugin.adapters", ("diffreg_plugin.adapters",))
LOSSES = Registry("loss", "diffreg_plugin.losses", ("diffreg_plugin.losses",))
SCORERS = Registry("scorer", "diffreg_plugin.scorers", ("diffreg_plugin.hypotheses",))

REGISTRIES = {
    "projections": PROJECTIONS,
    "embeddings": EMBEDDINGS,
    "denoisers": DENOISERS,
    "adapters": ADAPTERS,
    "losses": LOSSES,
    "scorers": SCORERS,
}


def list_plugins() -> dict[str, dict[str, str]]:
    """Every registered name per registry, mapped to the distribution that provides it.

    Returns:
        ``{"projections": {"sinkhorn": "diffreg-plugin", ...}, "embeddings": {...}, ...}``.
    """
    return {kind: registry.providers() for kind, registry in REGISTRIES.items()}
