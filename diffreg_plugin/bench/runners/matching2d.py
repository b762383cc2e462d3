"""The 2D image matching benchmark: an ELoFTR-style host, the ``image2d`` head, and SIFT.

``run(quick, seeds, out)`` measures, in one run, on the same data and with the same training
budget (steps, batch, batch order, AdamW with warm-up + cosine decay) and seeds for every
learned row:

=======================  ================================================================
row                      what it is
=======================  ================================================================
host alone               :class:`~diffreg_plugin.hosts.eloftr.ELoFTRHost` trained with
                         its own loss only (coarse focal + fine L2)
Diff-Reg(backbone)       the same host (same initial weights, same batches) trained jointly
                         with the ``image2d`` head through ``wrap(host, "eloftr", head,
                         loss_module=loss)``; evaluated with the head detached (its own
                         coarse matches)
Diff-Reg(steps=1)        that host with the head attached (``eval_mode="replace"``),
                         sampling from noise; the head's matrix is written back into
                         ``data['conf_matrix']``, the matches re-derived with the host's
                         ``get_coarse_match``, so the fine stage refines the head's matches
Diff-Reg(steps=k)        the same with k steps
warm start               init = the host's own coarse matrix (``sample_kwargs={"init":
                         "prior"}``) noised to ``warm_t``, ``warm_steps`` steps
GT diagnostic            init = the ground-truth matrix ``conf_matrix_gt`` noised to
                         ``gt_t``, ``warm_steps`` steps: uses the ground truth, a ceiling of
                         what the head can read from its input, not a method
remedy (backbone)        a third host trained jointly (same budget) with a head whose
                         diffusion loss noises, for a ``remedy_prob`` share of the items,
                         the host's detached coarse matrix instead of the ground truth (t
                         uniform in [0, warm_t]; the target stays the ground truth):
                         :class:`HostPredictionImage2D`. Head detached.
remedy (warm start)      that host + head, warm-started from the host's matrix exactly as in
                         training (noised to ``warm_t``, ``warm_steps`` steps): sampling on
                         the head's own kind of input, no ground truth
SIFT + RANSAC            kornia SIFT + mutual NN + ratio test, the same seeded RANSAC
=======================  ================================================================

Data (:mod:`~diffreg_plugin.bench.data.images2d`): homography pairs of real scikit-image photos,
split
by photo (the test photos, both motorcycle views included, are never seen in training), and
the real Middlebury motorcycle stereo pair (``skimage.data.stereo_motorcycle()``) with its
ground-truth disparity and calibration.

Metrics. Homography pairs: the homography from the final (fine) matches by seeded kornia
RANSAC (:func:`~diffreg_plugin.bench.baselines.classical2d.estimate_homography`), mean corner error
(HPatches protocol), AUC at 3/5/10 px; coarse-match precision = the share of the host's coarse
matches ``mkpts0_c -> mkpts1_c`` within ``coarse_px`` (one cell, Chebyshev) of the GT warp (a
pair without matches counts 0; for SIFT its matches before RANSAC); time per pair = median
wall time of matching + RANSAC. Stereo pair: precision of the fine matches against the GT
disparity (``stereo_px``), and the relative pose by the essential matrix (seeded RANSAC,
cheirality), rotation and translation-direction angles against ``R = I``, ``t = (-B, 0, 0)``.

Confidence intervals: a paired bootstrap over the test pairs (fixed seed) of the difference of
each row against Diff-Reg(backbone), and of Diff-Reg(backbone) against the host alone, for
AUC@5, AUC@10 and coarse precision: the pairs are resampled, the statistic of both rows is
recomputed on the resample per seed and the difference averaged over seeds; 95 % percentile
intervals. The spread over seeds (standard deviation) is given next to every mean.

Budget: the full mode (128 px images, 16 x 16 coarse cells, batch 4, 220 steps per learned row,
seeds 0 and 1, 48 test pairs) took 29 minutes on the shared 2-core machine (one thread; a
training step about 1.0-1.5 s, host alone and joint alike); ``--quick`` takes seconds.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from diffreg_plugin import metrics
from diffreg_plugin._checks import check_tensor
from diffreg_plugin._io import atomic_path, write_json
from diffreg_plugin.bench.baselines.classical2d import (
    estimate_homography,
    estimate_relative_pose,
    sift_homography,
    sift_match,
)
from diffreg_plugin.bench.data import images2d as data2d
from diffreg_plugin.bench.reporting import (
    Progress,
    format_cell,
    format_grid,
    jsonable,
    paired_bootstrap,
    summarize_seeds,
)
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.config import Config
from diffreg_plugin.denoiser import LossOutput, create_denoiser
from diffreg_plugin.diffusion import q_sample
from diffreg_plugin.heads.image2d import Image2DDenoiser
from diffreg_plugin.hosts.eloftr import (
    ELoFTRHost,
    ELoFTRHostConfig,
    ELoFTRHostLoss,
    match_pair,
    spvs_coarse,
    train_host,
)
from diffreg_plugin.wrap import get_state, unwrap, wrap

__all__ = [
    "CI_METRICS",
    "HOMOGRAPHY_COLUMNS",
    "QUICK",
    "ROWS",
    "STEREO_COLUMNS",
    "HostPredictionImage2D",
    "Matching2DConfig",
    "auc_rows",
    "format_table",
    "make_config",
    "paired_bootstrap",
    "row_labels",
    "run",
    "write_outputs",
]

#: Decimals per metric in the printed tables (3 for the others).
DIGITS = {"ms_per_pair": 0, "matches": 1, "rot_err": 2, "t_err": 2}

ROWS = (
    "host", "backbone", "steps1", "stepsk", "warm", "gt_diag", "remedy_backbone", "remedy_warm",
    "sift",
)  # fmt: skip
LEARNED = ROWS[:-1]
HOMOGRAPHY_COLUMNS = ("AUC@3", "AUC@5", "AUC@10", "precision", "matches", "ms_per_pair")
STEREO_COLUMNS = ("precision", "matches", "rot_err", "t_err")
CI_METRICS = ("AUC@5", "AUC@10", "precision")
AUC_THRESHOLDS = (3.0, 5.0, 10.0)
REFERENCE = "backbone"  # every CI is a difference against this row (and backbone vs host)


# ----- configuration ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Matching2DConfig(Config):
    """Options of the 2D matching benchmark (full mode; :data:`QUICK` overrides some).

    size: side of the square homography images (a multiple of 32; coarse grid size / 8).
    batch_size, iterations, lr, weight_decay, warmup: the training budget of every learned
        row (AdamW, linear warm-up then cosine decay, gradient clipping at 1).
    test_pairs: held-out homography pairs.
    host: :class:`~diffreg_plugin.hosts.eloftr.ELoFTRHostConfig` overrides (its seed is
        the run's seed).
    head_d_model, head_layers, head_heads: the ``image2d`` head. head_read_skip,
        head_read_skip_radius: its ``read_skip`` / ``read_skip_radius`` (the likelihood of the
        noisy input added to the logits, pooled over same-displacement neighbours; without it
        the head ignored its input above t of about 200 and more steps could not help).
    steps: the k of Diff-Reg(steps=k). warm_steps, warm_t: the warm starts (host matrix and
        remedy). gt_t: the noise level of the GT diagnostic (its steps are ``warm_steps``).
    remedy_prob: share of training items whose diffusion input is the noised host matrix.
    ransac_px: homography RANSAC inlier threshold; pose_ransac_px: essential-matrix RANSAC.
    coarse_px: coarse-match precision threshold (pixels, Chebyshev; 8 = one coarse cell).
    stereo_px: fine-match precision threshold on the stereo pair.
    stereo_scale, stereo_size: the stereo pair's resize factor and crop (H, W).
    threshold: the coarse confidence threshold of every learned row at evaluation (the host's
        own matrix and the head's written-back one alike); None = the host's ``thr`` (0.2,
        ELoFTR's default).
    sift_features: SIFT keypoints per image. bootstrap, bootstrap_seed: paired bootstrap.
    data_seed: fixes the training pairs, their order and the test pairs.
    """

    size: int = 128
    batch_size: int = 4
    iterations: int = 220
    lr: float = 1e-3
    weight_decay: float = 1e-2
    warmup: int = 30
    test_pairs: int = 48
    host: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    head_d_model: int = 64
    head_layers: int = 4
    head_heads: int = 4
    head_read_skip: bool = True
    head_read_skip_radius: int = 1
    steps: int = 4
    warm_steps: int = 2
    warm_t: int = 300
    gt_t: int = 300
    remedy_prob: float = 0.5
    ransac_px: float = 3.0
    pose_ransac_px: float = 1.0
    coarse_px: float = 8.0
    stereo_px: float = 1.0
    stereo_scale: float = 1.0 / 3.0
    stereo_size: Tuple[int, int] = (160, 224)
    threshold: Optional[float] = None
    sift_features: int = 512
    bootstrap: int = 1000
    bootstrap_seed: int = 0
    data_seed: int = 1234

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.size < 32 or self.size % 32:
            raise ValueError(f"size: expected a multiple of 32, got {self.size}")
        for name in ("batch_size", "iterations", "test_pairs", "steps", "warm_steps", "bootstrap"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.threshold is not None and not 0 <= self.threshold < 1:
            raise ValueError(f"threshold: expected None or in [0, 1), got {self.threshold}")
        if not 0 <= self.remedy_prob <= 1:
            raise ValueError(f"remedy_prob: expected in [0, 1], got {self.remedy_prob}")
        for name in ("warm_t", "gt_t"):
            if not 0 <= getattr(self, name) < 1000:
                raise ValueError(f"{name}: expected in [0, 1000), got {getattr(self, name)}")


QUICK = dict(size=64, batch_size=2, iterations=2, warmup=1, test_pairs=3, head_d_model=32,
             head_layers=2, head_heads=2, steps=2, warm_steps=1, bootstrap=200,
             stereo_scale=1.0 / 6.0, stereo_size=(64, 96), sift_features=256,
             host=dict(backbone="tiny", d_model=32, n_heads=2, n_layers=2, fine_dim=16,
                       fine_heads=2, fine_layers=1, fine_window=5,
                       train_pad_num_gt_min=8, thr=0.0))  # fmt: skip
"""Quick (CI) overrides: 64 px images, tiny host and head, two training steps; coarse threshold
0 (every mutual nearest neighbour), so that the untrained rows still produce matches."""


def make_config(quick: bool = False, **overrides: Any) -> Matching2DConfig:
    """The full-mode config, or the quick one, with ``overrides`` (strict keys)."""
    cfg = Matching2DConfig()
    if quick:
        cfg = cfg.replace(**QUICK)
    return cfg.replace(**overrides) if overrides else cfg


def host_config(cfg: Matching2DConfig, seed: int) -> ELoFTRHostConfig:
    """The reference host's config of this benchmark (``cfg.host`` overrides, ``seed``)."""
    return ELoFTRHostConfig().replace(**dict(cfg.host), seed=int(seed))


def homography_config(cfg: Matching2DConfig) -> data2d.HomographyConfig:
    """The pair generator: square images of ``cfg.size``, photos resized to twice that."""
    return data2d.HomographyConfig(size=(cfg.size, cfg.size), base_side=2 * cfg.size)


# ----- the remedy: a head trained on noised host predictions -------------------------------------
class HostPredictionImage2D(Image2DDenoiser):
    """An ``image2d`` head whose training also denoises the host's own coarse matrix.

    ``training_loss`` draws, per item, with probability ``prior_prob``, the clean input of the
    forward process from ``cond.prior`` (the host's detached ``conf_matrix``, which the
    ``eloftr`` adapter passes) at a timestep uniform in ``[0, prior_max_t]``; the other items
    noise the ground truth at a timestep uniform in ``[0, T)`` as usual. The target is always
    the ground truth. So the warm start ``sample(cond, init=host_matrix, start_t=prior_max_t)``
    meets at inference the input distribution it was trained on. The weights and config are
    those of a plain ``image2d`` head (copy them into one with :meth:`as_plain` to save or
    evaluate).

    Args:
        config, overrides: as :class:`~diffreg_plugin.heads.image2d.Image2DDenoiser`.
        prior_prob: share of items denoising the host's matrix (0 = a plain head).
        prior_max_t: the largest timestep of those items (the warm start's ``start_t``).
    """

    def __init__(
        self,
        config: Optional[Any] = None,
        *,
        prior_prob: float = 0.5,
        prior_max_t: int = 300,
        **overrides: Any,
    ) -> None:
        super().__init__(config, **overrides)
        if not 0 <= prior_prob <= 1:
            raise ValueError(f"prior_prob: expected in [0, 1], got {prior_prob}")
        if not 0 <= prior_max_t < self.config.num_timesteps:
            raise ValueError(
                f"prior_max_t: expected in [0, {self.config.num_timesteps}), got {prior_max_t}"
            )
        self.prior_prob = float(prior_prob)
        self.prior_max_t = int(prior_max_t)

    def training_loss(
        self,
        cond: MatchingCondition,
        target: Tensor,
        *,
        t: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
    ) -> LossOutput:
        """The diffusion loss with host-prediction inputs (see the class docstring).

        Args:
            cond: the condition; ``cond.prior`` (B, M, N) is the host's matrix (without it,
                or with ``prior_prob=0``, this is the plain loss).
            target: the ground-truth matrix (B, M, N), 0/1.
            t: timesteps (B,) int64, or None (drawn as described).
            generator: the random source of t, the branch choice and the noise.

        Returns:
            ``LossOutput(loss, x0_pred, t)``.
        """
        B, M, N = cond.shape
        if cond.prior is None or self.prior_prob == 0 or M == 0 or N == 0:
            return super().training_loss(cond, target, t=t, generator=generator)
        self.check_condition(cond)
        check_tensor("target", target, (B, M, N))
        device = cond.device
        gdev = generator.device if generator is not None else device
        pair = cond.pair_mask
        x0 = target.to(cond.dtype).masked_fill(~pair, 0.0)
        use_prior = (torch.rand(B, generator=generator, device=gdev) < self.prior_prob).to(device)
        if t is None:
            t_gt = torch.randint(0, self.config.num_timesteps, (B,), generator=generator,
                                 device=gdev).to(device)  # fmt: skip
            t_pr = torch.randint(0, self.prior_max_t + 1, (B,), generator=generator,
                                 device=gdev).to(device)  # fmt: skip
            t = torch.where(use_prior, t_pr, t_gt)
        prior = cond.prior.detach().to(cond.dtype).masked_fill(~pair, 0.0)
        clean = torch.where(use_prior[:, None, None], prior, x0)
        x_t = q_sample(
            clean, t, self.config.noise, schedule=self.schedule, generator=generator,
            rigid_eta=self.config.rigid_eta,
        ).x_t  # fmt: skip
        out = self(x_t, t, cond)
        loss = self._loss_fn(out.matrix, x0, cond.mask0, cond.mask1, **self._loss_kwargs())
        return LossOutput(loss, out.matrix, t)

    def as_plain(self) -> Image2DDenoiser:
        """A plain ``image2d`` head with these weights (registered, so it can be saved)."""
        plain = create_denoiser("image2d", config=self.config)
        plain.load_state_dict(self.state_dict(), strict=True)
        return plain.to(next(self.parameters()).device).train(self.training)


# ----- statistics ---------------------------------------------------------------------------------
def auc_rows(errors: np.ndarray, threshold: float) -> np.ndarray:
    """Vectorised :func:`~diffreg_plugin.metrics.homography_auc` over the rows of ``errors``.

    Args:
        errors: (R, P) non-negative errors (inf / NaN = failure), one set of P pairs per row.
        threshold: the AUC threshold (> 0).

    Returns:
        (R,) AUC in [0, 1] (equal to ``metrics.homography_auc(errors[r], [threshold])``).
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 2:
        raise ValueError(f"errors: expected (R, P), got shape {e.shape}")
    if not threshold > 0:
        raise ValueError(f"threshold: expected > 0, got {threshold}")
    R, P = e.shape
    if P == 0:
        return np.zeros(R)
    e = np.sort(np.where(np.isnan(e), np.inf, e), axis=1)
    inside = e < threshold  # a prefix of each sorted row
    prev = np.concatenate([np.zeros((R, 1)), e[:, :-1]], axis=1)
    rank = np.arange(1, P + 1, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        seg = np.where(inside, (e - prev) * (2 * rank - 1) / (2 * P), 0.0).sum(1)
    n = inside.sum(1)
    last = np.where(n > 0, e[np.arange(R), np.maximum(n - 1, 0)], 0.0)
    return (seg + (threshold - last) * n / P) / threshold


def _statistic(metric: str) -> Callable[[np.ndarray], np.ndarray]:
    """(R, P) per-pair values -> (R,) statistic: an AUC of corner errors, or a mean."""
    if metric.startswith("AUC@"):
        tau = float(metric[4:])
        return lambda v: auc_rows(v, tau)
    return lambda v: np.asarray(v, dtype=np.float64).mean(1)


# ----- models -------------------------------------------------------------------------------------
def build_host(cfg: Matching2DConfig, seed: int) -> ELoFTRHost:
    """The host with the seed's initial weights (the same for every variant of a seed)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ELoFTRHost(host_config(cfg, seed))


def build_head(cfg: Matching2DConfig, seed: int, remedy: bool = False) -> Image2DDenoiser:
    """The ``image2d`` head (or the remedy's, same architecture and initial weights)."""
    radius = cfg.head_read_skip_radius if cfg.head_read_skip else 0
    options = dict(feat_dim=host_config(cfg, seed).d_model, d_model=cfg.head_d_model,
                   n_layers=cfg.head_layers, n_heads=cfg.head_heads, agg_size=1,
                   warm_start_t=cfg.warm_t, read_skip=cfg.head_read_skip,
                   read_skip_radius=radius)  # fmt: skip
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(10_000 + seed)
        if remedy:
            return HostPredictionImage2D(prior_prob=cfg.remedy_prob, prior_max_t=cfg.warm_t,
                                         **options)  # fmt: skip
        return create_denoiser("image2d", **options)


def make_train_batches(cfg: Matching2DConfig) -> List[Dict[str, Any]]:
    """``iterations`` batches of training pairs (training photos only), fixed by data_seed."""
    pairs = data2d.HomographyPairs("train", cfg.iterations * cfg.batch_size, seed=cfg.data_seed,
                                   config=homography_config(cfg))  # fmt: skip
    B = cfg.batch_size
    keys = ("image0", "image1", "H_0to1")
    batches = []
    for k in range(cfg.iterations):
        items = [{key: pairs[k * B + i][key] for key in keys} for i in range(B)]
        batches.append(data2d.collate_pairs(items))
    return batches


def make_test_pairs(cfg: Matching2DConfig) -> List[Dict[str, Any]]:
    """Held-out homography pairs (test photos only), fixed by data_seed."""
    pairs = data2d.HomographyPairs("test", cfg.test_pairs, seed=cfg.data_seed + 1,
                                   config=homography_config(cfg))  # fmt: skip
    return [pairs[k] for k in range(cfg.test_pairs)]


def train_variant(
    variant: str,
    cfg: Matching2DConfig,
    seed: int,
    batches: Sequence[Mapping[str, Any]],
    progress: bool,
) -> Tuple[ELoFTRHost, Optional[Image2DDenoiser], Dict[str, Any]]:
    """Train ``"host_alone"``, ``"joint"`` or ``"remedy"``; returns (host, head, record).

    The host and the head are returned unwrapped and in eval mode (the remedy's head as a
    plain ``image2d`` head).
    """
    if variant not in ("host_alone", "joint", "remedy"):
        raise ValueError(f"variant: expected host_alone, joint or remedy, got {variant!r}")
    host = build_host(cfg, seed)
    loss_fn = ELoFTRHostLoss(host.config)
    head = None if variant == "host_alone" else build_head(cfg, seed, variant == "remedy")
    if head is not None:
        wrap(host, "eloftr", head, loss_module=loss_fn, seed=seed)
    bar = Progress(cfg.iterations, f"image2d seed {seed}: train {variant}", progress)
    start = time.perf_counter()
    history = train_host(
        host, loss_fn, lambda k: dict(batches[k]), cfg.iterations, lr=cfg.lr,
        weight_decay=cfg.weight_decay, warmup=cfg.warmup, clip=1.0,
        callback=lambda k, s: bar.update(f"loss {s['loss']:.3f}"),
    )  # fmt: skip
    bar.close()
    seconds = time.perf_counter() - start
    if head is not None:
        head = unwrap(host)
        if isinstance(head, HostPredictionImage2D):
            head = head.as_plain()
        head.eval()
    tenth = max(1, cfg.iterations // 10)
    record = {
        "seconds": seconds,
        "step_s_median": float(statistics.median(h["time_s"] for h in history)),
        "loss_first": float(np.mean([h["loss"] for h in history[:tenth]])),
        "loss_last": float(np.mean([h["loss"] for h in history[-tenth:]])),
        "loss_c_last": float(np.mean([h["loss_c"] for h in history[-tenth:]])),
        "loss_diffreg_last": (float(np.mean([h["loss_diffreg"] for h in history[-tenth:]]))
                              if head is not None else None),
    }  # fmt: skip
    return host.eval(), head, record


# ----- evaluation ---------------------------------------------------------------------------------
def _gt_matrix(host: ELoFTRHost, batch: Dict[str, Any]) -> Tensor:
    data = dict(batch)
    spvs_coarse(data, host.config)
    return data["conf_matrix_gt"]


def _homography_pair_metrics(
    H_est: Optional[Tensor], item: Mapping[str, Any], mk0: Tensor, mk1: Tensor,
    cfg: Matching2DConfig,
) -> Dict[str, float]:  # fmt: skip
    """Corner error of ``H_est`` and precision of the matches ``mk0 -> mk1`` (K, 2) px."""
    H_gt = item["H_0to1"]
    err = metrics.homography_corner_error(H_est, H_gt, cfg.size, cfg.size)
    if mk0.shape[0]:
        w = data2d.apply_homography(H_gt, mk0.double())
        prec = float(((w - mk1.double()).abs().amax(-1) <= cfg.coarse_px).double().mean())
    else:
        prec = 0.0
    return {"corner_error": err, "precision": prec, "matches": int(mk0.shape[0])}


def _stereo_metrics(mk0: Tensor, mk1: Tensor, pair: data2d.StereoPair, cfg: Matching2DConfig,
                    seed: int) -> Dict[str, float]:  # fmt: skip
    prec = data2d.stereo_match_precision(mk0.float(), mk1.float(), pair.disparity0, cfg.stereo_px)
    pose = estimate_relative_pose(mk0, mk1, pair.K0, pair.K1, cfg.pose_ransac_px, seed=seed)
    if pose.R is None:
        rot, terr = math.inf, math.inf
    else:
        r, t = metrics.relative_pose_error(
            pose.R.double(), pose.t.double(), torch.eye(3, dtype=torch.float64),
            pair.T_0to1[:3, 3].double(),
        )  # fmt: skip
        rot, terr = float(r), float(t)
    return {"precision": prec.precision, "matches": int(mk0.shape[0]), "rot_err": rot,
            "t_err": terr}  # fmt: skip


def _set_init(host: ELoFTRHost, init: Optional[Tensor]) -> None:
    """The GT diagnostic: this pair's ground-truth matrix as the sampler's init."""
    if init is not None:
        get_state(host).sample_kwargs["init"] = init


def evaluate_learned(
    host: ELoFTRHost,
    items: Sequence[Mapping[str, Any]],
    stereo: data2d.StereoPair,
    cfg: Matching2DConfig,
    seed: int,
    tick: Callable[[], None],
    gt_init: bool = False,
) -> Tuple[List[Dict[str, float]], Dict[str, float]]:
    """Per-pair homography metrics and the stereo metrics of one (possibly wrapped) host."""
    rows = []
    for item in items:
        batch = {"image0": item["image0"][None], "image1": item["image1"][None],
                 "H_0to1": item["H_0to1"][None]}  # fmt: skip
        if gt_init:
            _set_init(host, _gt_matrix(host, batch))
        start = time.perf_counter()
        out = match_pair(host, item["image0"], item["image1"], threshold=cfg.threshold)
        H_est, _ = estimate_homography(out["mkpts0_f"], out["mkpts1_f"], cfg.ransac_px, seed=seed)
        seconds = time.perf_counter() - start
        row = _homography_pair_metrics(H_est, item, out["mkpts0_c"], out["mkpts1_c"], cfg)
        row["seconds"] = seconds
        rows.append(row)
        tick()
    if gt_init:
        _set_init(host, _gt_matrix(host, data2d.stereo_batch(stereo)))
    out = match_pair(host, stereo.image0, stereo.image1, threshold=cfg.threshold)
    return rows, _stereo_metrics(out["mkpts0_f"], out["mkpts1_f"], stereo, cfg, seed)


def evaluate_sift(
    items: Sequence[Mapping[str, Any]],
    stereo: data2d.StereoPair,
    cfg: Matching2DConfig,
    seed: int,
    tick: Callable[[], None],
) -> Tuple[List[Dict[str, float]], Dict[str, float]]:
    """The classical row: SIFT + mutual NN + ratio test + the same seeded RANSAC."""
    rows = []
    for item in items:
        start = time.perf_counter()
        res = sift_homography(item["image0"], item["image1"], cfg.sift_features,
                              threshold=cfg.ransac_px, seed=seed)  # fmt: skip
        seconds = time.perf_counter() - start
        row = _homography_pair_metrics(res.H, item, res.mkpts0, res.mkpts1, cfg)
        row["seconds"] = seconds
        rows.append(row)
        tick()
    res = sift_match(stereo.image0, stereo.image1, cfg.sift_features)
    return rows, _stereo_metrics(res.mkpts0, res.mkpts1, stereo, cfg, seed)


def evaluate_rows(
    models: Mapping[str, Tuple[ELoFTRHost, Optional[Image2DDenoiser]]],
    items: Sequence[Mapping[str, Any]],
    stereo: data2d.StereoPair,
    cfg: Matching2DConfig,
    seed: int,
    tick: Callable[[], None],
) -> Dict[str, Tuple[List[Dict[str, float]], Dict[str, float]]]:
    """Every row of one seed: ``models`` holds (host, head) for host_alone, joint, remedy."""
    res = {}
    res["host"] = evaluate_learned(models["host_alone"][0], items, stereo, cfg, seed, tick)
    joint, head = models["joint"]
    res["backbone"] = evaluate_learned(joint, items, stereo, cfg, seed, tick)
    remedy, remedy_head = models["remedy"]
    res["remedy_backbone"] = evaluate_learned(remedy, items, stereo, cfg, seed, tick)
    warm = {"init": "prior", "start_t": cfg.warm_t}
    plans = (
        ("steps1", joint, head, 1, None, False),
        ("stepsk", joint, head, cfg.steps, None, False),
        ("warm", joint, head, cfg.warm_steps, warm, False),
        ("gt_diag", joint, head, cfg.warm_steps, {"init": "prior", "start_t": cfg.gt_t}, True),
        ("remedy_warm", remedy, remedy_head, cfg.warm_steps, warm, False),
    )
    for row, host, hd, steps, kwargs, gt in plans:
        wrap(host, "eloftr", hd, eval_mode="replace", num_steps=steps,
             sample_kwargs=dict(kwargs) if kwargs else None, seed=seed)  # fmt: skip
        try:
            res[row] = evaluate_learned(host, items, stereo, cfg, seed, tick, gt_init=gt)
        finally:
            unwrap(host)
    res["sift"] = evaluate_sift(items, stereo, cfg, seed, tick)
    return res


def _aggregate(per_pair: Sequence[Mapping[str, float]]) -> Dict[str, float]:
    errors = [p["corner_error"] for p in per_pair]
    aucs = metrics.homography_auc(errors, AUC_THRESHOLDS)
    return {
        "AUC@3": aucs[0], "AUC@5": aucs[1], "AUC@10": aucs[2],
        "precision": float(np.mean([p["precision"] for p in per_pair])),
        "matches": float(np.mean([p["matches"] for p in per_pair])),
        "ms_per_pair": 1000.0 * float(statistics.median(p["seconds"] for p in per_pair)),
    }  # fmt: skip


def _values(per_pair: Sequence[Sequence[Mapping[str, float]]], metric: str) -> np.ndarray:
    key = "corner_error" if metric.startswith("AUC@") else metric
    return np.array([[p[key] for p in seed_rows] for seed_rows in per_pair], dtype=np.float64)


def confidence_intervals(result_rows: Mapping[str, Any], cfg: Matching2DConfig
                         ) -> Dict[str, Dict[str, Dict[str, float]]]:  # fmt: skip
    """Paired bootstrap CIs: every row minus backbone, and backbone minus host."""
    out: Dict[str, Dict[str, Dict[str, float]]] = {}
    for row in ROWS:
        ref = "host" if row == REFERENCE else REFERENCE
        if row == "host":
            continue
        out[row] = {"against": ref}  # type: ignore[dict-item]
        for metric in CI_METRICS:
            a = _values(result_rows[row]["per_pair"], metric)
            b = _values(result_rows[ref]["per_pair"], metric)
            out[row][metric] = paired_bootstrap(a, b, _statistic(metric), cfg.bootstrap,
                                                cfg.bootstrap_seed)  # fmt: skip
    return out


def row_labels(cfg: Matching2DConfig) -> Dict[str, str]:
    """Row key -> printed label."""
    return {
        "host": "host alone (ELoFTR-style)",
        "backbone": "Diff-Reg(backbone)",
        "steps1": "Diff-Reg(steps=1)",
        "stepsk": f"Diff-Reg(steps={cfg.steps})",
        "warm": f"warm start (host matrix, t={cfg.warm_t}, {cfg.warm_steps} st.)",
        "gt_diag": f"GT diagnostic (uses GT: t={cfg.gt_t}, {cfg.warm_steps} st.)",
        "remedy_backbone": "remedy (backbone)",
        "remedy_warm": f"remedy warm start (t={cfg.warm_t}, {cfg.warm_steps} st.)",
        "sift": "SIFT + RANSAC (kornia)",
    }


def thresholds(cfg: Matching2DConfig) -> Dict[str, Any]:
    """The metric definitions (stated in every result)."""
    return {
        "AUC": "mean corner error of the RANSAC homography from the fine matches (HPatches), "
               f"AUC@3/5/10 px; RANSAC {cfg.ransac_px} px, seeded",
        "precision": f"coarse matches within {cfg.coarse_px} px (Chebyshev) of the GT warp "
                     "(SIFT: its matches); a pair without matches counts 0",
        "stereo": f"fine matches within {cfg.stereo_px} px of the GT disparity; pose by "
                  f"essential-matrix RANSAC ({cfg.pose_ransac_px} px): rotation and "
                  "translation-direction angles, degrees",
        "coarse threshold": "the host's thr" if cfg.threshold is None else f"{cfg.threshold}",
        "CI": f"paired bootstrap over test pairs, {cfg.bootstrap} resamples, seed "
              f"{cfg.bootstrap_seed}, 95 % percentile; difference averaged over seeds",
    }  # fmt: skip


# ----- the runner ---------------------------------------------------------------------------------
def run(
    quick: bool = False,
    seeds: Optional[Sequence[int]] = None,
    out: Optional[Path] = None,
    *,
    progress: bool = True,
    figure: bool = True,
    verbose: bool = True,
    threads: Optional[int] = 1,
    save_models: Optional[Path] = None,
    **overrides: Any,
) -> Dict[str, Any]:
    """Run the 2D matching benchmark: train the three learned variants per seed, score every row.

    Args:
        quick: the CI configuration (:data:`QUICK`).
        seeds: training seeds; None = (0,) quick, (0, 1) full.
        out: folder for ``matching2d[_quick].json`` and ``.png``; None = no files.
        progress: progress lines on stderr. figure: write the PNG (matplotlib). verbose: print.
        threads: torch intra-op threads during the run (restored); None = leave alone.
        save_models: a folder: the first seed's models go to ``<folder>/image2d.pt``
            (:func:`~diffreg_plugin.checkpoint.save_modules`).
        **overrides: fields of :class:`Matching2DConfig`.

    Returns:
        The result dict (what the JSON holds): ``config``, ``seeds``, ``labels``,
        ``thresholds``, ``rows`` (per row: ``per_seed``, ``mean``, ``spread``, ``per_pair``,
        ``stereo`` per seed, ``stereo_mean``), ``ci`` (paired bootstrap), ``training``,
        ``data``, ``wall_clock_s``.
    """
    seeds = tuple((0,) if quick else (0, 1)) if seeds is None else tuple(int(s) for s in seeds)
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds: expected distinct ints >= 0, got {seeds!r}")
    cfg = make_config(quick, **overrides)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        with torch.random.fork_rng(devices=[]):
            result = _run(quick, seeds, cfg, progress, save_models)
    finally:
        torch.set_num_threads(previous)
    if verbose:
        print(format_table(result))
    if out is not None:
        write_outputs(result, Path(out), figure=figure, verbose=verbose)
    return result


def _run(quick: bool, seeds: Tuple[int, ...], cfg: Matching2DConfig, progress: bool,
         save_models: Optional[Path]) -> Dict[str, Any]:  # fmt: skip
    wall = time.perf_counter()
    batches = make_train_batches(cfg)
    items = make_test_pairs(cfg)
    stereo = data2d.load_stereo_motorcycle(cfg.stereo_scale, cfg.stereo_size)
    per_seed: Dict[str, List[Dict[str, float]]] = {r: [] for r in ROWS}
    per_pair: Dict[str, List[List[Dict[str, float]]]] = {r: [] for r in ROWS}
    stereo_rows: Dict[str, List[Dict[str, float]]] = {r: [] for r in ROWS}
    training = []
    for seed in seeds:
        record: Dict[str, Any] = {"seed": seed}
        models = {}
        for variant in ("host_alone", "joint", "remedy"):
            host, head, info = train_variant(variant, cfg, seed, batches, progress)
            models[variant] = (host, head)
            record[variant] = info
        training.append(record)
        if save_models is not None and seed == seeds[0]:
            from diffreg_plugin.checkpoint import save_modules

            path = Path(save_models) / "image2d.pt"
            save_modules({"host_alone": models["host_alone"][0], "joint_host": models["joint"][0],
                          "joint_head": models["joint"][1], "remedy_host": models["remedy"][0],
                          "remedy_head": models["remedy"][1]}, path,
                         metadata={"config": cfg.to_dict(), "seed": seed})  # fmt: skip
        bar = Progress(len(items) * len(ROWS), f"image2d seed {seed}: evaluate", progress)
        res = evaluate_rows(models, items, stereo, cfg, seed, bar.update)
        bar.close()
        for r in ROWS:
            per_seed[r].append(_aggregate(res[r][0]))
            per_pair[r].append(res[r][0])
            stereo_rows[r].append(res[r][1])
    labels = row_labels(cfg)
    rows = {
        r: {"label": labels[r], "per_seed": per_seed[r],
            **summarize_seeds(per_seed[r], HOMOGRAPHY_COLUMNS),
            "per_pair": per_pair[r], "stereo": stereo_rows[r],
            "stereo_summary": summarize_seeds(stereo_rows[r], STEREO_COLUMNS)}
        for r in ROWS
    }  # fmt: skip
    result: Dict[str, Any] = {
        "task": "image2d",
        "quick": quick,
        "seeds": list(seeds),
        "config": cfg.to_dict(),
        "thresholds": thresholds(cfg),
        "labels": labels,
        "data": {
            "train_photos": list(data2d.photo_names("train")),
            "test_photos": list(data2d.photo_names("test")),
            "train_pairs": cfg.iterations * cfg.batch_size,
            "test_pairs": len(items),
            "stereo": (
                f"skimage.data.stereo_motorcycle, scale {cfg.stereo_scale:.3f}, "
                f"crop {tuple(cfg.stereo_size)}"
            ),
        },  # fmt: skip
        "rows": rows,
        "training": training,
    }
    result["ci"] = confidence_intervals(rows, cfg)
    result["wall_clock_s"] = time.perf_counter() - wall
    return result


# ----- output -------------------------------------------------------------------------------------
def format_table(result: Mapping[str, Any]) -> str:
    """The result as plain-text tables: homography (mean ± std over seeds), CIs, stereo."""
    cfg, rows = result["config"], result["rows"]
    n = len(result["seeds"])
    lines = [
        f"image2d: seeds {result['seeds']}" + (" (± = std over seeds)" if n > 1 else "")
        + f", {cfg['iterations']} training steps of batch {cfg['batch_size']} at "
        f"{cfg['size']} px, {result['data']['test_pairs']} held-out homography pairs, wall "
        f"clock {result.get('wall_clock_s', float('nan')):.0f} s",
    ]  # fmt: skip
    lines += [f"  {k}: {v}" for k, v in result["thresholds"].items()]
    head = ["row", *(c.replace("ms_per_pair", "ms/pair") for c in HOMOGRAPHY_COLUMNS)]
    cells = [[rows[r]["label"], *(
        format_cell(rows[r]["mean"][c], rows[r]["spread"][c], DIGITS.get(c, 3))
        for c in HOMOGRAPHY_COLUMNS)] for r in ROWS]  # fmt: skip
    lines += ["", "homography pairs", *format_grid(head, cells)]
    ci = result.get("ci", {})
    if ci:
        head = ["row", "vs", *(f"Δ{m} [95% CI]" for m in CI_METRICS)]
        cells = []
        for r in ROWS:
            if r not in ci:
                continue
            c = ci[r]
            cells.append([rows[r]["label"], c["against"], *(
                f"{c[m]['delta']:+.3f} [{c[m]['lo']:+.3f}, {c[m]['hi']:+.3f}]"
                for m in CI_METRICS)])  # fmt: skip
        lines += ["", "paired bootstrap over test pairs (difference of the row minus 'vs')",
                  *format_grid(head, cells)]  # fmt: skip
    head = ["row", *(c.replace("rot_err", "rot err°").replace("t_err", "t-dir err°")
                     for c in STEREO_COLUMNS)]  # fmt: skip
    cells = [[rows[r]["label"], *(format_cell(rows[r]["stereo_summary"]["mean"][c],
                                              rows[r]["stereo_summary"]["spread"][c],
                                              DIGITS.get(c, 3))
                                  for c in STEREO_COLUMNS)] for r in ROWS]  # fmt: skip
    lines += ["", f"stereo pair (Middlebury motorcycle, {result['data']['stereo']})",
              *format_grid(head, cells)]  # fmt: skip
    if result.get("training"):
        lines.append("")
        lines.append("training wall clock (s), host alone / joint / remedy: " + ", ".join(
            f"seed {t['seed']}: {t['host_alone']['seconds']:.0f} / {t['joint']['seconds']:.0f}"
            f" / {t['remedy']['seconds']:.0f}" for t in result["training"]))  # fmt: skip
    return "\n".join(lines)


def write_outputs(result: Mapping[str, Any], out: Path, *, figure: bool = True,
                  verbose: bool = True) -> Dict[str, Path]:  # fmt: skip
    """Write ``matching2d[_quick].json`` and, with matplotlib, a bar chart PNG."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "matching2d" + ("_quick" if result["quick"] else "")
    paths = {"json": out / f"{stem}.json"}
    write_json(paths["json"], jsonable(result))
    if figure:
        try:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure
        except ImportError as err:
            print(f"no figure: {err}", file=sys.stderr)
        else:
            fig = Figure(figsize=(13, 4), dpi=100)
            FigureCanvasAgg(fig)
            labels = [result["rows"][r]["label"] for r in ROWS]
            for k, metric in enumerate(("AUC@5", "AUC@10", "precision")):
                ax = fig.add_subplot(1, 3, k + 1)
                means = [result["rows"][r]["mean"][metric] for r in ROWS]
                errs = [result["rows"][r]["spread"][metric] or 0.0 for r in ROWS]
                colors = ["C2" if r == "gt_diag" else "C1" if r == "sift" else "C0" for r in ROWS]
                ax.bar(range(len(ROWS)), means, yerr=errs, color=colors)
                ax.set_xticks(range(len(ROWS)))
                ax.set_xticklabels(labels, rotation=50, ha="right", fontsize=6)
                ax.set_title(metric)
                ax.set_ylim(0, 1)
            fig.tight_layout()
            paths["png"] = out / f"{stem}.png"
            with atomic_path(paths["png"]) as tmp:
                fig.savefig(tmp)
    if verbose:
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return paths


def main(args: Any) -> int:
    """``diffreg bench image2d`` (options parsed by the CLI)."""
    run(quick=args.quick, seeds=args.seeds, out=Path(args.out),
        progress=not getattr(args, "no_progress", False),
        save_models=getattr(args, "save_models", None))  # fmt: skip
    return 0
