"""Evaluation metrics as the registration and matching literature defines them.

Rigid 3D (3DMatch, 2D-3D): inlier ratio (IR), feature match recall (FMR), registration RMSE and
registration recall (RR), rotation / translation errors. Non-rigid (4DMatch): IR against a
per-point ground truth, non-rigid feature match recall (NFMR), and the scene-flow metrics EPE,
AccS, AccR, Outlier. Image matching: relative pose error, pose AUC (LoFTR / SuperGlue), and the
HPatches homography corner error with its AUC.

Every threshold is a keyword argument; its unit is the unit of the data (metres on 3DMatch and
4DMatch, pixels for homographies, degrees for angles). Comparisons follow the hosts' code: a
correspondence is an inlier when its distance is strictly below the threshold, a pair counts
for FMR when its IR is strictly above the IR threshold, for RR when its RMSE is strictly below.

Per-pair metrics return Python floats; the elementwise errors (rotation, translation, relative
pose) return tensors with the batch shape so they can be collected and handed to the
aggregates (:func:`feature_match_recall`, :func:`registration_recall`, :func:`pose_auc`,
:func:`homography_auc`), which accept a tensor or a sequence of floats. Empty inputs never give
NaN: each function documents its value (an empty set of correspondences is a failure). NaN in
an estimate propagates into the elementwise errors; the aggregates count NaN as a failure.
Computations run in ``promote_types(dtype, float32)`` on the inputs' device; nothing here keeps
an autograd graph.
"""

from __future__ import annotations

import math
import numbers
from collections import abc
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from diffreg_plugin._checks import check_same_device, check_tensor

__all__ = [
    "inlier_ratio",
    "inlier_ratio_flow",
    "feature_match_recall",
    "registration_rmse",
    "registration_recall",
    "rotation_error_deg",
    "translation_error",
    "nfmr",
    "deformation_metrics",
    "relative_pose_error",
    "pose_auc",
    "homography_corner_error",
    "homography_auc",
]

ErrorsLike = Union[Tensor, Sequence[float]]

# Inverse distance weights use 1 / max(d, _IDW_EPS) (as Lepard does), so an anchor lying exactly
# on a query point dominates without dividing by zero.
_IDW_EPS = 1e-10
# Rows of the (G, A) distance matrix per chunk in nfmr: bounds memory to ~16 M entries.
_CHUNK_ENTRIES = 1 << 24


# ----- argument helpers ---------------------------------------------------------------------------
def _real(
    name: str,
    value: object,
    *,
    positive: bool = False,
    nonneg: bool = False,
    allow_inf: bool = False,
) -> float:
    """Validate a real scalar argument and return it as a float."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if positive and not v > 0:
        raise ValueError(f"{name}: expected a number > 0, got {v}")
    if nonneg and not v >= 0:
        raise ValueError(f"{name}: expected a number >= 0, got {v}")
    return v


def _cdtype(*tensors: Tensor) -> torch.dtype:
    """Promoted dtype of the inputs, at least float32 (half inputs are computed in float32)."""
    dtype = torch.float32
    for x in tensors:
        dtype = torch.promote_types(dtype, x.dtype)
    return dtype


def _as_errors(name: str, errors: ErrorsLike) -> Tensor:
    """A 1D floating CPU tensor from a tensor (P,) or a sequence of floats."""
    if not isinstance(errors, Tensor):
        try:
            errors = torch.as_tensor(list(errors), dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(f"{name}: expected a tensor (P,) or a sequence of floats") from exc
        if errors.dim() != 1:  # e.g. a list of lists
            raise ValueError(f"{name}: expected shape (P,), got {tuple(errors.shape)}")
    check_tensor(name, errors, (None,))
    if errors.dtype == torch.bool or errors.is_complex():
        raise ValueError(f"{name}: expected a real tensor, got dtype {errors.dtype}")
    # Floating inputs keep their dtype so that threshold comparisons round the threshold to it,
    # as the hosts' ``tensor > 0.05`` does (float32 0.05 must not pass ``> 0.05``).
    dtype = errors.dtype if errors.is_floating_point() else torch.float64
    return errors.detach().to(device="cpu", dtype=dtype)


def _thresholds(name: str, thresholds: Sequence[float]) -> List[float]:
    """A list of floats > 0 from a sequence (or 1D tensor) of thresholds."""
    if isinstance(thresholds, (str, bytes)) or not isinstance(thresholds, (abc.Sequence, Tensor)):
        kind = type(thresholds).__name__
        raise TypeError(f"{name}: expected a sequence of numbers > 0, got {kind}")
    if isinstance(thresholds, Tensor):
        check_tensor(name, thresholds, (None,))
        thresholds = thresholds.tolist()
    return [_real(name, t, positive=True) for t in thresholds]


# ----- rigid correspondences ----------------------------------------------------------------------
def inlier_ratio(
    src_corr: Tensor, tgt_corr: Tensor, R: Tensor, t: Tensor, threshold: float
) -> float:
    """Inlier ratio (IR) of correspondences under a ground-truth rigid transform.

    ``IR = mean_k [ ||R src_k + t - tgt_k|| < threshold ]``. Field values of ``threshold``:
    3DMatch 0.1 m, 4DMatch 0.04 m, 2D-3D (RGB-D Scenes, 7Scenes) 0.05 m in 3D.

    Args:
        src_corr: (K, D) source points of the correspondences (usually D = 3), floating.
        tgt_corr: (K, D) matched target points, floating.
        R: (D, D) ground-truth rotation mapping source onto target.
        t: (D,) ground-truth translation.
        threshold: inlier distance, in the unit of the points (> 0).

    Returns:
        The fraction in [0, 1]; 0.0 when K = 0 (no correspondences is a failure).
    """
    sizes: dict = {}
    check_tensor("src_corr", src_corr, ("K", "D"), sizes=sizes, floating=True)
    check_tensor("tgt_corr", tgt_corr, ("K", "D"), sizes=sizes, floating=True)
    check_tensor("R", R, ("D", "D"), sizes=sizes, floating=True)
    check_tensor("t", t, ("D",), sizes=sizes, floating=True)
    check_same_device(src_corr=src_corr, tgt_corr=tgt_corr, R=R, t=t)
    thr = _real("threshold", threshold, positive=True)
    if src_corr.shape[0] == 0:
        return 0.0
    dtype = _cdtype(src_corr, tgt_corr, R, t)
    with torch.no_grad():
        warped = src_corr.to(dtype) @ R.to(dtype).T + t.to(dtype)
        dist = torch.linalg.vector_norm(warped - tgt_corr.to(dtype), dim=-1)
        return float((dist < thr).to(dtype).mean())


def inlier_ratio_flow(
    src_corr: Tensor, tgt_corr: Tensor, gt_tgt: Tensor, threshold: float
) -> float:
    """Inlier ratio against a per-point ground truth (non-rigid scenes, e.g. 4DMatch).

    ``IR = mean_k [ ||gt_tgt_k - tgt_k|| < threshold ]``, where ``gt_tgt_k`` is where the source
    point ``src_k`` truly lands in the target frame (``src_corr + gt_flow`` when the ground
    truth is a scene flow). 4DMatch uses ``threshold`` = 0.04 m.

    Args:
        src_corr: (K, D) source points of the correspondences, floating (checked for shape only:
            the ground truth already encodes where they go).
        tgt_corr: (K, D) matched target points, floating.
        gt_tgt: (K, D) ground-truth target position of each source point, floating.
        threshold: inlier distance, in the unit of the points (> 0).

    Returns:
        The fraction in [0, 1]; 0.0 when K = 0.
    """
    sizes: dict = {}
    check_tensor("src_corr", src_corr, ("K", "D"), sizes=sizes, floating=True)
    check_tensor("tgt_corr", tgt_corr, ("K", "D"), sizes=sizes, floating=True)
    check_tensor("gt_tgt", gt_tgt, ("K", "D"), sizes=sizes, floating=True)
    check_same_device(src_corr=src_corr, tgt_corr=tgt_corr, gt_tgt=gt_tgt)
    thr = _real("threshold", threshold, positive=True)
    if src_corr.shape[0] == 0:
        return 0.0
    dtype = _cdtype(tgt_corr, gt_tgt)
    with torch.no_grad():
        dist = torch.linalg.vector_norm(gt_tgt.to(dtype) - tgt_corr.to(dtype), dim=-1)
        return float((dist < thr).to(dtype).mean())


def feature_match_recall(
    inlier_ratios: ErrorsLike, threshold: float = 0.05, *, inclusive: bool = False
) -> float:
    """Feature match recall (FMR): the fraction of pairs whose inlier ratio exceeds a threshold.

    ``FMR = mean_p [ IR_p > threshold ]`` (3DMatch / Lepard: threshold 0.05). 2D3D-MATR counts
    ``IR_p >= threshold`` with threshold 0.1: pass ``inclusive=True`` for that convention.

    Args:
        inlier_ratios: (P,) tensor or sequence, one IR in [0, 1] per pair; NaN counts as 0.
        threshold: IR threshold, a fraction (>= 0).
        inclusive: use ``>=`` instead of ``>``.

    Returns:
        The fraction of pairs in [0, 1]; 0.0 when P = 0.
    """
    ir = _as_errors("inlier_ratios", inlier_ratios)
    thr = _real("threshold", threshold, nonneg=True)
    if not isinstance(inclusive, bool):
        raise TypeError(f"inclusive: expected a bool, got {type(inclusive).__name__}")
    if ir.numel() == 0:
        return 0.0
    ok = ir >= thr if inclusive else ir > thr  # NaN compares False: a failure
    return float(ok.double().mean())


def registration_rmse(
    points: Tensor, R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor
) -> float:
    """Registration RMSE of an estimated rigid transform against the ground truth.

    ``RMSE = sqrt( mean_k ||(R_est p_k + t_est) - (R_gt p_k + t_gt)||^2 )`` over the given
    points (the source cloud or its GT-overlap points, as the benchmark prescribes).

    Args:
        points: (K, D) source points, floating.
        R_est: (D, D) estimated rotation. t_est: (D,) estimated translation.
        R_gt: (D, D) ground-truth rotation. t_gt: (D,) ground-truth translation.

    Returns:
        The RMSE in the unit of the points; ``inf`` when K = 0 (nothing verifies the estimate)
        or the estimate holds NaN, so :func:`registration_recall` counts it as a failure.
    """
    sizes: dict = {}
    check_tensor("points", points, ("K", "D"), sizes=sizes, floating=True)
    for name, x in (("R_est", R_est), ("R_gt", R_gt)):
        check_tensor(name, x, ("D", "D"), sizes=sizes, floating=True)
    for name, x in (("t_est", t_est), ("t_gt", t_gt)):
        check_tensor(name, x, ("D",), sizes=sizes, floating=True)
    check_same_device(points=points, R_est=R_est, t_est=t_est, R_gt=R_gt, t_gt=t_gt)
    if points.shape[0] == 0:
        return math.inf
    dtype = _cdtype(points, R_est, t_est, R_gt, t_gt)
    with torch.no_grad():
        p = points.to(dtype)
        # (R_est - R_gt) p + (t_est - t_gt): one product, and no cancellation of large offsets.
        diff = p @ (R_est.to(dtype) - R_gt.to(dtype)).T + (t_est.to(dtype) - t_gt.to(dtype))
        rmse = float(torch.sqrt((diff * diff).sum(-1).mean()))
    return math.inf if math.isnan(rmse) else rmse  # a NaN estimate is a failed registration


def registration_recall(rmses: ErrorsLike, threshold: float) -> float:
    """Registration recall (RR): the fraction of pairs with ``RMSE_p < threshold``.

    Field values: 3DMatch 0.2 m, 2D-3D 0.1 m.

    Args:
        rmses: (P,) tensor or sequence of per-pair RMSEs; NaN and inf count as failures.
        threshold: RMSE threshold, in the unit of the points (> 0).

    Returns:
        The fraction in [0, 1]; 0.0 when P = 0.
    """
    e = _as_errors("rmses", rmses)
    thr = _real("threshold", threshold, positive=True)
    if e.numel() == 0:
        return 0.0
    return float((e < thr).double().mean())  # NaN compares False: a failure


def _rotation_pair(R_est: Tensor, R_gt: Tensor) -> Tuple[Tensor, Tensor]:
    if not isinstance(R_est, Tensor) or R_est.dim() not in (2, 3):
        shape = tuple(R_est.shape) if isinstance(R_est, Tensor) else type(R_est).__name__
        raise ValueError(f"R_est: expected shape (3, 3) or (B, 3, 3), got {shape}")
    spec = (3, 3) if R_est.dim() == 2 else ("B", 3, 3)
    sizes: dict = {}
    check_tensor("R_est", R_est, spec, sizes=sizes, floating=True)
    check_tensor("R_gt", R_gt, spec, sizes=sizes, floating=True)
    check_same_device(R_est=R_est, R_gt=R_gt)
    return R_est, R_gt


def rotation_error_deg(R_est: Tensor, R_gt: Tensor) -> Tensor:
    """Geodesic angle between two rotations, in degrees.

    ``err = arccos( clamp((tr(R_est^T R_gt) - 1) / 2, -1, 1) )``, the definition of Lepard,
    2D3D-MATR and LoFTR. It is evaluated as ``atan2(s, c)`` with ``c = (tr M - 1) / 2`` and
    ``s = ||vee(M - M^T)|| / 2``, ``M = R_est^T R_gt``: identical for rotation matrices, but
    accurate near 0 and 180 degrees where the clamped arccos of a float32 trace has a noise
    floor of ~0.03 degrees.

    Args:
        R_est: (3, 3) or (B, 3, 3) estimated rotations, floating.
        R_gt: same shape, ground-truth rotations.

    Returns:
        Tensor of shape () or (B,), in [0, 180] degrees, dtype ``promote_types(dtype, float32)``.
    """
    R_est, R_gt = _rotation_pair(R_est, R_gt)
    dtype = _cdtype(R_est, R_gt)
    with torch.no_grad():
        M = R_est.to(dtype).transpose(-1, -2) @ R_gt.to(dtype)
        cos = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
        skew = torch.stack(
            [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]],
            dim=-1,
        )
        sin = torch.linalg.vector_norm(skew, dim=-1) / 2
        return torch.rad2deg(torch.atan2(sin, cos))


def translation_error(t_est: Tensor, t_gt: Tensor) -> Tensor:
    """Euclidean translation error ``||t_est - t_gt||``.

    Args:
        t_est: (D,) or (B, D) estimated translations, floating.
        t_gt: same shape, ground-truth translations.

    Returns:
        Tensor of shape () or (B,), in the unit of the translations.
    """
    if not isinstance(t_est, Tensor) or t_est.dim() not in (1, 2):
        shape = tuple(t_est.shape) if isinstance(t_est, Tensor) else type(t_est).__name__
        raise ValueError(f"t_est: expected shape (D,) or (B, D), got {shape}")
    spec = ("D",) if t_est.dim() == 1 else ("B", "D")
    sizes: dict = {}
    check_tensor("t_est", t_est, spec, sizes=sizes, floating=True)
    check_tensor("t_gt", t_gt, spec, sizes=sizes, floating=True)
    check_same_device(t_est=t_est, t_gt=t_gt)
    dtype = _cdtype(t_est, t_gt)
    with torch.no_grad():
        return torch.linalg.vector_norm(t_est.to(dtype) - t_gt.to(dtype), dim=-1)


# ----- non-rigid ----------------------------------------------------------------------------------
def nfmr(
    src_anchor: Tensor,
    tgt_anchor: Tensor,
    src_gt: Tensor,
    tgt_gt: Tensor,
    *,
    knn: int = 3,
    radius: float = 0.1,
    threshold: float = 0.04,
) -> float:
    """Non-rigid feature match recall (NFMR, 4DMatch / Lepard).

    The predicted matches act as motion anchors with flow ``f_a = tgt_anchor_a -
    src_anchor_a``. For each ground-truth source point ``x_g``, let ``N_g`` be its
    ``min(knn, A)`` nearest anchors (Euclidean distance ``d_ga`` between ``x_g`` and
    ``src_anchor_a``) and ``V_g = {a in N_g : d_ga <= radius}``. Then

    ``w_ga = 1 / max(d_ga, 1e-10)``, ``flow_g = sum_{a in V_g} w_ga f_a / sum_{a in V_g} w_ga``,

    and ``x_g`` is recovered when ``V_g`` is non-empty and ``||x_g + flow_g - tgt_gt_g|| <
    threshold``. ``NFMR = (#recovered) / G``. Defaults are 4DMatch's, in metres.

    Deviation from Lepard's script: there, a point whose nearest anchors all lie outside the
    radius still receives their plain average flow; here it counts as not recovered.

    Args:
        src_anchor: (A, D) source points of the predicted matches, floating.
        tgt_anchor: (A, D) their matched target points.
        src_gt: (G, D) ground-truth source points (the metric points).
        tgt_gt: (G, D) their ground-truth positions in the target frame.
        knn: number of nearest anchors blended (>= 1).
        radius: anchors farther than this are ignored, unit of the points (> 0; inf allowed).
        threshold: recovery distance, unit of the points (> 0).

    Returns:
        The fraction in [0, 1]; 0.0 when G = 0 or A = 0.
    """
    sizes: dict = {}
    check_tensor("src_anchor", src_anchor, ("A", "D"), sizes=sizes, floating=True)
    check_tensor("tgt_anchor", tgt_anchor, ("A", "D"), sizes=sizes, floating=True)
    check_tensor("src_gt", src_gt, ("G", "D"), sizes=sizes, floating=True)
    check_tensor("tgt_gt", tgt_gt, ("G", "D"), sizes=sizes, floating=True)
    check_same_device(src_anchor=src_anchor, tgt_anchor=tgt_anchor, src_gt=src_gt, tgt_gt=tgt_gt)
    if isinstance(knn, bool) or not isinstance(knn, numbers.Integral) or knn < 1:
        raise ValueError(f"knn: expected an int >= 1, got {knn!r}")
    rad = _real("radius", radius, positive=True, allow_inf=True)
    thr = _real("threshold", threshold, positive=True)
    A, G = src_anchor.shape[0], src_gt.shape[0]
    if A == 0 or G == 0:
        return 0.0
    dtype = _cdtype(src_anchor, tgt_anchor, src_gt, tgt_gt)
    k = min(int(knn), A)
    with torch.no_grad():
        anchors = src_anchor.to(dtype)
        flow = tgt_anchor.to(dtype) - anchors  # (A, D)
        query, target = src_gt.to(dtype), tgt_gt.to(dtype)
        recovered = torch.zeros((), dtype=torch.int64, device=query.device)
        chunk = max(1, _CHUNK_ENTRIES // A)
        for start in range(0, G, chunk):
            q = query[start : start + chunk]
            # Exact distances: the matmul shortcut of cdist loses precision at small radii.
            d = torch.cdist(q, anchors, compute_mode="donot_use_mm_for_euclid_dist")
            d_k, idx = torch.topk(d, k, dim=1, largest=False)  # (g, k)
            w = torch.where(d_k <= rad, 1.0 / d_k.clamp_min(_IDW_EPS), torch.zeros_like(d_k))
            w_sum = w.sum(1)
            blended = (w[:, :, None] * flow[idx]).sum(1) / w_sum.clamp_min(_IDW_EPS)[:, None]
            err = torch.linalg.vector_norm(q + blended - target[start : start + chunk], dim=-1)
            recovered += ((err < thr) & (w_sum > 0)).sum()
        return float(recovered) / G


def deformation_metrics(
    pred_flow: Tensor,
    gt_flow: Tensor,
    src_points: Optional[Tensor] = None,
    *,
    scale: Union[float, str] = 1.0,
    acc_strict: float = 0.025,
    acc_relax: float = 0.05,
    outlier: float = 0.3,
    rel_strict: float = 0.025,
    rel_relax: float = 0.05,
    rel_outlier: float = 0.3,
    eps: float = 1e-4,
) -> Dict[str, float]:
    """Scene-flow style metrics of a deformation: EPE, AccS, AccR, Outlier.

    With ``e_k = ||pred_k - gt_k||``, relative error ``r_k = e_k / (||gt_k|| + eps)`` and
    ``s`` the scale:

    - ``EPE = mean_k e_k``;
    - ``AccS = mean_k [ e_k < acc_strict * s  or  r_k < rel_strict ]``;
    - ``AccR = mean_k [ e_k < acc_relax * s   or  r_k < rel_relax ]``;
    - ``Outlier = mean_k [ e_k > outlier * s  or  r_k > rel_outlier ]``.

    The defaults are 4DMatch's, in metres (2.5 cm / 2.5 %, 5 cm / 5 %, 30 cm / 30 %) with
    ``scale=1``. ``scale`` multiplies the absolute thresholds only (the relative ones are
    already unitless): pass a number for data in other units (e.g. 1000 for millimetres), or
    ``"bbox"`` to make them fractions of the diagonal of ``src_points``' axis-aligned bounding
    box (object-size-relative thresholds).

    Args:
        pred_flow: (K, D) predicted displacement of each source point, floating.
        gt_flow: (K, D) ground-truth displacement.
        src_points: (K, D) source points; needed only for ``scale="bbox"``.
        scale: a number > 0, or ``"bbox"``.
        acc_strict, acc_relax, outlier: absolute thresholds, in data units / ``scale``.
        rel_strict, rel_relax, rel_outlier: relative-error thresholds, fractions.
        eps: added to ``||gt_k||`` so zero ground-truth flow divides safely, in data units.

    Returns:
        dict with float entries ``EPE`` (data units), ``AccS``, ``AccR``, ``Outlier`` (fractions
        in [0, 1]) and ``num_points`` (K, an int). K = 0 gives 0.0 for every metric (nothing
        measured; skip such pairs when averaging).
    """
    sizes: dict = {}
    check_tensor("pred_flow", pred_flow, ("K", "D"), sizes=sizes, floating=True)
    check_tensor("gt_flow", gt_flow, ("K", "D"), sizes=sizes, floating=True)
    if src_points is not None:
        check_tensor("src_points", src_points, ("K", "D"), sizes=sizes, floating=True)
    check_same_device(pred_flow=pred_flow, gt_flow=gt_flow, src_points=src_points)
    if isinstance(scale, str):
        if scale != "bbox":
            raise ValueError(f"scale: expected a number > 0 or 'bbox', got {scale!r}")
        if src_points is None:
            raise ValueError("src_points: required when scale='bbox'")
    else:
        scale = _real("scale", scale, positive=True)
    thr = {
        name: _real(name, value, nonneg=True)
        for name, value in (
            ("acc_strict", acc_strict),
            ("acc_relax", acc_relax),
            ("outlier", outlier),
            ("rel_strict", rel_strict),
            ("rel_relax", rel_relax),
            ("rel_outlier", rel_outlier),
        )
    }
    eps = _real("eps", eps, positive=True)
    K = pred_flow.shape[0]
    if K == 0:
        return {"EPE": 0.0, "AccS": 0.0, "AccR": 0.0, "Outlier": 0.0, "num_points": 0}
    dtype = _cdtype(pred_flow, gt_flow)
    with torch.no_grad():
        if scale == "bbox":
            p = src_points.to(_cdtype(src_points))
            s = float(torch.linalg.vector_norm(p.amax(0) - p.amin(0)))
            if not s > 0:
                raise ValueError("src_points: bounding box diagonal is 0, cannot use scale='bbox'")
        else:
            s = scale
        gt = gt_flow.to(dtype)
        err = torch.linalg.vector_norm(pred_flow.to(dtype) - gt, dim=-1)
        rel = err / (torch.linalg.vector_norm(gt, dim=-1) + eps)
        acc_s = (err < thr["acc_strict"] * s) | (rel < thr["rel_strict"])
        acc_r = (err < thr["acc_relax"] * s) | (rel < thr["rel_relax"])
        out = (err > thr["outlier"] * s) | (rel > thr["rel_outlier"])
        values = torch.stack([err.mean(), *(m.to(dtype).mean() for m in (acc_s, acc_r, out))])
        epe, acc_s_v, acc_r_v, out_v = values.tolist()  # one host synchronisation
    return {"EPE": epe, "AccS": acc_s_v, "AccR": acc_r_v, "Outlier": out_v, "num_points": K}


# ----- image matching -----------------------------------------------------------------------------
def relative_pose_error(
    R_est: Tensor,
    t_est: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    *,
    symmetric: bool = True,
    ignore_gt_t_thr: float = 0.0,
) -> Tuple[Tensor, Tensor]:
    """Relative pose error of two-view geometry: rotation angle and translation direction angle.

    ``rot_err = rotation_error_deg(R_est, R_gt)``; ``t_err = angle(t_est, t_gt)`` in degrees
    (evaluated as ``atan2(||t_est x t_gt||, t_est . t_gt)``), and with ``symmetric`` (the
    LoFTR / SuperGlue convention, as an essential matrix fixes t only up to sign)
    ``t_err = min(t_err, 180 - t_err)``. The pose AUC uses ``max(rot_err, t_err)``.

    Zero-length translations have no direction: then ``t_err`` is 90 degrees (the worst
    value under the sign ambiguity; 180 without ``symmetric``), unless ``||t_gt|| <
    ignore_gt_t_thr``, which sets ``t_err`` to 0 as LoFTR's option of the same name does for
    (near) pure rotations.

    Args:
        R_est: (3, 3) or (B, 3, 3) estimated rotations. t_est: (3,) or (B, 3), any scale.
        R_gt: ground-truth rotations, shape of ``R_est``. t_gt: shape of ``t_est``.
        symmetric: fold the translation angle onto [0, 90] degrees.
        ignore_gt_t_thr: ground-truth translations shorter than this get ``t_err = 0``.

    Returns:
        (rot_err_deg, t_err_deg), tensors of shape () or (B,), in degrees.
    """
    R_est, R_gt = _rotation_pair(R_est, R_gt)
    spec = (3,) if R_est.dim() == 2 else (R_est.shape[0], 3)
    check_tensor("t_est", t_est, spec, floating=True)
    check_tensor("t_gt", t_gt, spec, floating=True)
    check_same_device(R_est=R_est, t_est=t_est, R_gt=R_gt, t_gt=t_gt)
    if not isinstance(symmetric, bool):
        raise TypeError(f"symmetric: expected a bool, got {type(symmetric).__name__}")
    ignore = _real("ignore_gt_t_thr", ignore_gt_t_thr, nonneg=True)
    rot_err = rotation_error_deg(R_est, R_gt)
    dtype = _cdtype(t_est, t_gt)
    with torch.no_grad():
        a, b = t_est.to(dtype), t_gt.to(dtype)
        sin = torch.linalg.vector_norm(torch.cross(a, b, dim=-1), dim=-1)
        t_err = torch.rad2deg(torch.atan2(sin, (a * b).sum(-1)))
        if symmetric:
            t_err = torch.minimum(t_err, 180.0 - t_err)
        norm_a, norm_b = (torch.linalg.vector_norm(x, dim=-1) for x in (a, b))
        worst = torch.full_like(t_err, 90.0 if symmetric else 180.0)
        t_err = torch.where((norm_a == 0) | (norm_b == 0), worst, t_err)
        t_err = torch.where(norm_b < ignore, torch.zeros_like(t_err), t_err)
    return rot_err, t_err


def _recall_auc(name: str, errors: ErrorsLike, thresholds: Sequence[float]) -> List[float]:
    """Normalised area under the cumulative error curve, up to each threshold.

    Sorted errors ``e_1 <= ... <= e_P``; the curve joins (0, 0), (e_i, i / P) for the ``n``
    errors ``e_i < tau`` and (tau, n / P) by straight lines (trapezoidal rule); the area is
    divided by ``tau``. NaN counts as a failure (inf).
    """
    e = _as_errors(name, errors)
    taus = _thresholds("thresholds", thresholds)
    if e.numel() == 0:
        return [0.0] * len(taus)
    e = torch.where(torch.isnan(e), torch.full_like(e, math.inf), e)
    if bool((e < 0).any()):
        raise ValueError(f"{name}: expected non-negative errors, got min {float(e.min())}")
    e = torch.sort(e).values
    e64 = e.double()  # the area in float64; the comparison in the input's dtype
    P = e.numel()
    zero = e64.new_zeros(1)
    aucs = []
    for tau in taus:
        n = int((e < tau).sum())
        x = torch.cat([zero, e64[:n], e64.new_full((1,), tau)])
        y = torch.cat(
            [zero, torch.arange(1, n + 1, dtype=e64.dtype) / P, e64.new_full((1,), n / P)]
        )
        aucs.append(float(torch.trapezoid(y, x)) / tau)
    return aucs


def pose_auc(errors_deg: ErrorsLike, thresholds: Sequence[float] = (5, 10, 20)) -> List[float]:
    """Pose AUC at each angular threshold (LoFTR / SuperGlue / Efficient LoFTR convention).

    ``errors_deg`` are per-pair pose errors ``max(rot_err, t_err)`` (see
    :func:`relative_pose_error`); failed estimations should be given as ``inf`` (NaN is treated
    the same). With the sorted errors ``e_1 <= ... <= e_P`` and ``n`` of them below ``tau``, the
    recall curve is the polyline through (0, 0), (e_1, 1/P), ..., (e_n, n/P), (tau, n/P); the
    AUC is its area (trapezoidal rule) divided by ``tau``. An error equal to ``tau`` is not
    counted (as ``np.searchsorted`` in the hosts). Example: errors (0, 5, 10) give AUC@5 = 1/3,
    AUC@10 = 7/12, AUC@20 = 5/6.

    Args:
        errors_deg: (P,) tensor or sequence of non-negative errors, in degrees.
        thresholds: thresholds in degrees (> 0).

    Returns:
        One AUC in [0, 1] per threshold (multiply by 100 for the papers' tables); all 0.0 when
        P = 0.
    """
    return _recall_auc("errors_deg", errors_deg, thresholds)


def homography_corner_error(
    H_est: Optional[Tensor], H_gt: Tensor, width: float, height: float
) -> float:
    """Mean corner error of an estimated homography (HPatches protocol).

    The four image corners ``(0, 0), (w - 1, 0), (w - 1, h - 1), (0, h - 1)`` (pixel centres,
    as SuperPoint, LoFTR and image-matching-toolbox place them) are warped by both homographies
    (``x' = H [x, y, 1]^T``, then divided by its third coordinate); the error is the mean
    Euclidean distance between the two warps.

    Args:
        H_est: (3, 3) estimated homography mapping image 0 to image 1, floating; None for a
            failed estimation.
        H_gt: (3, 3) ground-truth homography.
        width: width of image 0, pixels (> 0).
        height: height of image 0, pixels (> 0).

    Returns:
        The error in pixels; ``inf`` when ``H_est`` is None, not finite, or sends a corner to
        infinity (a failure for :func:`homography_auc`).
    """
    check_tensor("H_gt", H_gt, (3, 3), floating=True, finite=True)
    w = _real("width", width, positive=True)
    h = _real("height", height, positive=True)
    if H_est is None:
        return math.inf
    check_tensor("H_est", H_est, (3, 3), floating=True)
    check_same_device(H_est=H_est, H_gt=H_gt)
    dtype = _cdtype(H_est, H_gt)
    with torch.no_grad():
        corners = torch.tensor(
            [[0.0, 0.0, 1.0], [w - 1, 0.0, 1.0], [w - 1, h - 1, 1.0], [0.0, h - 1, 1.0]],
            dtype=dtype,
            device=H_gt.device,
        )
        warped = []
        for H in (H_est.to(dtype), H_gt.to(dtype)):
            p = corners @ H.T
            warped.append(p[:, :2] / p[:, 2:])  # z = 0 gives inf/NaN: caught below
        err = torch.linalg.vector_norm(warped[0] - warped[1], dim=-1).mean()
        err = float(err)
    return err if math.isfinite(err) else math.inf


def homography_auc(errors_px: ErrorsLike, thresholds: Sequence[float] = (3, 5, 10)) -> List[float]:
    """Homography AUC at each pixel threshold: :func:`pose_auc`'s definition on corner errors.

    Args:
        errors_px: (P,) tensor or sequence of mean corner errors (see
            :func:`homography_corner_error`), pixels; inf / NaN are failures.
        thresholds: thresholds in pixels (> 0).

    Returns:
        One AUC in [0, 1] per threshold; all 0.0 when P = 0.
    """
    return _recall_auc("errors_px", errors_px, thresholds)
