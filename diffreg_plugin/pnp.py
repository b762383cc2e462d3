"""Pinhole camera geometry for 2D-3D heads: projection, lifting, and a differentiable weighted PnP.

Conventions: a pose ``(R, t)`` maps points of the point cloud's own frame into the camera frame,
``X_cam = X @ R.T + t`` (the convention of :func:`~diffreg_plugin.geometry.apply_transform` and of
OpenCV's ``solvePnP``). Intrinsics ``K (B, 3, 3)`` are pinhole matrices
``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; the third row is taken to be ``(0, 0, 1)``.
Pixels ``(u, v)`` are ``(column, row)``; depth is the camera-frame z, in the point cloud's units.

Every function here works on batches, keeps autograd, runs with autocast disabled in
``promote_types(dtype, float32)``, and is written not to synchronise with the host (shape checks
only, no value checks, no ``.item()``): degenerate inputs are reported through masks and flags
(tensors), not exceptions. Linear algebra therefore uses the ``*_ex`` solvers and Cholesky
(no error check) and closed forms for 3 x 3 matrices instead of ``torch.linalg.eigh`` / ``svd``
/ ``matrix_exp``, which synchronise on CUDA to check for errors or to pick a Pade degree.
"""

from __future__ import annotations

import math
import numbers
from typing import NamedTuple, Optional

import torch
from torch import Tensor

from diffreg_plugin._checks import check_mask, check_same_device, check_tensor
from diffreg_plugin._numerics import autocast_off, compute_dtype

__all__ = [
    "LiftedPoints",
    "PnPResult",
    "Projection",
    "lift_pixels",
    "normalize_pixels",
    "project_points",
    "weighted_pnp",
]


def _check_intrinsics(K: object, batch: Optional[int] = None) -> Tensor:
    return check_tensor("K", K, (batch, 3, 3), floating=True)


def _intrinsics_parts(K: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(fx, fy, cx, cy, skew), each (B, 1)."""
    return K[:, 0, 0:1], K[:, 1, 1:2], K[:, 0, 2:3], K[:, 1, 2:3], K[:, 0, 1:2]


def _safe_denominator(x: Tensor, tiny: float) -> Tensor:
    """``x`` with values of magnitude <= tiny replaced by ``tiny`` (sign kept where non-zero)."""
    return torch.where(x.abs() > tiny, x, torch.full_like(x, tiny))


# ----- projection and lifting ---------------------------------------------------------------------
class Projection(NamedTuple):
    """pixels: (B, K, 2) image positions ``(u, v)``. depth: (B, K) camera-frame z.

    Pixels of points with ``depth <= 0`` are finite but meaningless (mirrored through the
    camera centre, or divided by a tiny stand-in at depth ~0): test ``depth > 0``.
    """

    pixels: Tensor
    depth: Tensor


class LiftedPoints(NamedTuple):
    """points: (B, N, 3) camera-frame points, exactly 0 where invalid. valid: (B, N) bool."""

    points: Tensor
    valid: Tensor


def project_points(points: Tensor, R: Tensor, t: Tensor, K: Tensor) -> Projection:
    """Project points through a posed pinhole camera.

    Args:
        points: (B, P, 3) points in the point cloud's frame.
        R: (B, 3, 3) rotation into the camera frame.
        t: (B, 3) translation into the camera frame (same units as ``points``).
        K: (B, 3, 3) intrinsics in pixels.

    Returns:
        Projection(pixels (B, P, 2) ``K (X_cam / z)``, depth (B, P) ``z`` of ``X_cam``), in
        ``promote_types(dtype, float32)``. No NaN for finite inputs: a depth of magnitude below
        ``1e-12`` (float64: ``1e-30``) is divided as that stand-in.
    """
    sizes: dict = {}
    check_tensor("points", points, ("B", None, 3), sizes=sizes, floating=True)
    check_tensor("R", R, ("B", 3, 3), sizes=sizes, floating=True)
    check_tensor("t", t, ("B", 3), sizes=sizes, floating=True)
    _check_intrinsics(K, sizes["B"])
    check_same_device(points=points, R=R, t=t, K=K)
    cdtype = compute_dtype(points, R, t, K)
    with autocast_off(points.device):
        X = points.to(cdtype) @ R.to(cdtype).transpose(1, 2) + t.to(cdtype)[:, None, :]
        return _pinhole(X, K.to(cdtype))


def _pinhole(X: Tensor, K: Tensor) -> Projection:
    """Camera-frame points (B, P, 3) -> Projection, with a guarded depth."""
    z = X[..., 2]
    tiny = 1e-30 if X.dtype == torch.float64 else 1e-12
    zs = _safe_denominator(z, tiny)
    x, y = X[..., 0] / zs, X[..., 1] / zs
    fx, fy, cx, cy, skew = _intrinsics_parts(K)
    u = fx * x + skew * y + cx
    v = fy * y + cy
    return Projection(torch.stack([u, v], dim=-1), z)


def normalize_pixels(pixels: Tensor, K: Tensor) -> Tensor:
    """Pixels to normalised image coordinates ``K^-1 (u, v, 1)``: (B, P, 2) -> (B, P, 2).

    Closed form for upper-triangular ``K``; a zero focal length gives non-finite values (the
    callers here mask them).
    """
    fx, fy, cx, cy, skew = _intrinsics_parts(K)
    y = (pixels[..., 1] - cy) / fy
    x = (pixels[..., 0] - cx - skew * y) / fx
    return torch.stack([x, y], dim=-1)


def lift_pixels(pixels: Tensor, depth: Tensor, K: Tensor) -> LiftedPoints:
    """Back-project pixels with known depth into the camera frame: ``z K^-1 (u, v, 1)``.

    Args:
        pixels: (B, N, 2) image positions ``(u, v)`` in pixels.
        depth: (B, N) camera-frame depth; valid where finite and > 0 (0 is the usual "no
            measurement" value of depth maps).
        K: (B, 3, 3) intrinsics.

    Returns:
        LiftedPoints(points (B, N, 3), valid (B, N) bool): invalid depths (<= 0, NaN, inf),
        non-finite pixels and unusable intrinsics (non-finite, zero focal length) give
        ``valid = False`` and points exactly 0, with zero (finite) gradients there.
    """
    sizes: dict = {}
    check_tensor("pixels", pixels, ("B", "N", 2), sizes=sizes, floating=True)
    check_tensor("depth", depth, ("B", "N"), sizes=sizes, floating=True)
    _check_intrinsics(K, sizes["B"])
    check_same_device(pixels=pixels, depth=depth, K=K)
    cdtype = compute_dtype(pixels, depth, K)
    with autocast_off(pixels.device):
        Kc = K.to(cdtype)
        fx, fy = Kc[:, 0, 0], Kc[:, 1, 1]
        k_ok = torch.isfinite(Kc).flatten(1).all(1) & (fx != 0) & (fy != 0)
        Kg = torch.where(k_ok[:, None, None], Kc, torch.eye(3, dtype=cdtype, device=Kc.device))
        z = depth.to(cdtype)
        uv = pixels.to(cdtype)
        valid = torch.isfinite(z) & (z > 0) & torch.isfinite(uv).all(-1) & k_ok[:, None]
        # Replace before computing so that no NaN enters the graph (the backward of where would
        # otherwise multiply a zero gradient by a NaN derivative).
        z = torch.where(valid, z, torch.ones_like(z))
        uv = torch.where(valid[..., None], uv, torch.zeros_like(uv))
        xy = normalize_pixels(uv, Kg)
        points = torch.cat([xy * z[..., None], z[..., None]], dim=-1)
        points = torch.where(valid[..., None], points, torch.zeros_like(points))
    return LiftedPoints(points, valid)


# ----- small closed forms -------------------------------------------------------------------------
def _skew(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices ``[w]_x``."""
    zero = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], dim=-1
    ).reshape(*w.shape[:-1], 3, 3)  # fmt: skip


def _so3_exp(w: Tensor) -> Tensor:
    """Rodrigues' formula, (B, 3) -> (B, 3, 3), finite values and gradients at w = 0.

    (``torch.linalg.matrix_exp`` would synchronise on CUDA to choose its Pade degree.)
    """
    theta2 = (w * w).sum(-1)
    small = theta2 < 1e-8
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    W = _skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a[:, None, None] * W + b[:, None, None] * (W @ W)


def _det3(A: Tensor) -> Tensor:
    """Determinants of (B, 3, 3) matrices (closed form)."""
    c0, c1, c2 = A[..., 0], A[..., 1], A[..., 2]
    return (c0 * torch.linalg.cross(c1, c2)).sum(-1)


def _polar_rotation(A: Tensor, iters: int = 10) -> Tensor:
    """Orthogonal polar factor of (B, 3, 3) matrices with ``det > 0``: the closest rotation.

    Scaled Newton iteration ``X <- (g X + X^-T / g) / 2`` (Higham), with the inverse from the
    adjugate. Unlike the SVD route it has finite gradients when the singular values coincide,
    which is exactly the noise-free case (``A = s R``). Converges in about 3 steps for the
    near-rotations the DLT gives; 10 cover condition numbers up to ~1e8.
    """
    X = A
    for _ in range(iters):
        c0, c1, c2 = X[..., 0], X[..., 1], X[..., 2]
        cof = torch.stack(
            [torch.linalg.cross(c1, c2), torch.linalg.cross(c2, c0), torch.linalg.cross(c0, c1)],
            dim=-1,
        )  # columns of det(X) X^-T
        det = (c0 * cof[..., 0]).sum(-1)[:, None, None]
        inv_t = cof / det
        g = torch.sqrt(inv_t.flatten(1).norm(dim=1) / X.flatten(1).norm(dim=1))[:, None, None]
        X = 0.5 * (g * X + inv_t / g)
    return X


def _positive_definite(S: Tensor) -> Tensor:
    """(B, n, n) symmetric -> (B,) bool, True where a Cholesky factorisation succeeds."""
    return torch.linalg.cholesky_ex(S).info == 0


_PLANAR_TOL = 100.0
_NULL_TOL = 100.0


# ----- PnP ----------------------------------------------------------------------------------------
class PnPResult(NamedTuple):
    """R: (B, 3, 3) rotation into the camera frame (det +1). t: (B, 3). degenerate: (B,) bool.

    ``X_cam = X @ R.T + t``; degenerate items hold the identity and a zero translation.
    """

    R: Tensor
    t: Tensor
    degenerate: Tensor


def weighted_pnp(
    points3d: Tensor,
    pixels: Tensor,
    weights: Optional[Tensor],
    K_intr: Tensor,
    mask: Optional[Tensor] = None,
    refine_steps: int = 3,
    eps: float = 1e-8,
) -> PnPResult:
    """Weighted Perspective-n-Point: the camera pose that best explains weighted 3D-2D pairs.

    1. Normalise: pixels to normalised image coordinates ``K^-1 (u, v, 1)``; both sides
       centred at their weighted centroid and scaled to unit weighted RMS (Hartley).
    2. DLT: the 3 x 4 projection ``P`` minimising ``sum_k w_k ||a_k(P)||^2`` (the two algebraic
       residuals ``x_k p3.X_k - p1.X_k``, ``y_k p3.X_k - p2.X_k`` of each pair), i.e. the
       eigenvector of the smallest eigenvalue of the weighted 12 x 12 normal matrix. It is
       found by shifted inverse iteration (no autograd) and re-attached to the graph by one
       first-order perturbation step, whose gradient is the exact eigenvector derivative and
       needs only the smallest eigenvalue to be simple.
    3. Sign and scale: ``P`` is negated if the weighted mean depth of the points is negative
       (points in front of the camera); ``R`` is the orthogonal polar factor of ``P[:, :3]``
       (Newton iteration), the scale ``s = tr(R^T P[:, :3]) / 3`` (the least-squares scale of
       ``s R`` to ``P[:, :3]``) divides the translation, and the normalisations are undone.
    4. Refine (``refine_steps`` Levenberg-Marquardt steps, damping 1e-4, each kept only where
       it lowers the weighted reprojection error ``sum_k w_k ||pi(R X_k + t) - x_k||^2`` in
       normalised coordinates without losing points in front): the DLT minimises an algebraic
       error, which weights far points less; the refinement minimises the geometric one.
       Points at depth <= ``1e-6`` times the cloud's RMS radius drop out of the refinement.

    An item is ``degenerate`` (identity, zero translation, finite values and gradients) when its
    total weight is <= ``eps``, fewer than 6 points carry a normalised weight > ``eps``, its
    weighted 3D points are (numerically) coplanar or collinear (the 12-parameter DLT is
    undetermined for planar scenes), its pixels (numerically) coincide, the DLT null space is
    not one-dimensional, the DLT solution is a reflection once the points are put in front of
    the camera (inconsistent data), or ``K`` is unusable. Pairs with non-finite values or
    negative weights are dropped (weight 0). Thresholds are relative: ``100 eps_dtype`` for the
    planarity test (smallest eigenvalue of the trace-normalised 3D covariance) and the DLT
    null-space test. In float32 a cloud thinner than about 0.3 % of its extent is therefore
    planar (the normal matrix squares the condition number); solve in float64 for such scenes
    (the 2D-3D embeddings do).

    ``w_k`` multiplies the squared residuals, as in ``weighted_procrustes``; kornia's
    ``solve_pnp_dlt`` scales the rows of the system instead, which squares the weights.

    Args:
        points3d: (B, P, 3) points in the point cloud's frame.
        pixels: (B, P, 2) their image positions ``(u, v)`` in pixels.
        weights: (B, P) non-negative weights (e.g. a matching matrix's row mass); None = ones.
        K_intr: (B, 3, 3) intrinsics.
        mask: (B, P) bool, True = use the pair; None = all.
        refine_steps: Levenberg-Marquardt steps after the DLT (0 = the plain DLT).
        eps: weight threshold (see above).

    Returns:
        PnPResult(R (B, 3, 3), t (B, 3), degenerate (B,) bool) in
        ``promote_types(dtype, float32)``; ``X_cam = X @ R.T + t``.
    """
    sizes: dict = {}
    check_tensor("points3d", points3d, ("B", "P", 3), sizes=sizes, floating=True)
    check_tensor("pixels", pixels, ("B", "P", 2), sizes=sizes, floating=True)
    B, P = sizes["B"], sizes["P"]
    if weights is not None:
        check_tensor("weights", weights, (B, P), floating=True)
    _check_intrinsics(K_intr, B)
    check_same_device(points3d=points3d, pixels=pixels, weights=weights, K_intr=K_intr, mask=mask)
    mask = check_mask("mask", mask, B, P, points3d.device)
    if isinstance(refine_steps, bool) or not isinstance(refine_steps, numbers.Integral):
        raise TypeError(f"refine_steps: expected an int >= 0, got {type(refine_steps).__name__}")
    if refine_steps < 0:
        raise ValueError(f"refine_steps: expected an int >= 0, got {refine_steps}")
    if isinstance(eps, bool) or not isinstance(eps, numbers.Real) or not eps >= 0:
        raise ValueError(f"eps: expected a float >= 0, got {eps!r}")
    cdtype = compute_dtype(points3d, pixels, weights, K_intr)
    with autocast_off(points3d.device):
        return _weighted_pnp(
            points3d.to(cdtype), pixels.to(cdtype),
            None if weights is None else weights.to(cdtype), K_intr.to(cdtype), mask,
            int(refine_steps), float(eps),
        )  # fmt: skip


def _weighted_pnp(
    X: Tensor, uv: Tensor, w: Optional[Tensor], K: Tensor, mask: Tensor, steps: int, eps: float
) -> PnPResult:
    B, P, _ = X.shape
    dtype, device = X.dtype, X.device
    eye3 = torch.eye(3, dtype=dtype, device=device).expand(B, 3, 3)
    if P == 0:  # still attached to the inputs' graph
        zero = (X.sum() + uv.sum()) * 0.0
        return PnPResult(
            eye3 + zero, X.new_zeros(B, 3) + zero, torch.ones(B, dtype=torch.bool, device=device)
        )
    rel = 100.0 * torch.finfo(dtype).eps
    one = torch.ones((), dtype=dtype, device=device)

    # Unusable intrinsics: flag the item and compute with the identity.
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    k_ok = torch.isfinite(K).flatten(1).all(1) & (fx != 0) & (fy != 0)
    K = torch.where(k_ok[:, None, None], K, torch.eye(3, dtype=dtype, device=device))
    xn = normalize_pixels(uv, K)
    w = torch.ones(B, P, dtype=dtype, device=device) if w is None else w
    usable = mask & torch.isfinite(X).all(-1) & torch.isfinite(xn).all(-1)
    usable = usable & torch.isfinite(w) & (w > 0)
    # Replace before use: no NaN may enter the graph, even in unselected branches.
    w = torch.where(usable, w, torch.zeros_like(w))
    X = torch.where(usable[..., None], X, torch.zeros_like(X))
    xn = torch.where(usable[..., None], xn, torch.zeros_like(xn))

    W = w.sum(1)
    degenerate = ~k_ok | ~(W > eps)
    wn = w / torch.where(W > eps, W, one)[:, None]
    degenerate = degenerate | ((wn > eps).sum(1) < 6)

    # Hartley normalisation of both sides (weighted centroid, unit weighted RMS radius).
    def normalise(x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        centre = (wn[..., None] * x).sum(1)
        xc = x - centre[:, None]
        var = (wn * (xc * xc).sum(-1)).sum(1)
        # Spread below the rounding level of the coordinates: (numerically) one point.
        ok = var > rel * rel * (centre * centre).sum(-1) + torch.finfo(dtype).tiny
        scale = torch.sqrt(torch.where(ok, var, one))
        return xc / scale[:, None, None], centre, scale, ok

    Xs, c3, s3, ok3 = normalise(X)
    xs, c2, s2, ok2 = normalise(xn)
    degenerate = degenerate | ~ok3 | ~ok2
    # Coplanar / collinear points: the trace-1 covariance has a (near) zero eigenvalue.
    C3 = (wn[..., None, None] * Xs[..., :, None] * Xs[..., None, :]).sum(1)
    planar_tol = _PLANAR_TOL * torch.finfo(dtype).eps
    degenerate = degenerate | ~_positive_definite(C3 - planar_tol * eye3)

    # The weighted DLT normal matrix.
    Xh = torch.cat([Xs, torch.ones_like(Xs[..., :1])], dim=-1)  # (B, P, 4)
    zero = torch.zeros_like(Xh)
    a1 = torch.cat([Xh, zero, -xs[..., 0:1] * Xh], dim=-1)  # (B, P, 12)
    a2 = torch.cat([zero, Xh, -xs[..., 1:2] * Xh], dim=-1)
    M = torch.einsum("bp,bpi,bpj->bij", wn, a1, a1) + torch.einsum("bp,bpi,bpj->bij", wn, a2, a2)
    trace = torch.diagonal(M, dim1=1, dim2=2).sum(-1)
    M = M / torch.where(trace > 0, trace / 12.0, one)[:, None, None]  # mean eigenvalue 1
    eye12 = torch.eye(12, dtype=dtype, device=device)
    guard12 = torch.diag(torch.arange(1, 13, dtype=dtype, device=device))
    M = torch.where(degenerate[:, None, None], guard12, M)  # distinct eigenvalues, well posed

    with torch.no_grad():
        Md = M.detach()
        shifted = Md + (10.0 * torch.finfo(dtype).eps) * eye12
        v = torch.linspace(1.0, 2.0, 12, dtype=dtype, device=device).expand(B, 12)
        for _ in range(10):
            v = torch.linalg.solve_ex(shifted, v[..., None]).result[..., 0]
            v = v / _safe_denominator(v.norm(dim=-1, keepdim=True), 1e-30)
        v = torch.where(torch.isfinite(v).all(-1, keepdim=True), v, eye12[0].expand(B, 12))
        lam = (v * (Md @ v[..., None])[..., 0]).sum(-1)
        vvT = v[:, :, None] * v[:, None, :]
        # Null space of dimension >= 2: the second-smallest eigenvalue (that of the deflated
        # matrix) is (near) zero.
        null_tol = _NULL_TOL * torch.finfo(dtype).eps
        degenerate = degenerate | ~_positive_definite(Md + vvT - null_tol * eye12)
        bridge = Md - lam[:, None, None] * eye12 + vvT
        bridge = torch.where(degenerate[:, None, None], eye12.expand(B, 12, 12), bridge)
    # First-order re-attachment: value v (up to the inverse iteration's residual), gradient
    # dv = -(M - lam)^+ dM v.
    residual = (M @ v[..., None])[..., 0]
    residual = residual - (v * residual).sum(-1, keepdim=True) * v
    v = v - torch.linalg.solve_ex(bridge, residual[..., None]).result[..., 0]

    # Undo the 2D normalisation: [xn, 1] ~ T2^-1 [xs, 1].
    Ps = v.reshape(B, 3, 4)
    Pn = torch.cat([s2[:, None, None] * Ps[:, :2] + c2[:, :, None] * Ps[:, 2:], Ps[:, 2:]], 1)
    # Pn maps [Xs, 1] to the homogeneous normalised image coordinates.
    depth = (Xh @ Pn[:, 2, :, None])[..., 0]  # projective depth of each point
    front = (wn * depth).sum(1)
    Pn = Pn * torch.where(front < 0, -one, one)[:, None, None]
    A, b = Pn[:, :, :3], Pn[:, :, 3]
    det = _det3(A)
    size = (A.flatten(1).norm(dim=1) / math.sqrt(3.0)) ** 3
    # A reflection (inconsistent data) or a singular block.
    degenerate = degenerate | ~(det > 1e-6 * size)
    A = torch.where(degenerate[:, None, None], eye3, A)
    b = torch.where(degenerate[:, None], torch.zeros_like(b), b)
    R = _polar_rotation(A)
    scale = torch.diagonal(R.transpose(1, 2) @ A, dim1=1, dim2=2).sum(-1) / 3.0
    tn = b / torch.where(scale > 0, scale, one)[:, None]
    # X_cam ~ R (X - c3) / s3 + tn, in metric units s3 (R (X - c3) / s3 + tn).
    t = s3[:, None] * tn - (R @ c3[..., None])[..., 0]

    z_min = 1e-6 * s3
    for _ in range(steps):
        R, t = _lm_step(X, xn, wn, R, t, z_min)
    R = torch.where(degenerate[:, None, None], eye3, R)
    t = torch.where(degenerate[:, None], torch.zeros_like(t), t)
    return PnPResult(R, t, degenerate)


def _reprojection(
    X: Tensor, xn: Tensor, wn: Tensor, R: Tensor, t: Tensor, z_min: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Camera points, residuals (B, P, 2), in-front weights (B, P) and the weighted cost (B,)."""
    Xc = X @ R.transpose(1, 2) + t[:, None, :]
    z = Xc[..., 2]
    front = z > z_min[:, None]
    zs = torch.where(front, z, torch.ones_like(z))
    r = Xc[..., :2] / zs[..., None] - xn
    wf = torch.where(front, wn, torch.zeros_like(wn))
    return Xc, r, wf, (wf * (r * r).sum(-1)).sum(1)


def _lm_step(
    X: Tensor, xn: Tensor, wn: Tensor, R: Tensor, t: Tensor, z_min: Tensor
) -> tuple[Tensor, Tensor]:
    """One damped Gauss-Newton step on the pose, kept only where it lowers the cost.

    Left perturbation ``X_cam <- exp([w]_x) X_cam + tau``: ``R <- exp(w) R``,
    ``t <- exp(w) t + tau``.
    """
    Xc, r, wf, cost = _reprojection(X, xn, wn, R, t, z_min)
    z = torch.where(wf > 0, Xc[..., 2], torch.ones_like(Xc[..., 2]))
    px, py = Xc[..., 0] / z, Xc[..., 1] / z
    zero, inv_z = torch.zeros_like(z), 1.0 / z
    # d(pi)/d(X_cam) = (1/z) [[1, 0, -x/z], [0, 1, -y/z]]
    Jp = torch.stack([inv_z, zero, -px * inv_z, zero, inv_z, -py * inv_z], -1)
    Jp = Jp.reshape(*z.shape, 2, 3)
    eye = torch.eye(3, dtype=X.dtype, device=X.device).expand(*z.shape, 3, 3)
    Jx = torch.cat([-_skew(Xc), eye], -1)  # d(X_cam)/d(w, tau)
    J = Jp @ Jx  # (B, P, 2, 6)
    H = torch.einsum("bp,bpki,bpkj->bij", wf, J, J)
    g = torch.einsum("bp,bpki,bpk->bi", wf, J, r)
    diag = torch.diagonal(H, dim1=1, dim2=2)
    floor = 1e-12 * diag.sum(-1, keepdim=True) / 6.0 + torch.finfo(X.dtype).tiny ** 0.5
    H = H + torch.diag_embed(1e-4 * diag + floor)
    delta = -torch.linalg.solve_ex(H, g[..., None]).result[..., 0]
    delta = torch.where(torch.isfinite(delta).all(-1, keepdim=True), delta, torch.zeros_like(delta))
    E = _so3_exp(delta[:, :3])
    R_new = E @ R
    t_new = (E @ t[..., None])[..., 0] + delta[:, 3:]
    _, _, wf_new, cost_new = _reprojection(X, xn, wn, R_new, t_new, z_min)
    keep = (cost_new <= cost) & (wf_new.sum(1) >= wf.sum(1))
    return (
        torch.where(keep[:, None, None], R_new, R),
        torch.where(keep[:, None], t_new, t),
    )
