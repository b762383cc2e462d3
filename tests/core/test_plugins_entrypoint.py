"""A real third-party distribution (tests/core/plugin_fixture) found through its entry point.

The fast tests make the fixture discoverable without pip or network: the package is copied into
a temporary folder next to a hand-written ``.dist-info`` and the folder is put on ``sys.path``,
which is what an installed wheel looks like to ``importlib.metadata``. The slow test really
installs the fixture with pip (``pytest -m slow``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from diffreg_plugin.registry import PROJECTIONS

FIXTURE = Path(__file__).parent / "plugin_fixture"
DIST = "diffreg-example-plugin"
VERSION = "0.1"
PACKAGE = "diffreg_example_plugin"
GROUP = "diffreg_plugin.projections"
NAME = "example_sharpen"
VALUE = "diffreg_example_plugin:sharpened_softmax"


def _forget_plugin() -> None:
    for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
        del sys.modules[name]
    PROJECTIONS.refresh()


@pytest.fixture
def plugin_on_path(tmp_path, monkeypatch):
    """The fixture distribution, "installed" into tmp_path, visible to the global registries."""
    site = tmp_path / "site"
    shutil.copytree(FIXTURE / PACKAGE, site / PACKAGE, ignore=shutil.ignore_patterns("__pycache__"))
    info = site / f"{PACKAGE}-{VERSION}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {DIST}\nVersion: {VERSION}\n")
    (info / "entry_points.txt").write_text(f"[{GROUP}]\n{NAME} = {VALUE}\n")
    with monkeypatch.context() as patch:
        patch.syspath_prepend(str(site))  # also invalidates importlib's caches
        PROJECTIONS.refresh()
        yield site
    # sys.path is restored first, so the next listing no longer sees the plug-in.
    _forget_plugin()


def test_fixture_pyproject_declares_the_entry_point():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    project = tomllib.loads((FIXTURE / "pyproject.toml").read_text())["project"]
    assert project["name"] == DIST
    assert project["version"] == VERSION
    assert project["entry-points"][GROUP] == {NAME: VALUE}


def test_plugin_is_discovered_lazily_and_loads(plugin_on_path):
    assert NAME in PROJECTIONS.names()
    assert PROJECTIONS.providers()[NAME] == DIST
    assert PACKAGE not in sys.modules  # listed, not imported
    fn = PROJECTIONS.get(NAME)
    assert fn is sys.modules[PACKAGE].sharpened_softmax
    assert Path(sys.modules[PACKAGE].__file__).is_relative_to(plugin_on_path)
    assert PROJECTIONS.providers()[NAME] == DIST

    import torch

    logits = torch.randn(2, 3, 4)
    mask0 = torch.tensor([[True, True, False], [True, True, True]])
    mask1 = torch.tensor([[True, True, True, False], [True, True, True, True]])
    out = fn(logits, mask0, mask1)
    valid = mask0[:, :, None] & mask1[:, None, :]
    assert out.shape == (2, 3, 4)
    assert torch.all(out[~valid] == 0)
    torch.testing.assert_close(out.sum(-1), mask0.to(out.dtype))
    expected = torch.softmax(logits[1] / 0.5, dim=-1)
    torch.testing.assert_close(out[1], expected)
    with pytest.raises(TypeError, match="unexpected options"):
        fn(logits, mask0, mask1, iters=3)


def test_plugin_listed_by_list_plugins_and_cli(plugin_on_path, capsys):
    import json

    from diffreg_plugin import cli
    from diffreg_plugin.registry import list_plugins

    assert list_plugins()["projections"][NAME] == DIST
    assert cli.main(["plugins", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["projections"][NAME] == DIST
    assert cli.main(["plugins", "--check"]) == 0  # imports the plug-in: it loads
    out = capsys.readouterr().out
    assert any(line.split() == [NAME, DIST] for line in out.splitlines())


def test_denoiser_with_plugin_projection(plugin_on_path):
    import torch

    from diffreg_plugin.api import MatchingCondition, create_denoiser
    from diffreg_plugin.registry import DENOISERS

    if "generic" not in DENOISERS.names():
        pytest.skip("the generic denoiser is not registered yet")
    torch.manual_seed(0)
    denoiser = create_denoiser("generic", projection=NAME, d_model=16, n_layers=2, n_heads=2)
    channels = getattr(denoiser.config, "feat_dim", 16)
    B, M, N = 2, 5, 6
    mask0 = torch.ones(B, M, dtype=torch.bool)
    mask1 = torch.ones(B, N, dtype=torch.bool)
    mask0[1, -1] = False  # a padded row and column: their entries must be 0
    mask1[1, -2:] = False
    cond = MatchingCondition(
        torch.randn(B, M, channels), torch.randn(B, N, channels), mask0=mask0, mask1=mask1
    )
    x_t = torch.randn(B, M, N)
    t = torch.tensor([10, 500])
    with torch.no_grad():
        out = denoiser(x_t, t, cond)
    assert out.matrix.shape == (B, M, N)
    torch.testing.assert_close(out.matrix.sum(-1), mask0.float())
    assert torch.all(out.matrix[~cond.pair_mask] == 0)
    # The matrix is the plug-in's projection of the logits.
    fn = PROJECTIONS.get(NAME)
    torch.testing.assert_close(out.matrix, fn(out.logits, mask0, mask1))


def test_registry_forgets_plugin_after_teardown():
    # Runs after the tests above (file order): the fixture's teardown refreshed the registry.
    assert NAME not in PROJECTIONS.names()
    assert PACKAGE not in sys.modules


@pytest.mark.slow
def test_pip_installed_fixture(tmp_path, monkeypatch):
    """``pip install`` the fixture for real (offline, no deps) and find its entry point."""
    source = tmp_path / "src"
    shutil.copytree(  # build a copy: the build leaves build/ and egg-info behind
        FIXTURE, source, ignore=shutil.ignore_patterns("__pycache__", "build", "*.egg-info")
    )
    target = tmp_path / "site"
    command = [
        sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
        "--no-index", "--disable-pip-version-check", "--quiet", "--target", str(target),
        str(source),
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr

    infos = sorted(target.glob(f"{PACKAGE}-*.dist-info"))
    assert len(infos) == 1, infos
    dists = [d for d in metadata.distributions(path=[str(target)]) if d.metadata["Name"] == DIST]
    assert len(dists) == 1 and dists[0].version == VERSION
    entries = [e for e in dists[0].entry_points if e.group == GROUP]
    assert [(e.name, e.value) for e in entries] == [(NAME, VALUE)]

    try:
        with monkeypatch.context() as patch:
            patch.syspath_prepend(str(target))
            PROJECTIONS.refresh()
            assert PROJECTIONS.providers()[NAME] == DIST
            fn = PROJECTIONS.get(NAME)
            assert Path(sys.modules[PACKAGE].__file__).is_relative_to(target)
            assert callable(fn)
    finally:
        _forget_plugin()
    assert NAME not in PROJECTIONS.names()
