"""Progress lines, JSON conversion, paired bootstrap and tables shared by the benchmark runners."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np


class Progress:
    """tqdm when installed, else a line every ~10 % on stderr; silent when disabled."""

    def __init__(self, total: int, label: str, enabled: bool) -> None:
        self.total, self.label, self.enabled, self.done = total, label, enabled, 0
        self.bar = None
        self.start = time.perf_counter()
        if enabled:
            try:
                from tqdm.auto import tqdm
            except ImportError:
                print(f"{label}: 0/{total}", file=sys.stderr, flush=True)
            else:
                self.bar = tqdm(total=total, desc=label, leave=False, dynamic_ncols=True)

    def update(self, postfix: Optional[str] = None) -> None:
        self.done += 1
        if not self.enabled:
            return
        if self.bar is not None:
            if postfix:
                self.bar.set_postfix_str(postfix, refresh=False)
            self.bar.update(1)
        elif self.done == self.total or self.done % max(1, self.total // 10) == 0:
            elapsed = time.perf_counter() - self.start
            extra = f" ({postfix})" if postfix else ""
            print(f"{self.label}: {self.done}/{self.total}, {elapsed:.0f} s{extra}",
                  file=sys.stderr, flush=True)  # fmt: skip

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def jsonable(value: Any) -> Any:
    """``value`` as strict JSON can hold it: NaN -> null, +-inf -> "inf"/"-inf", tuples ->
    lists, numpy scalars -> Python numbers, mapping keys -> strings."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def paired_bootstrap(
    a: np.ndarray,
    b: np.ndarray,
    statistic: Callable[[np.ndarray], np.ndarray],
    resamples: int = 1000,
    seed: int = 0,
    level: float = 0.95,
) -> Dict[str, float]:
    """Paired bootstrap of ``statistic(a) - statistic(b)`` over pairs, averaged over seeds.

    Args:
        a, b: (S, P) per-pair values of two rows on the same P pairs for S seeds (or (P,)).
        statistic: (R, P) -> (R,), e.g. :func:`auc_rows` at a threshold, or a row mean.
        resamples: bootstrap resamples (the same pair indices for both rows and every seed).
        seed: the resampling seed (a private NumPy generator).
        level: the interval's coverage.

    Returns:
        ``{"delta": point estimate (mean over seeds of the full-sample difference), "lo", "hi"
        (percentile interval), "p_le_0": share of resamples with a difference <= 0}``.
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    if a.shape != b.shape:
        raise ValueError(f"a, b: expected the same (S, P) shape, got {a.shape} and {b.shape}")
    if not 0 < level < 1 or resamples < 1:
        raise ValueError(f"level in (0, 1) and resamples >= 1 expected, got {level}, {resamples}")
    S, P = a.shape
    delta = float(np.mean(statistic(a) - statistic(b)))
    if P == 0:
        return {"delta": delta, "lo": delta, "hi": delta, "p_le_0": float(delta <= 0)}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, P, size=(resamples, P))
    diffs = np.zeros(resamples)
    for s in range(S):
        diffs += statistic(a[s][idx]) - statistic(b[s][idx])
    diffs /= S
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(diffs, [alpha, 1.0 - alpha])
    return {"delta": delta, "lo": float(lo), "hi": float(hi), "p_le_0": float((diffs <= 0).mean())}


# ----- tables -------------------------------------------------------------------------------------
def summarize_seeds(
    per_seed: Sequence[Mapping[str, Optional[float]]], columns: Optional[Sequence[str]] = None
) -> Dict[str, Dict[str, Any]]:
    """Mean and sample standard deviation over seeds of each metric.

    A None or NaN entry is undefined (e.g. a rotation error on a set where nothing registered)
    and left out; an infinite entry is a failure (e.g. the error of a pose that could not be
    estimated), left out of the mean and counted in ``failures``.

    Args:
        per_seed: one ``{metric: value}`` per seed.
        columns: the metrics to summarise; None = the keys of the first seed.

    Returns:
        ``{"mean": ..., "spread": ..., "failures": ...}``, each ``{metric: value}``. The mean is
        None when no seed has a defined value and inf when every defined one failed; the spread
        is None with fewer than two finite values.
    """
    columns = list(per_seed[0]) if columns is None else list(columns)
    mean: Dict[str, Any] = {}
    spread: Dict[str, Any] = {}
    failures: Dict[str, int] = {}
    for c in columns:
        defined = [float(s[c]) for s in per_seed if s[c] is not None and not math.isnan(s[c])]
        finite = [v for v in defined if math.isfinite(v)]
        failures[c] = len(defined) - len(finite)
        mean[c] = float(np.mean(finite)) if finite else (math.inf if defined else None)
        spread[c] = float(np.std(finite, ddof=1)) if len(finite) > 1 else None
    return {"mean": mean, "spread": spread, "failures": failures}


def format_cell(value: Optional[float], spread: Optional[float], digits: int = 3) -> str:
    """``mean±spread`` with ``digits`` decimals; "n/a" for None or NaN, "fail" for inf."""
    if value is None or math.isnan(value):
        return "n/a"
    if math.isinf(value):
        return "fail"
    text = f"{value:.{digits}f}"
    return text + f"±{spread:.{digits}f}" if spread is not None else text


def format_grid(head: Sequence[str], cells: Sequence[Sequence[str]]) -> List[str]:
    """A plain-text table: the first column left-aligned, the others right-aligned."""
    widths = [max(len(row[k]) for row in [head, *cells]) for k in range(len(head))]
    lines = []
    for row in [head, ["-" * w for w in widths], *cells]:
        lines.append("  ".join(x.ljust(w) if k == 0 else x.rjust(w)
                               for k, (x, w) in enumerate(zip(row, widths))))  # fmt: skip
    return lines
