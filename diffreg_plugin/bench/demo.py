"""`diffreg demo`: register bundled 3D example pairs with the shipped host + Diff-Reg head.

For each task (rigid, non-rigid) the demo loads the shipped weights
(``diffreg_plugin/weights/<task>.pt``, written by
:mod:`diffreg_plugin.bench.runners.train_demo_weights`: a Lepard-style host trained alone, the same
host trained jointly with the head, and the head), builds example pairs from meshes that no
model saw in training (fixed seeds), and prints the benchmark's table on them: host alone,
Diff-Reg(backbone), Diff-Reg(steps=1), Diff-Reg(steps=k), best of 4 and 8 sampled chains, the
warm start, and the classical baseline. Nothing is trained. It writes ``demo_3d.json`` (every
number),
``demo_correspondences.png`` (the matches of host alone and of the head on one pair per task)
and ``demo_trajectory_<task>.png`` (the matching matrix over the sampling steps, rows and
columns in ground-truth order, so that a converging matrix lights up the diagonal; each step's
title gives its ground-truth hits and inlier ratio).

With only a few example pairs and one seed, the table illustrates the pipeline; the
benchmark (``diffreg bench rigid3d|nonrigid3d``) gives the numbers with seeds and spreads.

``diffreg bench permutation`` runs the former demo: the generic head on a synthetic
permutation problem (:func:`main_permutation`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import torch

from diffreg_plugin._io import write_json
from diffreg_plugin.bench.data import permutation
from diffreg_plugin.bench.reporting import jsonable, summarize_seeds
from diffreg_plugin.pipelines.registration import DEFAULT_SAMPLES, read_matches

# Example pairs per test preset (two presets per task); quick mode uses fewer.
EXAMPLES = 4
EXAMPLES_QUICK = 2
# Seeds of the example pairs: distinct from the benchmark's training (data_seed) and test
# (data_seed + 1000 + k) pairs.
EXAMPLE_SEED = 5000


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """Render the permutation problem's result rows as a plain-text table."""
    width = max(len(name) for name in rows)
    lines = [f"{'row':<{width}}  accuracy  ms/item", f"{'-' * width}  --------  -------"]
    for name, row in rows.items():
        lines.append(f"{name:<{width}}  {row['accuracy']:8.3f}  {row['ms_per_item']:7.2f}")
    return "\n".join(lines)


def main_permutation(args: argparse.Namespace) -> int:
    """``diffreg bench permutation``: the generic head on the synthetic permutation problem."""
    seeds = getattr(args, "seeds", None)
    seed = seeds[0] if seeds else getattr(args, "seed", 0)
    result = permutation.run(quick=args.quick, seed=seed)
    losses = result["losses"]
    k = max(1, len(losses) // 10)
    first, last = sum(losses[:k]) / k, sum(losses[-k:]) / k
    print(
        f"Permutation recovery: N={permutation.PermutationProblem().num_tokens} tokens, "
        f"{result['train_steps']} training steps in {result['train_seconds']:.1f} s, "
        f"loss {first:.4f} -> {last:.4f} (mean of first/last {k} steps)"
    )
    print(f"Row accuracy on a held-out batch of 64 items (seed {seed}):")
    print(format_table(result["rows"]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "bench_permutation.json"
    write_json(path, {"seed": seed, "quick": args.quick, **result})
    print(f"wrote {path}")
    return 0


def example_pairs(task: str, cfg: Any, count: int) -> Dict[str, List[Any]]:
    """Example pairs per test set of ``cfg`` (its overlap and rotation range; the shipped
    rigid3d weights' sets are at full SO(3)), from the held-out meshes, with fixed seeds."""
    from diffreg_plugin.bench.runners import registration3d

    return registration3d.make_test_sets(task, cfg, pairs=count, seed=EXAMPLE_SEED)


def _gt_matrix(batch: dict) -> np.ndarray:
    from diffreg_plugin.adapters.lepard import coarse_matches_to_matrix

    M, N = batch["s_pcd"].shape[1], batch["t_pcd"].shape[1]
    return coarse_matches_to_matrix(batch["coarse_matches"], 1, M, N)[0].float().numpy()


def _views(task: str, modules: dict, cfg: Any, pair: Any, batch: dict, seed: int) -> dict:
    """Host-alone and head matches on one pair, and the head's trajectory from noise."""
    from diffreg_plugin.bench.runners import registration3d as r3d
    from diffreg_plugin.wrap import get_state, unwrap, wrap

    host_alone, host, head = modules["host_alone"], modules["host"], modules["head"]
    with torch.no_grad():
        alone = host_alone(dict(batch))
        own = host(dict(batch))

    # the chain diffreg register keeps: the best of its default number of chains
    kwargs = {"return_trajectory": True, "num_samples": DEFAULT_SAMPLES[task]}
    wrap(host, "lepard", head, eval_mode="replace", num_steps=cfg.steps, sample_kwargs=kwargs,
         seed=seed, threshold=cfg.threshold)  # fmt: skip
    try:
        with torch.no_grad():
            refined = host(dict(batch))
        sample = get_state(host).last_sample
    finally:
        unwrap(host)
    gt = _gt_matrix(batch)

    def read(conf: torch.Tensor, data: dict):
        """Matches of a matrix and which are correct under the ground truth (IR's test)."""
        src_c, tgt_c, index = read_matches(conf, data, cfg.threshold)
        if task == "rigid3d":
            R, t = torch.from_numpy(pair.R).double(), torch.from_numpy(pair.t).double()
            true = src_c.double() @ R.T + t
        else:
            s_idx = batch["src_superpoint_index"][0, index[:, 0]]
            true = torch.from_numpy(pair.src + pair.flow).double()[s_idx]
        correct = (true - tgt_c.double()).norm(dim=-1) < r3d.thresholds(task)["ir"]
        return src_c, tgt_c, index, correct

    def matches(conf: torch.Tensor, data: dict, label: str) -> dict:
        src_c, tgt_c, _, correct = read(conf, data)
        return {"src": pair.src, "tgt": pair.tgt, "src_match": src_c.numpy(),
                "tgt_match": tgt_c.numpy(), "correct": correct.numpy(), "title": label}  # fmt: skip

    steps = []
    for k, estimate in enumerate(sample.trajectory):
        _, _, index, correct = read(estimate, batch)
        hits = int(gt[index[:, 0].numpy(), index[:, 1].numpy()].sum()) if len(index) else 0
        ir = float(correct.double().mean()) if len(index) else 0.0
        steps.append({"step": k + 1, "t": int(sample.timesteps[k]), "matches": len(index),
                      "gt_matches_found": hits, "gt_matches": int(gt.sum()),
                      "inlier_ratio": ir})  # fmt: skip
    labels = r3d.row_labels(task, cfg)
    return {
        "panels": [
            matches(alone["conf_matrix_pred"], alone, f"{task}: {labels['host']}"),
            matches(refined["conf_matrix_pred"], refined, f"{task}: {labels['stepsk']}"),
        ],
        "matrices": [own["conf_matrix_pred"][0].numpy()]
        + [m[0].numpy() for m in sample.trajectory],
        "titles": ["host (joint) matrix"]
        + [
            f"step {s['step']} (t={s['t']})\nGT hits {s['gt_matches_found']}/{s['gt_matches']}, "
            f"IR {s['inlier_ratio']:.2f}"
            for s in steps
        ],
        "gt": gt,
        "steps": steps,
    }


def main(args: argparse.Namespace) -> int:
    """``diffreg demo``: the 3D demo with the shipped weights (see the module docstring)."""
    from diffreg_plugin.bench.runners import registration3d as r3d

    start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    count = EXAMPLES_QUICK if args.quick else EXAMPLES
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # small tensors: a second thread only waits (restored below)
    report: Dict[str, Any] = {"seed": args.seed, "quick": args.quick, "tasks": {}}
    panels: List[dict] = []
    try:
        for task in ("rigid3d", "nonrigid3d"):
            modules, cfg, metadata = r3d.load_models(task)
            sets = example_pairs(task, cfg, count)
            batches = {name: [r3d.lepard_batch(p, cfg) for p in ps] for name, ps in sets.items()}
            rows = r3d.ROWS if not args.quick else tuple(r for r in r3d.ROWS if r != "baseline")
            result = {
                "task": task, "quick": args.quick, "seeds": [args.seed], "config": cfg.to_dict(),
                "thresholds": r3d.thresholds(task), "labels": r3d.row_labels(task, cfg),
                "data": {"train_pairs": cfg.train_pairs}, "sets": {},
                "training": metadata.get("training_record", []),
                "weights": {k: v for k, v in metadata.items() if k != "config"},
            }  # fmt: skip
            for name, pairs in sets.items():
                per_pair = r3d.evaluate_rows(
                    task, modules["host_alone"], modules["host"], modules["head"], pairs,
                    batches[name], cfg, args.seed, rows=rows,
                )  # fmt: skip
                result["sets"][name] = {
                    "pairs": len(pairs),
                    "overlap_mean": float(np.mean([p.overlap for p in pairs])),
                    "rows": {
                        row: {"label": result["labels"][row], **summarize_seeds(
                            [r3d.aggregate(task, per_pair[row])]), "per_pair": [per_pair[row]]}
                        for row in rows
                    },
                }  # fmt: skip
            every = [_views(task, modules, cfg, p, b, args.seed)
                     for name in sets for p, b in zip(sets[name], batches[name])]  # fmt: skip
            views = every[0]  # the first pair's matches and matrices are drawn
            panels += views["panels"]
            result["trajectory"] = views["steps"]
            result["trajectory_mean"] = _mean_trajectory([v["steps"] for v in every])
            result["ordering"] = r3d.ordering(result)
            result["wall_clock_s"] = time.perf_counter() - start
            print(r3d.format_table(result, rows=rows, title=f"demo, {task} (example pairs)"))
            print("sampling trajectory on the first pair: " + ", ".join(
                f"step {s['step']}: {s['gt_matches_found']}/{s['gt_matches']} GT matches "
                f"({s['matches']} read out, IR {s['inlier_ratio']:.2f})" for s in views["steps"]
            ))  # fmt: skip
            print(f"mean over the {len(every)} example pairs: " + ", ".join(
                f"step {s['step']}: GT share {s['gt_share']:.2f}, IR {s['inlier_ratio']:.2f}"
                for s in result["trajectory_mean"]
            ))  # fmt: skip
            print()
            report["tasks"][task] = result
            try:
                from diffreg_plugin.bench import figures

                chosen = _subset(len(views["matrices"]) - 1, 6)
                figures.trajectory(
                    [views["matrices"][0]] + [views["matrices"][k + 1] for k in chosen],
                    [views["titles"][0]] + [views["titles"][k + 1] for k in chosen],
                    views["gt"],
                    out / f"demo_trajectory_{task}.png",
                    title=f"{task}: the head's estimate over {cfg.steps} sampling steps from "
                    f"noise (the kept chain of {DEFAULT_SAMPLES[task]}; "
                    "rows/columns in ground-truth order)",
                )
            except ImportError as err:
                print(f"no figure: {err}")
    finally:
        torch.set_num_threads(previous)
    report["wall_clock_s"] = time.perf_counter() - start
    path = out / "demo_3d.json"
    write_json(path, jsonable(report))
    written = [path]
    try:
        from diffreg_plugin.bench import figures

        written.append(
            figures.correspondences(
                panels,
                out / "demo_correspondences.png",
                title="matches on held-out example pairs (green: correct under the ground truth)",
            )  # fmt: skip
        )
        written += [out / f"demo_trajectory_{task}.png" for task in report["tasks"]]
    except ImportError as err:
        print(f"no figure: {err}")
    print(f"demo finished in {report['wall_clock_s']:.0f} s; wrote "
          + ", ".join(str(p) for p in written))  # fmt: skip
    return 0


def _mean_trajectory(trajectories: List[List[dict]]) -> List[dict]:
    """Per step, the mean over pairs of the share of GT matches found and of the IR."""
    return [
        {
            "step": k + 1,
            "gt_share": float(np.mean([t[k]["gt_matches_found"] / max(1, t[k]["gt_matches"])
                                       for t in trajectories])),
            "inlier_ratio": float(np.mean([t[k]["inlier_ratio"] for t in trajectories])),
        }
        for k in range(len(trajectories[0]))
    ]  # fmt: skip


def _subset(n: int, most: int) -> List[int]:
    """At most ``most`` indices of range(n), evenly spread, always the first and the last."""
    if n <= most:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, most)})
