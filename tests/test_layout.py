"""The layering of docs/ARCHITECTURE.md: imports point from the outer layers to the core only.

core (diffreg_plugin/*.py) <- heads/, adapters/ <- bench/ <- apps/. Every import statement of a
module counts, also those inside functions (the lazy ones); the core's registries name their
built-in modules as strings, which this test does not see and which are imported on demand.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "diffreg_plugin"

# layer -> the layers it must not import
FORBIDDEN = {
    "core": ("heads", "adapters", "bench", "apps"),
    "heads": ("adapters", "bench", "apps"),
    "adapters": ("heads", "bench", "apps"),
    "bench": (),  # the runners that read the shipped pipelines go through apps (see the doc)
    "apps": (),
}


def layer_of_module(name: str) -> str:
    parts = name.split(".")
    if len(parts) > 1 and parts[1] in ("heads", "adapters", "bench", "apps"):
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
        "def f():\n    from diffreg_plugin.bench.hosts import lepard\n"
        "    import diffreg_plugin.heads.points3d\n"
    )
    found = imported_modules(sample)
    assert {"diffreg_plugin.bench.hosts", "diffreg_plugin.heads.points3d"} <= found
    assert {layer_of_module(m) for m in found} == {"bench", "heads"}
