"""`diffreg demo`: train the generic head on the synthetic permutation problem; print the table."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from . import permutation


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """Render the result rows as a plain-text table."""
    width = max(len(name) for name in rows)
    lines = [f"{'row':<{width}}  accuracy  ms/item", f"{'-' * width}  --------  -------"]
    for name, row in rows.items():
        lines.append(f"{name:<{width}}  {row['accuracy']:8.3f}  {row['ms_per_item']:7.2f}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    result = permutation.run(quick=args.quick, seed=args.seed)
    losses = result["losses"]
    k = max(1, len(losses) // 10)
    first, last = sum(losses[:k]) / k, sum(losses[-k:]) / k
    print(
        f"Permutation recovery: N={permutation.PermutationProblem().num_tokens} tokens, "
        f"{result['train_steps']} training steps in {result['train_seconds']:.1f} s, "
        f"loss {first:.4f} -> {last:.4f} (mean of first/last {k} steps)"
    )
    print(f"Row accuracy on a held-out batch of 64 items (seed {args.seed}):")
    print(format_table(result["rows"]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "demo_permutation.json"
    path.write_text(json.dumps({"seed": args.seed, "quick": args.quick, **result}, indent=1))
    print(f"wrote {path}")
    return 0
