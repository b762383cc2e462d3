"""FPFH + RANSAC (+ ICP): the classical global registration, Open3D's implementation.

``diffreg register --fallback fpfh`` runs it beside the learned pose, and the 3D benchmark
reports it as the baseline a user would pick instead. open3d is imported on the first call.
"""

from __future__ import annotations

import time
from typing import Tuple

import numpy as np

from diffreg_plugin._checks import check_int, check_positive
from diffreg_plugin.io.pointclouds import check_points

__all__ = ["fpfh_ransac"]

_OPEN3D_HINT = (
    "fpfh_ransac needs open3d: install the 'open3d' extra (pip install 'diffreg-plugin[open3d]') "
    "or the package itself (pip install open3d-cpu, or open3d; on Debian open3d also needs the "
    "system library libusb-1.0-0)"
)


def fpfh_ransac(
    src: np.ndarray,
    tgt: np.ndarray,
    voxel_size: float,
    *,
    icp: bool = True,
    max_iterations: int = 100_000,
    confidence: float = 0.999,
    mutual_filter: bool = True,
    seed: int = 0,
) -> Tuple[np.ndarray, np.ndarray, float]:
    """Global rigid registration with FPFH features and RANSAC (Open3D), then point-to-point ICP.

    Every radius scales with ``voxel_size`` (Open3D's usual recipe): both clouds are downsampled
    on a voxel grid of that size; normals are estimated within 2 voxels (up to 30 neighbours);
    FPFH within 5 voxels (up to 100 neighbours); RANSAC draws 3 feature matches per hypothesis,
    prunes it with an edge-length check (0.9) and a distance check, and counts inliers within
    1.5 voxels; ICP refines on the full-resolution clouds with a 1-voxel correspondence distance.
    A good ``voxel_size`` is 2-3 times the point spacing (0.02-0.03 for 1024 points on a shape
    of diameter 1).

    Open3D has no per-call generator: ``seed`` reseeds Open3D's own global generator
    (``open3d.utility.random.seed``) before RANSAC. RANSAC runs on several threads, so two calls
    with the same seed usually, but not always, agree.

    Args:
        src: (N, 3) source points.
        tgt: (M, 3) target points.
        voxel_size: voxel size (> 0), unit of the points.
        icp: refine with point-to-point ICP.
        max_iterations: RANSAC iteration cap.
        confidence: RANSAC stopping confidence in (0, 1].
        mutual_filter: keep only mutual nearest feature matches.
        seed: seed of Open3D's generator (>= 0).

    Returns:
        ``(R, t, seconds)``: (3, 3) float64 rotation and (3,) float64 translation with
        ``tgt ≈ src @ R.T + t``, and the wall time of the call.

    Raises:
        ImportError: when open3d is not installed (says what to install).
        ValueError: naming the argument for bad inputs.
    """
    src_np, tgt_np = check_points("src", src, 8), check_points("tgt", tgt, 8)
    voxel = check_positive("voxel_size", voxel_size)
    iters = check_int("max_iterations", max_iterations, 1)
    conf = check_positive("confidence", confidence)
    if conf > 1.0:
        raise ValueError(f"confidence: expected a number in (0, 1], got {confidence!r}")
    seed = check_int("seed", seed, 0)
    try:
        import open3d as o3d
    except ImportError as err:
        raise ImportError(f"{_OPEN3D_HINT} ({err})") from err
    reg = o3d.pipelines.registration
    start = time.perf_counter()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        full_s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_np))
        full_t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt_np))
        down_s, down_t = full_s.voxel_down_sample(voxel), full_t.voxel_down_sample(voxel)
        feats = []
        for cloud in (down_s, down_t):
            cloud.estimate_normals(
                o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30)
            )
            feats.append(
                reg.compute_fpfh_feature(
                    cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
                )
            )
        o3d.utility.random.seed(seed)
        result = reg.registration_ransac_based_on_feature_matching(
            down_s,
            down_t,
            feats[0],
            feats[1],
            mutual_filter,
            1.5 * voxel,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel),
            ],
            reg.RANSACConvergenceCriteria(iters, conf),
        )
        transform = np.asarray(result.transformation, dtype=np.float64)
        if icp:
            refined = reg.registration_icp(
                full_s,
                full_t,
                voxel,
                transform,
                reg.TransformationEstimationPointToPoint(False),
                reg.ICPConvergenceCriteria(max_iteration=50),
            )
            transform = np.asarray(refined.transformation, dtype=np.float64)
    seconds = time.perf_counter() - start
    return transform[:3, :3].copy(), transform[:3, 3].copy(), seconds
