"""Train the weights that ship with the package (``diffreg_plugin/weights/<task>.pt``).

``python -m diffreg_plugin.bench.runners.train_demo_weights [--tasks rigid3d nonrigid3d] [--out
DIR]``

For each task this runs the benchmark's training
(:func:`~diffreg_plugin.bench.runners.registration3d.train_models`) with :data:`DEMO_CONFIG` and
seed
0: the Lepard-style host alone and the same host (same initial weights, same batches) jointly
with the Diff-Reg head, on the benchmark's training pairs (training meshes only; the demo's
example pairs come from held-out meshes). It saves the three modules (``host_alone``, ``host``,
``head``) in one checkpoint (:func:`~diffreg_plugin.checkpoint.save_modules`), floating tensors
stored in float16 to keep the files small, with the config and the training record as metadata.

The ``image2d`` task (:func:`train_image2d`, the weights of ``diffreg match``) trains the
reference ELoFTR-style host (:class:`~diffreg_plugin.hosts.eloftr.ELoFTRHost`,
:data:`IMAGE2D_HOST`) jointly with the ``image2d`` Diff-Reg head (:data:`IMAGE2D_HEAD`) through
``wrap(host, "eloftr", head, loss_module=loss)`` on the homography pairs of
:class:`~diffreg_plugin.bench.data.images2d.HomographyPairs` (``split="train"``: the training photos
only), with the host's recipe (:func:`~diffreg_plugin.hosts.eloftr.train_host`: AdamW,
warm-up, cosine decay, clipping); it then scores the host's own matches and the head's on
held-out pairs (``split="test"``: photos never seen in training) and saves ``host`` and
``head`` to ``image2d.pt`` with the scores in the metadata.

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

from diffreg_plugin.bench.runners import registration3d as r3d
from diffreg_plugin.hosts.zoo import WEIGHTS_DIR

#: Every task this script trains: the 3D registration tasks and the 2D matcher of
#: ``diffreg match``.
ALL_TASKS: Tuple[str, ...] = (*r3d.TASKS, "image2d")

#: The host of ``image2d.pt``: the tiny CNN backbone and width 64 keep the host near 0.7 M
#: parameters (the file, head included, 1.9 MB in float16) and a joint training step of batch
#: 8 at 160 x 160 pixels near 2.5 s on one idle core (about 4 s on the shared 2-core machine).
IMAGE2D_HOST: Dict[str, Any] = {"backbone": "tiny", "d_model": 64, "n_heads": 4, "n_layers": 4}
#: The ``image2d`` head of ``image2d.pt`` (its defaults; ``feat_dim`` = the host's width).
IMAGE2D_HEAD: Dict[str, Any] = {"d_model": 64, "n_layers": 4, "n_heads": 4}
#: The training run of ``image2d.pt``: ``steps`` steps of ``batch`` pairs (default
#: :class:`~diffreg_plugin.bench.data.images2d.HomographyConfig`: 160 x 160, rotations up to 30
#: degrees), AdamW at ``lr`` with ``warmup`` steps then cosine decay, and the held-out
#: evaluation (``test_pairs`` pairs of the test photos, the head sampled with ``sample_steps``
#: from noise and ``warm_steps`` from the host's matrix noised to ``warm_start_t``; these are
#: also ``diffreg match``'s defaults, stored in the file's metadata).
IMAGE2D_TRAINING: Dict[str, Any] = {
    "steps": 250, "batch": 8, "lr": 1e-3, "warmup": 30, "train_seed": 0,
    "test_pairs": 48, "test_seed": 1, "sample_steps": 4, "warm_steps": 2, "warm_start_t": 300,
}  # fmt: skip

#: Overrides of the benchmark's full-mode config for the shipped models, per task (width 72
#: keeps a task's three modules near 1.4 MB in float16). rigid3d: the full-SO(3) recipe
#: (a rotation-invariant host: FPFH inputs, principal-axis codes in self-attention
#: only; training rotations over all of SO(3); the real scan held out; ICP in the learned rows;
#: the test sets of the SO(3) table in docs/RESULTS.md). nonrigid3d: the benchmark's defaults.
DEMO_CONFIG: Dict[str, Dict[str, Any]] = {
    "rigid3d": {
        "host_features": "fpfh", "host_frame": "local", "train_rotation_deg": 180.0,
        "hold_out_scans": True, "icp": True,
        "test_sets": ("partial@180", "3dmatch@180", "partial@60"),
    },
    "nonrigid3d": {},
}  # fmt: skip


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
        task: ``"rigid3d"``, ``"nonrigid3d"`` or ``"image2d"`` (:func:`train_image2d`).
        out_dir: the folder of the checkpoint.
        seed: the training seed.
        progress: progress bars on stderr.
        **overrides: config fields on top of :data:`DEMO_CONFIG`.

    Returns:
        The checkpoint's path.
    """
    if task == "image2d":
        return train_image2d(out_dir, seed=seed, progress=progress, **overrides)
    options = dict(DEMO_CONFIG.get(task, {}))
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
    from diffreg_plugin.checkpoint import save_modules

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
        "recipe": "python -m diffreg_plugin.bench.runners.train_demo_weights --tasks " + task,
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


# ----- image2d: the reference ELoFTR-style host and the image2d head ----------------------------
def _homography_batch(pairs: Any, start: int, size: int) -> Dict[str, Any]:
    from diffreg_plugin.bench.data.images2d import collate_pairs

    batch = collate_pairs([pairs[start + i] for i in range(size)])
    return {key: batch[key] for key in ("image0", "image1", "H_0to1")}


@torch.no_grad()
def evaluate_image2d(
    host: torch.nn.Module,
    head: Optional[torch.nn.Module],
    pairs: Any,
    *,
    steps: int = 4,
    warm: bool = False,
    warm_start_t: int = 300,
    seed: int = 0,
    threshold: Optional[float] = None,
) -> Dict[str, float]:
    """Score the matches of ``host`` (``head=None``) or of host + head on homography pairs.

    Each pair goes through :func:`~diffreg_plugin.pipelines.matching.match_tensors` (the code path
    of ``diffreg match``). Scores (means over pairs): ``precision`` (share of coarse matches
    within 8 px, one cell, of the ground-truth warp, pairs with no match count 0),
    ``precision_fine_3px`` (refined matches within 3 px), ``matches`` (per pair) and the
    homography AUC at 3 / 5 / 10 px from the refined matches (RANSAC at 3 px).

    Args:
        host: a (plain) ELoFTR-style host. head: its ``image2d`` head, or None.
        pairs: a dataset of homography pairs (``image0``, ``image1`` (1, H, W), ``H_0to1``).
        steps, warm, warm_start_t, seed, threshold: as in ``match_tensors``.

    Returns:
        The scores (floats).
    """
    from diffreg_plugin.bench.baselines.classical2d import estimate_homography
    from diffreg_plugin.bench.data.images2d import apply_homography
    from diffreg_plugin.metrics import homography_auc, homography_corner_error
    from diffreg_plugin.pipelines.matching import match_tensors

    prec, prec_f, counts, errors = [], [], [], []
    for k in range(len(pairs)):
        item = pairs[k]
        out = match_tensors(
            host, head, item["image0"], item["image1"], steps=steps, warm=warm,
            warm_start_t=warm_start_t, seed=seed, threshold=threshold,
        )  # fmt: skip
        n = int(out["mkpts0_c"].shape[0])
        counts.append(n)
        H = item["H_0to1"]
        if n:
            w_c = apply_homography(H, out["mkpts0_c"].double())
            w_f = apply_homography(H, out["mkpts0_f"].double())
            prec.append(float(((w_c - out["mkpts1_c"]).abs().amax(-1) <= 8).double().mean()))
            prec_f.append(float(((w_f - out["mkpts1_f"]).norm(dim=-1) <= 3).double().mean()))
        else:
            prec.append(0.0)
            prec_f.append(0.0)
        H_est, _ = estimate_homography(out["mkpts0_f"], out["mkpts1_f"], 3.0)
        h, w = item["image0"].shape[-2:]
        errors.append(homography_corner_error(H_est, H, w, h))
    auc = homography_auc(errors)
    return {
        "precision": sum(prec) / len(prec),
        "precision_fine_3px": sum(prec_f) / len(prec_f),
        "matches": sum(counts) / len(counts),
        "auc@3": auc[0],
        "auc@5": auc[1],
        "auc@10": auc[2],
    }


def train_image2d(out_dir: Path, *, seed: int = 0, progress: bool = True, **overrides: Any) -> Path:
    """Train the reference ELoFTR-style host jointly with the ``image2d`` head; save ``image2d.pt``.

    The host (:data:`IMAGE2D_HOST`) and head (:data:`IMAGE2D_HEAD`, ``feat_dim`` = the host's
    ``d_model``) are built under ``torch.manual_seed(seed)``, wrapped with the ``eloftr``
    adapter (the diffusion loss is added to the host's ``data['loss']``), and trained with
    :func:`~diffreg_plugin.hosts.eloftr.train_host` on batches of training-photo
    homography pairs (:data:`IMAGE2D_TRAINING`), on one thread. Then the host alone, the head
    from noise and the head warm-started are scored on held-out pairs
    (:func:`evaluate_image2d`), and ``host`` + ``head`` (unwrapped) are saved in float16 with
    the configs, the training record and the scores as metadata.

    Args:
        out_dir: the folder of ``image2d.pt``.
        seed: the seed of the initial weights and of the diffusion noise.
        progress: a progress line on stderr every 10 steps.
        **overrides: keys of :data:`IMAGE2D_TRAINING` (e.g. ``steps=20`` for a smoke run).

    Returns:
        The checkpoint's path.
    """
    from diffreg_plugin.bench.data.images2d import HomographyPairs
    from diffreg_plugin.checkpoint import save_modules
    from diffreg_plugin.denoiser import create_denoiser
    from diffreg_plugin.hosts.eloftr import ELoFTRHost, ELoFTRHostLoss, train_host
    from diffreg_plugin.wrap import unwrap, wrap

    unknown = sorted(set(overrides) - set(IMAGE2D_TRAINING))
    if unknown:
        raise ValueError(f"overrides: unknown keys {unknown}; expected {sorted(IMAGE2D_TRAINING)}")
    run = {**IMAGE2D_TRAINING, **overrides}
    steps, batch = int(run["steps"]), int(run["batch"])
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    try:
        torch.manual_seed(seed)  # the initial weights only
        host = ELoFTRHost(**IMAGE2D_HOST)
        head = create_denoiser("image2d", feat_dim=host.config.d_model, **IMAGE2D_HEAD)
        loss_fn = ELoFTRHostLoss(host.config)
        wrap(host, "eloftr", head, loss_module=loss_fn, seed=seed)
        train = HomographyPairs("train", steps * batch, seed=int(run["train_seed"]))

        def report(k: int, scalars: dict) -> None:
            if progress and (k % 10 == 9 or k == steps - 1):
                print(
                    f"image2d step {k + 1}/{steps}: loss {scalars['loss']:.3f} (coarse "
                    f"{scalars['loss_c']:.3f}, fine {scalars['loss_f']:.3f}, diffreg "
                    f"{scalars.get('loss_diffreg', float('nan')):.3f}), "
                    f"{scalars['time_s']:.2f} s/step, {time.perf_counter() - start:.0f} s",
                    file=sys.stderr, flush=True,
                )  # fmt: skip

        history = train_host(
            host, loss_fn, lambda k: _homography_batch(train, k * batch, batch), steps,
            lr=float(run["lr"]), warmup=int(run["warmup"]), callback=report,
        )  # fmt: skip
        train_s = time.perf_counter() - start
        unwrap(host)
        host.eval()
        head.eval()
        test = HomographyPairs("test", int(run["test_pairs"]), seed=int(run["test_seed"]))
        sample = {"steps": int(run["sample_steps"]), "seed": seed}
        warm = {"steps": int(run["warm_steps"]), "warm": True, "seed": seed,
                "warm_start_t": int(run["warm_start_t"])}  # fmt: skip
        scores = {
            "host": evaluate_image2d(host, None, test),
            f"head, {sample['steps']} steps from noise": evaluate_image2d(
                host, head, test, **sample
            ),
            f"head, warm t={warm['warm_start_t']}, {warm['steps']} steps": evaluate_image2d(
                host, head, test, **warm
            ),
        }
    finally:
        torch.set_num_threads(previous)
    total = time.perf_counter() - start

    def _mean(key: str, part: slice) -> float:
        values = [h[key] for h in history[part] if key in h]
        return sum(values) / max(len(values), 1)

    metadata = {
        "task": "image2d",
        "host_config": host.config.to_dict(),
        "head_config": head.config.to_dict(),
        "training": run,
        "seed": seed,
        "training_record": {
            "seconds": train_s,
            "loss_first10": _mean("loss", slice(0, 10)),
            "loss_last10": _mean("loss", slice(-10, None)),
            "loss_diffreg_last10": _mean("loss_diffreg", slice(-10, None)),
        },
        "test_scores": scores,
        "defaults": {
            "steps": sample["steps"],
            "warm_steps": warm["steps"],
            "warm_start_t": warm["warm_start_t"],
        },
        "wall_clock_s": total,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "recipe": "python -m diffreg_plugin.bench.runners.train_demo_weights --tasks image2d",
    }
    path = Path(out_dir) / "image2d.pt"
    save_modules({"host": host, "head": head}, path, metadata=metadata, dtype=torch.float16)
    print(f"image2d: trained {steps} steps in {train_s:.0f} s; held-out scores:")
    for name, row in scores.items():
        print(f"  {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return path


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m diffreg_plugin.bench.runners.train_demo_weights",
        description=__doc__.split("\n")[0],
    )
    parser.add_argument("--tasks", nargs="+", default=list(ALL_TASKS), choices=list(ALL_TASKS))
    parser.add_argument("--out", type=Path, default=WEIGHTS_DIR, help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--iterations", type=int, default=None, help="override the iterations (image2d: steps)"
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    for task in args.tasks:
        extra = {}
        if args.iterations is not None:
            extra = {"steps" if task == "image2d" else "iterations": args.iterations}
        train_and_save(task, args.out, seed=args.seed, progress=not args.no_progress, **extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
