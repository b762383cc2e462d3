"""Run every script in examples/ as a user would, and check what it prints.

Each script runs in a subprocess (``sys.executable``, cwd = the repository root) with a timeout;
the test checks the exit status and one line of its output that says the example did its job.
The plug-in example gets the package in examples/plugin_package made discoverable without pip:
copied into a temporary site folder next to a hand-written ``.dist-info`` (what an installed
wheel looks like to ``importlib.metadata``), which goes on ``PYTHONPATH``.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
TIMEOUT = 120  # seconds per script; each takes well under 60 s on one loaded core
PLUGIN = EXAMPLES / "plugin_package"
PLUGIN_PACKAGE = "diffreg_examples_plugin"
PLUGIN_ENTRY_POINTS = {
    "diffreg_plugin.projections": {"examples_slot_softmax": "diffreg_examples_plugin:slot_softmax"},
    "diffreg_plugin.embeddings": {
        "examples_partner_mean": "diffreg_examples_plugin:PartnerMeanEmbedding"
    },
}


def run_example(name: str, env: dict | None = None) -> str:
    """Run ``examples/<name>`` and return its stdout; fail with its output on a bad exit."""
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT,
    )  # fmt: skip
    assert done.returncode == 0, f"{name} exited {done.returncode}\n{done.stdout}\n{done.stderr}"
    return done.stdout


def line_with(output: str, pattern: str) -> re.Match:
    """The first match of ``pattern`` in ``output`` (fails, showing the output, if none)."""
    found = re.search(pattern, output)
    assert found is not None, f"no line matching {pattern!r} in:\n{output}"
    return found


def test_generic_head():
    out = run_example("generic_head.py")
    found = line_with(out, r"match precision: ([0-9.]+) \((\d+)/(\d+) correct\)")
    assert int(found.group(3)) > 0 and float(found.group(1)) >= 0.5


def test_wrap_lepard_host():
    out = run_example("wrap_lepard_host.py")
    assert all(math.isfinite(float(v)) for v in re.findall(r"total loss ([-0-9.naif]+)", out))
    found = line_with(out, r"eval \(replace, 2 sampling steps\): (\d+) coarse matches")
    assert int(found.group(1)) >= 0
    line_with(out, r"unwrapped: .* wrapped=False")


def test_wrap_eloftr_host():
    out = run_example("wrap_eloftr_host.py")
    losses = [float(v) for v in re.findall(r"diffusion ([-0-9.naif]+)\)", out)]
    assert losses and all(math.isfinite(v) for v in losses)
    line_with(out, r"eval \(replace, 2 sampling steps\) on an unseen .*: \d+ coarse matches")
    line_with(out, r"unwrapped: wrapped=False")


def test_kornia_loftr_training():
    pytest.importorskip("kornia.feature")
    out = run_example("kornia_loftr_training.py")
    found = re.findall(
        r"total ([-0-9.naif]+) = keypoint loss ([-0-9.naif]+) .*diffusion ([-0-9.naif]+)", out
    )
    assert len(found) == 2 and all(math.isfinite(float(v)) for row in found for v in row)
    line_with(out, r"eval \(replace, 2 sampling steps\): \d+ matches .* all finite: True")


def test_custom_adapter():
    out = run_example("custom_adapter.py")
    line_with(out, r"eval replace: host scores are the head's matrix: True")
    line_with(out, r"eval shadow \(instance adapter\): host output kept: True")


def test_checkpoint_and_export():
    out = run_example("checkpoint_and_export.py")
    line_with(out, r"outputs bitwise equal: True")
    line_with(out, r"equals head\.sample: True")
    line_with(out, r"all checks passed: True")


def _fake_install(site: Path) -> None:
    """The example plug-in as an installed wheel would lay it out in ``site``."""
    shutil.copytree(
        PLUGIN / PLUGIN_PACKAGE, site / PLUGIN_PACKAGE, ignore=shutil.ignore_patterns("__pycache__")
    )
    info = site / f"{PLUGIN_PACKAGE}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: diffreg-examples-plugin\nVersion: 0.1\n"
    )
    lines = []
    for group, entries in PLUGIN_ENTRY_POINTS.items():
        lines.append(f"[{group}]")
        lines.extend(f"{name} = {value}" for name, value in entries.items())
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")


def test_plugin_pyproject_declares_the_entry_points():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    project = tomllib.loads((PLUGIN / "pyproject.toml").read_text())["project"]
    assert project["name"] == "diffreg-examples-plugin"
    assert project["entry-points"] == PLUGIN_ENTRY_POINTS


def test_use_plugin(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    _fake_install(site)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site), env.get("PYTHONPATH")]))
    out = run_example("use_plugin.py", env=env)
    line_with(out, r"found 'examples_slot_softmax' from 'diffreg-examples-plugin'")
    line_with(out, r"head embedding module: diffreg_examples_plugin\.PartnerMeanEmbedding")
    found = line_with(out, r"sampled: (\d+) matches, (\d+) correct")
    assert int(found.group(1)) > 0


def test_use_plugin_without_the_plugin_says_how_to_install():
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / "use_plugin.py")],
        cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT,
    )  # fmt: skip
    if done.returncode == 0:
        pytest.skip("the example plug-in is installed in this environment")
    assert done.returncode == 1 and "pip install examples/plugin_package" in done.stderr


def test_wrap_lightglue():
    out = run_example("wrap_lightglue.py")
    loss = re.search(r"trained the head 6 steps on a frozen LightGlue \((\w+) weights\), last "
                     r"diffusion loss ([0-9.]+)", out)  # fmt: skip
    assert loss and math.isfinite(float(loss.group(2))), out
    assert re.search(r"LightGlue alone: \d+ matches; with the head \(2 steps\): \d+ matches", out)
