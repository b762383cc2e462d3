"""Geometry: match extraction from matching matrices, weighted Procrustes, rigid transforms.

Conventions (see ``api.py``): matching matrices ``(B, M, N)``, masks bool with True = valid.
Rigid transforms map side 0 onto side 1: ``tgt ~= src @ R.T + t`` with ``R (B, D, D)``,
``t (B, D)``, D in {2, 3}.
"""

from __future__ import annotations

import numbers
from typing import Any, NamedTuple, Optional

import torch
from torch import Tensor

from diffreg_plugin._checks import (
    check_int,
    check_mask,
    check_positive,
    check_same_device,
    check_tensor,
    is_tracing,
)
from diffreg_plugin._numerics import autocast_off

__all__ = [
    "Matches",
    "extract_matches",
    "mutual_max_mask",
    "ProcrustesResult",
    "weighted_procrustes",
    "apply_transform",
    "pose_fitness",
    "view_matchability",
    "ransac_procrustes",
    "icp_refine",
    "interpolate_flow",
]


# ----- matches ------------------------------------------------------------------------------------
class Matches(NamedTuple):
    """Sparse matches of a batch of matching matrices.

    b: (K,) int64 item index. i: (K,) int64 row (side 0) index. j: (K,) int64 column (side 1)
    index. score: (K,) the matrix entry, same dtype as the matrix (keeps its autograd graph).
    Sorted by item, then by score descending, ties in row-major (i, j) order.
    """

    b: Tensor
    i: Tensor
    j: Tensor
    score: Tensor


def extract_matches(
    matrix: Tensor,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    threshold: float = 0.2,
    mutual: bool = True,
    topk: Optional[int] = None,
    confidence: Optional[Tensor] = None,
) -> Matches:
    """Read matches off a matching matrix.

    An entry is kept when it is valid under both masks, strictly greater than ``threshold`` and,
    with ``mutual``, equal to the maximum of its row and of its column (over valid entries; tied
    maxima are all kept, as in Efficient LoFTR). ``topk`` then keeps the ``topk``
    highest-scoring kept entries of each item (ties broken in row-major order).

    Args:
        matrix: (B, M, N) matching matrix (e.g. a projection's output), floating, finite.
        mask0: (B, M) bool, True = valid row; None = all valid.
        mask1: (B, N) bool, True = valid column; None = all valid.
        threshold: keep entries strictly above this value.
        mutual: keep only mutual nearest neighbours (row and column maximum).
        topk: None, or an int >= 1: at most this many matches per item.
        confidence: (B, M, N) floating, optional: the score to report (and sort and keep
            ``topk`` by) instead of the matrix entry, e.g. ``SampleOutput.agreement``, the
            share of sampled chains that contain each match. The matches are still chosen on
            ``matrix``.

    Returns:
        Matches(b, i, j, score), each (K,), sorted by (b, score descending); K = 0 (with the
        right dtypes and device) when nothing passes or the input is empty.
    """
    check_tensor("matrix", matrix, (None, None, None), floating=True, finite=True)
    B, M, N = matrix.shape
    mask0 = check_mask("mask0", mask0, B, M, matrix.device)
    mask1 = check_mask("mask1", mask1, B, N, matrix.device)
    if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real):
        raise TypeError(f"threshold: expected a float, got {type(threshold).__name__}")
    if not isinstance(mutual, bool):
        raise TypeError(f"mutual: expected a bool, got {type(mutual).__name__}")
    if topk is not None:
        if isinstance(topk, bool) or not isinstance(topk, numbers.Integral):
            raise TypeError(f"topk: expected None or an int >= 1, got {type(topk).__name__}")
        if topk < 1:
            raise ValueError(f"topk: expected None or an int >= 1, got {topk}")
    if confidence is not None:
        check_tensor("confidence", confidence, (B, M, N), floating=True, finite=True)
        check_same_device(matrix=matrix, confidence=confidence)
    scores = matrix if confidence is None else confidence
    if matrix.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=matrix.device)
        return Matches(empty, empty.clone(), empty.clone(), scores.new_zeros(0))

    keep = _keep_mask(matrix.detach(), mask0, mask1, threshold, mutual)
    if topk is not None and topk < M * N:
        flat = scores.detach().masked_fill(~keep, float("-inf")).reshape(B, M * N)
        best = torch.sort(flat, dim=1, descending=True, stable=True).indices[:, :topk]
        chosen = torch.zeros_like(keep.reshape(B, M * N)).scatter_(1, best, True)
        keep &= chosen.reshape(B, M, N)
    b, i, j = keep.nonzero(as_tuple=True)
    score = scores[b, i, j]
    # nonzero() is row-major; two stable sorts give (b, score descending, then i, j).
    order = torch.sort(score.detach(), descending=True, stable=True).indices
    order = order[torch.sort(b[order], stable=True).indices]
    return Matches(b[order], i[order], j[order], score[order])


def _keep_mask(values: Tensor, mask0: Tensor, mask1: Tensor, threshold: float, mutual: bool):
    valid = mask0[:, :, None] & mask1[:, None, :]
    keep = valid & (values > threshold)
    if mutual:
        masked = values.masked_fill(~valid, float("-inf"))
        keep &= masked == masked.amax(dim=2, keepdim=True)
        keep &= masked == masked.amax(dim=1, keepdim=True)
    return keep


def mutual_max_mask(matrix: Tensor, mask0: Tensor, mask1: Tensor, threshold: float = 0.1) -> Tensor:
    """The hard matches of a matrix: valid entries above ``threshold`` that are mutual maxima.

    The 0/1 matrix every training input of a head is built from; :meth:`sample` re-noises it
    instead of a soft estimate with ``x0_update="hard"``.

    Args:
        matrix: (B, M, N) floating, finite.
        mask0: (B, M) bool. mask1: (B, N) bool (True = valid).
        threshold: keep entries strictly above it.

    Returns:
        (B, M, N) bool; tied maxima are all kept (as :func:`extract_matches`).
    """
    return _keep_mask(matrix, mask0, mask1, threshold, True)


# ----- Procrustes ---------------------------------------------------------------------------------
class ProcrustesResult(NamedTuple):
    """R: (B, D, D) rotations (det +1). t: (B, D) translations. degenerate: (B,) bool."""

    R: Tensor
    t: Tensor
    degenerate: Tensor


def weighted_procrustes(
    src: Tensor,
    tgt: Tensor,
    weights: Optional[Tensor] = None,
    mask: Optional[Tensor] = None,
    eps: float = 1e-8,
) -> ProcrustesResult:
    """Weighted rigid alignment: the R, t minimising ``sum_k w_k ||R src_k + t - tgt_k||^2``.

    Kabsch/Umeyama without scale: SVD of the weighted cross-covariance ``H = U S V^T``,
    ``R = V diag(1, .., 1, d) U^T`` with ``d = sign(det(V U^T))``, so ``det(R) = +1`` even when
    the best orthogonal fit is a reflection. Batched, differentiable, no host synchronisation
    in the maths (the input validation does one), autocast disabled.

    An item is ``degenerate`` when its rotation is undetermined: total weight <= ``eps``, the
    cross-covariance (numerically) zero (a single point, all points identical on either side,
    uncorrelated sides), or for D = 3 of rank 1 (collinear points). Then R = identity and
    t = the weighted centroid difference (zero when the total weight is 0); values and
    gradients stay finite. The rank test is relative: ``s_2 <= tol * s_1`` and
    ``s_1 <= tol * sqrt(tr C_src tr C_tgt)`` with ``tol = 1000 * finfo(dtype).eps``.

    Gradients through the SVD are unstable when H has (nearly) repeated singular values, e.g.
    perfectly isotropic point sets; this is inherent to differentiating the SVD.

    Args:
        src: (B, K, D) source points (side 0), floating, finite.
        tgt: (B, K, D) corresponding target points (side 1), floating, finite.
        weights: (B, K) non-negative finite weights; None = all ones.
        mask: (B, K) bool, True = valid correspondence; None = all valid.
        eps: total weights <= eps count as no weight.

    Returns:
        ProcrustesResult(R (B, D, D), t (B, D), degenerate (B,) bool), R and t in
        ``promote_types(dtype, float32)`` (float32 for half inputs).
    """
    sizes: dict = {}
    check_tensor("src", src, ("B", "K", "D"), sizes=sizes, floating=True)
    check_tensor("tgt", tgt, ("B", "K", "D"), sizes=sizes, floating=True)
    B, K, D = src.shape
    if D not in (2, 3):
        raise ValueError(f"src: expected (B, K, 2) or (B, K, 3), got {tuple(src.shape)}")
    if weights is not None:
        check_tensor("weights", weights, (B, K), floating=True)
    check_same_device(src=src, tgt=tgt, weights=weights, mask=mask)
    mask = check_mask("mask", mask, B, K, src.device)
    if isinstance(eps, bool) or not isinstance(eps, numbers.Real) or not eps >= 0:
        raise ValueError(f"eps: expected a float >= 0, got {eps!r}")

    cdtype = torch.promote_types(torch.promote_types(src.dtype, tgt.dtype), torch.float32)
    if weights is not None:
        cdtype = torch.promote_types(cdtype, weights.dtype)
    device = src.device
    # One synchronisation for all value checks; which argument failed is sorted out afterwards.
    checks = [~torch.isfinite(src).all(), ~torch.isfinite(tgt).all()]
    if weights is not None:
        checks.append((~torch.isfinite(weights) | (weights < 0)).any())
    # skipped while torch.export/compile trace: the test reads data (see _checks.is_tracing)
    if src.numel() and not is_tracing() and bool(torch.stack(checks).any()):
        for name, x in (("src", src), ("tgt", tgt)):
            if not bool(torch.isfinite(x).all()):
                raise ValueError(f"{name}: contains NaN or Inf values")
        raise ValueError("weights: expected finite, non-negative values")

    with autocast_off(device):
        eye = torch.eye(D, dtype=cdtype, device=device).expand(B, D, D)
        if K == 0:
            return ProcrustesResult(
                eye.clone(),
                torch.zeros(B, D, dtype=cdtype, device=device),
                torch.ones(B, dtype=torch.bool, device=device),
            )
        x = src.to(cdtype)
        y = tgt.to(cdtype)
        ones = torch.ones((), dtype=cdtype, device=device)
        w = weights.to(cdtype) if weights is not None else ones.expand(B, K)
        w = torch.where(mask, w, torch.zeros_like(w))
        W = w.sum(1)  # (B,)
        has_weight = W > 0
        W_safe = torch.where(has_weight, W, ones)

        # Shift both clouds by their heaviest point first (R, t do not depend on the shift, so it
        # is detached): identical points then centre to exact zeros, and far-away clouds keep
        # their precision.
        ref = w.detach().argmax(1)[:, None, None].expand(B, 1, D)
        x_ref = x.detach().gather(1, ref)  # (B, 1, D)
        y_ref = y.detach().gather(1, ref)
        xs, ys = x - x_ref, y - y_ref
        wn = w / W_safe[:, None]
        mu_x = (wn[:, :, None] * xs).sum(1, keepdim=True)  # (B, 1, D), shifted frame
        mu_y = (wn[:, :, None] * ys).sum(1, keepdim=True)
        xc, yc = xs - mu_x, ys - mu_y
        H = (xc * wn[:, :, None]).transpose(1, 2) @ yc  # (B, D, D) weighted cross-covariance

        tol = 1000.0 * torch.finfo(cdtype).eps
        with torch.no_grad():
            s = torch.linalg.svdvals(H)  # descending
            var_x = (wn * (xc * xc).sum(2)).sum(1)
            var_y = (wn * (yc * yc).sum(2)).sum(1)
            degenerate = (W <= eps) | (s[:, 0] <= tol * torch.sqrt(var_x * var_y))
            if D == 3:
                degenerate |= s[:, 1] <= tol * s[:, 0]
        # Distinct singular values for the stand-in keep the SVD backward finite there.
        guard = torch.diag(torch.arange(D, 0, -1, dtype=cdtype, device=device)).expand(B, D, D)
        H = torch.where(degenerate[:, None, None], guard, H)
        U, _, Vh = torch.linalg.svd(H)
        V = Vh.transpose(1, 2)
        sign = torch.where(torch.linalg.det(V @ U.transpose(1, 2)) < 0, -ones, ones)
        fix = torch.ones(B, D, dtype=cdtype, device=device)
        fix = torch.cat([fix[:, :-1], sign[:, None]], 1)
        R = (V * fix[:, None, :]) @ U.transpose(1, 2)
        R = torch.where(degenerate[:, None, None], eye, R)
        centre_x = (x_ref + mu_x).squeeze(1)  # (B, D), original frame
        centre_y = (y_ref + mu_y).squeeze(1)
        t = centre_y - (R @ centre_x[:, :, None]).squeeze(2)
        t = torch.where(has_weight[:, None], t, torch.zeros_like(t))
    return ProcrustesResult(R, t, degenerate)


def apply_transform(points: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """Apply rigid transforms: ``points @ R^T + t``.

    Args:
        points: (B, K, D) points, D in {2, 3}.
        R: (B, D, D) rotations.
        t: (B, D) translations.

    Returns:
        (B, K, D) transformed points, in the promoted dtype of the inputs.
    """
    sizes: dict = {}
    check_tensor("points", points, ("B", None, "D"), sizes=sizes, floating=True)
    check_tensor("R", R, ("B", "D", "D"), sizes=sizes, floating=True)
    check_tensor("t", t, ("B", "D"), sizes=sizes, floating=True)
    check_same_device(points=points, R=R, t=t)
    dtype = torch.promote_types(torch.promote_types(points.dtype, R.dtype), t.dtype)
    return points.to(dtype) @ R.to(dtype).transpose(1, 2) + t.to(dtype)[:, None, :]


# ----- robust estimators on correspondences ------------------------------------------------
def pose_fitness(
    src: Tensor,
    tgt: Tensor,
    R: Tensor,
    t: Tensor,
    radius: float,
    weights: Optional[tuple[Tensor, Tensor]] = None,
) -> Tensor:
    """Share of ``src`` points that land within ``radius`` of a ``tgt`` point, per pose.

    A check of a pose that needs no correspondences: it scores any pose on the clouds
    themselves (the fitness of ICP and of Open3D's RANSAC). Computed in chunks of poses, so
    memory stays near 4 M distances whatever the number of poses.

    With ``weights`` (each point's predicted matchability in [0, 1], e.g. from
    :func:`view_matchability`), a source point that lands within ``radius`` scores its own
    weight plus that of the nearest target point, minus 1: contact between two regions both
    predicted to overlap counts +1, between two predicted not to, -1. At low overlap a wrong
    pose often lays more surface on surface than the true one, but in the wrong regions.

    Args:
        src: (P, 3) source cloud. tgt: (Q, 3) target cloud.
        R: (H, 3, 3) rotations, t: (H, 3) translations, ``tgt ~= src @ R.T + t``.
        radius: distance in the unit of the clouds (> 0).
        weights: optional (source weights (P,), target weights (Q,)), finite.

    Returns:
        (H,) float64 scores: shares in [0, 1], or in [-1, 1] with ``weights``; zeros when
        either cloud is empty.
    """
    check_tensor("src", src, (None, 3), floating=True)
    check_tensor("tgt", tgt, (None, 3), floating=True)
    sizes: dict = {}
    check_tensor("R", R, ("H", 3, 3), sizes=sizes, floating=True)
    check_tensor("t", t, ("H", 3), sizes=sizes, floating=True)
    radius = check_positive("radius", radius)
    w_src, w_tgt = _check_weights(weights, len(src), len(tgt))
    src, tgt = src.detach().double(), tgt.detach().double()
    R, t = R.detach().double(), t.detach().double()
    H = R.shape[0]
    if len(src) == 0 or len(tgt) == 0:
        return torch.zeros(H, dtype=torch.float64, device=src.device)
    chunk = max(1, 4_000_000 // (len(src) * len(tgt)))
    shares = []
    for k in range(0, H, chunk):
        moved = src[None] @ R[k : k + chunk].transpose(1, 2) + t[k : k + chunk, None, :]
        nearest, index = torch.cdist(moved, tgt[None].expand(len(moved), -1, -1)).min(-1)
        close = (nearest <= radius).double()
        if w_src is not None:
            close = close * (w_src + w_tgt[index] - 1)
        shares.append(close.mean(-1))
    return torch.cat(shares) if shares else torch.zeros(0, dtype=torch.float64, device=src.device)


def _check_weights(weights: Any, P: int, Q: int) -> tuple[Optional[Tensor], Optional[Tensor]]:
    """(source (P,), target (Q,)) float64 weights of :func:`pose_fitness`, or (None, None)."""
    if weights is None:
        return None, None
    if not isinstance(weights, (tuple, list)) or len(weights) != 2:
        raise ValueError("weights: expected a (source weights (P,), target weights (Q,)) pair")
    check_tensor("weights[0]", weights[0], (P,), floating=True, finite=True)
    check_tensor("weights[1]", weights[1], (Q,), floating=True, finite=True)
    return weights[0].detach().double(), weights[1].detach().double()


def view_matchability(
    matrix: Tensor,
    pos0: Tensor,
    pos1: Tensor,
    clouds: tuple[Tensor, Tensor],
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor]:
    """Each view point's predicted matchability: the mass of its nearest superpoint's row
    (source) or column (target) of a matching matrix, over the largest such mass.

    Args:
        matrix: (M, N) matching matrix of one item (e.g. a Sinkhorn estimate without its
            dustbin; rows and columns of matched superpoints carry the mass).
        pos0: (M, 3), pos1: (N, 3) superpoint positions, in the frame of ``clouds``.
        clouds: (source cloud (P, 3), target cloud (Q, 3)).
        mask0: optional (M,) bool valid superpoints; mask1 likewise (N,).

    Returns:
        (source weights (P,), target weights (Q,)) float64 in [0, 1] for :func:`pose_fitness`;
        all zeros without a valid superpoint or without mass.
    """
    sizes: dict = {}
    check_tensor("matrix", matrix, ("M", "N"), sizes=sizes, floating=True)
    check_tensor("pos0", pos0, ("M", 3), sizes=sizes, floating=True)
    check_tensor("pos1", pos1, ("N", 3), sizes=sizes, floating=True)
    if not isinstance(clouds, (tuple, list)) or len(clouds) != 2:
        raise ValueError("clouds: expected a (source cloud (P, 3), target cloud (Q, 3)) pair")
    check_tensor("clouds[0]", clouds[0], (None, 3), floating=True)
    check_tensor("clouds[1]", clouds[1], (None, 3), floating=True)
    out = []
    for mass, pos, cloud, mask, name in (
        (matrix.sum(1), pos0, clouds[0], mask0, "mask0"),
        (matrix.sum(0), pos1, clouds[1], mask1, "mask1"),
    ):
        mass, pos, cloud = mass.detach().double(), pos.detach().double(), cloud.detach().double()
        if mask is not None:
            check_tensor(name, mask, (len(pos),), dtype=torch.bool)
            mass, pos = mass[mask], pos[mask]
        if len(pos) == 0 or len(cloud) == 0 or not bool((mass > 0).any()):
            out.append(torch.zeros(len(cloud), dtype=torch.float64, device=cloud.device))
            continue
        nearest = torch.cdist(cloud, pos).argmin(-1)
        out.append((mass / mass.max()).clamp(0, 1)[nearest])
    return out[0], out[1]


def _refit_on_inliers(
    src: Tensor, tgt: Tensor, R: Tensor, t: Tensor, inliers: Tensor, tau: float, rounds: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Refit H hypotheses (R (H, 3, 3), t (H, 3), inliers (H, K)) on their inliers, batched.

    Each hypothesis stops on its own: at a degenerate fit (the last pose stays), or when its
    inliers fall below 3 or no longer change (the new pose stays, the inliers do not).
    """
    H, K = inliers.shape
    xs, ys = src[None].expand(H, K, 3), tgt[None].expand(H, K, 3)
    active = torch.ones(H, dtype=torch.bool)
    for _ in range(rounds):
        if not bool(active.any()):
            break
        fit = weighted_procrustes(xs, ys, mask=inliers)
        ok = active & ~fit.degenerate
        R = torch.where(ok[:, None, None], fit.R, R)
        t = torch.where(ok[:, None], fit.t, t)
        new = (xs @ R.transpose(1, 2) + t[:, None, :] - ys).norm(dim=-1) < tau
        moved_on = ok & (new.sum(1) >= 3) & (new != inliers).any(1)
        inliers = torch.where(moved_on[:, None], new, inliers)
        active = moved_on
    return R, t, inliers


def ransac_procrustes(
    src: Tensor,
    tgt: Tensor,
    *,
    iterations: int = 1000,
    tau: float = 0.08,
    refine: int = 3,
    generator: Optional[torch.Generator] = None,
    clouds: Optional[tuple[Tensor, Tensor]] = None,
    fitness_radius: float = 0.02,
    candidates: int = 1000,
    fitness_points: int = 256,
    coarse_points: int = 64,
    finalists: int = 50,
    weights: Optional[tuple[Tensor, Tensor]] = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """A rigid pose from putative correspondences: RANSAC over 3-point Procrustes hypotheses.

    ``iterations`` triplets are drawn at once and solved in one batched
    :func:`~diffreg_plugin.geometry.weighted_procrustes` call; the hypothesis with the most
    correspondences within ``tau`` wins (degenerate triplets count none), then its inliers are
    refitted ``refine`` times (inliers recomputed after each fit).

    With ``clouds``, the inlier count only shortlists: of the ``candidates`` hypotheses with
    the most inliers (at least 3), the one whose moved source cloud has the largest
    :func:`pose_fitness` at ``fitness_radius`` wins, returned as drawn. Coarse matches that
    miss their true partner by a neighbour or two often agree on a slightly wrong pose, which
    then gathers more inliers than the true one; the clouds themselves tell the two apart.
    The candidates are checked as drawn: refitting them on their inliers first pulls a right
    hypothesis towards that wrong consensus (measured on the rigid benchmark: 0.13 RR lost on
    3DMatch-like pairs). To stay cheap the check runs twice: every candidate on
    ``coarse_points`` source points, then the ``finalists`` best on ``fitness_points``. With
    ``weights`` (the views' predicted matchability) the check is :func:`pose_fitness`'s
    weighted score: contact in regions predicted not to overlap counts against a pose.

    Args:
        src: (K, 3) source points of the correspondences.
        tgt: (K, 3) target points.
        iterations: number of hypotheses (>= 1).
        tau: inlier distance, unit of the points.
        refine: refits of the winner on its inliers (without the fitness check).
        generator: random generator of the triplets (CPU).
        clouds: optional (source cloud (P, 3), target cloud (Q, 3)), the full views in the
            frame and unit of ``src`` / ``tgt``.
        fitness_radius: distance of :func:`pose_fitness`, unit of the points.
        candidates: hypotheses shortlisted for the fitness check (>= 1; 1 = the inlier count
            alone decides, as without ``clouds``).
        fitness_points: source-cloud points of the final check (evenly spaced in index).
        coarse_points: source-cloud points of the first pass (0 = no first pass: every
            candidate gets the final check).
        finalists: candidates that the first pass sends to the final check (>= 1).
        weights: optional (source weights (P,), target weights (Q,)) of ``clouds`` for the
            check (:func:`view_matchability`); needs ``clouds``.

    Returns:
        (R (3, 3), t (3,), inliers (K,) bool) with ``tgt ~= src @ R.T + t``. With fewer than 3
        correspondences (or only degenerate triplets) R is the identity and t the centroid
        difference (0 for none), and ``inliers`` is all False: no pose was determined.
    """
    check_tensor("src", src, ("K", 3), floating=True)
    check_tensor("tgt", tgt, (src.shape[0], 3), floating=True)
    iterations = check_int("iterations", iterations)
    refine = check_int("refine", refine, low=0)
    candidates = check_int("candidates", candidates)
    fitness_points = check_int("fitness_points", fitness_points)
    coarse_points = check_int("coarse_points", coarse_points, low=0)
    finalists = check_int("finalists", finalists)
    tau = check_positive("tau", tau)
    fitness_radius = check_positive("fitness_radius", fitness_radius)
    if clouds is not None:
        if not isinstance(clouds, (tuple, list)) or len(clouds) != 2:
            raise ValueError("clouds: expected a (source cloud (P, 3), target cloud (Q, 3)) pair")
        check_tensor("clouds[0]", clouds[0], (None, 3), floating=True, finite=True)
        check_tensor("clouds[1]", clouds[1], (None, 3), floating=True, finite=True)
        _check_weights(weights, len(clouds[0]), len(clouds[1]))
    elif weights is not None:
        raise ValueError("weights: the views' weights need clouds")
    src, tgt = src.detach().double(), tgt.detach().double()
    K = src.shape[0]
    eye = torch.eye(3, dtype=torch.float64)
    none = torch.zeros(K, dtype=torch.bool)
    if K < 3:
        t = tgt.mean(0) - src.mean(0) if K else torch.zeros(3, dtype=torch.float64)
        return eye, t, none
    idx = torch.randint(0, K, (iterations, 3), generator=generator)
    fit = weighted_procrustes(src[idx], tgt[idx])
    pred = src[None] @ fit.R.transpose(1, 2) + fit.t[:, None, :]  # (H, K, 3)
    close = (pred - tgt[None]).norm(dim=-1) < tau
    repeated = (idx[:, 0] == idx[:, 1]) | (idx[:, 0] == idx[:, 2]) | (idx[:, 1] == idx[:, 2])
    count = close.sum(1).masked_fill(fit.degenerate | repeated, -1)
    order = count.argsort(descending=True, stable=True)
    if int(count[order[0]]) < 3:
        return eye, tgt.mean(0) - src.mean(0), none
    checked = clouds is not None and candidates > 1
    shortlist = order[: candidates if checked else 1]
    shortlist = shortlist[count[shortlist] >= 3]
    R, t, inliers = fit.R[shortlist], fit.t[shortlist], close[shortlist]
    if not checked:
        R, t, inliers = _refit_on_inliers(src, tgt, R, t, inliers, tau, refine)
    best = 0
    if checked and len(shortlist) > 1:

        def fitness(index: Tensor, R: Tensor, t: Tensor) -> Tensor:  # on source points index
            index = index.to(clouds[0].device)
            w = None if weights is None else (weights[0][index], weights[1])
            return pose_fitness(clouds[0][index], clouds[1], R, t, fitness_radius, w)

        fine = _even_index(len(clouds[0]), fitness_points)
        keep = torch.arange(len(shortlist))
        if 0 < coarse_points < len(fine) and finalists < len(keep):
            coarse = fine[_even_index(len(fine), coarse_points)]
            keep = fitness(coarse, R, t).argsort(descending=True, stable=True)[:finalists]
        best = int(keep[fitness(fine, R[keep], t[keep]).argmax()])
    return R[best], t[best], inliers[best]


def _even_index(size: int, count: int) -> Tensor:
    """At most ``count`` of ``range(size)``, evenly spaced."""
    if size <= count:
        return torch.arange(size)
    return torch.linspace(0, size - 1, count).round().long()


def _even_subset(points: Tensor, count: int) -> Tensor:
    """At most ``count`` of ``points`` (P, D), evenly spaced in index."""
    return points[_even_index(len(points), count).to(points.device)]


def icp_refine(
    src: Tensor,
    tgt: Tensor,
    R: Tensor,
    t: Tensor,
    *,
    iterations: int = 30,
    max_distance: float = 0.05,
) -> tuple[Tensor, Tensor, float]:
    """Point-to-point ICP from an initial pose (nearest neighbours within ``max_distance``).

    Used by ``diffreg register`` after RANSAC (the benchmark's learned rows report the RANSAC
    pose itself).

    Args:
        src: (P, 3) source cloud. tgt: (Q, 3) target cloud.
        R: (3, 3), t: (3,): the initial pose, ``tgt ~= src @ R.T + t``.
        iterations: most ICP iterations.
        max_distance: correspondence distance, unit of the points.

    Returns:
        (R, t, overlap): the refined pose (the initial one when fewer than 3 points are ever
        within ``max_distance``) and the fraction of source points within it at the end.
    """
    src, tgt = src.detach().double(), tgt.detach().double()
    R, t = R.detach().double(), t.detach().double()
    fraction = 0.0
    for _ in range(iterations):
        d, j = torch.cdist(src @ R.T + t, tgt).min(1)
        keep = d < max_distance
        fraction = float(keep.double().mean())
        if int(keep.sum()) < 3:
            break
        fit = weighted_procrustes(src[keep][None], tgt[j[keep]][None])
        if bool(fit.degenerate[0]):
            break
        step = (fit.R[0] - R).abs().max() + (fit.t[0] - t).abs().max()
        R, t = fit.R[0], fit.t[0]
        if float(step) < 1e-7:
            break
    return R, t, fraction


def interpolate_flow(anchor_src: Tensor, anchor_tgt: Tensor, query: Tensor, k: int = 3) -> Tensor:
    """Flow at ``query`` points blended from matched anchors (inverse distance, k nearest).

    Args:
        anchor_src: (A, 3) matched source points. anchor_tgt: (A, 3) their matched targets.
        query: (Q, 3) source points to move.
        k: anchors blended per query point.

    Returns:
        (Q, 3) float64 flow; zeros when there is no anchor (nothing is known: no motion).
    """
    query = query.detach().double()
    if anchor_src.shape[0] == 0:
        return torch.zeros_like(query)
    a = anchor_src.detach().double()
    flow = anchor_tgt.detach().double() - a
    d = torch.cdist(query, a, compute_mode="donot_use_mm_for_euclid_dist")
    d_k, idx = d.topk(min(k, a.shape[0]), dim=1, largest=False)
    w = 1.0 / d_k.clamp_min(1e-10)
    return (w[..., None] * flow[idx]).sum(1) / w.sum(1, keepdim=True)
