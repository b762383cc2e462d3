"""The reverse-chain variants side by side: which ``x0_update`` / ``renoise`` makes steps help.

Nothing is retrained: one set of trained models is sampled with every chain variant
(``soft``/``hard`` estimates x ``ddim``/``fresh`` re-noising) at 1, 4 and 10 steps and as a
warm start, on the same pairs with the same seeds, so the rows differ only by the chain.

- ``rigid3d`` / ``nonrigid3d``: a checkpoint of :mod:`registration3d` (default: the shipped
  weights), its test sets, the main metric (RR / NFMR) with a paired-bootstrap 95 % interval
  against soft DDIM at 1 step (which equals every variant at 1 step).
- ``permutation``: the generic head trained on :mod:`permutation`'s synthetic problem (one
  training per seed), row accuracy on 512 held-out items.

``python -m diffreg_plugin.bench.runners.chains rigid3d [--checkpoint PATH] [--test-pairs 100]``
prints the table and writes ``results/chains_<task>.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from diffreg_plugin._io import write_json
from diffreg_plugin.bench.reporting import jsonable, paired_bootstrap

CHAINS = (("soft", "ddim"), ("hard", "fresh"), ("hard", "ddim"), ("soft", "fresh"))
STEPS = (1, 4, 10)


def variants(warm_start_t: int = 300, warm_steps: int = 3) -> List[tuple]:
    """(label, num_steps, sample_kwargs) of every chain variant."""
    out = []
    for x0_update, renoise in CHAINS:
        chain = {"x0_update": x0_update, "renoise": renoise}
        out += [(f"{x0_update}/{renoise} steps={k}", k, chain) for k in STEPS]
        warm = {**chain, "init": "prior", "start_t": warm_start_t}
        out.append((f"{x0_update}/{renoise} warm t={warm_start_t}", warm_steps, warm))
    return out


def run_3d(
    task: str, checkpoint: Optional[Path] = None, test_pairs: int = 100, seed: int = 0
) -> Dict[str, Any]:
    """Every variant of a 3D checkpoint's head on the benchmark's test sets (see module doc)."""
    from diffreg_plugin.bench.runners import registration3d as r3d
    from diffreg_plugin.wrap import unwrap, wrap

    modules, cfg, _ = r3d.load_models(task, checkpoint)
    cfg = cfg.replace(test_pairs=test_pairs)
    main = r3d.metric_columns(task)[0]
    result: Dict[str, Any] = {"task": task, "metric": main, "sets": {}}
    host = modules["host"]
    for name, pairs in r3d.make_test_sets(task, cfg).items():
        batches = [r3d.lepard_batch(p, cfg) for p in pairs]
        rows: Dict[str, Any] = {}
        for label, steps, kwargs in variants(cfg.warm_start_t, cfg.warm_steps):
            wrap(host, "lepard", modules["head"], eval_mode="replace", num_steps=steps,
                 sample_kwargs=kwargs, seed=seed, threshold=cfg.threshold)  # fmt: skip
            try:
                per_pair = r3d._evaluate_host(task, host, pairs, batches, cfg, seed, lambda: None)
            finally:
                unwrap(host)
            rows[label] = {
                **r3d.aggregate(task, per_pair),
                "main": r3d.per_pair_main(task, per_pair),
            }
        base = np.array(rows["soft/ddim steps=1"]["main"])
        for row in rows.values():
            row["vs_soft_ddim_1"] = paired_bootstrap(np.array(row["main"]), base, _mean)
        result["sets"][name] = rows
    return result


def run_permutation(seeds: Sequence[int] = (0, 1), train_steps: int = 600) -> Dict[str, Any]:
    """Every variant of the generic head on the synthetic permutation problem."""
    from diffreg_plugin.bench.data import permutation as P
    from diffreg_plugin.denoiser import create_denoiser

    rows: Dict[str, List[float]] = {}
    for seed in seeds:
        problem = P.PermutationProblem()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            head = create_denoiser("generic", feat_dim=problem.feat_dim, d_model=64, n_layers=4)
        P.train(head, problem, steps=train_steps, batch=16,
                generator=torch.Generator().manual_seed(seed))  # fmt: skip
        head.eval()
        cond, target = P.make_batch(problem, 512, torch.Generator().manual_seed(100 + seed))
        prior = P.corrupt(
            target, problem.prior_corruption, torch.Generator().manual_seed(200 + seed)
        )
        for label, steps, kwargs in variants():
            kwargs = {**kwargs, "init": prior} if "init" in kwargs else kwargs
            out = head.sample(cond, steps, generator=torch.Generator().manual_seed(7), **kwargs)
            rows.setdefault(label, []).append(P.row_accuracy(out.matrix, target))
    return {"task": "permutation", "metric": "row accuracy", "seeds": list(seeds), "rows": rows}


def _mean(values: np.ndarray) -> np.ndarray:
    return values.mean(1)


def format_table(result: Dict[str, Any]) -> str:
    """The result as plain text."""
    lines = [f"chain variants, {result['task']}: {result['metric']}"]
    if result["task"] == "permutation":
        for label, values in result["rows"].items():
            lines.append(f"  {label:28s} {np.mean(values):.3f}  (seeds: "
                         + ", ".join(f"{v:.3f}" for v in values) + ")")  # fmt: skip
        return "\n".join(lines)
    metric = result["metric"]
    for name, rows in result["sets"].items():
        lines.append(f"{name}:")
        for label, row in rows.items():
            ci = row["vs_soft_ddim_1"]
            lines.append(
                f"  {label:28s} {metric} {row[metric]:.3f}  IR {row['IR']:.3f}  matches "
                f"{row['matches']:.1f}  vs soft/ddim steps=1 {ci['delta']:+.3f} "
                f"[{ci['lo']:+.3f}, {ci['hi']:+.3f}]"
            )
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m diffreg_plugin.bench.runners.chains")
    parser.add_argument("task", choices=("rigid3d", "nonrigid3d", "permutation"))
    parser.add_argument("--checkpoint", type=Path, default=None, help="3D: default shipped")
    parser.add_argument("--test-pairs", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("results"))
    args = parser.parse_args(argv)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if args.task == "permutation":
            result = run_permutation()
        else:
            result = run_3d(args.task, args.checkpoint, args.test_pairs)
    finally:
        torch.set_num_threads(previous)
    print(format_table(result))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"chains_{args.task}.json"
    write_json(path, jsonable(result))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
