"""``diffreg bench scans``: ``diffreg register`` on real-scan pairs, against FPFH + RANSAC + ICP.

The only real 3D scan that ships inside the project's dependencies is the Stanford bunny of
``pybullet_data`` (:data:`~diffreg_plugin.bench.data.pairs3d.REAL_SCANS`; the other meshes of
pyvista and pybullet_data are modelled shapes). From it the runner cuts pairs of partial views
(overlap 30-80 %, the ``partial`` preset, 1024 points a view, the benchmark's noise and
outliers) in two rotation ranges, up to 45 degrees and the whole of SO(3), and registers each
pair five ways:

- ``learned``: :func:`~diffreg_plugin.pipelines.registration.register_clouds` without ICP
  (the learned correspondences, best of 8 chains, and RANSAC alone);
- ``one_chain``: one sampling chain instead of the default best of 8, plus ICP;
- ``learned_icp``: the default best of 8 chains plus ICP (``diffreg register``'s default);
- ``fallback``: the same plus ``--fallback fpfh`` (the better of the two poses by
  :func:`~diffreg_plugin.pipelines.registration.pose_overlap`);
- ``fpfh``: Open3D's FPFH + RANSAC + ICP alone (:func:`~diffreg_plugin.bench.baselines.
  classical3d.fpfh_ransac`).

A pair succeeds when the rotation error is at most 5 degrees and the translation error at most
5 % of the object's diameter. The table has the success rate, the median errors, the seconds
per pair (each call whole: loading the weights, the features, ICP) and the paired-bootstrap
95 % CI of each row's success rate minus FPFH's. Give ``--checkpoint`` a model trained with
``hold_out_scans`` (as the shipped ``rigid3d.pt`` is) so that the bunny is unseen.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from diffreg_plugin import metrics
from diffreg_plugin._io import write_json
from diffreg_plugin.bench.data import pairs3d as data3d
from diffreg_plugin.bench.reporting import Progress, format_grid, paired_bootstrap

__all__ = ["ROWS", "SETS", "main", "run"]

#: Row key -> label, in table order.
ROWS: Dict[str, str] = {
    "learned": "register, learned (no ICP)",
    "one_chain": "register --samples 1 (+ ICP)",
    "learned_icp": "register, learned + ICP",
    "fallback": "register --fallback fpfh",
    "fpfh": "FPFH+RANSAC+ICP (open3d)",
}

#: Set name -> largest rotation between the two views (degrees).
SETS: Dict[str, float] = {"bunny <=45deg": 45.0, "bunny SO(3)": 180.0}

#: Success thresholds: rotation error (degrees) and translation error (object diameters).
MAX_RRE, MAX_RTE = 5.0, 0.05

#: The FPFH voxel: 0.03 diameters, the rigid3d benchmark's (``Registration3DConfig.fpfh_voxel``).
FPFH_VOXEL = 0.03


def _register(row: str, pair: Any, checkpoint: Optional[Path], seed: int) -> Dict[str, Any]:
    from diffreg_plugin.pipelines.fpfh import fpfh_ransac
    from diffreg_plugin.pipelines.registration import register_clouds

    start = time.perf_counter()
    if row == "fpfh":
        R, t, _ = fpfh_ransac(pair.src, pair.tgt, FPFH_VOXEL, icp=True, seed=seed)
        method = "fpfh"
    else:
        out = register_clouds(
            pair.src, pair.tgt, checkpoint_path=checkpoint, refine=row != "learned",
            samples=1 if row == "one_chain" else None,
            fallback="fpfh" if row == "fallback" else None, seed=seed,
        )  # fmt: skip
        R, t, method = out["transform"][:3, :3], out["transform"][:3, 3], out["method"]
    seconds = time.perf_counter() - start
    R_gt = torch.from_numpy(pair.R.astype(np.float64))
    rre = float(metrics.rotation_error_deg(torch.from_numpy(np.asarray(R, np.float64)), R_gt))
    rte = float(np.linalg.norm(np.asarray(t, np.float64) - pair.t.astype(np.float64)))
    return {"rre": rre, "rte": rte, "success": float(rre <= MAX_RRE and rte <= MAX_RTE),
            "seconds": seconds, "method": method}  # fmt: skip


def run(
    pairs: int = 40,
    seed: int = 0,
    *,
    checkpoint: Optional[Path] = None,
    out: Optional[Path] = None,
    progress: bool = True,
    verbose: bool = True,
) -> Dict[str, Any]:
    """Register ``pairs`` bunny pairs per set (:data:`SETS`) with every row of :data:`ROWS`.

    Args:
        pairs: pairs per set (>= 1). seed: seed of the pairs, the sampling and RANSAC.
        checkpoint: the rigid3d checkpoint of ``diffreg register`` (None: the shipped one).
        out: folder for ``scans.json``; None = no file.
        progress: a progress bar on stderr. verbose: print the table.

    Returns:
        ``{"config", "sets": {set: {"rows": {row: {"label", "success", "rre_median",
        "rte_median", "seconds_mean", "kept_fpfh", "vs_fpfh" (CI dict; not for fpfh),
        "per_pair"}}}}, "wall_clock_s"}``.
    """
    if isinstance(pairs, bool) or not isinstance(pairs, int) or pairs < 1:
        raise ValueError(f"pairs: expected an int >= 1, got {pairs!r}")
    wall = time.perf_counter()
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        data = {
            name: data3d.make_rigid_pairs(sorted(data3d.REAL_SCANS), pairs, "partial", 1024,
                                          max_rotation_deg=rotation, seed=seed + 7000 + k)
            for k, (name, rotation) in enumerate(SETS.items())
        }  # fmt: skip
        bar = Progress(len(SETS) * pairs * len(ROWS), "scans: register", progress)
        sets: Dict[str, Any] = {}
        for name, items in data.items():
            per_row: Dict[str, List[Dict[str, Any]]] = {row: [] for row in ROWS}
            for pair in items:
                for row in ROWS:
                    per_row[row].append(_register(row, pair, checkpoint, seed))
                    bar.update()
            sets[name] = {
                "pairs": len(items),
                "overlap_mean": float(np.mean([p.overlap for p in items])),
                "max_rotation_deg": SETS[name],
                "rows": _summaries(per_row),
            }
        bar.close()
    finally:
        torch.set_num_threads(previous)
    result = {
        "config": {"pairs": pairs, "seed": seed, "checkpoint": None if checkpoint is None
                   else str(checkpoint), "meshes": sorted(data3d.REAL_SCANS),
                   "max_rre_deg": MAX_RRE, "max_rte": MAX_RTE, "fpfh_voxel": FPFH_VOXEL},
        "sets": sets,
        "wall_clock_s": time.perf_counter() - wall,
    }  # fmt: skip
    if verbose:
        print(format_table(result))
    if out is not None:
        path = Path(out) / "scans.json"
        write_json(path, result)
        if verbose:
            print(f"wrote {path}")
    return result


def _summaries(per_row: Dict[str, List[Dict[str, Any]]]) -> Dict[str, Any]:
    def mean(v: np.ndarray) -> np.ndarray:
        return v.mean(-1)

    base = np.array([p["success"] for p in per_row["fpfh"]])
    rows = {}
    for row, items in per_row.items():
        success = np.array([p["success"] for p in items])
        rows[row] = {
            "label": ROWS[row],
            "success": float(success.mean()),
            "rre_median": float(np.median([p["rre"] for p in items])),
            "rte_median": float(np.median([p["rte"] for p in items])),
            "seconds_mean": float(np.mean([p["seconds"] for p in items])),
            "kept_fpfh": float(np.mean([p["method"] == "fpfh" for p in items])),
            "vs_fpfh": None if row == "fpfh" else paired_bootstrap(success, base, mean),
            "per_pair": items,
        }
    return rows


def format_table(result: Dict[str, Any]) -> str:
    """The printed table: one block per set."""
    lines = [
        f"diffreg register on real-scan pairs ({', '.join(result['config']['meshes'])}); "
        f"success = RRE <= {MAX_RRE:g} deg and RTE <= {MAX_RTE:g} diameters"
    ]
    for name, block in result["sets"].items():
        lines += ["", f"{name}: {block['pairs']} pairs, mean overlap {block['overlap_mean']:.2f}"]
        cells = []
        for row in block["rows"].values():
            ci = row["vs_fpfh"]
            delta = "" if ci is None else f"{ci['delta']:+.3f} [{ci['lo']:+.3f}, {ci['hi']:+.3f}]"
            cells.append([row["label"], f"{row['success']:.3f}", delta,
                          f"{row['rre_median']:.1f}", f"{row['rte_median']:.3f}",
                          f"{row['seconds_mean']:.2f}"])  # fmt: skip
        head = ["row", "success", "minus FPFH (95 % CI)", "RRE med", "RTE med", "s/pair"]
        lines += format_grid(head, cells)
    return "\n".join(lines)


def main(args: Any) -> int:
    """``diffreg bench scans`` (options parsed by the CLI)."""
    pairs = getattr(args, "test_pairs", None) or (3 if args.quick else 40)
    seeds: Sequence[int] = args.seeds or (0,)
    if len(seeds) != 1:
        print("diffreg bench scans: error: --seeds takes one seed", file=sys.stderr)
        return 2
    run(pairs, int(seeds[0]), checkpoint=getattr(args, "checkpoint", None), out=args.out,
        progress=not getattr(args, "no_progress", False))  # fmt: skip
    return 0
