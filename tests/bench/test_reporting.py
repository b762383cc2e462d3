"""The shared table helpers of the benchmark runners (bench/reporting.py)."""

from __future__ import annotations

import math

from diffreg_plugin.bench.reporting import format_cell, format_grid, summarize_seeds


def test_summarize_seeds_undefined_and_failed_values():
    per_seed = [
        {"RR": 0.5, "RRE": None, "err": math.inf, "all_fail": math.inf},
        {"RR": 0.7, "RRE": 2.0, "err": 1.0, "all_fail": math.inf},
        {"RR": 0.6, "RRE": float("nan"), "err": 3.0, "all_fail": math.inf},
    ]
    out = summarize_seeds(per_seed)
    assert math.isclose(out["mean"]["RR"], 0.6) and math.isclose(out["spread"]["RR"], 0.1)
    assert out["mean"]["RRE"] == 2.0 and out["spread"]["RRE"] is None  # None / NaN: undefined
    assert out["failures"]["RRE"] == 0
    assert out["mean"]["err"] == 2.0 and out["failures"]["err"] == 1  # inf: a failure
    assert out["mean"]["all_fail"] == math.inf and out["failures"]["all_fail"] == 3
    assert summarize_seeds([{"x": None}])["mean"]["x"] is None
    assert list(summarize_seeds(per_seed, ["RR"])["mean"]) == ["RR"]


def test_format_cell_and_grid():
    assert format_cell(None, None) == "n/a" and format_cell(float("nan"), 0.1) == "n/a"
    assert format_cell(math.inf, None) == "fail"
    assert format_cell(0.12345, None) == "0.123" and format_cell(12.0, 1.26, 1) == "12.0±1.3"
    lines = format_grid(["row", "RR"], [["host", "0.5"], ["a longer row", "0.25"]])
    assert lines[0] == f"{'row':<12}  {'RR':>4}" and lines[1] == "------------  ----"
    assert lines[3] == "a longer row  0.25"
