"""Progress lines and JSON conversion shared by the benchmark runners."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Mapping, Optional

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
