"""Unit tests of diffreg_plugin.registry with hand-made entry points and throwaway registries."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
import textwrap
import types
import warnings
from importlib import metadata
from pathlib import Path

import pytest

from diffreg_plugin import registry as reg_mod
from diffreg_plugin.registry import BUILTIN, PluginError, Registry

GROUP = "diffreg_plugin_tests.widgets"
HOLDER = "_diffreg_test_holder"


class FakeDist(metadata.Distribution):
    """An in-memory distribution, so hand-made entry points carry a distribution name."""

    def __init__(self, name: str, entry_points: dict[str, str], group: str = GROUP) -> None:
        self._name = name
        lines = [f"[{group}]", *(f"{key} = {value}" for key, value in entry_points.items())]
        self._files = {
            "METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n",
            "entry_points.txt": "\n".join(lines) + "\n",
        }

    def read_text(self, filename: str) -> str | None:
        return self._files.get(filename)

    def locate_file(self, path: str) -> Path:
        return Path(path)


def dist_entries(name: str, entry_points: dict[str, str]) -> list[metadata.EntryPoint]:
    """Entry points declared by a fake distribution ``name``."""
    return list(FakeDist(name, entry_points).entry_points)


@pytest.fixture
def fake_eps(monkeypatch):
    """Set the entry points the registry sees: ``fake_eps(group=[EntryPoint, ...])``."""
    table: dict[str, list[metadata.EntryPoint]] = {}
    calls: list[str] = []

    def entry_points(group: str) -> list[metadata.EntryPoint]:
        calls.append(group)
        return list(table.get(group, []))

    monkeypatch.setattr(reg_mod, "_entry_points", entry_points)

    def set_entries(entries: list[metadata.EntryPoint], group: str = GROUP) -> list[str]:
        table[group] = entries
        return calls

    return set_entries


@pytest.fixture
def modules(tmp_path, monkeypatch):
    """Write importable modules into tmp_path: ``modules(name=source)``; unloaded afterwards."""
    monkeypatch.syspath_prepend(str(tmp_path))
    written: list[str] = []

    def write(**sources: str) -> None:
        for name, source in sources.items():
            (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
            written.append(name)
        importlib.invalidate_caches()

    yield write
    for name in written:
        sys.modules.pop(name, None)


@pytest.fixture
def holder(monkeypatch):
    """A module built-in test modules import to reach the throwaway registry under test."""
    module = types.ModuleType(HOLDER)
    monkeypatch.setitem(sys.modules, HOLDER, module)
    return module


def widget_registry(*builtin_modules: str) -> Registry:
    return Registry("widget", GROUP, builtin_modules)


# ----- laziness --------------------------------------------------------------------------------
def test_importing_registry_lists_no_entry_points():
    # A fresh interpreter: count entry-point listings of our groups during the imports.
    code = textwrap.dedent(
        """
        import json
        from importlib import metadata
        calls = []
        original = metadata.entry_points
        def spy(*args, **kwargs):
            calls.append(kwargs.get("group"))
            return original(*args, **kwargs)
        metadata.entry_points = spy
        import diffreg_plugin.registry as r
        import diffreg_plugin.api  # the built-ins' users import no plug-in either
        ours = [g for g in calls if g is None or str(g).startswith("diffreg_plugin")]
        state = {k: [v._entry_points is None, sorted(v._loaded)] for k, v in r.REGISTRIES.items()}
        print(json.dumps({"ours": ours, "state": state}))
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["ours"] == []
    assert all(unlisted and not loaded for unlisted, loaded in result["state"].values())


def test_listing_waits_for_first_lookup(fake_eps):
    calls = fake_eps([metadata.EntryPoint("w", "nowhere_mod:w", GROUP)])
    registry = widget_registry()
    registry.register("local", object())
    assert calls == []
    assert registry.names() == ["local", "w"]
    registry.names()
    assert calls == [GROUP]  # listed once, then cached


def test_plugin_module_imported_only_at_get(fake_eps, modules):
    modules(lazy_widget_mod="VALUE = object()\nIMPORTED = True\n")
    fake_eps(dist_entries("lazy-dist", {"lazy": "lazy_widget_mod:VALUE"}))
    registry = widget_registry()
    assert "lazy" in registry.names()
    assert registry.providers() == {"lazy": "lazy-dist"}
    assert "lazy" in registry
    assert "lazy_widget_mod" not in sys.modules
    obj = registry.get("lazy")
    assert sys.modules["lazy_widget_mod"].VALUE is obj
    assert registry.get("lazy") is obj  # cached
    assert registry.providers() == {"lazy": "lazy-dist"}


# ----- broken plug-ins -------------------------------------------------------------------------
def test_broken_plugin_raises_only_when_requested(fake_eps, modules):
    modules(
        boom_widget_mod="raise RuntimeError('boom at import')\n",
        partial_widget_mod="OTHER = 1\n",
        good_widget_mod="GOOD = 'good'\n",
    )
    fake_eps(
        dist_entries(
            "broken-dist",
            {
                "boom": "boom_widget_mod:THING",
                "noattr": "partial_widget_mod:MISSING",
                "nomod": "no_such_widget_module_xyz:THING",
            },
        )
        + dist_entries("good-dist", {"good": "good_widget_mod:GOOD"})
    )
    registry = widget_registry()
    # Listing works and shows the broken ones with their distribution.
    assert registry.names() == ["boom", "good", "noattr", "nomod"]
    assert registry.providers()["boom"] == "broken-dist"
    assert registry.get("good") == "good"

    with pytest.raises(PluginError) as info:
        registry.get("boom")
    message = str(info.value)
    assert "'boom'" in message and "'broken-dist'" in message
    assert "RuntimeError: boom at import" in message
    assert isinstance(info.value.__cause__, RuntimeError)

    with pytest.raises(PluginError, match=r"'noattr'.*'broken-dist'.*AttributeError"):
        registry.get("noattr")
    with pytest.raises(PluginError, match=r"'nomod'.*ModuleNotFoundError"):
        registry.get("nomod")
    # Still listed, still failing the same way, nothing half-registered.
    assert registry.names() == ["boom", "good", "noattr", "nomod"]
    with pytest.raises(PluginError, match="boom at import"):
        registry.get("boom")


def test_hand_made_entry_point_without_distribution(fake_eps):
    fake_eps([metadata.EntryPoint("orphan", "no_such_widget_module_xyz:X", GROUP)])
    registry = widget_registry()
    assert registry.providers() == {"orphan": "unknown"}
    with pytest.raises(PluginError, match=r"'orphan' from distribution 'unknown'"):
        registry.get("orphan")


def test_plugin_that_registers_itself_on_import(fake_eps, modules, holder):
    registry = widget_registry()
    holder.REG = registry
    modules(
        self_reg_widget_mod=f"""
        import {HOLDER} as h

        def thing():
            return 1

        h.REG.register("selfreg", thing, provider="self-dist")
        """
    )
    fake_eps(dist_entries("self-dist", {"selfreg": "self_reg_widget_mod:thing"}))
    assert registry.get("selfreg") is sys.modules["self_reg_widget_mod"].thing
    assert registry.providers() == {"selfreg": "self-dist"}


# ----- duplicates ------------------------------------------------------------------------------
def test_entry_point_duplicating_builtin_warns_and_builtin_wins(fake_eps, modules):
    modules(dup_widget_mod="raise AssertionError('the duplicate must never be imported')\n")
    fake_eps(
        dist_entries("dup-dist", {"alpha": "dup_widget_mod:alpha", "beta": "dup_widget_mod:b"})
    )
    registry = widget_registry()

    def alpha():
        return "builtin"

    registry.register("alpha", alpha, provider=BUILTIN)  # as a built-in module would
    with pytest.warns(UserWarning) as record:
        names = registry.names()
    assert names == ["alpha", "beta"]
    assert len(record) == 1
    message = str(record[0].message)
    assert "'alpha'" in message and "'dup-dist'" in message and repr(BUILTIN) in message
    assert "built-in is used" in message

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per listing
        assert registry.get("alpha") is alpha
        assert registry.providers() == {"alpha": BUILTIN, "beta": "dup-dist"}
    assert "dup_widget_mod" not in sys.modules

    registry.refresh()
    with pytest.warns(UserWarning, match="dup-dist"):
        registry.names()


def test_builtin_registered_after_listing_still_wins_and_warns(fake_eps):
    fake_eps(dist_entries("late-dist", {"late": "no_such_widget_module_xyz:late"}))
    registry = widget_registry()
    assert registry.providers() == {"late": "late-dist"}  # listed before the built-in exists
    sentinel = object()
    registry.register("late", sentinel, provider=BUILTIN)
    assert registry.get("late") is sentinel
    with pytest.warns(UserWarning, match="late-dist"):
        assert registry.providers() == {"late": BUILTIN}


def test_own_distribution_entry_point_is_not_a_duplicate(fake_eps):
    fake_eps(dist_entries("diffreg_plugin", {"own": "diffreg_plugin.registry:BUILTIN"}))
    registry = widget_registry()
    registry.register("own", "x")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert registry.names() == ["own"]


def test_two_distributions_same_name_warn_first_wins(fake_eps, modules):
    modules(first_widget_mod="W = 'first'\n", second_widget_mod="W = 'second'\n")
    fake_eps(
        dist_entries("first-dist", {"w": "first_widget_mod:W"})
        + dist_entries("second-dist", {"w": "second_widget_mod:W"})
        + dist_entries("first-dist", {"w": "first_widget_mod:W"})  # same dist seen twice: silent
    )
    registry = widget_registry()
    with pytest.warns(UserWarning) as record:
        assert registry.providers() == {"w": "first-dist"}
    assert len(record) == 1
    assert "'first-dist'" in str(record[0].message) and "'second-dist'" in str(record[0].message)
    assert registry.get("w") == "first"


def test_two_different_builtin_registrations_raise():
    registry = widget_registry()

    @registry.register("x")
    def first():
        return 1

    def second():
        return 2

    assert registry.get("x") is first  # the decorator returned the function
    registry.register("x", first)  # the same object again is fine
    with pytest.raises(ValueError, match=r"'x' is already registered.*second"):
        registry.register("x", second)
    with pytest.raises(ValueError, match="already registered"):
        registry.register("x", first, provider="other-dist")
    registry.register("lam", lambda: 1)
    with pytest.raises(ValueError, match="already registered"):
        registry.register("lam", lambda: 2)  # lambdas share a qualname; still different
    with pytest.raises(TypeError):
        registry.register("", first)


def test_reexecuted_definition_may_register_again(modules, holder):
    # A module that is imported again (reload, retried import) re-registers its definitions.
    registry = widget_registry()
    holder.REG = registry
    modules(reexec_widget_mod=f"import {HOLDER} as h\n\n@h.REG.register('f')\ndef f():\n    pass\n")
    module = importlib.import_module("reexec_widget_mod")
    reloaded = importlib.reload(module)
    assert registry.get("f") is reloaded.f


# ----- built-in modules ------------------------------------------------------------------------
def test_builtin_modules_imported_at_first_lookup(modules, holder, fake_eps):
    fake_eps([])
    registry = widget_registry("builtin_widget_mod")
    holder.REG = registry
    modules(
        builtin_widget_mod=f"""
        import {HOLDER} as h

        @h.REG.register("alpha")
        def alpha():
            return "a"

        # A look-up while the built-ins import must not recurse.
        assert "alpha" in h.REG.names()
        """
    )
    assert "builtin_widget_mod" not in sys.modules
    assert registry.get("alpha")() == "a"
    assert registry.providers() == {"alpha": BUILTIN}


def test_failed_builtin_import_is_retried_not_forgotten(modules, holder, fake_eps):
    fake_eps([])
    registry = widget_registry("flaky_widget_mod")
    holder.REG = registry
    holder.FAIL = True
    modules(
        flaky_widget_mod=f"""
        import {HOLDER} as h

        @h.REG.register("alpha")
        def alpha():
            return "a"

        if h.FAIL:
            raise ImportError("flaky built-in")
        """
    )
    with pytest.raises(ImportError, match="flaky built-in"):
        registry.names()
    with pytest.raises(ImportError, match="flaky built-in"):  # not silently skipped next time
        registry.get("alpha")
    holder.FAIL = False
    assert registry.names() == ["alpha"]
    assert registry.get("alpha")() == "a"


# ----- unknown names ---------------------------------------------------------------------------
def test_unknown_name_suggests_close_match(fake_eps):
    fake_eps(dist_entries("some-dist", {"gamma": "no_such_widget_module_xyz:g"}))
    registry = widget_registry()
    registry.register("alpha", 1)
    registry.register("beta", 2)
    with pytest.raises(ValueError) as info:
        registry.get("alpah")
    message = str(info.value)
    assert "unknown widget 'alpah'" in message
    assert "Did you mean 'alpha'?" in message
    assert "Registered: alpha, beta, gamma" in message
    with pytest.raises(ValueError, match="Did you mean 'gamma'"):
        registry.get("GAMMA")
    with pytest.raises(ValueError) as info:
        registry.get("zzzzzz")
    assert "Did you mean" not in str(info.value)
    with pytest.raises(TypeError):
        registry.get(None)  # type: ignore[arg-type]


def test_unknown_name_in_empty_registry(fake_eps):
    fake_eps([])
    with pytest.raises(ValueError, match="Registered: none"):
        widget_registry().get("anything")


# ----- refresh and list_plugins ----------------------------------------------------------------
def test_refresh_forgets_loaded_plugins(fake_eps, modules):
    modules(gone_widget_mod="W = 'w'\n")
    fake_eps(dist_entries("gone-dist", {"w": "gone_widget_mod:W"}))
    registry = widget_registry()
    registry.register("kept", 1)
    assert registry.get("w") == "w"
    fake_eps([])  # the distribution is uninstalled
    assert "w" in registry.names()  # the listing is cached until refresh()
    registry.refresh()
    assert registry.names() == ["kept"]
    with pytest.raises(ValueError, match="unknown widget 'w'"):
        registry.get("w")


def test_list_plugins_shape(fake_eps, monkeypatch):
    fake_eps(dist_entries("ext-dist", {"ext": "no_such_widget_module_xyz:e"}))
    widgets = widget_registry()
    widgets.register("alpha", 1, provider=BUILTIN)
    gadgets = Registry("gadget", "diffreg_plugin_tests.gadgets")
    monkeypatch.setattr(reg_mod, "REGISTRIES", {"widgets": widgets, "gadgets": gadgets})
    assert reg_mod.list_plugins() == {
        "widgets": {"alpha": BUILTIN, "ext": "ext-dist"},
        "gadgets": {},
    }


def test_global_registries():
    assert list(reg_mod.REGISTRIES) == [
        "projections",
        "embeddings",
        "denoisers",
        "adapters",
        "losses",
        "scorers",
    ]
    for key, registry in reg_mod.REGISTRIES.items():
        assert registry.group == f"diffreg_plugin.{key}"
        assert isinstance(registry.kind, str) and registry.kind in repr(registry)


def test_default_provider_names_the_package_not_the_builtins(modules, holder, fake_eps):
    fake_eps([])
    registry = widget_registry()
    holder.REG = registry
    modules(
        user_widget_mod=f"import {HOLDER} as h\n\ndef f():\n    pass\n\nh.REG.register('u', f)\n"
    )
    importlib.import_module("user_widget_mod")

    def local():
        pass

    registry.register("local", local)
    registry.register("thing", object())  # no __module__ to read
    assert registry.providers() == {"u": "user_widget_mod", "local": __name__.partition(".")[0],
                                   "thing": "unknown"}  # fmt: skip
    assert reg_mod.DENOISERS.providers()["generic"] == BUILTIN  # the package's own definitions
