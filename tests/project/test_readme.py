"""The README's short example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[2] / "README.md"


def test_ten_lines_run_as_written():
    text = README.read_text()
    section = text[text.index("## Ten lines") :]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    with torch.random.fork_rng():
        exec(compile(code, "README.md", "exec"), scope)
    assert scope["out"].matrix.shape == (2, 50, 60) and scope["warm"].matrix.shape == (2, 50, 60)
    assert scope["out"].agreement.shape == (2, 50, 60) and torch.isfinite(scope["loss"])
    assert len(scope["m"].score) == len(scope["m"].i)
