"""Train the weights that ship with the package (``diffreg_plugin/weights/<task>.pt``).

``python -m diffreg_plugin.bench.train_demo_weights [--tasks rigid3d nonrigid3d] [--out DIR]``

For each task this runs the benchmark's training
(:func:`~diffreg_plugin.bench.registration3d.train_models`) with :data:`DEMO_CONFIG` and seed
0: the Lepard-style host alone and the same host (same initial weights, same batches) jointly
with the Diff-Reg head, on the benchmark's training pairs (training meshes only; the demo's
example pairs come from held-out meshes). It saves the three modules (``host_alone``, ``host``,
``head``) in one checkpoint (:func:`~diffreg_plugin.checkpoint.save_modules`), floating tensors
stored in float16 to keep the files small, with the config and the training record as metadata.

Reproducible: the data, the initial weights, the batch order and the diffusion noise come from
fixed seeds, and training runs on one thread; the same torch version on the same kind of CPU
gives the same weights (other BLAS builds may differ in the last bits). No network access.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

import torch

from . import registration3d as r3d

#: Overrides of the benchmark's full-mode config for the shipped models (none: the shipped
#: models are the benchmark's seed-0 models; width 72 keeps a task's three modules near 1.4 MB
#: in float16).
DEMO_CONFIG: Dict[str, Any] = {}


def train_and_save(
    task: str,
    out_dir: Path,
    *,
    seed: int = 0,
    progress: bool = True,
    **overrides: Any,
) -> Path:
    """Train one task's host alone, joint host and head, and save them to ``out_dir/<task>.pt``.

    Args:
        task: ``"rigid3d"`` or ``"nonrigid3d"``.
        out_dir: the folder of the checkpoint.
        seed: the training seed.
        progress: progress bars on stderr.
        **overrides: config fields on top of :data:`DEMO_CONFIG`.

    Returns:
        The checkpoint's path.
    """
    options = dict(DEMO_CONFIG)
    options.update(overrides)
    cfg = r3d.make_config(**options)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # reproducible sums, and no waiting threads on a shared machine
    try:
        start = time.perf_counter()
        pairs = r3d.make_train_pairs(task, cfg)
        batches = [r3d.lepard_batch(p, cfg) for p in pairs]
        host_alone, host, head, record = r3d.train_models(task, cfg, seed, batches, progress)
        total = time.perf_counter() - start
    finally:
        torch.set_num_threads(previous)
    return save_trained(task, cfg, seed, (host_alone, host, head), record, out_dir, total)


def save_trained(
    task: str,
    cfg: Any,
    seed: int,
    models: Tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module],
    record: Dict[str, Any],
    out_dir: Path,
    wall_clock_s: float,
) -> Path:
    """Save ``(host_alone, host, head)`` of one task as ``out_dir/<task>.pt`` (float16).

    Used by :func:`train_and_save` and by ``registration3d.run(..., save_models=DIR)`` (the
    benchmark's first seed), so both write the same file for the same config and seed.
    """
    from ..checkpoint import save_modules

    summary = {
        "seed": seed,
        **{
            variant: {k: record[variant][k] for k in ("seconds", "loss_first", "loss_last")}
            for variant in ("host_alone", "joint")
        },
    }
    metadata = {
        "task": task,
        "config": cfg.to_dict(),
        "seed": seed,
        "training_record": [summary],
        "wall_clock_s": wall_clock_s,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "recipe": "python -m diffreg_plugin.bench.train_demo_weights --tasks " + task,
    }
    host_alone, host, head = models
    path = Path(out_dir) / f"{task}.pt"
    save_modules({"host_alone": host_alone, "host": host, "head": head}, path,
                 metadata=metadata, dtype=torch.float16)  # fmt: skip
    print(
        f"{task}: trained in {wall_clock_s:.0f} s (host alone "
        f"{summary['host_alone']['seconds']:.0f} s, joint {summary['joint']['seconds']:.0f} s); "
        f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)"
    )
    return path


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m diffreg_plugin.bench.train_demo_weights", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--tasks", nargs="+", default=list(r3d.TASKS), choices=list(r3d.TASKS))
    parser.add_argument("--out", type=Path, default=r3d.WEIGHTS_DIR, help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=None, help="override the iterations")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    extra = {} if args.iterations is None else {"iterations": args.iterations}
    for task in args.tasks:
        train_and_save(task, args.out, seed=args.seed, progress=not args.no_progress, **extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
