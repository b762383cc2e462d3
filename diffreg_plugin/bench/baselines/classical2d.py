"""Classical 2D baselines and the robust estimators every row of the 2D benchmark shares.

- :func:`sift_match`: kornia's SIFT (``kornia.feature.SIFTFeature``: DoG detector + RootSIFT
  descriptor, no learned weights) + mutual nearest neighbours with Lowe's ratio test
  (``kornia.feature.match_smnn``), with timings.
- :func:`estimate_homography`: kornia's RANSAC (``kornia.geometry.RANSAC``, model
  ``"homography"``, seeded: it draws from a private generator and leaves torch's global random
  state alone) on any matches, so that the learned rows and the SIFT row share one estimator.
- :func:`sift_homography`: the two above, i.e. the classical row of the homography table.
- :func:`estimate_relative_pose`: the essential matrix by kornia's RANSAC (``"essential"``,
  five-point samples, on camera-normalised points), then the pose by the cheirality test
  (``kornia.geometry.epipolar.motion_from_essential_choose_solution``); for the stereo pair.

Only kornia and torch are needed (no OpenCV). Points are pixels ``(x, y)``; images (H, W),
(1, H, W) or (1, 1, H, W) float in [0, 1].
"""

from __future__ import annotations

import time
from typing import NamedTuple, Optional

import torch
from torch import Tensor

from diffreg_plugin._checks import check_tensor

__all__ = [
    "MatchResult",
    "PoseResult",
    "estimate_homography",
    "estimate_relative_pose",
    "sift_features",
    "sift_homography",
    "sift_match",
    "sift_relative_pose",
]


class MatchResult(NamedTuple):
    """Matches and (optionally) a homography.

    mkpts0, mkpts1: (K, 2) float32 pixels; scores: (K,) (1 - descriptor distance ratio for
    SIFT, higher is better); H: (3, 3) float64 image 0 -> image 1, or None (not estimated /
    failed); inliers: (K,) bool (all False without H); timings: seconds per stage
    (``detect``, ``match``, ``ransac``, ``total``).
    """

    mkpts0: Tensor
    mkpts1: Tensor
    scores: Tensor
    H: Optional[Tensor]
    inliers: Tensor
    timings: dict


class PoseResult(NamedTuple):
    """R (3, 3), t (3,) unit vector (``X1 = R X0 + t`` up to scale), E (3, 3), inliers (K,) bool,
    or R = t = E = None when the estimation failed; timings in seconds."""

    R: Optional[Tensor]
    t: Optional[Tensor]
    E: Optional[Tensor]
    inliers: Tensor
    timings: dict


def _as_image(name: str, image: Tensor) -> Tensor:
    if not isinstance(image, Tensor):
        raise TypeError(f"{name}: expected a tensor (H, W), (1, H, W) or (1, 1, H, W)")
    if image.dim() == 2:
        image = image[None, None]
    elif image.dim() == 3:
        image = image[None]
    check_tensor(name, image, (1, 1, None, None), floating=True, finite=True)
    return image


def _check_points(mkpts0: Tensor, mkpts1: Tensor) -> tuple[Tensor, Tensor]:
    sizes: dict = {}
    check_tensor("mkpts0", mkpts0, ("K", 2), sizes=sizes, floating=True)
    check_tensor("mkpts1", mkpts1, ("K", 2), sizes=sizes, floating=True)
    return mkpts0.detach(), mkpts1.detach()


_SIFT_CACHE: dict = {}


def _sift(num_features: int, device: torch.device):  # noqa: ANN202 - a kornia module
    import kornia.feature as KF

    key = (num_features, str(device))
    if key not in _SIFT_CACHE:
        # Building it initialises a few conv layers from the global RNG: keep that stream intact.
        with torch.random.fork_rng(devices=[]):
            _SIFT_CACHE[key] = KF.SIFTFeature(
                num_features=num_features, upright=False, device=device
            )
    return _SIFT_CACHE[key]


@torch.no_grad()
def sift_features(image: Tensor, num_features: int = 512) -> tuple[Tensor, Tensor]:
    """SIFT keypoints and RootSIFT descriptors (kornia, no learned weights).

    Args:
        image: (H, W), (1, H, W) or (1, 1, H, W) in [0, 1].
        num_features: at most this many keypoints (strongest DoG responses).

    Returns:
        keypoints (N, 2) pixels (x, y) and descriptors (N, 128).
    """
    if isinstance(num_features, bool) or not isinstance(num_features, int) or num_features < 1:
        raise ValueError(f"num_features: expected an int >= 1, got {num_features!r}")
    import kornia.feature as KF

    img = _as_image("image", image).float()
    lafs, _, descs = _sift(num_features, img.device)(img)
    return KF.get_laf_center(lafs)[0], descs[0]


@torch.no_grad()
def sift_match(
    image0: Tensor, image1: Tensor, num_features: int = 512, ratio: float = 0.8
) -> MatchResult:
    """SIFT + mutual nearest neighbours + ratio test (``kornia.feature.match_smnn``).

    Args:
        image0, image1: grayscale images in [0, 1].
        num_features: keypoints per image.
        ratio: Lowe's ratio threshold on the descriptor distances (0 < ratio <= 1).

    Returns:
        A :class:`MatchResult` without H.
    """
    if not 0 < ratio <= 1:
        raise ValueError(f"ratio: expected in (0, 1], got {ratio}")
    import kornia.feature as KF

    t0 = time.perf_counter()
    k0, d0 = sift_features(image0, num_features)
    k1, d1 = sift_features(image1, num_features)
    t1 = time.perf_counter()
    if k0.shape[0] < 2 or k1.shape[0] < 2:  # the ratio test needs two neighbours
        idx = torch.zeros(0, 2, dtype=torch.long, device=k0.device)
        dist = torch.zeros(0, 1, device=k0.device)
    else:
        dist, idx = KF.match_smnn(d0, d1, th=ratio)
    t2 = time.perf_counter()
    m0, m1 = k0[idx[:, 0]].float(), k1[idx[:, 1]].float()
    timings = {"detect": t1 - t0, "match": t2 - t1, "ransac": 0.0, "total": t2 - t0}
    empty = torch.zeros(m0.shape[0], dtype=torch.bool, device=m0.device)
    return MatchResult(m0, m1, 1.0 - dist.reshape(-1).float(), None, empty, timings)


@torch.no_grad()
def estimate_homography(
    mkpts0: Tensor,
    mkpts1: Tensor,
    threshold: float = 3.0,
    max_iter: int = 10,
    confidence: float = 0.999,
    seed: int = 0,
) -> tuple[Optional[Tensor], Tensor]:
    """Robust homography from matches (kornia RANSAC, MSAC score, LM refinement).

    Args:
        mkpts0, mkpts1: (K, 2) matched pixels of image 0 and image 1.
        threshold: inlier threshold, pixels (one-way transfer error in image 1).
        max_iter: RANSAC batches (of 2048 samples each).
        confidence: early-stopping confidence.
        seed: RANSAC's private seed (the global random state is left unchanged).

    Returns:
        (H, inliers): H (3, 3) float64 mapping image 0 to image 1, normalised to ``H[2, 2] = 1``,
        or None when fewer than 5 matches or no model was found; inliers (K,) bool.
    """
    from kornia.geometry.ransac import RANSAC

    p0, p1 = _check_points(mkpts0, mkpts1)
    if not threshold > 0:
        raise ValueError(f"threshold: expected > 0, got {threshold}")
    K = p0.shape[0]
    none = torch.zeros(K, dtype=torch.bool, device=p0.device)
    if K < 5:  # a model needs more inliers than its 4-point sample
        return None, none
    ransac = RANSAC(
        "homography", inl_th=float(threshold), max_iter=int(max_iter),
        confidence=float(confidence), seed=int(seed),
    )  # fmt: skip
    H, inliers = ransac(p0.double(), p1.double())
    if not bool(torch.isfinite(H).all()) or float(H.abs().sum()) == 0.0:
        return None, none
    if abs(float(H[2, 2])) > 1e-12:
        H = H / H[2, 2]
    return H.double(), inliers.bool()


def sift_homography(
    image0: Tensor,
    image1: Tensor,
    num_features: int = 512,
    ratio: float = 0.8,
    threshold: float = 3.0,
    seed: int = 0,
) -> MatchResult:
    """The classical row: SIFT + mutual NN + ratio test + RANSAC homography, timed.

    Args:
        image0, image1: grayscale images in [0, 1].
        num_features, ratio: see :func:`sift_match`.
        threshold, seed: see :func:`estimate_homography`.

    Returns:
        A :class:`MatchResult` with H (None on failure) and the inliers.
    """
    res = sift_match(image0, image1, num_features, ratio)
    t0 = time.perf_counter()
    H, inliers = estimate_homography(res.mkpts0, res.mkpts1, threshold, seed=seed)
    dt = time.perf_counter() - t0
    timings = dict(res.timings, ransac=dt, total=res.timings["total"] + dt)
    return res._replace(H=H, inliers=inliers, timings=timings)


@torch.no_grad()
def estimate_relative_pose(
    mkpts0: Tensor,
    mkpts1: Tensor,
    K0: Tensor,
    K1: Tensor,
    threshold: float = 1.0,
    max_iter: int = 10,
    confidence: float = 0.999,
    seed: int = 0,
) -> PoseResult:
    """Relative pose from matches: essential matrix by RANSAC, then the cheirality test.

    The points are normalised with the intrinsics (``K^-1 [x, y, 1]``) and the pixel threshold
    is divided by the mean focal length (the convention of LoFTR / SuperGlue's evaluation).

    Args:
        mkpts0, mkpts1: (K, 2) matched pixels.
        K0, K1: (3, 3) intrinsics of image 0 and image 1.
        threshold: inlier threshold in pixels (Sampson distance).
        max_iter, confidence, seed: RANSAC's (seeded: the global random state is unchanged).

    Returns:
        A :class:`PoseResult`: ``X1 = R X0 + t`` with ``|t| = 1``; None entries on failure
        (fewer than 6 matches, no model, or no point in front of both cameras).
    """
    from kornia.geometry.epipolar import motion_from_essential_choose_solution
    from kornia.geometry.ransac import RANSAC

    p0, p1 = _check_points(mkpts0, mkpts1)
    check_tensor("K0", K0, (3, 3), floating=True, finite=True)
    check_tensor("K1", K1, (3, 3), floating=True, finite=True)
    if not threshold > 0:
        raise ValueError(f"threshold: expected > 0, got {threshold}")
    t_start = time.perf_counter()
    K = p0.shape[0]
    none = torch.zeros(K, dtype=torch.bool, device=p0.device)
    fail = PoseResult(None, None, None, none, {"total": 0.0})
    if K < 6:  # more inliers than the 5-point sample
        return fail
    K0d, K1d = K0.double().to(p0.device), K1.double().to(p0.device)

    def normalise(p: Tensor, Km: Tensor) -> Tensor:
        h = torch.cat([p.double(), torch.ones_like(p[:, :1], dtype=torch.float64)], -1)
        n = torch.linalg.solve(Km, h.T).T
        return n[:, :2] / n[:, 2:]

    n0, n1 = normalise(p0, K0d), normalise(p1, K1d)
    focal = float((K0d[0, 0] + K0d[1, 1] + K1d[0, 0] + K1d[1, 1]) / 4)
    ransac = RANSAC(
        "essential", inl_th=float(threshold) / focal, max_iter=int(max_iter),
        confidence=float(confidence), seed=int(seed),
    )  # fmt: skip
    E, inliers = ransac(n0, n1)
    if not bool(torch.isfinite(E).all()) or float(E.abs().sum()) == 0.0 or int(inliers.sum()) < 5:
        return fail._replace(timings={"total": time.perf_counter() - t_start})
    m = inliers.bool()
    R, t, _, count = motion_from_essential_choose_solution(
        E[None], K0d[None], K1d[None], p0.double()[m][None], p1.double()[m][None]
    )
    timings = {"total": time.perf_counter() - t_start}
    if int(count.reshape(-1)[0]) == 0:
        return fail._replace(inliers=m, timings=timings)
    t = t.reshape(3)
    t = t / t.norm().clamp_min(1e-12)
    return PoseResult(R.reshape(3, 3), t, E, m, timings)


def sift_relative_pose(
    image0: Tensor,
    image1: Tensor,
    K0: Tensor,
    K1: Tensor,
    num_features: int = 512,
    ratio: float = 0.8,
    threshold: float = 1.0,
    seed: int = 0,
) -> tuple[MatchResult, PoseResult]:
    """SIFT matches and the relative pose (the classical row of the stereo table)."""
    res = sift_match(image0, image1, num_features, ratio)
    pose = estimate_relative_pose(res.mkpts0, res.mkpts1, K0, K1, threshold, seed=seed)
    total = res.timings["total"] + pose.timings["total"]
    return res._replace(timings=dict(res.timings, ransac=pose.timings["total"], total=total)), pose
