"""``diffreg register SRC TGT``: register two point clouds with the shipped host + head.

The pipeline is the rigid3d / nonrigid3d benchmark's (:mod:`diffreg_plugin.bench.runners.
registration3d`): a Lepard-style reference host with a Diff-Reg head, loaded from the shipped
weights or a checkpoint; the head's mutual matches feed RANSAC + ICP (rigid) or an
inverse-distance flow (non-rigid).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from diffreg_plugin._checks import check_int
from diffreg_plugin._io import atomic_path, check_output_path, write_text
from diffreg_plugin.apps import WEIGHTS_DIR
from diffreg_plugin.bench.data import pairs3d as data3d
from diffreg_plugin.bench.hosts.lepard import make_lepard_batch
from diffreg_plugin.bench.runners.registration3d import (
    TASKS,
    Registration3DConfig,
    chain_scorer,
    make_config,
    pose_check,
    read_matches,
    solver_generator,
)
from diffreg_plugin.geometry import icp_refine, interpolate_flow, pose_fitness, ransac_procrustes
from diffreg_plugin.wrap import unwrap, wrap

__all__ = [
    "DEFAULT_SAMPLES",
    "MIN_POINTS",
    "load_pipeline",
    "main_register",
    "pose_overlap",
    "register_clouds",
    "shipped_weights",
    "write_registration",
]

#: Fewest distinct points per cloud that ``register`` accepts (fewer give too few superpoints).
MIN_POINTS = 16

#: Sampling chains per call by task (``register_clouds(samples=None)``): the best of 8 rigid
#: chains by the fitness of their poses; non-rigid, each superpoint's row from the best-fitting
#: of 8 chains (NFMR +0.012 over one chain on 300 benchmark pairs, at 3.5 times the time).
DEFAULT_SAMPLES = {"rigid3d": 8, "nonrigid3d": 8}


def shipped_weights(task: str) -> Path:
    """Path of the shipped demo weights of ``task`` (``rigid3d`` or ``nonrigid3d``)."""
    if task not in TASKS:
        raise ValueError(f"task: expected one of {sorted(TASKS)}, got {task!r}")
    return WEIGHTS_DIR / f"{task}.pt"


def load_pipeline(
    task: str, checkpoint_path: Optional[Path] = None
) -> Tuple[Dict[str, torch.nn.Module], Registration3DConfig, Dict[str, Any]]:
    """The modules, benchmark config and metadata of a checkpoint (default: the shipped one).

    The file must hold a ``"host"`` and a ``"head"`` (``checkpoint.save_host_and_head`` or
    ``save_modules``); the shipped files also hold ``"host_alone"``. The config is read from
    the metadata key ``"config"`` when present (else the full-mode defaults with the host's
    width).
    """
    from diffreg_plugin.checkpoint import load_modules

    path = Path(checkpoint_path) if checkpoint_path is not None else shipped_weights(task)
    if checkpoint_path is None and not path.is_file():
        raise ValueError(
            f"no shipped weights at {path}; train them with "
            "python -m diffreg_plugin.bench.runners.train_demo_weights, or pass --checkpoint"
        )
    modules, metadata = load_modules(path, map_location="cpu")
    for key in ("host", "head"):
        if key not in modules:
            raise ValueError(f"{path}: needs modules 'host' and 'head', found {sorted(modules)}")
    if "config" in metadata:
        cfg = Registration3DConfig.from_dict(
            {k: tuple(v) if isinstance(v, list) else v for k, v in metadata["config"].items()}
        )
    else:
        cfg = make_config(d_model=int(modules["host"].config.d_model))
    return modules, cfg, metadata


#: register_clouds' loaded pipelines: (task, file, mtime, size) -> load_pipeline's result.
#: Private, so a caller's own load_pipeline modules (which it may train) are never shared.
_LOADED: Dict[Tuple[str, str, int, int], Any] = {}


def _cached_pipeline(task: str, checkpoint_path: Optional[Path]) -> Any:
    """:func:`load_pipeline`, read once per file version (loading is ~0.1 s of a 0.6 s call)."""
    path = Path(checkpoint_path) if checkpoint_path is not None else shipped_weights(task)
    try:
        stat = path.stat()
    except OSError:
        return load_pipeline(task, checkpoint_path)  # its own error names the problem
    key = (task, str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    if key not in _LOADED:
        if len(_LOADED) >= 4:
            _LOADED.clear()
        _LOADED[key] = load_pipeline(task, checkpoint_path)
    return _LOADED[key]


def _prepare_cloud(name: str, points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name}: expected points of shape (P, 3), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{name}: contains NaN or Inf coordinates")
    distinct = len(np.unique(pts, axis=0)) if len(pts) else 0
    if distinct <= 1 and len(pts) > 1:
        raise ValueError(f"{name}: all {len(pts)} points are identical; nothing to register")
    if distinct < MIN_POINTS:
        raise ValueError(
            f"{name}: {distinct} distinct point(s); registration needs at least {MIN_POINTS}"
        )
    return pts


def _subsample(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``count`` distinct points (seeded): repeated points would crowd the superpoints."""
    distinct = np.unique(points, axis=0)
    if len(distinct) < len(points):
        points = distinct
    return points[rng.choice(len(points), count, replace=False)] if len(points) > count else points


def register_clouds(
    src: np.ndarray,
    tgt: np.ndarray,
    *,
    nonrigid: bool = False,
    checkpoint_path: Optional[Path] = None,
    steps: Optional[int] = None,
    warm: bool = False,
    samples: Optional[int] = None,
    refine: bool = True,
    fallback: Optional[str] = None,
    seed: int = 0,
) -> Dict[str, Any]:
    """Register two clouds with the shipped (or a given) host + Diff-Reg head.

    Both clouds are centred on their own centroid and divided by one common scale, the larger
    of their two diameters (the shipped weights were trained on views of objects of diameter 1:
    two partial views of one object, rotations up to 60 degrees rigid / 30 degrees non-rigid,
    any translation). Clouds larger than the trained ``points`` are subsampled (seeded) for
    matching; the flow is returned for every source point. The result is in the clouds' own
    unit.

    Args:
        src: (P, 3) source points. tgt: (Q, 3) target points.
        nonrigid: estimate a per-point flow instead of one rigid transform.
        checkpoint_path: a checkpoint with "host" and "head"; None = the shipped weights.
        steps: sampling steps (default: the config's ``steps``; with ``warm`` its warm steps).
        warm: warm-start from the host's own matrix (``warm_start_t``) instead of pure noise.
        samples: K independent sampling chains combined by a consistency score
            (``sample(..., num_samples=K)``: the benchmark's "best of K" rows; rigid: the
            chain whose pose fits the clouds best; non-rigid: each superpoint's row from the
            chain whose flow fits the target best around it); 1 = one chain;
            None = :data:`DEFAULT_SAMPLES` (8: on the bunny scans best of 8 + ICP is above
            one chain + ICP by 0.10-0.175 success, at about 4.5 times the time).
        refine: rigid: refine the RANSAC pose with point-to-point ICP (:func:`icp_refine`).
        fallback: rigid: ``"fpfh"`` also runs FPFH + RANSAC (+ ICP with ``refine``; needs
            open3d) and keeps whichever pose has the larger :func:`pose_overlap`; None = the
            learned pose only.
        seed: seed of the subsampling, the sampling noise and RANSAC.

    Returns:
        dict with ``valid`` (bool: a transform / flow was determined), ``message``,
        ``src_corr`` (K, 3), ``tgt_corr`` (K, 3), ``score`` (K,) (the matrix entries), and for
        rigid ``transform`` (4, 4) (``tgt ~= src @ R.T + t``), ``inlier`` (K,) bool, for
        non-rigid ``flow`` (P, 3) (``src + flow`` is each point's place in the target).
        ``valid`` is False (transform identity, flow 0) when fewer than 3 correspondences
        (rigid: fewer than 3 RANSAC inliers; non-rigid: none) are found, e.g. for clouds that
        do not overlap. Rigid results also hold ``method`` (``"learned"`` or ``"fpfh"``: whose
        pose was kept) and ``overlap`` ({method: :func:`pose_overlap` of its pose}). Every
        result holds ``seconds``, the wall time of the call.

    Raises:
        ValueError: naming the cloud: NaN or Inf, fewer than :data:`MIN_POINTS` distinct
            points, all points identical; or an unusable checkpoint.
        ImportError: open3d is missing for an FPFH host (the shipped rigid3d weights) or for
            ``fallback="fpfh"``.
    """
    start = time.perf_counter()
    if fallback not in (None, "fpfh"):
        raise ValueError(f"fallback: expected None or 'fpfh', got {fallback!r}")
    if fallback is not None and nonrigid:
        raise ValueError("fallback: 'fpfh' is a rigid estimator; not available with nonrigid")
    src = _prepare_cloud("src", src)
    tgt = _prepare_cloud("tgt", tgt)
    task = "nonrigid3d" if nonrigid else "rigid3d"
    modules, cfg, _ = _cached_pipeline(task, checkpoint_path)
    host, head = modules["host"], modules["head"]
    # Every product (diameters, Procrustes, ICP) runs on coordinates of order 1: each cloud is
    # first taken relative to its bounding-box centre and divided by the larger extent, so
    # clouds in any unit (1e-200 .. 1e200) register alike.
    boxes = [0.5 * p.min(0) + 0.5 * p.max(0) for p in (src, tgt)]
    extent = max(float(np.abs(p - b).max()) for p, b in zip((src, tgt), boxes))
    if not np.isfinite(extent):
        raise ValueError("src, tgt: the coordinates span more than float64 can hold")
    unit = [(p - b) / extent for p, b in zip((src, tgt), boxes)]
    c_src, c_tgt = (b + u.mean(0) * extent for b, u in zip(boxes, unit))  # the clouds' means
    diam = [data3d.normalize_unit_diameter(u)[2] * extent for u in unit]
    scale = max(diam)
    note = ""
    if min(diam) < scale / 3:
        note = (
            f"the clouds' sizes differ {scale / min(diam):.1f}-fold (diameters {diam[0]:.4g}, "
            f"{diam[1]:.4g}); the weights expect two views of one object at one scale"
        )
    rng = np.random.default_rng(seed)
    s_n, t_n = ((u - u.mean(0)) * (extent / scale) for u in unit)
    sub_s, sub_t = (_subsample(p, cfg.points, rng) for p in (s_n, t_n))
    data = make_lepard_batch(
        [torch.from_numpy(sub_s).float()], [torch.from_numpy(sub_t).float()],
        num_superpoints=cfg.superpoints,
    )  # fmt: skip
    k = steps if steps is not None else (cfg.warm_steps if warm else cfg.steps)
    kwargs: Dict[str, Any] = {"init": "prior", "start_t": cfg.warm_start_t} if warm else {}
    samples = DEFAULT_SAMPLES[task] if samples is None else check_int("samples", samples, 1)
    if samples > 1:
        kwargs.update(num_samples=samples, **chain_scorer(task, cfg, seed))
    wrap(host, "lepard", head, eval_mode="replace", num_steps=int(k), sample_kwargs=kwargs,
         seed=seed, threshold=cfg.threshold)  # fmt: skip
    try:
        with torch.no_grad():
            out = host.eval()(data)
    finally:
        unwrap(host)
    conf = out["conf_matrix_pred"]
    src_c, tgt_c, index = read_matches(conf, out, cfg.threshold)
    score = conf[0, index[:, 0], index[:, 1]].double().numpy() if len(index) else np.zeros(0)
    a = src_c.double().numpy() * scale + c_src
    b = tgt_c.double().numpy() * scale + c_tgt
    result: Dict[str, Any] = {"src_corr": a, "tgt_corr": b, "score": score, "note": note}
    if not nonrigid:
        # the best-of-K scorer's generator, views and weights: the pose it scored comes back
        R, t, inlier = ransac_procrustes(
            src_c, tgt_c, iterations=cfg.ransac_iterations, tau=cfg.ransac_tau,
            generator=solver_generator(seed), **pose_check(cfg, out),
        )  # fmt: skip
        valid = int(inlier.sum()) >= 3
        if valid and refine:
            # ICP on the (subsampled) clouds: the matches are between coarse superpoints
            R, t, _ = icp_refine(
                torch.from_numpy(sub_s), torch.from_numpy(sub_t), R, t,
                max_distance=2 * cfg.voxel_size / 3,
            )  # fmt: skip
        R_np = R.double().numpy() if valid else np.eye(3)
        t_np = t.double().numpy() if valid else np.zeros(3)
        tau = cfg.fpfh_voxel  # ICP's correspondence distance: an inlier of either pose
        overlap = {"learned": pose_overlap(sub_s, sub_t, R_np, t_np, tau) if valid else 0.0}
        message = (
            f"{len(index)} correspondences, {int(inlier.sum())} RANSAC inliers"
            if valid
            else f"no transform: {len(index)} correspondences and {int(inlier.sum())} "
            "consistent ones (need 3); the clouds may not overlap"
        )
        method = "learned"
        if fallback == "fpfh":
            from diffreg_plugin.bench.baselines.classical3d import fpfh_ransac

            R_f, t_f, _ = fpfh_ransac(s_n, t_n, cfg.fpfh_voxel, icp=refine, seed=seed)
            overlap["fpfh"] = pose_overlap(sub_s, sub_t, R_f, t_f, tau)
            if overlap["fpfh"] > overlap["learned"]:
                method, R_np, t_np, valid = "fpfh", R_f, t_f, True
            message += (
                f"; pose overlap learned {overlap['learned']:.2f}, fpfh {overlap['fpfh']:.2f}: "
                f"kept {method}"
            )
        T = np.eye(4)
        T[:3, :3] = R_np
        T[:3, 3] = (t_np * scale + c_tgt - R_np @ c_src) if valid else np.zeros(3)
        result.update(transform=T, inlier=inlier.numpy(), valid=valid, method=method,
                      overlap=overlap, message=message)  # fmt: skip
    else:
        valid = len(index) > 0
        # in the normalised frame (distances of order 1), then back to the clouds' unit
        shift = (c_tgt - c_src) / scale
        flow = (
            scale
            * interpolate_flow(
                src_c.double(), tgt_c.double() + torch.from_numpy(shift), torch.from_numpy(s_n)
            ).numpy()
        )
        result.update(flow=flow, valid=valid)
        if valid:
            mag = np.linalg.norm(flow, axis=1)
            result["message"] = (
                f"{len(index)} correspondences; flow magnitude mean {mag.mean():.4g}, median "
                f"{np.median(mag):.4g}, max {mag.max():.4g} (unit of the clouds)"
            )
        else:
            result["message"] = "no correspondences: flow set to 0; the clouds may not overlap"
    result["seconds"] = time.perf_counter() - start
    return result


def pose_overlap(
    src: np.ndarray, tgt: np.ndarray, R: np.ndarray, t: np.ndarray, tau: float
) -> float:
    """Share of ``src`` points that land within ``tau`` of a ``tgt`` point under ``(R, t)``.

    The inlier check that picks between two poses: it needs no correspondences, so it scores a
    learned and a classical pose alike. src: (P, 3), tgt: (Q, 3), R: (3, 3), t: (3,), with
    ``tgt ~= src @ R.T + t``; tau in the clouds' unit.
    """
    src, tgt = (torch.from_numpy(np.asarray(p, dtype=np.float64)) for p in (src, tgt))
    R, t = (torch.from_numpy(np.asarray(a, dtype=np.float64))[None] for a in (R, t))
    return float(pose_fitness(src, tgt, R, t, tau)[0])


def write_registration(result: Dict[str, Any], path: Path) -> Path:
    """Write a :func:`register_clouds` result as ``.npz`` or ``.txt``.

    ``.npz``: arrays ``valid`` (bool), ``src_corr`` (K, 3), ``tgt_corr`` (K, 3), ``score``
    (K,), ``seconds``, and ``transform`` (4, 4) + ``inlier`` (K,) + ``method`` +
    ``overlap_learned`` (+ ``overlap_fpfh``) (rigid) or ``flow`` (P, 3) (non-rigid).

    ``.txt``: ``#`` comment lines (the message; for rigid the 4 x 4 transform rows, prefixed
    ``# T``), then one line per row of data: rigid ``sx sy sz tx ty tz score inlier`` per
    correspondence; non-rigid ``fx fy fz`` per source point (in the input's order).
    """
    path = Path(path)
    if path.suffix.lower() not in (".npz", ".txt"):
        raise ValueError(f"out: expected a .npz or .txt file, got {path}")
    if path.suffix.lower() == ".npz":
        arrays = {
            k: np.asarray(v) for k, v in result.items() if k not in ("message", "note", "overlap")
        }
        arrays.update({f"overlap_{k}": np.asarray(v) for k, v in result.get("overlap", {}).items()})
        with atomic_path(path) as tmp:
            np.savez(tmp, **arrays)
        return path
    lines = [f"# {result['message']}", f"# valid {int(result['valid'])}"]
    if "transform" in result:
        lines += ["# T " + " ".join(f"{v:.9g}" for v in row) for row in result["transform"]]
        lines.append("# sx sy sz tx ty tz score inlier")
        for a, b, s, i in zip(result["src_corr"], result["tgt_corr"], result["score"],
                              result["inlier"]):  # fmt: skip
            lines.append(" ".join(f"{v:.9g}" for v in (*a, *b, s)) + f" {int(i)}")
    else:
        lines.append("# fx fy fz (flow of each source point)")
        lines += [" ".join(f"{v:.9g}" for v in row) for row in result["flow"]]
    return write_text(path, "\n".join(lines) + "\n")


def main_register(args: Any) -> int:
    """``diffreg register SRC TGT``: print the result; exit 1 when nothing was determined."""
    try:
        if args.out is not None:  # before any work: a bad path must not cost a run
            check_output_path(args.out, "--out", (".npz", ".txt"),
                              protect=(args.src, args.tgt, args.checkpoint))  # fmt: skip
        src = data3d.load_point_cloud(args.src)
        tgt = data3d.load_point_cloud(args.tgt)
        previous = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            result = register_clouds(
                src, tgt, nonrigid=args.nonrigid, checkpoint_path=args.checkpoint,
                steps=args.steps, warm=args.warm, samples=getattr(args, "samples", None),
                refine=not args.no_icp,
                fallback=getattr(args, "fallback", None), seed=args.seed,
            )  # fmt: skip
        finally:
            torch.set_num_threads(previous)
    except (ValueError, ImportError) as err:  # ImportError: open3d for FPFH (host or fallback)
        print(f"diffreg register: error: {err}", file=sys.stderr)
        return 2
    if result["note"]:
        print(f"warning: {result['note']}", file=sys.stderr)
    print(result["message"])
    if "transform" in result and result["valid"]:
        print("transform (tgt = R @ src + t), 4 x 4:")
        for row in result["transform"]:
            print("  " + " ".join(f"{v: .6f}" for v in row))
    if args.out is not None:
        print(f"wrote {write_registration(result, args.out)}")
    return 0 if result["valid"] else 1
