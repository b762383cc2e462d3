"""The layering of docs/ARCHITECTURE.md: imports point from the outer layers to the core only.

core (diffreg_plugin/*.py) <- heads/, adapters/ <- hosts/, io/ <- pipelines/ <- apps/ <- bench/.
Every import statement of a module counts, also those inside functions (the lazy ones); the
core's registries and checkpoint loader name their built-in modules as strings, which this
test does not see and which are imported on demand. There is no exception list.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "diffreg_plugin"

LAYERS = ("heads", "adapters", "hosts", "io", "pipelines", "apps", "bench")

# layer -> the layers it must not import
FORBIDDEN = {
    "core": LAYERS,
    "heads": ("adapters", "hosts", "io", "pipelines", "apps", "bench"),
    "adapters": ("heads", "hosts", "io", "pipelines", "apps", "bench"),
    "hosts": ("io", "pipelines", "apps", "bench"),
    "io": ("heads", "adapters", "hosts", "pipelines", "apps", "bench"),
    "pipelines": ("apps", "bench"),
    "apps": ("bench",),
    "bench": (),
}


def layer_of_module(name: str) -> str:
    parts = name.split(".")
    if len(parts) > 1 and parts[1] in LAYERS:
        return parts[1]
    return "core"


def source_files() -> list[tuple[str, Path]]:
    files = [(p.relative_to(ROOT).with_suffix(""), p) for p in PACKAGE.rglob("*.py")]
    files += [(Path("diffreg_plugin") / p.relative_to(ROOT).with_suffix(""), p)
              for p in (ROOT / "adapters").rglob("*.py")]  # fmt: skip
    return [(".".join(rel.parts), path) for rel, path in files]


def imported_modules(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return {name for name in found if name.startswith("diffreg_plugin.")}


@pytest.mark.parametrize("module,path", source_files(), ids=lambda v: str(v))
def test_imports_follow_the_layers(module, path):
    layer = layer_of_module(module)
    bad = sorted(m for m in imported_modules(path) if layer_of_module(m) in FORBIDDEN[layer])
    assert not bad, f"{module} ({layer}) imports {bad}"


def test_no_relative_imports_across_packages():
    # Absolute imports keep a moved module's imports true; the tree uses them throughout.
    for module, path in source_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                assert node.level == 0, f"{module}: relative import at line {node.lineno}"


def test_the_check_sees_lazy_imports(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text(
        "def f():\n    from diffreg_plugin.bench.runners import scans\n"
        "    import diffreg_plugin.heads.points3d\n"
    )
    found = imported_modules(sample)
    assert {"diffreg_plugin.bench.runners", "diffreg_plugin.heads.points3d"} <= found
    assert {layer_of_module(m) for m in found} == {"bench", "heads"}


def test_examples_use_the_library_only():
    # examples are what users copy: they must not reach into the benchmark zoo
    for path in (ROOT / "examples").rglob("*.py"):
        bad = sorted(m for m in imported_modules(path) if layer_of_module(m) == "bench")
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"
