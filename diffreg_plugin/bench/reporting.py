"""Progress lines and JSON conversion shared by the benchmark runners."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Callable, Dict, Mapping, Optional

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
