"""The registration pipeline of ``diffreg register``: host + head, read-out, robust pose or flow.

:func:`register_clouds` runs a Lepard-style reference host with its Diff-Reg head (the shipped
weights, :mod:`diffreg_plugin.hosts.zoo`, or a checkpoint) on two clouds; the head's mutual
matches feed RANSAC + ICP (rigid) or an inverse-distance flow (non-rigid); with several chains
the rigid pose is the one the best-of-K scorer judged, read off the sample (:func:`judged_pose`).
The read-out pieces (:func:`read_matches`, :func:`pose_check`, :func:`chain_scorer`,
:func:`judged_pose`) are the ones the 3D benchmark scores its rows with, so a benchmark row and
``register`` agree.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, ClassVar, Dict, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from diffreg_plugin._checks import check_int
from diffreg_plugin.config import Config
from diffreg_plugin.geometry import (
    extract_matches,
    icp_refine,
    interpolate_flow,
    pose_fitness,
    ransac_procrustes,
    view_matchability,
)
from diffreg_plugin.hosts.lepard import make_lepard_batch
from diffreg_plugin.hosts.zoo import load_pretrained, weights_path
from diffreg_plugin.hypotheses import flow_fitness_score, rigid_fitness_score
from diffreg_plugin.io.pointclouds import normalize_unit_diameter
from diffreg_plugin.sampling import SampleOutput
from diffreg_plugin.wrap import get_state, unwrap, wrap

__all__ = [
    "DEFAULT_SAMPLES",
    "MIN_POINTS",
    "TASKS",
    "RegistrationConfig",
    "chain_scorer",
    "judged_pose",
    "load_pipeline",
    "pose_check",
    "pose_overlap",
    "read_matches",
    "register_clouds",
]

#: The registration tasks, each with its shipped weights.
TASKS = ("rigid3d", "nonrigid3d")


@dataclasses.dataclass(frozen=True)
class RegistrationConfig(Config):
    """The knobs of the registration read-out (lengths in object diameters, as trained).

    points: most points per cloud that are matched (larger clouds are subsampled).
    superpoints: coarse superpoints per cloud. steps: sampling steps from noise.
    warm_start_t, warm_steps: the warm start (``register --warm``) from the host's matrix.
    threshold: read-out threshold (mutual maxima strictly above it).
    ransac_iterations, ransac_tau: the rigid RANSAC's hypotheses and inlier distance.
    fitness_candidates, fitness_radius: of the hypotheses with the most inliers, the one that
    lays the most source points within ``fitness_radius`` of the target view wins (1 = the
    most inliers alone). fitness_matchability: weight that check by each view point's
    predicted matchability (the head's row / column mass).
    voxel_size: the superpoints' spacing; ICP's correspondence distance is 2/3 of it.
    fpfh_voxel: the FPFH fallback's voxel size (also the inlier distance of ``pose_overlap``).
    flow_fitness_radius: non-rigid best of K: the truncation distance of the flow's fit
    (0 = the head's own scorer). nonrigid_combine: "rows" (each superpoint's row from the
    chain that fits best around it) or "best" (one chain per pair).
    """

    points: int = 1024
    superpoints: int = 128
    steps: int = 4
    warm_start_t: int = 300
    warm_steps: int = 3
    threshold: float = 0.1
    ransac_iterations: int = 1000
    ransac_tau: float = 0.08
    fitness_candidates: int = 1000
    fitness_radius: float = 0.02
    fitness_matchability: bool = True
    voxel_size: float = 0.08
    fpfh_voxel: float = 0.03
    flow_fitness_radius: float = 0.05
    nonrigid_combine: str = "rows"

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        "points": (4, None), "superpoints": (4, None), "steps": (1, None),
        "warm_start_t": (0, 999), "warm_steps": (1, None),
        "ransac_iterations": (1, None), "fitness_candidates": (1, None),
    }  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("ransac_tau", "fitness_radius", "voxel_size", "fpfh_voxel"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a number > 0, got {getattr(self, name)!r}")
        if not self.flow_fitness_radius >= 0:
            raise ValueError(
                f"flow_fitness_radius: expected a number >= 0, got {self.flow_fitness_radius!r}"
            )
        if self.nonrigid_combine not in ("best", "rows"):
            raise ValueError(
                f"nonrigid_combine: expected 'best' or 'rows', got {self.nonrigid_combine!r}"
            )
        if not 0.0 <= self.threshold < 1.0:
            raise ValueError(f"threshold: expected a number in [0, 1), got {self.threshold!r}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> RegistrationConfig:
        """The fields of ``values`` this config knows (a training config holds more)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})


#: Fewest distinct points per cloud that ``register`` accepts (fewer give too few superpoints).
MIN_POINTS = 16

#: Sampling chains per call by task (``register_clouds(samples=None)``): the best of 8 rigid
#: chains by the fitness of their poses; non-rigid, each superpoint's row from the best-fitting
#: of 8 chains (NFMR +0.012 over one chain on 300 benchmark pairs, at 3.5 times the time).
DEFAULT_SAMPLES = {"rigid3d": 8, "nonrigid3d": 8}


def load_pipeline(
    task: str, checkpoint_path: Optional[Path] = None
) -> Tuple[Dict[str, torch.nn.Module], RegistrationConfig, Dict[str, Any]]:
    """The modules, read-out config and metadata of a checkpoint (default: the shipped one).

    The file must hold a ``"host"`` and a ``"head"`` (``checkpoint.save_host_and_head`` or
    ``save_modules``); the shipped files also hold ``"host_alone"``. The read-out config takes
    its fields from the metadata key ``"config"`` (the training config) when present, else
    its defaults.
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {sorted(TASKS)}, got {task!r}")
    modules, metadata = load_pretrained(task, checkpoint_path)
    cfg = RegistrationConfig.from_mapping(metadata.get("config", {}))
    return modules, cfg, metadata


#: register_clouds' loaded pipelines: (task, file, mtime, size) -> load_pipeline's result.
#: Private, so a caller's own load_pipeline modules (which it may train) are never shared.
_LOADED: Dict[Tuple[str, str, int, int], Any] = {}


def _cached_pipeline(task: str, checkpoint_path: Optional[Path]) -> Any:
    """:func:`load_pipeline`, read once per file version (loading is ~0.1 s of a 0.6 s call)."""
    path = Path(checkpoint_path) if checkpoint_path is not None else weights_path(task)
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
    diam = [normalize_unit_diameter(u)[2] * extent for u in unit]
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
        sample = get_state(host).last_sample
    finally:
        unwrap(host)
    conf = out["conf_matrix_pred"]
    src_c, tgt_c, index = read_matches(conf, out, cfg.threshold)
    score = conf[0, index[:, 0], index[:, 1]].double().numpy() if len(index) else np.zeros(0)
    a = src_c.double().numpy() * scale + c_src
    b = tgt_c.double().numpy() * scale + c_tgt
    result: Dict[str, Any] = {"src_corr": a, "tgt_corr": b, "score": score, "note": note}
    if not nonrigid:
        # best of K: the pose the scorer judged; one chain (or a scorer without a pose): solved
        judged = judged_pose(sample, src_c, tgt_c, index, tau=cfg.ransac_tau,
                             same_matches=cfg.threshold == head.config.x0_threshold)  # fmt: skip
        if judged is not None:
            R, t, inlier = judged
        else:
            R, t, inlier = ransac_procrustes(
                src_c, tgt_c, iterations=cfg.ransac_iterations, tau=cfg.ransac_tau,
                generator=torch.Generator().manual_seed(int(seed)), **pose_check(cfg, out),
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
            from diffreg_plugin.pipelines.fpfh import fpfh_ransac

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


# ----- read-out -------------------------------------------------------------------------------
def read_matches(conf: Tensor, data: dict, threshold: float) -> Tuple[Tensor, Tensor, Tensor]:
    """Mutual maxima above ``threshold`` of a one-pair matrix (1, M, N).

    Returns:
        (src (K, 3), tgt (K, 3), index (K, 2)): the matched superpoints and their indices.
    """
    m = extract_matches(
        conf.detach().float(), data["src_mask"], data["tgt_mask"], threshold=threshold,
        mutual=True,
    )  # fmt: skip
    src = data["s_pcd"][0, m.i].float()
    tgt = data["t_pcd"][0, m.j].float()
    return src, tgt, torch.stack([m.i, m.j], 1)


def pose_check(cfg: RegistrationConfig, data: dict, head_estimate: bool = True) -> Dict[str, Any]:
    """:func:`ransac_procrustes` keywords of the fitness check of one pair's read-out.

    ``data``: the host's output for one pair (its views ``src_pcd_list`` / ``tgt_pcd_list``,
    superpoints, masks and ``conf_matrix_pred``). The views and matchability weights are those
    the best-of-K scorer of :func:`chain_scorer` reads from the same matrix, so a one-chain
    row's pose is checked as a best-of-K chain is judged. ``head_estimate``: the matrix is a
    head's estimate. The weights need a matrix whose row and column masses say which
    superpoints match (the heads' Sinkhorn estimates); the host's dual-softmax confidences do
    not (measured: host-alone RR 0.00 with the weights, 0.6 without), so host rows
    (``head_estimate`` False) get the plain check.
    """
    views = (data["src_pcd_list"][0], data["tgt_pcd_list"][0])
    weights = None
    if cfg.fitness_matchability and head_estimate:
        weights = view_matchability(
            data["conf_matrix_pred"][0].detach(), data["s_pcd"][0], data["t_pcd"][0], views,
            data["src_mask"][0].bool(), data["tgt_mask"][0].bool(),
        )  # fmt: skip
    return {
        "clouds": views,
        "candidates": cfg.fitness_candidates,
        "fitness_radius": cfg.fitness_radius,
        "weights": weights,
    }


def chain_scorer(task: str, cfg: RegistrationConfig, seed: int = 0) -> Dict[str, Any]:
    """The best-of-K rows' scorer keywords; the scorers read the views from ``cond.views``.

    Rigid with the fitness check: the chain whose pose (the read-out's own solver) fits the
    views best (:func:`rigid_fitness_score`), its triplets drawn from a generator seeded with
    ``seed``; the pose it judged comes back with the sample (:func:`judged_pose`), so the
    picked chain is not solved again (a fresh draw would judge other triplets and lose the
    pose that won: measured best of 8 0.81 instead of 0.91 RR on 3DMatch-like pairs).
    Non-rigid: by how closely the flow lays the source view on the target view
    (:func:`flow_fitness_score`), each superpoint's row from the chain that fits best around it
    (``nonrigid_combine="rows"``) or one chain per pair. ``fitness_candidates`` 1 /
    ``flow_fitness_radius`` 0: the head's configured scorer.
    """
    if task == "nonrigid3d" and cfg.flow_fitness_radius > 0:
        scorer = functools.partial(flow_fitness_score, radius=cfg.flow_fitness_radius)
        return {"scorer": scorer, "combine": cfg.nonrigid_combine}
    if task != "rigid3d" or cfg.fitness_candidates == 1:
        return {}
    scorer = functools.partial(
        rigid_fitness_score, radius=cfg.ransac_tau, fitness_radius=cfg.fitness_radius,
        hypotheses=cfg.ransac_iterations, candidates=cfg.fitness_candidates,
        matchability=cfg.fitness_matchability, seed=seed,
    )  # fmt: skip
    return {"scorer": scorer}


def judged_pose(
    sample: Optional[SampleOutput],
    src: Tensor,
    tgt: Tensor,
    index: Tensor,
    *,
    tau: float,
    same_matches: bool = True,
) -> Optional[Tuple[Tensor, Tensor, Tensor]]:
    """The rigid pose a best-of-K scorer judged for a one-pair sample, with its inliers among
    the read-out's correspondences; None when the sample carries no pose (one chain, or a
    scorer without one, such as ``rigid_inliers``): solve the read-out then.

    Args:
        sample: the head's sample of the pair (``get_state(host).last_sample``), or None.
        src: (K, 3) source points of the read-out's correspondences. tgt: (K, 3) their targets.
        index: (K, 2) their (row, column) in the sample's matrix (:func:`read_matches`).
        tau: the inlier distance (``cfg.ransac_tau``), for ``same_matches`` False.
        same_matches: the read-out's matches are the scorer's (the same matrix and threshold
            as the head's ``x0_threshold``): the inliers are read off the scorer's inlier
            matches, exactly as its RANSAC counted them; else they are the correspondences
            within ``tau`` of the pose (none when the scorer found no pose).

    Returns:
        (R (3, 3), t (3,) float64, inlier (K,) bool) on the CPU, ``tgt ~= src @ R.T + t``; or
        None.
    """
    extras = sample.extras if sample is not None else None
    if not extras or not {"R", "t", "inliers"} <= set(extras):
        return None
    R, t, matches = (extras[key][0].cpu() for key in ("R", "t", "inliers"))
    if same_matches or not bool(matches.any()):
        return R, t, matches[index[:, 0], index[:, 1]]
    moved = src.double() @ R.T + t
    return R, t, (moved - tgt.double()).norm(dim=-1) < tau
