"""The 3D registration benchmark: a Lepard-style host alone, with the Diff-Reg head, and a classic.

``run("rigid3d")`` (3DMatch-like and 3DLoMatch-like test sets) and ``run("nonrigid3d")``
(4DMatch-like and 4DLoMatch-like) measure, in one run, on the same data and with the same
training budget and seeds for every learned row:

=====================  ==================================================================
row                    what it is
=====================  ==================================================================
host alone             :class:`~diffreg_plugin.hosts.lepard.LepardHost` trained with
                       its own loss only
Diff-Reg(backbone)     the same host (same initial weights, same batches) trained jointly
                       with the diffusion head (``wrap(host, "lepard", head,
                       loss_module=loss)``, shadow train mode, loss weight 1); its own
                       coarse matrix read out as for the host
Diff-Reg(steps=1)      that host with the head sampling from noise, 1 step (eval mode
                       "replace": the refined matrix is what the host returns)
Diff-Reg(steps=k)      the same with k steps
Diff-Reg(best of K)    K = 4, 8 chains of k steps sampled at once
                       (``sample_kwargs={"num_samples": K}``); a scorer keeps one
                       (:func:`chain_scorer`; rigid: the fitness of the chain's pose
                       on the views; non-rigid: each superpoint's row from the chain
                       whose flow lays the source view closest to the target view
                       around it, ``combine="rows"``)
Diff-Reg(warm ...)     the head warm-started from the host's own matrix noised to t
                       (``sample_kwargs={"init": "prior", "start_t": t}``), a few steps
classical baseline     rigid: FPFH + RANSAC + ICP (Open3D); non-rigid: CPD (pycpd)
=====================  ==================================================================

Data (:mod:`~diffreg_plugin.bench.data.pairs3d`): shapes split by mesh (no test shape is seen in
training; near-symmetric shapes are left out); every length is in object diameters (= 1). The
training pairs and the test pairs are fixed by ``data_seed``; the seeds vary the initial
weights, the batch order and the diffusion noise (host alone and joint training of one seed
start from the same host weights and see the same batches).

Read-out (the same for every learned row): matches are the mutual maxima of the matrix above
``threshold`` (:func:`~diffreg_plugin.geometry.extract_matches`), between the coarse
superpoints. Rigid pose: :func:`ransac_procrustes` over those matches (3-point hypotheses;
of the ``fitness_candidates`` with the most inliers, the one that lays the most source points
within ``fitness_radius`` of the target view wins, as drawn); the best-of-K rows take the pose
their scorer judged, which the sample carries (:func:`judged_pose`).
Non-rigid flow: each point's flow blended from its 3 nearest matched source superpoints
(inverse distance, :func:`interpolate_flow`).

Metrics and thresholds (object diameter = 1; stated in every result as ``thresholds``):

- both: hits = ground-truth matches among a pair's read-out matches (IR x matches, the
  "GT hits" of the chain diagnosis), a match-level count that still moves where RR sits at
  its floor;
- rigid: IR = fraction of matches within 0.1 under the ground truth (3DMatch: 0.1 m with the
  same 0.06 coarse ground-truth radius as here); FMR = fraction of pairs with IR > 0.05; RR =
  fraction of pairs whose pose has an RMSE over the clean source points below 0.1 (3DMatch's
  0.2 m is 5-7 % of a fragment's extent and about 3 coarse radii; 0.1 is 10 % of the object);
  RRE (degrees) and RTE: medians over all pairs;
- non-rigid: 4DMatch's thresholds times 2.5 (= our coarse ground-truth radius 0.06 over
  4DMatch's 0.024 m): IR within 0.1 of the true target; NFMR with 3 anchors, radius 0.25,
  recovery within 0.1 (at the full-resolution ground-truth correspondences); EPE / AccS (0.0625
  or 2.5 %) / AccR (0.125 or 5 %) / Outlier (0.75 or 30 %) of the interpolated flow at those
  points.

Time per pair is the median wall time of one pair (batch 1) from the host forward to the pose
(or flow), so the learned rows include the host. The training wall-clock of host alone and of
joint training is reported per seed, and, since a shared machine's load drifts over minutes,
also the cost of one training step of each, timed in alternation (``step_seconds``). Timings on
a shared CPU are noisy: compare ratios within one run. The classical baseline has nothing to
train and runs once (with the first seed).

The ``ordering`` section of the result compares adjacent rows of host -> backbone -> steps=1
-> steps=k -> best of 4 -> best of 8 on the main metric (RR, NFMR) with a paired bootstrap over
the test pairs (95 % interval; :func:`ordering`), and the same steps on the GT hits.

``diffreg bench rigid3d|nonrigid3d [--quick] [--seeds 0 1] [--iterations N] [--test-pairs N]
[--out DIR]`` runs it from the command line and writes ``registration3d_<task>[_quick].json``
and ``.png``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable, ClassVar, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from diffreg_plugin import metrics
from diffreg_plugin._checks import check_int
from diffreg_plugin._io import write_json
from diffreg_plugin.bench.data import pairs3d as data3d
from diffreg_plugin.bench.reporting import (
    Progress,
    format_cell,
    format_grid,
    jsonable,
    paired_bootstrap,
    summarize_seeds,
)
from diffreg_plugin.bench.training import warmup_cosine
from diffreg_plugin.denoiser import MatchingMatrixDenoiser, create_denoiser
from diffreg_plugin.geometry import (
    icp_refine,
    interpolate_flow,
    ransac_procrustes,
)
from diffreg_plugin.hosts.lepard import (
    INPUT_FEATURES,
    POSITION_FRAMES,
    LepardHost,
    LepardHostLoss,
    add_fpfh,
    make_lepard_batch,
)
from diffreg_plugin.pipelines.registration import (
    RegistrationConfig,
    chain_scorer,
    judged_pose,
    load_pipeline,
    pose_check,
    read_matches,
)
from diffreg_plugin.wrap import clip_grad_norm_, get_state, is_wrapped, unwrap, wrap

__all__ = [
    "ORDERING",
    "ROWS",
    "SET_NAMES",
    "TASKS",
    "Registration3DConfig",
    "build_head",
    "build_host",
    "collate",
    "format_table",
    "lepard_batch",
    "main",
    "make_test_sets",
    "make_train_pairs",
    "run",
    "set_specs",
    "thresholds",
    "train",
    "versus_baseline",
]

#: task -> ((test set name, data3d overlap preset), ...): the default test sets.
TASKS: Dict[str, Tuple[Tuple[str, str], ...]] = {
    "rigid3d": (("3DMatch-like", "3dmatch"), ("3DLoMatch-like", "3dlomatch")),
    "nonrigid3d": (("4DMatch-like", "4dmatch"), ("4DLoMatch-like", "4dlomatch")),
}

#: Test set name of each overlap preset a ``test_sets`` entry may name, per task.
SET_NAMES: Dict[str, Dict[str, str]] = {
    "rigid3d": {"3dmatch": "3DMatch-like", "3dlomatch": "3DLoMatch-like",
                "partial": "Partial-like"},
    "nonrigid3d": {"4dmatch": "4DMatch-like", "4dlomatch": "4DLoMatch-like"},
}  # fmt: skip

#: Decimals per metric in the printed tables (3 for the others).
DIGITS = {"ms_per_pair": 0, "matches": 1, "hits": 1, "RRE": 1}

#: Row keys in table order (labels depend on the config, see :func:`row_labels`).
ROWS = ("host", "backbone", "steps1", "stepsk", "best4", "best8", "warm", "baseline")

#: The paper's ordering, extended by multi-hypothesis sampling: adjacent rows are compared.
ORDERING = ("host", "backbone", "steps1", "stepsk", "best4", "best8")

#: K of the best-of-K rows (``sample(..., num_samples=K)`` at ``steps`` steps).
BEST_OF = {"best4": 4, "best8": 8}

# 4DMatch's thresholds are in metres at a 0.024 m coarse ground-truth radius; ours is 0.06.
_NONRIGID_SCALE = 2.5


@dataclasses.dataclass(frozen=True)
class Registration3DConfig(RegistrationConfig):
    """Sizes, budget and read-out of the benchmark (lengths in object diameters).

    The read-out fields are :class:`RegistrationConfig`'s, the knobs ``diffreg register``
    takes from a model's saved config; the others size the data, the models and the training.
    points: points per view. superpoints: coarse superpoints per view (farthest point sampling).
    train_pairs: training pairs (shared by every learned row). test_pairs: pairs per test set.
    train_overlap: overlap range of the training pairs (covers both test presets).
    train_rotation_deg, test_rotation_deg: rigid task: the largest rotation between the views
    of a training / test pair (180 = the whole of SO(3)).
    test_sets: the test sets; empty = the task's default (:data:`TASKS`) at
    ``test_rotation_deg``. Each entry is an overlap preset of :data:`SET_NAMES` (rigid3d:
    ``3dmatch`` 30-100 %, ``3dlomatch`` 10-30 %, ``partial`` 30-80 %), optionally with its own
    largest rotation (rigid only): ``"partial@180"`` is named "Partial-like SO(3)",
    ``"3dmatch@60"`` "3DMatch-like <=60deg". Every set has ``test_pairs`` pairs.
    hold_out_scans: keep the real scans (:data:`~diffreg_plugin.bench.data.pairs3d.REAL_SCANS`)
    out of training, so that a real-scan evaluation sees shapes the models never saw.
    iterations, batch_size, lr, warmup: Adam with linear warm-up and cosine decay, gradient
    clipping at 1; the same for host alone and joint training.
    d_model, n_heads, host_layers, knn, voxel_size: the host (and the head's width).
    host_frame: the host's ``position_frame`` ("raw" as Lepard; "pca" or "local": invariant
    to a rotation of either cloud, see :class:`LepardHostConfig`). host_features: its
    ``input_features`` ("ppf"; "fpfh" adds FPFH descriptors, needs open3d).
    head_layers: attention layers of the head. match_radius: coarse ground-truth radius.
    head_matchability: the head's ``matchability_weight``; None = the head's default.
    steps: k of the Diff-Reg(steps=k) row. warm_start_t, warm_steps: the warm-start row.
    threshold: read-out threshold of every learned row (mutual maxima strictly above it).
    ransac_iterations, ransac_tau: the rigid pose solver (3-point hypotheses, inlier distance).
    fitness_candidates, fitness_radius: the hypotheses with the most inliers that the solver
    shortlists, and the distance at which it then scores each on the full views
    (:func:`~diffreg_plugin.geometry.pose_fitness`); 1 = the inlier count alone decides.
    fitness_matchability: weight the head rows' check by each view point's predicted
    matchability, read off the read-out's matrix
    (:func:`~diffreg_plugin.geometry.view_matchability`): contact between regions the head
    leaves unmatched counts against a pose. The host rows keep the plain check (its
    dual-softmax confidences carry no matchability, :func:`pose_check`).
    flow_fitness_radius: non-rigid best of K: the truncation distance of
    :func:`~diffreg_plugin.hypotheses.flow_fitness_score`, the rows' scorer; 0 = the head's
    own scorer (``isometry``, one chain per pair).
    nonrigid_combine: non-rigid best of K with that scorer: "rows" (each superpoint's row from
    the chain whose flow fits best around it) or "best" (one chain per pair).
    icp: refine the learned rows' RANSAC poses with point-to-point ICP on the full views
    (:func:`icp_refine`, as ``diffreg register`` does; the classical baseline always has ICP).
    fpfh_voxel: the FPFH baseline's voxel size. cpd_max_points, cpd_iterations: CPD's caps.
    data_seed: seed of the mesh split and of the training and test pairs.
    """

    train_pairs: int = 1024
    test_pairs: int = 100
    train_overlap: Tuple[float, float] = (0.1, 1.0)
    train_rotation_deg: float = 60.0
    test_rotation_deg: float = 60.0
    test_sets: Tuple[str, ...] = ()
    hold_out_scans: bool = False
    iterations: int = 600
    batch_size: int = 8
    lr: float = 2e-3
    warmup: int = 20
    d_model: int = 72
    n_heads: int = 4
    host_layers: int = 4
    host_frame: str = "raw"
    host_features: str = "ppf"
    head_layers: int = 4
    head_matchability: Optional[float] = None
    knn: int = 16
    match_radius: float = 0.06
    icp: bool = False
    cpd_max_points: int = 256
    cpd_iterations: int = 50
    data_seed: int = 0

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        **RegistrationConfig.BOUNDS, "train_rotation_deg": (0, 180), "test_rotation_deg": (0, 180),
    }  # fmt: skip
    #: switched-off experiments of saved configs (the shipped weights hold them off)
    RETIRED: ClassVar[Mapping[str, tuple]] = {
        "fitness_refit": (False,), "head_self_condition": (None, 0.0),
        "head_wrong_matches": (None, 0.0),
    }  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.host_features not in INPUT_FEATURES:
            raise ValueError(
                f"host_features: expected one of {INPUT_FEATURES}, got {self.host_features!r}"
            )
        if self.host_frame not in POSITION_FRAMES:
            raise ValueError(
                f"host_frame: expected one of {POSITION_FRAMES}, got {self.host_frame!r}"
            )
        for name in ("points", "superpoints", "train_pairs", "test_pairs", "iterations",
                     "batch_size", "steps", "warm_steps", "ransac_iterations", "knn",
                     "fitness_candidates", "cpd_max_points", "cpd_iterations"):  # fmt: skip
            check_int(name, getattr(self, name))
        if self.superpoints < 4 or self.points < self.superpoints:
            raise ValueError(
                f"superpoints: expected 4 <= superpoints <= points, got {self.superpoints} "
                f"superpoints for {self.points} points"
            )
        if self.batch_size > self.train_pairs:
            raise ValueError(
                f"batch_size: {self.batch_size} exceeds train_pairs={self.train_pairs}"
            )
        if not 0 <= self.warm_start_t < 1000 or self.warm_steps > self.warm_start_t + 1:
            raise ValueError(
                f"warm_start_t: expected 0 <= warm_start_t < 1000 with warm_steps <= "
                f"warm_start_t + 1, got {self.warm_start_t} and {self.warm_steps}"
            )
        for name in ("lr", "match_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a number > 0, got {getattr(self, name)!r}")
        if not isinstance(self.test_sets, tuple):
            raise ValueError(f"test_sets: expected a tuple of str, got {self.test_sets!r}")
        for entry in self.test_sets:
            if not isinstance(entry, str):
                raise ValueError(f"test_sets: expected str entries, got {entry!r}")
            _parse_set(entry, self.test_rotation_deg)

    def readout(self) -> RegistrationConfig:
        """The read-out knobs of this config, as ``diffreg register`` takes them."""
        return RegistrationConfig.from_mapping(dataclasses.asdict(self))


def _parse_set(entry: str, default_rotation: float) -> Tuple[str, float, bool]:
    """``"preset[@deg]"`` -> (preset, largest rotation, whether the rotation was given)."""
    preset, at, degrees = entry.partition("@")
    known = sorted({p for names in SET_NAMES.values() for p in names})
    if preset not in known:
        raise ValueError(f"test_sets: unknown preset {preset!r} in {entry!r}; known: {known}")
    if not at:
        return preset, float(default_rotation), False
    try:
        rotation = float(degrees)
    except ValueError:
        rotation = math.nan
    if not 0.0 <= rotation <= 180.0:
        raise ValueError(
            f"test_sets: expected 'preset@degrees' with degrees in [0, 180], got {entry!r}"
        )
    if preset not in SET_NAMES["rigid3d"]:
        raise ValueError(f"test_sets: {entry!r}: a rotation applies to rigid presets only")
    return preset, rotation, True


def set_specs(task: str, cfg: Registration3DConfig) -> List[Tuple[str, str, float]]:
    """(set name, overlap preset, largest rotation) of each test set of ``task``, in order."""
    if not cfg.test_sets:
        return [(name, preset, cfg.test_rotation_deg) for name, preset in TASKS[task]]
    specs = []
    for entry in cfg.test_sets:
        preset, rotation, given = _parse_set(entry, cfg.test_rotation_deg)
        if preset not in SET_NAMES[task]:
            raise ValueError(
                f"test_sets: preset {preset!r} is not a {task} set; known: "
                f"{sorted(SET_NAMES[task])}"
            )
        name = SET_NAMES[task][preset]
        if given:
            name += " SO(3)" if rotation >= 180.0 else f" <={rotation:g}deg"
        specs.append((name, preset, rotation))
    names = [name for name, _, _ in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"test_sets: two entries give the same set: {list(cfg.test_sets)}")
    return specs


#: Quick mode (CI): tiny sizes; runs in seconds per task.
QUICK = dict(
    points=384, superpoints=48, train_pairs=24, test_pairs=6, iterations=40, batch_size=4,
    warmup=5, d_model=48, host_layers=2, head_layers=2, knn=12, steps=3, warm_steps=2,
    ransac_iterations=300, cpd_max_points=128, cpd_iterations=20,
)  # fmt: skip


def thresholds(task: str) -> Dict[str, Any]:
    """The metric thresholds of ``task`` (object diameter = 1), as stated in the results."""
    if task == "rigid3d":
        return {
            "unit": "object diameter = 1",
            "IR": "match distance under the GT transform < 0.1",
            "FMR": "IR > 0.05",
            "RR": "RMSE of the pose over the clean source points < 0.1",
            "RRE_RTE": "median over all pairs (degrees, diameters)",
            "ir": 0.1,
            "fmr": 0.05,
            "rr": 0.1,
        }
    s = _NONRIGID_SCALE
    return {
        "unit": "object diameter = 1; 4DMatch's metre thresholds x 2.5 (coarse GT radius 0.06 "
        "here, 0.024 m in 4DMatch)",
        "IR": "distance of the matched target to the true target < 0.1",
        "NFMR": "3 nearest anchors within 0.25, recovered within 0.1, at the GT correspondences",
        "EPE_AccS_AccR_Outlier": "flow at the GT correspondences; AccS < 0.0625 or 2.5 %, "
        "AccR < 0.125 or 5 %, Outlier > 0.75 or 30 %",
        "ir": 0.04 * s,
        "nfmr_radius": 0.1 * s,
        "nfmr_threshold": 0.04 * s,
        "deformation_scale": s,
    }


def _best_of(task: str, cfg: Registration3DConfig) -> str:
    rows = chain_scorer(task, cfg.readout()).get("combine") == "rows"
    return "rows of" if rows else "best of"


def row_labels(task: str, cfg: Registration3DConfig) -> Dict[str, str]:
    """Printed label of each row key of :data:`ROWS`."""
    return {
        "host": "host alone",
        "backbone": "Diff-Reg(backbone)",
        "steps1": "Diff-Reg(steps=1)",
        "stepsk": f"Diff-Reg(steps={cfg.steps})",
        **{
            row: f"Diff-Reg({_best_of(task, cfg)} {k}, {cfg.steps} steps)"
            for row, k in BEST_OF.items()
        },
        "warm": f"Diff-Reg(warm t={cfg.warm_start_t}, {cfg.warm_steps} steps)",
        "baseline": "FPFH+RANSAC+ICP" if task == "rigid3d" else "CPD (non-rigid)",
    }


# ----- data -------------------------------------------------------------------------------------
def _meshes(split_seed: int, hold_out_scans: bool = False) -> Tuple[List[str], List[str]]:
    train_ids, test_ids = data3d.mesh_split(split_seed)
    # a near-symmetric shape has no unique pose (data3d.NEAR_SYMMETRIC)
    keep = [m for m in test_ids if m not in data3d.NEAR_SYMMETRIC]
    drop = data3d.NEAR_SYMMETRIC | (data3d.REAL_SCANS if hold_out_scans else frozenset())
    return [m for m in train_ids if m not in drop], keep


def lepard_batch(pair: Any, cfg: Registration3DConfig) -> dict:
    """A one-pair Lepard batch (superpoints, masks, ground truth) of a data3d pair (with the
    FPFH descriptors when the host reads them, computed once here)."""
    src, tgt = torch.from_numpy(pair.src), torch.from_numpy(pair.tgt)
    if isinstance(pair, data3d.RigidPair):
        T = torch.from_numpy(pair.transform)[None]
        batch = make_lepard_batch(
            [src], [tgt], T, num_superpoints=cfg.superpoints, match_radius=cfg.match_radius
        )
    else:
        batch = make_lepard_batch(
            [src], [tgt], None, [torch.from_numpy(pair.flow)],
            num_superpoints=cfg.superpoints, match_radius=cfg.match_radius,
        )  # fmt: skip
    return add_fpfh(batch) if cfg.host_features == "fpfh" else batch


def make_train_pairs(task: str, cfg: Registration3DConfig) -> List[Any]:
    """The training pairs (train meshes only), the same for every row and seed."""
    train_ids, _ = _meshes(cfg.data_seed, cfg.hold_out_scans)
    if task == "rigid3d":
        return data3d.make_rigid_pairs(
            train_ids, cfg.train_pairs, tuple(cfg.train_overlap), cfg.points,
            max_rotation_deg=cfg.train_rotation_deg, seed=cfg.data_seed,
        )  # fmt: skip
    return data3d.make_nonrigid_pairs(
        train_ids, cfg.train_pairs, tuple(cfg.train_overlap), cfg.points, seed=cfg.data_seed
    )


def make_test_sets(
    task: str, cfg: Registration3DConfig, pairs: Optional[int] = None, seed: Optional[int] = None
) -> Dict[str, List[Any]]:
    """Test set name -> pairs of the held-out meshes (:func:`set_specs`: each set's overlap
    and rotation range).

    ``pairs`` per set (default ``cfg.test_pairs``); set ``k`` is drawn with seed ``seed + k``
    (default ``cfg.data_seed + 1000``: distinct from the training pairs' seed).
    """
    _, test_ids = _meshes(cfg.data_seed)
    count = cfg.test_pairs if pairs is None else pairs
    first = cfg.data_seed + 1000 if seed is None else seed
    sets = {}
    for k, (name, preset, rotation) in enumerate(set_specs(task, cfg)):
        if task == "rigid3d":
            sets[name] = data3d.make_rigid_pairs(
                test_ids, count, preset, cfg.points, max_rotation_deg=rotation, seed=first + k
            )
        else:
            sets[name] = data3d.make_nonrigid_pairs(
                test_ids, count, preset, cfg.points, seed=first + k
            )
    return sets


def collate(items: Sequence[dict]) -> dict:
    """Stack one-pair Lepard batches into one batch, padding the superpoint dimension.

    Equivalent to calling :func:`make_lepard_batch` on all pairs at once (farthest point
    sampling is per cloud), without running the sampling again.
    """
    out: dict = {}
    for key in items[0]:
        values = [item[key] for item in items]
        if isinstance(values[0], list):
            out[key] = [v for value in values for v in value]
        elif values[0].dim() >= 2:
            length = max(v.shape[1] for v in values)
            padded = []
            for v in values:
                pad = [0, 0] * (v.dim() - 2) + [0, length - v.shape[1]]
                padded.append(torch.nn.functional.pad(v, pad) if length > v.shape[1] else v)
            out[key] = torch.cat(padded)
        else:
            out[key] = torch.cat(values)
    return out


# ----- models -----------------------------------------------------------------------------------
def build_host(cfg: Registration3DConfig, seed: int) -> LepardHost:
    """The reference host with initial weights drawn from ``seed`` (global RNG left as it was)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return LepardHost(
            d_model=cfg.d_model, n_heads=cfg.n_heads, n_layers=cfg.host_layers, knn=cfg.knn,
            voxel_size=cfg.voxel_size, position_frame=cfg.host_frame,
            input_features=cfg.host_features,
        )  # fmt: skip


def build_head(task: str, cfg: Registration3DConfig, seed: int) -> MatchingMatrixDenoiser:
    """The diffusion head (``rigid3d`` or ``deformable3d``), initial weights from ``seed``."""
    name = "rigid3d" if task == "rigid3d" else "deformable3d"
    options = (
        {} if cfg.head_matchability is None else {"matchability_weight": cfg.head_matchability}
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 7919)  # not the host's stream
        return create_denoiser(
            name, feat_dim=cfg.d_model, d_model=cfg.d_model, n_heads=cfg.n_heads,
            n_layers=cfg.head_layers, voxel_size=cfg.voxel_size,
            **options,
        )  # fmt: skip


def train(
    host: torch.nn.Module,
    loss_fn: LepardHostLoss,
    batches: Sequence[dict],
    cfg: Registration3DConfig,
    seed: int = 0,
    *,
    progress: Optional[Callable[[int, float], None]] = None,
) -> Dict[str, Any]:
    """Train ``host`` (wrapped or not) on ``batches`` for ``cfg.iterations`` steps.

    The batch order comes from ``(cfg.data_seed, seed)``, so host alone and joint training of
    one seed see the same batches in the same order. Adam, linear warm-up then cosine decay,
    gradient clipping at 1.

    Args:
        host: the host (wrap it first to train jointly with a head).
        loss_fn: the host's loss module (hooked by wrap when wrapped).
        batches: one-pair batches from :func:`lepard_batch`.
        cfg: the config.
        seed: the training seed (batch order).
        progress: called as ``progress(iteration, loss)`` after every step.

    Returns:
        ``{"seconds", "losses", "diffusion_losses"}``: the wall time of the optimisation loop
        and the per-step total and diffusion losses (the latter empty without a head).
    """
    params = [p for p in host.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    total = cfg.iterations
    schedule = warmup_cosine(optimizer, total, cfg.warmup)
    order = np.random.default_rng([cfg.data_seed, seed, 17])
    host.train()
    losses: List[float] = []
    diffusion: List[float] = []
    start = time.perf_counter()
    for step in range(total):
        idx = order.choice(len(batches), cfg.batch_size, replace=False)
        data = collate([batches[i] for i in idx])
        info = loss_fn(host(data))
        optimizer.zero_grad(set_to_none=True)
        info["loss"].backward()
        clip_grad_norm_(host, 1.0, params)  # a wrapped host's head apart from the host
        optimizer.step()
        schedule.step()
        losses.append(float(info["loss"].detach()))
        if "loss_diffreg" in info:
            diffusion.append(float(info["loss_diffreg"]))
        if progress is not None:
            progress(step, losses[-1])
    seconds = time.perf_counter() - start
    host.eval()
    return {"seconds": seconds, "losses": losses, "diffusion_losses": diffusion}


# ----- per-pair evaluation ----------------------------------------------------------------------
def _rigid_pair_metrics(
    pair: Any, src_c: Tensor, tgt_c: Tensor, R: Tensor, t: Tensor, has_matches: bool
) -> Dict[str, Any]:
    thr = thresholds("rigid3d")
    R_gt = torch.from_numpy(pair.R).double()
    t_gt = torch.from_numpy(pair.t).double()
    clean = torch.from_numpy(pair.src[pair.src_inlier]).double()
    rmse = metrics.registration_rmse(clean, R.double(), t.double(), R_gt, t_gt)
    out = {
        "rmse": rmse,
        "rre": float(metrics.rotation_error_deg(R.double(), R_gt)),
        "rte": float(metrics.translation_error(t.double(), t_gt)),
    }
    if has_matches:
        out["ir"] = metrics.inlier_ratio(src_c.double(), tgt_c.double(), R_gt, t_gt, thr["ir"])
        out["matches"] = int(src_c.shape[0])
        out["hits"] = round(out["ir"] * out["matches"])
    return out


def _nonrigid_pair_metrics(
    pair: Any, data: dict, index: Tensor, anchor_src: Tensor, anchor_tgt: Tensor,
    dense_flow: Optional[Tensor] = None,
) -> Dict[str, Any]:  # fmt: skip
    thr = thresholds("nonrigid3d")
    corr = pair.correspondences
    src_gt = torch.from_numpy(pair.src[corr[:, 0]]).double()
    gt_flow = torch.from_numpy(pair.flow[corr[:, 0]]).double()
    tgt_gt = src_gt + gt_flow
    if dense_flow is None:
        pred = interpolate_flow(anchor_src, anchor_tgt, src_gt)
    else:
        pred = dense_flow[torch.from_numpy(corr[:, 0])].double()
    deform = metrics.deformation_metrics(pred, gt_flow, scale=thr["deformation_scale"])
    # the true target of each matched source superpoint: its point plus the GT flow there
    s_idx = data["src_superpoint_index"][0, index[:, 0]]
    true_tgt = torch.from_numpy(pair.src + pair.flow).double()[s_idx]
    ir = metrics.inlier_ratio_flow(
        anchor_src.double(), anchor_tgt.double(), true_tgt, thr["ir"]
    ) if len(index) else 0.0  # fmt: skip
    out = {
        "ir": ir,
        "matches": int(len(index)),
        "hits": round(ir * len(index)),
        "nfmr": metrics.nfmr(
            anchor_src.double(),
            anchor_tgt.double(),
            src_gt,
            tgt_gt,
            knn=3,
            radius=thr["nfmr_radius"],
            threshold=thr["nfmr_threshold"],
        ),  # fmt: skip
    }
    out.update({k: deform[k] for k in ("EPE", "AccS", "AccR", "Outlier")})
    return out


def _evaluate_host(
    task: str,
    host: torch.nn.Module,
    pairs: Sequence[Any],
    batches: Sequence[dict],
    cfg: Registration3DConfig,
    seed: int,
    tick: Callable[[], None],
    head_estimate: bool = False,
) -> List[Dict[str, Any]]:
    """Per-pair metrics of one learned row: host forward (wrapped or not), read-out, solver
    (``head_estimate``: the read-out is the attached head's, see :func:`pose_check`). A
    best-of-K row's pose is the one its scorer judged (:func:`judged_pose`)."""
    rows = []
    host.eval()
    state = get_state(host) if is_wrapped(host) else None
    same = state is not None and cfg.threshold == state.head.config.x0_threshold
    for pair, batch in zip(pairs, batches):
        start = time.perf_counter()
        if state is not None:
            state.last_sample = None  # this pair's sample, not the previous one's
        with torch.no_grad():
            data = host(dict(batch))
        src_c, tgt_c, index = read_matches(data["conf_matrix_pred"], data, cfg.threshold)
        if task == "rigid3d":
            sample = state.last_sample if state is not None else None
            judged = judged_pose(sample, src_c, tgt_c, index, tau=cfg.ransac_tau,
                                 same_matches=same)  # fmt: skip
            if judged is not None:
                R, t, inliers = judged
            else:
                R, t, inliers = ransac_procrustes(
                    src_c, tgt_c, iterations=cfg.ransac_iterations, tau=cfg.ransac_tau,
                    generator=torch.Generator().manual_seed(int(seed)),
                    **pose_check(cfg.readout(), data, head_estimate),
                )  # fmt: skip
            if cfg.icp and bool(inliers.any()):
                R, t, _ = icp_refine(
                    torch.from_numpy(pair.src), torch.from_numpy(pair.tgt), R, t,
                    max_distance=2 * cfg.voxel_size / 3,
                )  # fmt: skip
            seconds = time.perf_counter() - start
            row = _rigid_pair_metrics(pair, src_c, tgt_c, R, t, True)
        else:
            seconds = time.perf_counter() - start  # the flow is interpolated inside the metric
            row = _nonrigid_pair_metrics(pair, data, index, src_c, tgt_c)
        row["seconds"] = seconds
        rows.append(row)
        tick()
    return rows


def _evaluate_baseline(
    task: str, pairs: Sequence[Any], batches: Sequence[dict], cfg: Registration3DConfig,
    seed: int, tick: Callable[[], None],
) -> List[Dict[str, Any]]:  # fmt: skip
    from diffreg_plugin.bench.baselines import classical3d as baselines3d

    rows = []
    for pair, batch in zip(pairs, batches):
        if task == "rigid3d":
            R, t, seconds = baselines3d.fpfh_ransac(pair.src, pair.tgt, cfg.fpfh_voxel, seed=seed)
            row = _rigid_pair_metrics(
                pair, torch.zeros(0, 3), torch.zeros(0, 3), torch.from_numpy(R),
                torch.from_numpy(t), False,
            )  # fmt: skip
        else:
            flow, seconds = baselines3d.cpd_nonrigid(
                pair.src, pair.tgt, max_points=cfg.cpd_max_points,
                max_iterations=cfg.cpd_iterations, seed=seed,
            )  # fmt: skip
            flow_t = torch.from_numpy(flow)
            # CPD's correspondences: mutual nearest target superpoints of the moved source
            # superpoints within the coarse ground-truth radius (its matches for IR and NFMR)
            s_idx = batch["src_superpoint_index"][0]
            moved = (batch["s_pcd"][0].double() + flow_t[s_idx])[None]
            d = torch.cdist(moved, batch["t_pcd"].double())
            close = torch.exp(-d / cfg.match_radius) * (d < cfg.match_radius)
            src_c, tgt_c, index = read_matches(close, batch, 0.0)
            row = _nonrigid_pair_metrics(pair, batch, index, src_c, tgt_c, dense_flow=flow_t)
        row["seconds"] = seconds
        rows.append(row)
        tick()
    return rows


def aggregate(task: str, per_pair: Sequence[Dict[str, Any]]) -> Dict[str, Optional[float]]:
    """Per-set metrics of one row and seed from its per-pair values."""
    thr = thresholds(task)
    out: Dict[str, Optional[float]] = {}
    has = "ir" in per_pair[0] if per_pair else False
    if task == "rigid3d":
        ir = [p["ir"] for p in per_pair] if has else None
        out["IR"] = float(np.mean(ir)) if has else None
        out["FMR"] = metrics.feature_match_recall(ir, thr["fmr"]) if has else None
        out["hits"] = float(np.mean([p["hits"] for p in per_pair])) if has else None
        out["RR"] = metrics.registration_recall([p["rmse"] for p in per_pair], thr["rr"])
        out["RRE"] = float(np.median([p["rre"] for p in per_pair]))
        out["RTE"] = float(np.median([p["rte"] for p in per_pair]))
    else:
        out["IR"] = float(np.mean([p["ir"] for p in per_pair]))
        out["hits"] = float(np.mean([p["hits"] for p in per_pair]))
        out["NFMR"] = float(np.mean([p["nfmr"] for p in per_pair]))
        for key in ("EPE", "AccS", "AccR", "Outlier"):
            out[key] = float(np.mean([p[key] for p in per_pair]))
    out["matches"] = float(np.mean([p["matches"] for p in per_pair])) if has else None
    out["ms_per_pair"] = 1000.0 * float(np.median([p["seconds"] for p in per_pair]))
    return out


def metric_columns(task: str) -> Tuple[str, ...]:
    """The table's metric columns of ``task`` (the first is the main metric)."""
    if task == "rigid3d":
        return ("RR", "IR", "hits", "FMR", "RRE", "RTE", "matches", "ms_per_pair")
    return ("NFMR", "IR", "hits", "EPE", "AccS", "AccR", "Outlier", "matches", "ms_per_pair")


def train_models(
    task: str,
    cfg: Registration3DConfig,
    seed: int,
    train_batches: Sequence[dict],
    progress: bool = False,
) -> Tuple[LepardHost, LepardHost, MatchingMatrixDenoiser, Dict[str, Any]]:
    """Train (a) the host alone and (b) the same host jointly with the head, from one seed.

    Both hosts start from the same initial weights and see the same batches in the same order
    (:func:`train`); the joint host is wrapped with the ``lepard`` adapter (shadow train mode,
    loss weight 1) for training and returned unwrapped.

    Returns:
        (host_alone, joint_host, head, record) with ``record`` holding per variant the training
        seconds, the first/last tenth's mean loss and the per-step losses.
    """
    record: Dict[str, Any] = {"seed": seed}
    trained = {}
    for variant in ("host_alone", "joint"):
        host, loss_fn = build_host(cfg, seed), LepardHostLoss()
        head = None
        if variant == "joint":
            head = build_head(task, cfg, seed)
            wrap(host, "lepard", head, loss_module=loss_fn, seed=seed)
        bar = Progress(cfg.iterations, f"{task} seed {seed}: train {variant}", progress)
        try:
            info = train(host, loss_fn, train_batches, cfg, seed,
                         progress=lambda i, v, bar=bar: bar.update(f"loss {v:.3f}"))  # fmt: skip
        finally:
            bar.close()
        tenth = max(1, cfg.iterations // 10)
        record[variant] = {
            "seconds": info["seconds"],
            "loss_first": float(np.mean(info["losses"][:tenth])),
            "loss_last": float(np.mean(info["losses"][-tenth:])),
            "losses": info["losses"],
            "diffusion_losses": info["diffusion_losses"],
        }
        trained[variant] = (host, loss_fn, head)
    # the wall clocks above drift with the machine's load: time the two steps interleaved
    record["step_seconds"] = _step_costs(
        {v: trained[v][:2] for v in trained}, collate(list(train_batches[: cfg.batch_size]))
    )
    head = unwrap(trained["joint"][0]).eval()
    return trained["host_alone"][0].eval(), trained["joint"][0].eval(), head, record


def _step_costs(models: Dict[str, Tuple[torch.nn.Module, Any]], batch: dict, rounds: int = 5):
    """Median seconds of one forward + backward of each model, timed in alternation.

    Gradients are discarded (no optimiser step): the models are unchanged.
    """
    times: Dict[str, List[float]] = {name: [] for name in models}
    for _ in range(rounds):
        for name, (host, loss_fn) in models.items():
            host.train()
            start = time.perf_counter()
            loss_fn(host(dict(batch)))["loss"].backward()
            times[name].append(time.perf_counter() - start)
            host.zero_grad(set_to_none=True)
    out = {name: float(np.median(v)) for name, v in times.items()}
    out["ratio_joint_to_host"] = out["joint"] / out["host_alone"]
    return out


def head_rows(
    task: str, cfg: Registration3DConfig, seed: int = 0
) -> Dict[str, Tuple[int, Dict[str, Any]]]:
    """Row key -> (num_steps, sample_kwargs) of the rows that sample with the head."""
    scorer = chain_scorer(task, cfg.readout(), seed)
    return {
        "steps1": (1, {}),
        "stepsk": (cfg.steps, {}),
        **{row: (cfg.steps, {**scorer, "num_samples": k}) for row, k in BEST_OF.items()},
        "warm": (cfg.warm_steps, {"init": "prior", "start_t": cfg.warm_start_t}),
    }


def evaluate_rows(
    task: str,
    host_alone: torch.nn.Module,
    joint_host: torch.nn.Module,
    head: MatchingMatrixDenoiser,
    pairs: Sequence[Any],
    batches: Sequence[dict],
    cfg: Registration3DConfig,
    seed: int,
    tick: Callable[[], None] = lambda: None,
    rows: Sequence[str] = ROWS,
) -> Dict[str, List[Dict[str, Any]]]:
    """Per-pair metrics of every row on one test set.

    The head rows attach the head to the joint host with ``wrap(..., eval_mode="replace")``
    (the plug-in path a user runs) and detach it afterwards.
    """
    results: Dict[str, List[Dict[str, Any]]] = {}
    if "host" in rows:
        results["host"] = _evaluate_host(task, host_alone, pairs, batches, cfg, seed, tick)
    if "backbone" in rows:
        results["backbone"] = _evaluate_host(task, joint_host, pairs, batches, cfg, seed, tick)
    for row, (steps, sample_kwargs) in head_rows(task, cfg, seed).items():
        if row not in rows:
            continue
        wrap(joint_host, "lepard", head, eval_mode="replace", num_steps=steps,
             sample_kwargs=sample_kwargs, seed=seed, threshold=cfg.threshold)  # fmt: skip
        try:
            results[row] = _evaluate_host(
                task, joint_host, pairs, batches, cfg, seed, tick, head_estimate=True
            )
        finally:
            unwrap(joint_host)
    if "baseline" in rows:
        results["baseline"] = _evaluate_baseline(task, pairs, batches, cfg, seed, tick)
    return results


# ----- the runner -------------------------------------------------------------------------------
def load_models(
    task: str, checkpoint: Optional[Path] = None
) -> Tuple[Dict[str, torch.nn.Module], Registration3DConfig, Dict[str, Any]]:
    """A checkpoint's modules (default: the shipped ones), the config they were trained with
    (the metadata's ``"config"``; else the full-mode defaults with the host's width) and the
    metadata."""
    modules, _, metadata = load_pipeline(task, checkpoint)
    saved = metadata.get("config")
    if saved is None:
        return modules, make_config(d_model=int(modules["host"].config.d_model)), metadata
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}
    cfg = Registration3DConfig.from_dict(values)  # retired fields dropped at their off values
    return modules, cfg, metadata


def make_config(quick: bool = False, **overrides: Any) -> Registration3DConfig:
    """The full-mode config, or the quick one, with ``overrides`` (strict keys)."""
    base = Registration3DConfig()
    if quick:
        base = base.replace(**QUICK)
    for key in ("train_overlap", "test_sets"):  # lists (JSON, argparse) -> the tuple fields
        if isinstance(overrides.get(key), list):
            overrides[key] = tuple(overrides[key])
    return base.replace(**overrides) if overrides else base


def run(
    task: str,
    quick: bool = False,
    seeds: Optional[Sequence[int]] = None,
    *,
    out: Optional[Path] = None,
    progress: bool = True,
    figure: bool = True,
    verbose: bool = True,
    threads: Optional[int] = 1,
    save_models: Optional[Path] = None,
    **overrides: Any,
) -> Dict[str, Any]:
    """Run the benchmark of ``task``: train, evaluate every row on both test sets, report.

    Args:
        task: ``"rigid3d"`` or ``"nonrigid3d"``.
        quick: the tiny CI configuration (:data:`QUICK`).
        seeds: training seeds (each trains host alone and host + head); None = (0,) in quick
            mode, (0, 1) in full mode. The classical baseline, which has nothing to train,
            runs once, with the first seed (RANSAC's seed, CPD's subsampling); its label says
            so when there are several seeds.
        out: folder for ``registration3d_<task>[_quick].json`` and ``.png``; None = no files.
        progress: progress bars (tqdm if installed, else a line every 10 %) on stderr.
        figure: write the PNG (needs matplotlib; skipped with a note when it is missing).
        verbose: print the table to stdout.
        threads: torch intra-op threads during the run (restored afterwards); None = leave
            the setting alone. The tensors are small: on a shared 2-core machine a second
            thread mostly waits (a quick run took 9 times longer with 2 threads than with 1).
        save_models: a folder: save the first seed's models there as ``<task>.pt`` (the
            format of :mod:`~diffreg_plugin.bench.runners.train_demo_weights`, which writes the same
            file for the same config and seed).
        **overrides: fields of :class:`Registration3DConfig` (e.g. ``iterations=60``).

    Returns:
        The result dict (what the JSON holds): ``task``, ``config``, ``seeds``, ``thresholds``,
        ``labels``, ``sets`` (per test set and row: ``per_seed`` metrics, ``mean``, ``spread``,
        and ``per_pair`` values), ``training`` (per seed: seconds and losses of host alone
        and joint), ``ordering`` (the paper's claimed order checked on the main metric) and
        ``wall_clock_s``.
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {sorted(TASKS)}, got {task!r}")
    seeds = tuple((0,) if quick else (0, 1)) if seeds is None else tuple(int(s) for s in seeds)
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds: expected distinct ints >= 0, got {seeds!r}")
    cfg = make_config(quick, **overrides)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        result = _run(task, quick, seeds, cfg, progress, save_models)
    finally:
        torch.set_num_threads(previous)
    if verbose:
        print(format_table(result))
    if out is not None:
        write_outputs(result, Path(out), figure=figure, verbose=verbose)
    return result


def _run(
    task: str,
    quick: bool,
    seeds: Tuple[int, ...],
    cfg: Registration3DConfig,
    progress: bool,
    save_models: Optional[Path] = None,
) -> Dict[str, Any]:
    wall = time.perf_counter()
    labels = row_labels(task, cfg)

    train_pairs = make_train_pairs(task, cfg)
    train_batches = [lepard_batch(p, cfg) for p in train_pairs]
    test_sets = make_test_sets(task, cfg)
    specs = {name: (preset, rotation) for name, preset, rotation in set_specs(task, cfg)}
    test_batches = {name: [lepard_batch(p, cfg) for p in ps] for name, ps in test_sets.items()}
    n_test = sum(len(ps) for ps in test_sets.values())

    per_seed: Dict[str, Dict[str, List[Dict[str, Any]]]] = {
        name: {row: [] for row in ROWS} for name in test_sets
    }
    per_pair: Dict[str, Dict[str, List[List[Dict[str, Any]]]]] = {
        name: {row: [] for row in ROWS} for name in test_sets
    }
    training: List[Dict[str, Any]] = []
    for seed in seeds:
        host_alone, joint_host, head, record = train_models(task, cfg, seed, train_batches,
                                                            progress)  # fmt: skip
        training.append(record)
        if save_models is not None and seed == seeds[0]:
            from diffreg_plugin.bench.runners.train_demo_weights import save_trained

            models = (host_alone, joint_host, head)
            save_trained(task, cfg, seed, models, record, Path(save_models),
                         time.perf_counter() - wall)  # fmt: skip
        n_rows = len(ROWS) - (seed != seeds[0])
        bar = Progress(n_test * n_rows, f"{task} seed {seed}: evaluate", progress)
        for name, pairs in test_sets.items():
            rows = ROWS if seed == seeds[0] else tuple(r for r in ROWS if r != "baseline")
            results = evaluate_rows(
                task, host_alone, joint_host, head, pairs, test_batches[name], cfg, seed,
                bar.update, rows=rows,
            )  # fmt: skip
            for row in rows:
                per_seed[name][row].append(aggregate(task, results[row]))
                per_pair[name][row].append(results[row])
        bar.close()

    if len(seeds) > 1:
        labels["baseline"] += f" (1 run, seed {seeds[0]})"
    sets: Dict[str, Any] = {}
    for name in test_sets:
        sets[name] = {
            "pairs": len(test_sets[name]),
            "overlap_mean": float(np.mean([p.overlap for p in test_sets[name]])),
            "preset": specs[name][0],
            "max_rotation_deg": specs[name][1] if task == "rigid3d" else None,
            "rows": {
                row: {
                    "label": labels[row],
                    "per_seed": per_seed[name][row],
                    **summarize_seeds(per_seed[name][row]),
                    "per_pair": per_pair[name][row],
                }
                for row in ROWS
            },
        }
    result: Dict[str, Any] = {
        "task": task,
        "quick": quick,
        "seeds": list(seeds),
        "config": cfg.to_dict(),
        "thresholds": thresholds(task),
        "labels": labels,
        "data": {
            "train_meshes": _meshes(cfg.data_seed, cfg.hold_out_scans)[0],
            "test_meshes": _meshes(cfg.data_seed)[1],
            "train_pairs": len(train_pairs),
            "train_overlap_mean": float(np.mean([p.overlap for p in train_pairs])),
        },
        "sets": sets,
        "training": training,
    }
    result["ordering"] = ordering(result)
    result["versus_baseline"] = versus_baseline(result)
    result["wall_clock_s"] = time.perf_counter() - wall
    return result


def per_pair_main(task: str, pairs: Sequence[Dict[str, Any]]) -> List[float]:
    """The main metric of each pair: rigid 1.0 when registered (RMSE < RR threshold), else
    0.0 (their mean is RR); non-rigid the pair's NFMR (their mean is NFMR)."""
    if task == "rigid3d":
        limit = thresholds(task)["rr"]
        return [float(p["rmse"] < limit) for p in pairs]
    return [float(p["nfmr"]) for p in pairs]


def ordering(result: Dict[str, Any], resamples: int = 1000) -> Dict[str, Any]:
    """Each adjacent step of :data:`ORDERING` on the main metric, per set, with a CI.

    The paper's order host < backbone < steps=1 < steps=k, extended by best of 4 < best of 8.
    For each step, a paired bootstrap over the test pairs (the per-pair values averaged over
    seeds, the same resampled pairs for both rows, :func:`paired_bootstrap`) gives the
    difference and its 95 % interval. A step "holds" when the difference is >= 0, is
    "resolved" when the interval lies above 0 and "falls" when it lies below 0.

    The same steps on the GT hits (ground-truth matches among the read-out matches) go to
    ``hits_steps`` when every row has them: they judge the matches where the main metric
    sits at its floor (a pose from a few coarse matches in a small overlap misses RR's
    threshold however many of them are right).
    """
    task = result["task"]
    main = metric_columns(task)[0]
    checks = {}
    for name, block in result["sets"].items():
        rows = block["rows"]
        chain = [r for r in ORDERING if r in rows and rows[r]["per_pair"]]
        main_steps = _ordered_steps(rows, chain, lambda p: per_pair_main(task, p), resamples)
        checks[name] = {"metric": main, "steps": main_steps, "pairs": block["pairs"]}
        if all("hits" in q for r in chain for seed in rows[r]["per_pair"] for q in seed):
            checks[name]["hits_steps"] = _ordered_steps(
                rows, chain, lambda p: [float(q["hits"]) for q in p], resamples
            )
    return checks


def _ordered_steps(
    rows: Mapping[str, Any],
    chain: Sequence[str],
    values: Callable[[Sequence[Dict[str, Any]]], List[float]],
    resamples: int,
) -> List[Dict[str, Any]]:
    """Paired-bootstrap steps between adjacent rows of ``chain`` on one per-pair value."""
    out = []
    for a, b in zip(chain, chain[1:]):
        va = np.array([values(p) for p in rows[a]["per_pair"]])
        vb = np.array([values(p) for p in rows[b]["per_pair"]])
        ci = paired_bootstrap(vb, va, lambda v: v.mean(1), resamples, seed=0)
        out.append({
            "from": a, "to": b, "delta": ci["delta"], "lo": ci["lo"], "hi": ci["hi"],
            "holds": ci["delta"] >= 0, "resolved": ci["lo"] > 0, "falls": ci["hi"] < 0,
        })  # fmt: skip
    return out


def versus_baseline(result: Dict[str, Any], resamples: int = 1000) -> Dict[str, Any]:
    """Every learned row minus the classical baseline on the main metric, per set, with a CI.

    The paired bootstrap of :func:`ordering`; the baseline ran once (the first seed), so its
    per-pair values stand for every seed.
    """
    task = result["task"]
    out: Dict[str, Any] = {}
    for name, block in result["sets"].items():
        rows = block["rows"]
        if not rows.get("baseline", {}).get("per_pair"):
            continue
        base = np.array([per_pair_main(task, p) for p in rows["baseline"]["per_pair"]])
        out[name] = {}
        for row in ROWS:
            if row == "baseline" or not rows.get(row, {}).get("per_pair"):
                continue
            values = np.array([per_pair_main(task, p) for p in rows[row]["per_pair"]])
            tiled = np.repeat(base[:1], len(values), axis=0)
            ci = paired_bootstrap(values, tiled, lambda v: v.mean(1), resamples, seed=0)
            out[name][row] = {k: ci[k] for k in ("delta", "lo", "hi")}
    return out


def format_table(
    result: Dict[str, Any], rows: Sequence[str] = ROWS, title: Optional[str] = None
) -> str:
    """The result as plain-text tables: one per test set, rows x metrics, mean ± spread."""
    task = result["task"]
    cols = metric_columns(task)
    n = len(result["seeds"])
    lines = [
        f"{title or task}: seeds {result['seeds']}"
        + (" (± = standard deviation over seeds)" if n > 1 else "")
        + f", {result['config']['iterations']} training iterations on "
        f"{result['data']['train_pairs']} training pairs, wall clock "
        f"{result.get('wall_clock_s', float('nan')):.0f} s",
        "thresholds: " + "; ".join(
            f"{k} {v}" for k, v in result["thresholds"].items() if isinstance(v, str)
        ),
    ]  # fmt: skip
    for name, block in result["sets"].items():
        table = block["rows"]
        cells = [[table[r]["label"]] + [
            format_cell(table[r]["mean"][c], table[r]["spread"][c], DIGITS.get(c, 3))
            for c in cols
        ] for r in rows]  # fmt: skip
        head = ["row"] + [c.replace("ms_per_pair", "ms/pair") for c in cols]
        lines.append("")
        lines.append(
            f"{name}: {block['pairs']} test pairs, mean overlap {block['overlap_mean']:.2f}"
        )
        lines += format_grid(head, cells)
        order = result.get("ordering", {}).get(name)
        if order:
            for metric, key in ((order["metric"], "steps"), ("GT hits", "hits_steps")):
                if key not in order:
                    continue
                lines.append(f"order on {metric} (paired bootstrap 95 % CI over the pairs):")
                for s in order[key]:
                    mark = "resolved" if s["resolved"] else "falls" if s["falls"] else "within CI"
                    lines.append(
                        f"  {s['from']} -> {s['to']}: {s['delta']:+.3f} "
                        f"[{s['lo']:+.3f}, {s['hi']:+.3f}] ({mark})"
                    )
        versus = result.get("versus_baseline", {}).get(name)
        if versus and order:
            lines.append(f"minus the baseline on {order['metric']} (paired bootstrap 95 % CI):")
            lines += [
                f"  {row}: {ci['delta']:+.3f} [{ci['lo']:+.3f}, {ci['hi']:+.3f}]"
                for row, ci in versus.items()
            ]
    if result.get("training"):
        lines.append("")
        lines.append("training wall clock (s), host alone vs joint: " + ", ".join(
            f"seed {t['seed']}: {t['host_alone']['seconds']:.0f} vs {t['joint']['seconds']:.0f}"
            for t in result["training"]
        ))  # fmt: skip
        costs = [t["step_seconds"] for t in result["training"] if "step_seconds" in t]
        if costs:
            lines.append("one training step (forward + backward, interleaved median): " + ", ".join(
                f"{c['host_alone'] * 1000:.0f} ms vs {c['joint'] * 1000:.0f} ms "
                f"(x{c['ratio_joint_to_host']:.2f})" for c in costs
            ))  # fmt: skip
    return "\n".join(lines)


def write_outputs(
    result: Dict[str, Any], out: Path, *, figure: bool = True, verbose: bool = True
) -> Dict[str, Path]:
    """Write the JSON (every number) and, with matplotlib, the PNG bar chart."""
    out.mkdir(parents=True, exist_ok=True)
    stem = f"registration3d_{result['task']}" + ("_quick" if result["quick"] else "")
    paths = {"json": out / f"{stem}.json"}
    write_json(paths["json"], jsonable(result))
    if figure:
        try:
            from diffreg_plugin.bench import figures

            paths["png"] = figures.bar_chart(result, out / f"{stem}.png")
        except ImportError as err:
            print(f"no figure: {err}", file=sys.stderr)
    if verbose:
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return paths


def main(args: Any) -> int:
    """``diffreg bench rigid3d|nonrigid3d`` (options parsed by the CLI)."""
    options = {"iterations": "iterations", "test_pairs": "test_pairs", "test_sets": "test_sets",
               "train_rotation": "train_rotation_deg", "host_frame": "host_frame",
               "host_features": "host_features",
               "fitness_candidates": "fitness_candidates",
               "flow_fitness_radius": "flow_fitness_radius",
               "nonrigid_combine": "nonrigid_combine"}  # fmt: skip
    overrides = {
        field: value for key, field in options.items()
        if (value := getattr(args, key, None)) is not None
    }  # fmt: skip
    for flag in ("hold_out_scans", "icp"):
        if getattr(args, flag, False):
            overrides[flag] = True
    if getattr(args, "fitness_unweighted", False):
        overrides["fitness_matchability"] = False
    run(args.task, quick=args.quick, seeds=args.seeds, out=args.out,
        progress=not getattr(args, "no_progress", False),
        save_models=getattr(args, "save_models", None), **overrides)  # fmt: skip
    return 0
