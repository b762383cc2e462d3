"""Classical 3D registration baselines a user would pick instead of a learned matcher.

- :func:`fpfh_ransac`: rigid. FPFH descriptors on voxel-downsampled clouds, RANSAC over their
  nearest-neighbour matches, then optional point-to-point ICP; Open3D's implementation.
- :func:`cpd_nonrigid`: non-rigid. Coherent Point Drift (Myronenko and Song), the Gaussian
  motion-coherence model, through the ``pycpd`` package (pure numpy).

Both take (N, 3) arrays (numpy, or anything ``np.asarray`` accepts such as CPU tensors) in any
unit, use the convention ``tgt ≈ src @ R.T + t`` (and ``src + flow ≈`` its place in the target)
and return the wall time in seconds of the whole call, feature computation included. The
optional packages are imported inside the functions; when one is missing an ImportError says
what to install (the ``bench3d`` extra, or the package itself).
"""

from __future__ import annotations

import time
from typing import Tuple

import numpy as np

from diffreg_plugin._checks import check_int, check_positive
from diffreg_plugin.io.pointclouds import check_points
from diffreg_plugin.pipelines.fpfh import fpfh_ransac

__all__ = ["cpd_nonrigid", "fpfh_ransac"]

_PYCPD_HINT = (
    "cpd_nonrigid needs pycpd: install the 'bench3d' extra (pip install 'diffreg-plugin[bench3d]') "
    "or the package itself (pip install pycpd)"
)


def _gaussian_kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.exp(-np.maximum(d2, 0.0) / (2.0 * beta * beta))


def cpd_nonrigid(
    src: np.ndarray,
    tgt: np.ndarray,
    *,
    beta: float = 2.0,
    lam: float = 2.0,
    w: float = 0.2,
    max_iterations: int = 100,
    tolerance: float = 1e-5,
    max_points: int = 512,
    seed: int = 0,
) -> Tuple[np.ndarray, float]:
    """Non-rigid Coherent Point Drift (pycpd): a smooth flow that moves ``src`` onto ``tgt``.

    Both clouds are first normalised together (one centre, one scale: the RMS distance to the
    centre of all points), so ``beta`` and ``lam`` are in those units whatever the data's unit.
    The source is the Gaussian mixture's centroids, displaced by ``G W`` with the Gaussian kernel
    ``G`` of width ``beta``. Clouds larger than ``max_points`` are randomly subsampled (seeded);
    the fitted motion field ``v(z) = sum_k exp(-|z - y_k|^2 / (2 beta^2)) w_k`` is then
    evaluated at every source point, so the flow is defined for all of them. pycpd's cost is
    O(M N) memory and O(M^3) time per iteration (M = N = 512: about 0.05 s per iteration on
    one CPU core). The defaults are CPD's (``beta = lam = 2`` on normalised data) with an
    outlier weight of 0.2, since part of each partial view has no counterpart.

    Args:
        src: (N, 3) source points.
        tgt: (M, 3) target points.
        beta: kernel width (> 0), normalised units (the clouds' RMS radius is 1); larger is
            smoother.
        lam: regularisation weight (> 0, pycpd's ``alpha``); larger is stiffer.
        w: weight of the uniform outlier component, in [0, 1).
        max_iterations: EM iteration cap (>= 1).
        tolerance: stop when the mixture variance changes by less than this (normalised units).
        max_points: subsample each cloud to at most this many points (>= 3).
        seed: seed of the subsampling (>= 0).

    Returns:
        ``(flow, seconds)``: (N, 3) float64 flow in the unit of the points (``src + flow`` is
        each point's estimated place in the target), and the wall time of the call.

    Raises:
        ImportError: when pycpd is not installed (says what to install).
        ValueError: naming the argument for bad inputs.
    """
    src_np, tgt_np = check_points("src", src, 3), check_points("tgt", tgt, 3)
    beta = check_positive("beta", beta)
    lam = check_positive("lam", lam)
    w = check_positive("w", w, allow_zero=True)
    if w >= 1.0:
        raise ValueError(f"w: expected a number in [0, 1), got {w!r}")
    iters = check_int("max_iterations", max_iterations, 1)
    tol = check_positive("tolerance", tolerance, allow_zero=True)
    cap = check_int("max_points", max_points, 3)
    seed = check_int("seed", seed, 0)
    try:
        from pycpd import DeformableRegistration
    except ImportError as err:
        raise ImportError(f"{_PYCPD_HINT} ({err})") from err
    start = time.perf_counter()
    both = np.concatenate([src_np, tgt_np])
    center = both.mean(0)
    scale = float(np.sqrt(((both - center) ** 2).sum(1).mean()))
    if not scale > 0:
        raise ValueError("src: all points of src and tgt coincide; nothing to register")
    y_all, x_all = (src_np - center) / scale, (tgt_np - center) / scale
    rng = np.random.default_rng(seed)
    y = y_all[rng.choice(len(y_all), cap, replace=False)] if len(y_all) > cap else y_all
    x = x_all[rng.choice(len(x_all), cap, replace=False)] if len(x_all) > cap else x_all
    solver = DeformableRegistration(
        X=np.ascontiguousarray(x),
        Y=np.ascontiguousarray(y),
        alpha=lam,
        beta=beta,
        w=w,
        max_iterations=iters,
        tolerance=tol,
    )
    solver.register()
    flow = _gaussian_kernel(y_all, y, beta) @ solver.W * scale
    seconds = time.perf_counter() - start
    return flow, seconds
