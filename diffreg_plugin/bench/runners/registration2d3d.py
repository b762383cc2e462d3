"""The 2D-3D registration benchmark: a 2D3D-MATR-style host, the Diff-Reg heads, and SIFT.

``run(quick, seeds, out)`` measures, in one run, on the same data and with the same training
budget (iterations, batches, batch order) and seeds for every learned row:

=====================  ==================================================================
row                    what it is
=====================  ==================================================================
host alone             :class:`~diffreg_plugin.hosts.matr2d3d.Matr2D3DHost` trained
                       with its own circle loss only
Diff-Reg(backbone)     the same host (same initial weights, same batches) trained jointly
                       with the ``cross2d3d`` head (embedding ``lifted_procrustes_fourier``)
                       through ``wrap(host, "matr2d3d", head, loss_module=loss)``; its own
                       coarse matcher at evaluation (head detached)
Diff-Reg(steps=1)      that host with the head attached (``eval_mode="replace"``): the
                       head's refined coarse correspondences feed the host's fine stage
Diff-Reg(steps=k)      the same with k steps (full 10, quick 3)
Diff-Reg PnP (k)       a third host trained jointly the same way with a ``cross2d3d`` head
                       whose embedding is ``pnp_fourier`` (no image depth in the head),
                       evaluated with k steps
SIFT + PnP (ceiling)   kornia SIFT between the test image and the LEFT image (the point
                       cloud's source view, whose pixels carry the 3D points through the
                       disparity), then the same PnP-RANSAC
=====================  ==================================================================

Test data (real): ``skimage.data.stereo_motorcycle()`` (Middlebury 2014) through
:func:`~diffreg_plugin.bench.data.images2d.load_stereo_motorcycle` at scale 1/3 (166 x 247). The
point
cloud is the LEFT view's disparity back-projected (``Z = f B / (d + doffs)``, left camera
frame, metres) over a random horizontal window of the left image (overlap varies), subsampled;
the image is a random crop of the RIGHT view, rotated in-plane about its principal point by a
random angle (a camera roll: ``K`` stays consistent) and resampled to the working size
(96 x 128, intrinsics scaled). GT pose (cloud -> camera): ``R = Rz(roll)``, ``t = Rz (-B, 0,
0)`` (a left-frame point has ``x_right = x_left - B``). The host (and the lifted head) needs a
depth map of the image: the right view's depth is not shipped, so it is the left depth
forward-warped to the right view with a z-buffer (nearest surface wins, 1-px cracks filled from
the nearest neighbour); this plays the RGB-D sensor's depth (as RGB-D Scenes V2 has one). The
motorcycle scene is never used in training.

Training data (synthetic, no test asset): piecewise-planar scenes (a back wall, a floor, 2-3
tilted panels at 0.8-1.8 m) textured with scikit-image's training photos
(:data:`~diffreg_plugin.bench.data.images2d.PHOTOS_TRAIN`; the test photos incl. both motorcycle
views
are held out), ray-cast with exact depth; the point cloud is the visible surface seen from a
second camera (0.1-0.3 m baseline, small rotation), cut to a random horizontal window, in that
camera's frame; ``transform`` maps it into the image camera.

Read-out (the same for every learned row): the host's fine correspondences (pixel, 3D point);
pose by PnP-RANSAC (:func:`pnp_ransac`: OpenCV's ``solvePnPRansac`` is not installed here, so
6-point hypotheses solved in one batch by :func:`~diffreg_plugin.pnp.weighted_pnp`, scored by
reprojection inliers, refit on the inliers); the same solver for the SIFT row.

Metrics (2D3D-MATR's, stated in ``thresholds``): IR = fraction of correspondences whose image
pixel, lifted with the image depth, lies within 5 cm of the GT-transformed 3D point (a pixel
without depth counts as an outlier); FMR = fraction of pairs with IR >= 0.1; RR = fraction of
pairs whose pose RMSE over the pair's cloud points is below 0.1 m; RRE (degrees) and RTE (m):
medians over the pairs. 2D3D-MATR's RGB-D Scenes thresholds are kept because the scene has a
comparable scale (the motorcycle is 0.8-2.5 m from the camera). Time per pair: median wall
time of one pair from the host forward (or SIFT) to the pose.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from diffreg_plugin import metrics
from diffreg_plugin._io import atomic_path, write_json
from diffreg_plugin.bench.data import images2d as data2d
from diffreg_plugin.bench.reporting import (
    Progress,
    format_cell,
    format_grid,
    jsonable,
    summarize_seeds,
)
from diffreg_plugin.bench.training import warmup_cosine
from diffreg_plugin.config import Config
from diffreg_plugin.denoiser import MatchingMatrixDenoiser, create_denoiser
from diffreg_plugin.hosts.matr2d3d import Matr2D3DHost, Matr2D3DHostLoss, make_matr2d3d_batch
from diffreg_plugin.pnp import weighted_pnp
from diffreg_plugin.wrap import clip_grad_norm_, unwrap, wrap

__all__ = [
    "QUICK",
    "ROWS",
    "Registration2D3DConfig",
    "TestPair2D3D",
    "format_table",
    "make_test_pairs",
    "make_textured_scene",
    "make_train_batches",
    "motorcycle_cloud_correspondence",
    "pnp_ransac",
    "run",
    "write_outputs",
]

#: Decimals per metric in the printed tables (3 for the others).
DIGITS = {"ms_per_pair": 0, "matches": 1, "RRE": 2}

ROWS = ("host", "backbone", "steps1", "stepsk", "pnp", "baseline")
COLUMNS = ("IR", "FMR", "RR", "RRE", "RTE", "matches", "ms_per_pair")


@dataclasses.dataclass(frozen=True)
class Registration2D3DConfig(Config):
    """Options of the 2D-3D benchmark (full mode; :data:`QUICK` overrides some).

    height, width: working size (multiples of the host's 12 x 16 grid and stride 8).
    num_points: cloud points per pair; num_nodes: superpoints.
    train_pairs, test_pairs, iterations: data sizes and training steps (every learned row).
    lr, warmup: Adam with linear warm-up then cosine decay.
    d_model, host_layers, head_d_model, head_layers: widths and depths.
    steps: the k of Diff-Reg(steps=k) and of the PnP row.
    max_roll_deg: in-plane rotation of the test images; crop_width: range of the right-image
    crop (pixels at scale 1/3) resampled to ``width``; cloud_window: fraction of the left image
    width that the cloud covers.
    ransac_iterations, ransac_tau_px: PnP-RANSAC hypotheses and reprojection inlier threshold.
    ir_threshold, fmr_threshold, rr_threshold: metres, fraction, metres.
    data_seed: fixes the training scenes, their order and the test pairs.
    """

    height: int = 96
    width: int = 128
    num_points: int = 2048
    num_nodes: int = 64
    train_pairs: int = 60
    test_pairs: int = 12
    iterations: int = 500
    lr: float = 1e-3
    warmup: int = 20
    d_model: int = 64
    host_layers: int = 2
    head_d_model: int = 64
    head_layers: int = 4
    steps: int = 10
    max_roll_deg: float = 10.0
    crop_width: Tuple[float, float] = (150.0, 220.0)
    cloud_window: Tuple[float, float] = (0.55, 1.0)
    ransac_iterations: int = 256
    ransac_tau_px: float = 3.0
    ir_threshold: float = 0.05
    fmr_threshold: float = 0.1
    rr_threshold: float = 0.1
    data_seed: int = 1234


QUICK = dict(train_pairs=3, test_pairs=2, iterations=3, warmup=1, steps=3, num_points=1024,
             num_nodes=32, d_model=32, head_d_model=32, head_layers=2, host_layers=1,
             ransac_iterations=64)  # fmt: skip
"""Quick (CI) overrides: tiny sizes, a few iterations."""


# ----- test data: the real stereo pair ------------------------------------------------------------
class TestPair2D3D(dict):
    """One test pair (a dict): ``image`` (H, W), ``depth`` (H, W) m (warped), ``intrinsics``,
    ``points`` (N, 3) left frame, ``transform`` (4, 4) cloud -> camera, ``roll_deg``,
    ``overlap``, and for the SIFT row ``left_image`` (h, w), ``left_points`` (h, w, 3) (NaN
    outside the cloud window or without disparity), ``left_window`` (x0, x1)."""

    __test__ = False  # not a pytest class


def _stereo() -> data2d.StereoPair:
    return data2d.load_stereo_motorcycle(scale=1.0 / 3.0, size=None)


def _fill_cracks(depth: Tensor) -> Tensor:
    """Fill 0-holes from the nearest (smallest) positive depth in a 3 x 3 neighbourhood."""
    big = torch.where(depth > 0, depth, torch.full_like(depth, 1e9))
    near = -F.max_pool2d(-big[None, None], 3, stride=1, padding=1)[0, 0]
    return torch.where(depth > 0, depth, torch.where(near < 1e8, near, torch.zeros_like(depth)))


def _back_project(depth: Tensor, K: Tensor) -> Tensor:
    """(H, W) depth -> (H, W, 3) points in the camera frame (NaN where depth <= 0)."""
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype), torch.arange(W, dtype=K.dtype),
                          indexing="ij")  # fmt: skip
    z = depth.to(K.dtype)
    X = torch.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
    return torch.where((z > 0)[..., None], X, torch.full_like(X, float("nan")))


def motorcycle_cloud_correspondence(
    u_left: float, v_left: float, stereo: Optional[data2d.StereoPair] = None
) -> Dict[str, Any]:
    """The GT of one left pixel: its 3D point (left frame), and where the GT pose projects it.

    Returns ``point`` (3,), ``disparity`` and ``projected`` (u, v) in the right view (under
    ``K1`` and the stereo pose; equals ``(u_left - d, v_left)``).
    """
    s = stereo if stereo is not None else _stereo()
    d = float(s.disparity0[int(v_left), int(u_left)])
    z = float(data2d.depth_from_disparity(torch.tensor(d), float(s.K0[0, 0]), s.baseline, s.doffs))
    K0 = s.K0
    X = torch.tensor([(u_left - K0[0, 2]) * z / K0[0, 0], (v_left - K0[1, 2]) * z / K0[1, 1], z],
                     dtype=torch.float64)  # fmt: skip
    X1 = X + s.T_0to1[:3, 3]
    p = s.K1 @ (X1 / X1[2])
    return {"point": X, "disparity": d, "projected": p[:2]}


def make_test_pairs(cfg: Registration2D3DConfig) -> List[TestPair2D3D]:
    """Test pairs from the real motorcycle pair (see the module docstring); fixed by data_seed."""
    s = _stereo()
    g = np.random.default_rng([cfg.data_seed, 2])
    Hs, Ws = s.depth0.shape
    left_pts = _back_project(s.depth0, s.K0)  # (Hs, Ws, 3) float64
    depth1 = _fill_cracks(s.depth1)
    H, W = cfg.height, cfg.width
    pairs = []
    for _ in range(cfg.test_pairs):
        # the cloud: a horizontal window of the left view
        frac = g.uniform(*cfg.cloud_window)
        wx = int(round(frac * Ws))
        x0 = int(g.integers(0, Ws - wx + 1))
        window = left_pts.clone()
        window[:, :x0] = float("nan")
        window[:, x0 + wx :] = float("nan")
        flat = window.reshape(-1, 3)
        ok = torch.nonzero(torch.isfinite(flat).all(1)).squeeze(1)
        pick = ok[torch.from_numpy(g.permutation(ok.numel())[: cfg.num_points])]
        points = flat[pick].float()
        # the image: a rolled crop of the right view, resampled to (H, W)
        cw = min(g.uniform(*cfg.crop_width), Ws * 0.95, Hs * 0.95 * W / H)
        scale = W / cw
        ch = cw * H / W
        ox = g.uniform(0, Ws - cw)
        oy = g.uniform(0, Hs - ch)
        roll = math.radians(g.uniform(-cfg.max_roll_deg, cfg.max_roll_deg))
        K1 = s.K1
        f = float(K1[0, 0]) * scale
        Kn = torch.tensor([[f, 0.0, (float(K1[0, 2]) - ox + 0.5) * scale - 0.5],
                           [0.0, f, (float(K1[1, 2]) - oy + 0.5) * scale - 0.5],
                           [0.0, 0.0, 1.0]], dtype=torch.float64)  # fmt: skip
        c, sn = math.cos(roll), math.sin(roll)
        Rz = torch.tensor([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        Hmap = K1 @ Rz.T @ torch.linalg.inv(Kn)  # output pixel -> right-image pixel
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                              torch.arange(W, dtype=torch.float64), indexing="ij")  # fmt: skip
        src = torch.stack([u, v, torch.ones_like(u)], -1) @ Hmap.T
        src = src[..., :2] / src[..., 2:]
        grid = torch.stack([(src[..., 0] + 0.5) / Ws * 2 - 1, (src[..., 1] + 0.5) / Hs * 2 - 1],
                           -1)[None].float()  # fmt: skip
        blur = max(0.0, 0.5 * (1.0 / scale - 1.0)) if scale < 1 else 0.0
        right = s.image1[0]
        if blur > 0.05:  # light antialiasing before the downscale
            right = _blur(right, blur)
        image = F.grid_sample(right[None, None], grid, mode="bilinear", padding_mode="zeros",
                              align_corners=False)[0, 0]  # fmt: skip
        depth = F.grid_sample(depth1[None, None], grid, mode="nearest", padding_mode="zeros",
                              align_corners=False)[0, 0]  # fmt: skip
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = Rz
        T[:3, 3] = Rz @ s.T_0to1[:3, 3]
        pairs.append(TestPair2D3D(
            image=image.clamp(0, 1), depth=depth, intrinsics=Kn.float(), points=points,
            transform=T.float(), roll_deg=math.degrees(roll),
            overlap=_overlap(points, depth, Kn.float(), T.float(), cfg.ir_threshold),
            left_image=s.image0[0], left_points=window.float(), left_window=(x0, x0 + wx),
        ))  # fmt: skip
    return pairs


def _blur(image: Tensor, sigma: float) -> Tensor:
    r = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    y = F.conv2d(F.pad(image[None, None], (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    y = F.conv2d(F.pad(y, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return y[0, 0]


def _overlap(points: Tensor, depth: Tensor, K: Tensor, T: Tensor, tol: float) -> float:
    """Fraction of cloud points visible in the image (inside, depth agrees within ``tol``)."""
    X = points @ T[:3, :3].T + T[:3, 3]
    z = X[:, 2].clamp_min(1e-6)
    u = (K[0, 0] * X[:, 0] / z + K[0, 2]).round().long()
    v = (K[1, 1] * X[:, 1] / z + K[1, 2]).round().long()
    H, W = depth.shape
    inside = (X[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = depth[v.clamp(0, H - 1), u.clamp(0, W - 1)]
    vis = inside & (d > 0) & ((d - X[:, 2]).abs() < tol)
    return float(vis.float().mean())


# ----- training data: textured piecewise-planar scenes --------------------------------------------
def _rot(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))  # fmt: skip
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def _cast(planes: Sequence[dict], origin: np.ndarray, rays: np.ndarray,
          textures: Sequence[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Ray-cast ``planes`` (world frame): depth along the rays (inf = miss) and intensity."""
    from scipy.ndimage import map_coordinates

    n = rays.shape[0]
    best = np.full(n, np.inf)
    shade = np.zeros(n)
    for pl in planes:
        normal = np.cross(pl["e1"], pl["e2"])
        denom = rays @ normal
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = ((pl["p0"] - origin) @ normal) / denom
            t = np.where((np.abs(denom) > 1e-6) & (t > 0.05) & (t < 50.0), t, np.inf)
            X = origin + np.where(np.isfinite(t), t, 0.0)[:, None] * rays
            a = (X - pl["p0"]) @ pl["e1"]
            b = (X - pl["p0"]) @ pl["e2"]
        ok = np.isfinite(t) & (np.abs(a) <= pl["ext"][0]) & (np.abs(b) <= pl["ext"][1])
        hit = ok & (t < best)
        if not hit.any():
            continue
        tex = textures[pl["tex"]]
        rows = b[hit] * pl["scale"] + pl["off"][0]
        cols = a[hit] * pl["scale"] + pl["off"][1]
        shade[hit] = map_coordinates(tex, [rows, cols], order=1, mode="grid-wrap")
        best[hit] = t[hit]
    return best, shade


def make_textured_scene(
    height: int = 96,
    width: int = 128,
    *,
    num_points: int = 2048,
    photos: Optional[Sequence[np.ndarray]] = None,
    rng: Optional[np.random.Generator] = None,
) -> Dict[str, Tensor]:
    """A ray-cast RGB-D view of a textured piecewise-planar scene and a partial cloud of it.

    Planes: a back wall (2-3 m, yawed), a floor, 2-3 bounded panels at 0.8-1.8 m with random
    orientations, each textured with a photo (wrapped). The cloud: the visible surface from a
    second camera (0.1-0.3 m baseline, small rotation), cut to a random horizontal window of
    that view, in the second camera's frame.

    Args:
        height, width: image size. num_points: cloud size.
        photos: grey textures (default: :data:`data2d.PHOTOS_TRAIN`, never a test photo).
        rng: numpy generator.

    Returns:
        ``image`` (H, W) in [0, 1], ``depth`` (H, W) metres (0 = miss), ``intrinsics``,
        ``points`` (N, 3), ``transform`` (4, 4) cloud -> camera.
    """
    g = rng if rng is not None else np.random.default_rng(0)
    if photos is None:
        photos = _train_photos()
    f = g.uniform(1.4, 2.0) * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    tex = [int(i) for i in g.permutation(len(photos))]
    inf = np.inf

    def texture(k: int) -> dict:
        return {"tex": tex[k % len(tex)], "scale": g.uniform(150, 400),
                "off": g.uniform(0, 500, size=2)}  # fmt: skip

    wall_R = _rot(g.uniform(-0.35, 0.35), g.uniform(-0.1, 0.1), 0.0)
    planes = [
        dict(p0=np.array([0, 0, g.uniform(2.0, 3.0)]), e1=wall_R[:, 0], e2=wall_R[:, 1],
             ext=(inf, inf), **texture(0)),
        dict(p0=np.array([0, g.uniform(0.5, 0.9), 0]), e1=np.array([1.0, 0, 0]),
             e2=np.array([0, 0, 1.0]), ext=(inf, inf), **texture(1)),
    ]  # fmt: skip
    for k in range(int(g.integers(2, 4))):
        z = g.uniform(0.8, 1.8)
        c = np.array([g.uniform(-0.3, 0.3) * z * width / f * 2, g.uniform(-0.3, 0.3) * z, z])
        R = _rot(g.uniform(-0.8, 0.8), g.uniform(-0.5, 0.5), g.uniform(-0.3, 0.3))
        planes.append(
            dict(
                p0=c,
                e1=R[:, 0],
                e2=R[:, 1],
                ext=(g.uniform(0.12, 0.35), g.uniform(0.12, 0.35)),
                **texture(2 + k),
            )
        )
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    rays = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u, float)], -1)
    rays = rays.reshape(-1, 3)
    t, shade = _cast(planes, np.zeros(3), rays, photos)
    depth = np.where(np.isfinite(t), t, 0.0).reshape(height, width)  # rays have z = 1
    image = shade.reshape(height, width)
    # the second view
    dirx = 1.0 if g.uniform() < 0.5 else -1.0
    c2 = np.array([dirx * g.uniform(0.1, 0.3), g.uniform(-0.05, 0.05), g.uniform(-0.1, 0.1)])
    R2 = _rot(g.uniform(-0.12, 0.12), g.uniform(-0.08, 0.08), g.uniform(-0.15, 0.15))
    t2, _ = _cast(planes, c2, rays @ R2.T, photos)
    cols = np.tile(np.arange(width), height)
    frac = g.uniform(0.55, 1.0)
    wx = int(round(frac * width))
    x0 = int(g.integers(0, width - wx + 1))
    keep = np.isfinite(t2) & (t2 < 6.0) & (cols >= x0) & (cols < x0 + wx)
    X2 = rays[keep] * t2[keep, None]  # the second camera's frame
    X2 = X2[g.permutation(X2.shape[0])[:num_points]]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R2, c2  # X_cam1 = R2 X2 + c2
    return {
        "image": torch.from_numpy(image).float().clamp(0, 1),
        "depth": torch.from_numpy(depth).float(),
        "intrinsics": torch.from_numpy(K).float(),
        "points": torch.from_numpy(X2).float(),
        "transform": torch.from_numpy(T).float(),
    }


_PHOTO_CACHE: Dict[str, np.ndarray] = {}


def _train_photos() -> List[np.ndarray]:
    out = []
    for name in data2d.photo_names("train"):
        if name not in _PHOTO_CACHE:
            _PHOTO_CACHE[name] = data2d.load_photo(name).numpy().astype(np.float64)
        out.append(_PHOTO_CACHE[name])
    return out


def make_train_batches(cfg: Registration2D3DConfig) -> List[dict]:
    """``cfg.train_pairs`` host batches of textured synthetic scenes (fixed by data_seed)."""
    g = np.random.default_rng([cfg.data_seed, 1])
    photos = _train_photos()
    batches = []
    while len(batches) < cfg.train_pairs:
        sc = make_textured_scene(cfg.height, cfg.width, num_points=cfg.num_points, photos=photos,
                                 rng=g)  # fmt: skip
        if (
            sc["points"].shape[0] < 4 * cfg.num_nodes
            or float((sc["depth"] > 0).float().mean()) < 0.5
        ):
            continue
        b = make_matr2d3d_batch(sc["image"], sc["depth"], sc["intrinsics"], sc["points"],
                                sc["transform"], num_nodes=cfg.num_nodes)  # fmt: skip
        if b["pcd_corr_indices"].numel() < 16:
            continue
        batches.append(b)
    return batches


def _test_batch(pair: TestPair2D3D, cfg: Registration2D3DConfig) -> dict:
    return make_matr2d3d_batch(pair["image"], pair["depth"], pair["intrinsics"], pair["points"],
                               pair["transform"], num_nodes=cfg.num_nodes)  # fmt: skip


# ----- models and training ------------------------------------------------------------------------
def build_host(cfg: Registration2D3DConfig, seed: int) -> Matr2D3DHost:
    """The reference host, initial weights from ``seed`` (global RNG left as it was)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return Matr2D3DHost(d_model=cfg.d_model, n_layers=cfg.host_layers,
                            num_correspondences=32)  # fmt: skip


def build_head(cfg: Registration2D3DConfig, seed: int, embedding: str) -> MatchingMatrixDenoiser:
    """A ``cross2d3d`` head with ``embedding``; weights from ``seed`` (not the host's stream)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 7919)
        return create_denoiser("cross2d3d", feat_dim=cfg.d_model, feat_dim1=cfg.d_model,
                               d_model=cfg.head_d_model, n_layers=cfg.head_layers,
                               embedding=embedding)  # fmt: skip


def train(host: torch.nn.Module, loss_fn: Matr2D3DHostLoss, batches: Sequence[dict],
          cfg: Registration2D3DConfig, tick: Callable[[float], None] = lambda v: None,
          ) -> Dict[str, Any]:  # fmt: skip
    """Adam, warm-up + cosine, clip 1 (host and head apart); the batch order comes from data_seed
    alone."""
    params = [p for p in host.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    total = cfg.iterations
    sched = warmup_cosine(opt, total, cfg.warmup)
    order = np.random.default_rng([cfg.data_seed, 17])
    host.train()
    losses, diff = [], []
    start = time.perf_counter()
    for _ in range(total):
        data = batches[int(order.integers(len(batches)))]
        out = host(data)
        info = loss_fn(data, out)
        opt.zero_grad(set_to_none=True)
        info["loss"].backward()
        clip_grad_norm_(host, 1.0, params)  # a wrapped host's head apart from the host
        opt.step()
        sched.step()
        losses.append(float(info["loss"].detach()))
        if "loss_diffreg" in info:
            diff.append(float(info["loss_diffreg"]))
        tick(losses[-1])
    seconds = time.perf_counter() - start
    host.eval()
    return {"seconds": seconds, "losses": losses, "diffusion_losses": diff}


# ----- PnP-RANSAC ---------------------------------------------------------------------------------
def _project(P: Tensor, R: Tensor, t: Tensor, K: Tensor) -> Tuple[Tensor, Tensor]:
    X = P @ R.transpose(-1, -2) + t[..., None, :]
    z = X[..., 2]
    zs = z.clamp_min(1e-9)
    uv = torch.stack([K[0, 0] * X[..., 0] / zs + K[0, 2], K[1, 1] * X[..., 1] / zs + K[1, 2]], -1)
    return uv, z


@torch.no_grad()
def pnp_ransac(points3d: Tensor, pixels: Tensor, K: Tensor, *, iterations: int = 256,
               tau_px: float = 3.0, generator: Optional[torch.Generator] = None,
               ) -> Tuple[Tensor, Tensor, int]:  # fmt: skip
    """PnP-RANSAC over :func:`weighted_pnp` (OpenCV is not installed here).

    ``iterations`` 6-point hypotheses solved in one batch (DLT, no refinement), scored by the
    count of pairs in front of the camera with reprojection error below ``tau_px``; the best
    is refit on its inliers (DLT + 5 Levenberg-Marquardt steps) twice.

    Args:
        points3d: (M, 3) points (cloud frame). pixels: (M, 2) ``(u, v)``. K: (3, 3).

    Returns:
        (R (3, 3), t (3,), inliers) float64; identity / zero and 0 inliers when M < 6 or no
        hypothesis is valid.
    """
    P, uv, K = points3d.double(), pixels.double(), K.double()
    M = P.shape[0]
    eye, zero = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    if M < 6:
        return eye, zero, 0
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    idx = torch.rand(iterations, M, generator=g).argsort(1)[:, :6]
    res = weighted_pnp(P[idx], uv[idx], None, K.expand(iterations, 3, 3), refine_steps=0)
    proj, z = _project(P[None], res.R, res.t, K)
    err = (proj - uv[None]).norm(dim=-1)
    inl = (z > 0) & (err < tau_px)
    count = inl.sum(1).masked_fill(res.degenerate, -1)
    best = int(count.argmax())
    if int(count[best]) < 6:
        return eye, zero, 0
    R, t, mask = res.R[best], res.t[best], inl[best]
    for _ in range(2):
        if int(mask.sum()) < 6:
            break
        fit = weighted_pnp(P[mask][None], uv[mask][None], None, K[None], refine_steps=5)
        if bool(fit.degenerate[0]):
            break
        p2, z2 = _project(P, fit.R[0], fit.t[0], K)
        m2 = (z2 > 0) & ((p2 - uv).norm(dim=-1) < tau_px)
        if int(m2.sum()) < int(mask.sum()):
            break
        R, t, mask = fit.R[0], fit.t[0], m2
    return R, t, int(mask.sum())


# ----- evaluation ---------------------------------------------------------------------------------
def _pair_metrics(pair: TestPair2D3D, pix_uv: Tensor, pts: Tensor, R: Tensor, t: Tensor,
                  cfg: Registration2D3DConfig) -> Dict[str, Any]:  # fmt: skip
    T = pair["transform"].double()
    K = pair["intrinsics"].double()
    depth = pair["depth"]
    H, W = depth.shape
    if pts.shape[0]:
        iu = pix_uv[:, 0].round().long().clamp(0, W - 1)
        iv = pix_uv[:, 1].round().long().clamp(0, H - 1)
        z = depth[iv, iu].double()
        lifted = torch.stack([(pix_uv[:, 0].double() - K[0, 2]) * z / K[0, 0],
                              (pix_uv[:, 1].double() - K[1, 2]) * z / K[1, 1], z], -1)  # fmt: skip
        lifted = torch.where((z > 0)[:, None], lifted, torch.full_like(lifted, 1e6))
        ir = metrics.inlier_ratio(pts.double(), lifted, T[:3, :3], T[:3, 3], cfg.ir_threshold)
    else:
        ir = 0.0
    cloud = pair["points"].double()
    rmse = metrics.registration_rmse(cloud, R.double(), t.double(), T[:3, :3], T[:3, 3])
    return {
        "IR": ir, "matches": int(pts.shape[0]), "rmse": rmse,
        "RRE": float(metrics.rotation_error_deg(R.double(), T[:3, :3])),
        "RTE": float(metrics.translation_error(t.double(), T[:3, 3])),
    }  # fmt: skip


def _pose_and_metrics(pair: TestPair2D3D, uv: Tensor, pts: Tensor, cfg: Registration2D3DConfig,
                      g: torch.Generator, start: float) -> Dict[str, Any]:  # fmt: skip
    """PnP-RANSAC on the correspondences (uv (K, 2) pixels, pts (K, 3)), the pair's metrics,
    and the seconds since ``start`` (matching + pose)."""
    R, t, _ = pnp_ransac(pts, uv, pair["intrinsics"], iterations=cfg.ransac_iterations,
                         tau_px=cfg.ransac_tau_px, generator=g)  # fmt: skip
    seconds = time.perf_counter() - start
    return {**_pair_metrics(pair, uv, pts, R, t, cfg), "seconds": seconds}


def _evaluate_host(host: torch.nn.Module, pairs: Sequence[TestPair2D3D], batches: Sequence[dict],
                   cfg: Registration2D3DConfig, seed: int, tick: Callable[[], None],
                   ) -> List[Dict[str, Any]]:  # fmt: skip
    rows = []
    host.eval()
    for k, (pair, batch) in enumerate(zip(pairs, batches)):
        g = torch.Generator().manual_seed(seed * 100_003 + k)
        start = time.perf_counter()
        with torch.no_grad():
            out = host(dict(batch))
        hw = out["img_corr_pixels"].double()
        uv = torch.stack([hw[:, 1], hw[:, 0]], -1)
        rows.append(_pose_and_metrics(pair, uv, out["pcd_corr_points"], cfg, g, start))
        tick()
    return rows


def _evaluate_sift(pairs: Sequence[TestPair2D3D], cfg: Registration2D3DConfig, seed: int,
                   tick: Callable[[], None]) -> List[Dict[str, Any]]:  # fmt: skip
    from diffreg_plugin.bench.baselines.classical2d import sift_match

    rows = []
    for k, pair in enumerate(pairs):
        g = torch.Generator().manual_seed(seed * 100_003 + k)
        start = time.perf_counter()
        with torch.no_grad():
            m = sift_match(pair["image"], pair["left_image"], num_features=1024)
        lp = pair["left_points"]
        h, w = lp.shape[:2]
        k0, k1 = m.mkpts0, m.mkpts1
        x = k1[:, 0].round().long().clamp(0, w - 1)
        y = k1[:, 1].round().long().clamp(0, h - 1)
        pts = lp[y, x]
        ok = torch.isfinite(pts).all(1)
        rows.append(_pose_and_metrics(pair, k0[ok].double(), pts[ok], cfg, g, start))
        tick()
    return rows


def _aggregate(per_pair: Sequence[Dict[str, Any]], cfg: Registration2D3DConfig) -> Dict[str, float]:
    irs = [p["IR"] for p in per_pair]
    return {
        "IR": float(np.mean(irs)),
        "FMR": metrics.feature_match_recall(irs, cfg.fmr_threshold, inclusive=True),
        "RR": metrics.registration_recall([p["rmse"] for p in per_pair], cfg.rr_threshold),
        "RRE": float(statistics.median(p["RRE"] for p in per_pair)),
        "RTE": float(statistics.median(p["RTE"] for p in per_pair)),
        "matches": float(np.mean([p["matches"] for p in per_pair])),
        "ms_per_pair": 1000.0 * float(statistics.median(p["seconds"] for p in per_pair)),
    }


def row_labels(cfg: Registration2D3DConfig) -> Dict[str, str]:
    """Row key -> printed label."""
    return {
        "host": "host alone (2D3D-MATR-style)",
        "backbone": "Diff-Reg(backbone)",
        "steps1": "Diff-Reg(steps=1)",
        "stepsk": f"Diff-Reg(steps={cfg.steps})",
        "pnp": f"Diff-Reg PnP (steps={cfg.steps})",
        "baseline": "SIFT + PnP-RANSAC (ceiling)",
    }


def thresholds(cfg: Registration2D3DConfig) -> Dict[str, Any]:
    """The metric definitions and thresholds (stated in every result)."""
    return {
        "IR": f"3D distance (pixel lifted with the image depth vs GT-moved point) < "
              f"{cfg.ir_threshold} m",
        "FMR": f"fraction of pairs with IR >= {cfg.fmr_threshold}",
        "RR": f"fraction of pairs with pose RMSE over the cloud < {cfg.rr_threshold} m",
        "RRE/RTE": "medians over pairs, degrees / metres",
        "PnP": f"own RANSAC over weighted_pnp, {cfg.ransac_iterations} 6-point hypotheses, "
               f"{cfg.ransac_tau_px} px",
        "ir_threshold": cfg.ir_threshold, "fmr_threshold": cfg.fmr_threshold,
        "rr_threshold": cfg.rr_threshold,
    }  # fmt: skip


# ----- the runner ---------------------------------------------------------------------------------
def make_config(quick: bool = False, **overrides: Any) -> Registration2D3DConfig:
    """The full-mode config, or the quick one, with ``overrides`` (strict keys)."""
    cfg = Registration2D3DConfig()
    if quick:
        cfg = cfg.replace(**QUICK)
    return cfg.replace(**overrides) if overrides else cfg


def run(
    quick: bool = False,
    seeds: Optional[Sequence[int]] = None,
    out: Optional[Path] = None,
    *,
    progress: bool = True,
    figure: bool = True,
    verbose: bool = True,
    threads: Optional[int] = 1,
    **overrides: Any,
) -> Dict[str, Any]:
    """Run the 2D-3D benchmark: train the three learned variants per seed, evaluate every row.

    Args:
        quick: the CI configuration (:data:`QUICK`).
        seeds: training seeds; None = (0,) quick, (0, 1) full.
        out: folder for ``registration2d3d[_quick].json`` (and ``.png`` with matplotlib).
        progress: progress lines on stderr. figure: write the PNG. verbose: print the table.
        threads: torch intra-op threads during the run (restored); None = leave alone.
        **overrides: fields of :class:`Registration2D3DConfig`.

    Returns:
        The result dict (what the JSON holds): ``config``, ``seeds``, ``thresholds``,
        ``labels``, ``rows`` (per row ``per_seed``, ``mean``, ``spread``, ``per_pair``),
        ``test`` (pairs, overlaps, rolls), ``training`` (per seed and variant: seconds,
        losses), ``ordering`` and ``wall_clock_s``.
    """
    seeds = tuple((0,) if quick else (0, 1)) if seeds is None else tuple(int(s) for s in seeds)
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds: expected distinct ints >= 0, got {seeds!r}")
    cfg = make_config(quick, **overrides)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        result = _run(quick, seeds, cfg, progress)
    finally:
        torch.set_num_threads(previous)
    if verbose:
        print(format_table(result))
    if out is not None:
        write_outputs(result, Path(out), figure=figure, verbose=verbose)
    return result


def _run(quick: bool, seeds: Tuple[int, ...], cfg: Registration2D3DConfig, progress: bool
         ) -> Dict[str, Any]:  # fmt: skip
    wall = time.perf_counter()
    train_batches = make_train_batches(cfg)
    pairs = make_test_pairs(cfg)
    test_batches = [_test_batch(p, cfg) for p in pairs]
    per_seed: Dict[str, List[Dict[str, float]]] = {r: [] for r in ROWS}
    per_pair: Dict[str, List[List[Dict[str, Any]]]] = {r: [] for r in ROWS}
    training = []
    for seed in seeds:
        record: Dict[str, Any] = {"seed": seed}
        models = {}
        for variant, embedding in (("host_alone", None), ("joint", "lifted_procrustes_fourier"),
                                   ("joint_pnp", "pnp_fourier")):  # fmt: skip
            host, loss_fn = build_host(cfg, seed), Matr2D3DHostLoss()
            head = None
            if embedding is not None:
                head = build_head(cfg, seed, embedding)
                wrap(host, "matr2d3d", head, loss_module=loss_fn, seed=seed)
            bar = Progress(cfg.iterations, f"2d3d seed {seed}: train {variant}", progress)
            info = train(host, loss_fn, train_batches, cfg, lambda v, b=bar: b.update(f"{v:.3f}"))
            bar.close()
            if head is not None:
                head = unwrap(host).eval()
            tenth = max(1, cfg.iterations // 10)
            record[variant] = {"seconds": info["seconds"],
                               "loss_first": float(np.mean(info["losses"][:tenth])),
                               "loss_last": float(np.mean(info["losses"][-tenth:])),
                               "losses": info["losses"],
                               "diffusion_losses": info["diffusion_losses"]}  # fmt: skip
            models[variant] = (host.eval(), head)
        training.append(record)
        bar = Progress(len(pairs) * len(ROWS), f"2d3d seed {seed}: evaluate", progress)
        res: Dict[str, List[Dict[str, Any]]] = {}
        res["host"] = _evaluate_host(models["host_alone"][0], pairs, test_batches, cfg, seed,
                                     bar.update)  # fmt: skip
        joint, head = models["joint"]
        res["backbone"] = _evaluate_host(joint, pairs, test_batches, cfg, seed, bar.update)
        for row, steps, (h, hd) in (("steps1", 1, models["joint"]),
                                    ("stepsk", cfg.steps, models["joint"]),
                                    ("pnp", cfg.steps, models["joint_pnp"])):  # fmt: skip
            wrap(h, "matr2d3d", hd, eval_mode="replace", num_steps=steps, seed=seed)
            try:
                res[row] = _evaluate_host(h, pairs, test_batches, cfg, seed, bar.update)
            finally:
                unwrap(h)
        res["baseline"] = _evaluate_sift(pairs, cfg, seed, bar.update)
        bar.close()
        for r in ROWS:
            per_seed[r].append(_aggregate(res[r], cfg))
            per_pair[r].append(res[r])
    labels = row_labels(cfg)
    result: Dict[str, Any] = {
        "task": "cross2d3d",
        "quick": quick,
        "seeds": list(seeds),
        "config": cfg.to_dict(),
        "thresholds": thresholds(cfg),
        "labels": labels,
        "data": {
            "test": "skimage.data.stereo_motorcycle (Middlebury 2014), right view vs left-view "
            "cloud; image depth = left depth forward-warped (z-buffer) to the right view",
            "train": "textured piecewise-planar ray-cast scenes, photos "
            + ", ".join(data2d.photo_names("train")),
            "train_pairs": len(train_batches),
            "test_pairs": len(pairs),
            "overlap": [p["overlap"] for p in pairs],
            "roll_deg": [p["roll_deg"] for p in pairs],
        },  # fmt: skip
        "rows": {
            r: {
                "label": labels[r],
                "per_seed": per_seed[r],
                **summarize_seeds(per_seed[r], COLUMNS),
                "per_pair": per_pair[r],
            }
            for r in ROWS
        },  # fmt: skip
        "training": training,
    }
    result["ordering"] = ordering(result)
    result["wall_clock_s"] = time.perf_counter() - wall
    return result


def ordering(result: Dict[str, Any]) -> Dict[str, Any]:
    """The paper's order host < backbone < steps=1 < steps=k on RR (and IR): holds / resolved."""
    chain = ("host", "backbone", "steps1", "stepsk")
    out = {}
    for metric in ("RR", "IR"):
        steps = []
        for a, b in zip(chain, chain[1:]):
            ra, rb = result["rows"][a], result["rows"][b]
            d = rb["mean"][metric] - ra["mean"][metric]
            sa, sb = ra["spread"][metric] or 0.0, rb["spread"][metric] or 0.0
            steps.append({"from": a, "to": b, "delta": d, "holds": d > 0,
                          "resolved": bool(len(result["seeds"]) > 1 and d > sa + sb)})  # fmt: skip
        out[metric] = steps
    return out


def format_table(result: Dict[str, Any]) -> str:
    """The result as a plain-text table (mean ± standard deviation over seeds)."""
    n = len(result["seeds"])
    cfg = result["config"]
    ov = result["data"]["overlap"]
    lines = [
        f"cross2d3d (RGB-D image -> point cloud): seeds {result['seeds']}"
        + (" (± = std over seeds)" if n > 1 else "")
        + f", {cfg['iterations']} training iterations on {result['data']['train_pairs']} "
        f"synthetic pairs, {result['data']['test_pairs']} motorcycle test pairs (overlap "
        f"{min(ov):.2f}-{max(ov):.2f}), wall clock "
        f"{result.get('wall_clock_s', float('nan')):.0f} s",
        "thresholds: " + "; ".join(f"{k} {v}" for k, v in result["thresholds"].items()
                                   if isinstance(v, str)),
    ]  # fmt: skip
    head = ["row"] + [c.replace("ms_per_pair", "ms/pair").replace("RTE", "RTE(m)") for c in COLUMNS]
    cells = [[result["rows"][r]["label"]] + [format_cell(result["rows"][r]["mean"][c],
             result["rows"][r]["spread"][c], DIGITS.get(c, 3)) for c in COLUMNS]
             for r in ROWS]  # fmt: skip
    lines.append("")
    lines += format_grid(head, cells)
    for metric, steps in result.get("ordering", {}).items():
        lines.append(f"paper's order on {metric}: " + ", ".join(
            f"{s['from']}->{s['to']} {s['delta']:+.3f}"
            + (" (resolved)" if s["resolved"] else "" if s["holds"] else " (falls)")
            for s in steps))  # fmt: skip
    if result.get("training"):
        lines.append("training wall clock (s), host alone / joint lifted / joint PnP: " + ", ".join(
            f"seed {t['seed']}: {t['host_alone']['seconds']:.0f} / {t['joint']['seconds']:.0f}"
            f" / {t['joint_pnp']['seconds']:.0f}" for t in result["training"]))  # fmt: skip
    return "\n".join(lines)


def write_outputs(result: Dict[str, Any], out: Path, *, figure: bool = True,
                  verbose: bool = True) -> Dict[str, Path]:  # fmt: skip
    """Write ``registration2d3d[_quick].json`` and, with matplotlib, a bar chart PNG."""
    out.mkdir(parents=True, exist_ok=True)
    stem = "registration2d3d" + ("_quick" if result["quick"] else "")
    paths = {"json": out / f"{stem}.json"}
    write_json(paths["json"], jsonable(result))
    if figure:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError as err:
            print(f"no figure: {err}", file=sys.stderr)
        else:
            fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
            labels = [result["rows"][r]["label"] for r in ROWS]
            for ax, metric in zip(axes, ("IR", "FMR", "RR")):
                means = [result["rows"][r]["mean"][metric] for r in ROWS]
                errs = [result["rows"][r]["spread"][metric] or 0.0 for r in ROWS]
                ax.bar(range(len(ROWS)), means, yerr=errs, color="C0")
                ax.set_xticks(range(len(ROWS)))
                ax.set_xticklabels(labels, rotation=45, ha="right", fontsize=7)
                ax.set_title(metric)
                ax.set_ylim(0, 1)
            fig.tight_layout()
            paths["png"] = out / f"{stem}.png"
            with atomic_path(paths["png"]) as tmp:
                fig.savefig(tmp, dpi=100)
            plt.close(fig)
    if verbose:
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return paths


def main(args: Any) -> int:
    """CLI entry: ``args.quick``, ``args.seeds``, ``args.out``, ``args.no_progress``."""
    run(quick=args.quick, seeds=args.seeds, out=Path(args.out),
        progress=not getattr(args, "no_progress", False))  # fmt: skip
    return 0
