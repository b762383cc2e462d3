"""Tests of the ``diffreg`` command line (diffreg_plugin.cli)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import types
from pathlib import Path

import pytest

from diffreg_plugin import cli
from diffreg_plugin.registry import REGISTRIES, PluginError


def _expected_listing() -> tuple[dict[str, dict[str, str]], set[str]]:
    """What ``plugins`` should show: the listing of every registry that lists, and the others."""
    listing, failing = {}, set()
    for kind, registry in REGISTRIES.items():
        try:
            listing[kind] = registry.providers()
        except Exception:  # a built-in module that does not import (yet)
            failing.add(kind)
    return listing, failing


def test_plugins_table(capsys):
    code = cli.main(["plugins"])
    out, err = capsys.readouterr()
    listing, failing = _expected_listing()
    assert code == (2 if failing else 0)
    for kind, registry in REGISTRIES.items():
        assert f"{kind} (" in out and registry.group in out
    for kind, providers in listing.items():
        block = out.split(f"{kind} (", 1)[1].split("\n\n", 1)[0]
        for name, dist in providers.items():
            assert any(line.split() == [name, dist] for line in block.splitlines()), (name, block)
        if not providers:
            assert "(none)" in block
    for kind in failing:
        assert f"cannot list {kind}" in err
    assert all(line.startswith("diffreg: error: ") for line in err.splitlines())


def test_plugins_table_lists_builtins_that_exist(capsys):
    # Names the library is known to ship, where their module already exists.
    cli.main(["plugins"])
    out = capsys.readouterr().out
    listing, _ = _expected_listing()
    if "denoisers" in listing:
        assert "generic" in listing["denoisers"] and "generic" in out
    if "losses" in listing:
        assert {"focal", "nll"} <= set(listing["losses"])
    assert any(listing.values()), "no registry lists any built-in"


def test_plugins_json(capsys):
    code = cli.main(["plugins", "--json"])
    out, _ = capsys.readouterr()
    listing, failing = _expected_listing()
    assert code == (2 if failing else 0)
    assert json.loads(out) == listing


def test_plugins_check_reports_broken_plugin(capsys, monkeypatch):
    from importlib import metadata

    from diffreg_plugin import registry as reg_mod

    registry = reg_mod.Registry("widget", "diffreg_plugin_tests.widgets")
    registry.register("fine", object())
    broken = metadata.EntryPoint("bad", "no_such_widget_module_xyz:bad", registry.group)
    monkeypatch.setattr(reg_mod, "_entry_points", lambda group: [broken])
    monkeypatch.setattr(reg_mod, "REGISTRIES", {"widgets": registry})

    assert cli.main(["plugins"]) == 0  # listing alone does not import plug-ins
    out = capsys.readouterr().out
    assert "bad" in out and "fine" in out

    assert cli.main(["plugins", "--check"]) == 2
    out, err = capsys.readouterr()
    assert "(fails to load)" in out
    assert len(err.splitlines()) == 1 and "'bad'" in err and "ModuleNotFoundError" in err


def test_unknown_subcommand_fails(capsys):
    assert cli.main(["no-such-command"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert cli.main([]) == 2  # a subcommand is required
    assert cli.main(["plugins", "--bogus"]) == 2


def test_version_and_help(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("diffreg ")
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("plugins", "bench-ops", "demo"):
        assert command in out


def test_subcommand_options():
    parser = cli.build_parser()
    bench = parser.parse_args(["bench-ops"])
    assert (bench.quick, bench.repeats, bench.out) == (False, 5, Path("results/bench_ops.json"))
    bench = parser.parse_args(["bench-ops", "--quick", "--repeats", "2", "--out", "x.json"])
    assert (bench.quick, bench.repeats, bench.out) == (True, 2, Path("x.json"))
    demo = parser.parse_args(["demo"])
    assert (demo.quick, demo.seed, demo.out) == (False, 0, Path("results"))
    demo = parser.parse_args(["demo", "--quick", "--seed", "3", "--out", "d"])
    assert (demo.quick, demo.seed, demo.out) == (True, 3, Path("d"))
    with pytest.raises(SystemExit):
        parser.parse_args(["bench-ops", "--repeats", "0"])


@pytest.mark.parametrize(
    ("command", "module"),
    [("bench-ops", "diffreg_plugin.bench.runners.ops"), ("demo", "diffreg_plugin.bench.demo")],
)
def test_subcommand_calls_lazy_main(command, module, monkeypatch, capsys):
    seen = []
    fake = types.ModuleType(module)
    fake.main = lambda args: seen.append(args)  # returns None -> exit 0
    monkeypatch.setitem(sys.modules, module, fake)
    assert cli.main([command, "--quick"]) == 0
    assert len(seen) == 1 and seen[0].quick is True and seen[0].command == command

    fake.main = lambda args: 3
    assert cli.main([command]) == 3

    def broken(args):
        raise PluginError("projection 'x' from distribution 'd' failed to load:\nboom")

    fake.main = broken
    assert cli.main([command]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "failed to load: boom" in err


def test_subcommand_module_missing(monkeypatch, capsys):
    monkeypatch.setitem(
        sys.modules, "diffreg_plugin.bench.runners.ops", None
    )  # import -> ModuleNotFound
    assert cli.main(["bench-ops"]) == 2
    assert "bench-ops is not available" in capsys.readouterr().err


def test_package_import_loads_no_optional_heavy_package():
    heavy = ["open3d", "ot", "matplotlib", "pyvista", "scipy", "cv2", "timm", "kornia"]
    code = (
        "import sys, diffreg_plugin, diffreg_plugin.cli, diffreg_plugin.adapters; "
        f"print([m for m in {heavy!r} if m in sys.modules])"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert done.stdout.strip() == "[]"


def test_console_script(tmp_path):
    script = Path(sys.executable).parent / "diffreg"
    found = str(script) if script.exists() else shutil.which("diffreg")
    assert found is not None, "the diffreg console script is not installed (pip install -e .)"
    done = subprocess.run(
        [found, "plugins", "--json"], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    listing, failing = _expected_listing()
    assert done.returncode == (2 if failing else 0), done.stderr
    assert json.loads(done.stdout) == listing
