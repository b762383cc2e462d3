"""A small 2D3D-MATR-style reference host for the 2D-3D benchmarks (trains on 2 CPU cores).

It has 2D3D-MATR's interfaces (minhaolee/2D3DMATR): module names, ``forward(data_dict) ->
output_dict`` on one unbatched sample, the output keys, the coarse matcher's signature and
outputs, and ``OverallLoss.forward(data_dict, output_dict) -> dict``; so the ``matr2d3d``
adapter attaches to it exactly as to 2D3D-MATR::

    data = make_matr2d3d_batch(image, depth, K, points, transform)   # one sample, as collated
    host, loss_fn = Matr2D3DHost(), Matr2D3DHostLoss()
    drp.wrap(host, "matr2d3d", head, loss_module=loss_fn)             # before the optimizer
    out = host(data)                                                  # output_dict
    loss = loss_fn(data, out)                                         # {'loss', 'c_loss', ...}

``Matr2D3DHost.forward`` follows 2D3D-MATR's order:

1. unpack: back-project ``depth`` (sensor units / ``depth_scale``, 0 beyond ``depth_limit`` m)
   with ``intrinsics`` to per-pixel points and masks; project the fine points with the ground
   truth ``transform`` (when given) to pixels.
2. ``img_backbone`` (:class:`ImageEncoder`): ``"tiny"`` by default, a 6-conv CNN to stride 8,
   or any timm CNN with ``pretrained=False`` cut after stride 8; the stride-8 map is the coarse
   input, the stride-2 map is projected and upsampled to full resolution for the fine stage.
   ``pcd_backbone`` (:class:`PointEncoder`, ``forward(feats, data_dict)``): the kNN
   PointNet-style encoder of the Lepard reference host
   (:class:`~diffreg_plugin.hosts.lepard.PointEncoder`), once at the superpoints
   (``data_dict['points'][-1]``) and once at every fine point.
3. ``transformer`` (:class:`FusionTransformer`, the signature of 2D3D-MATR's
   ``CrossModalFusionModule``): the coarse image map resized to ``img_grid``, NeRF-style Fourier
   codes (no pi, input kept, as 2D3D-MATR) of the normalised cell coordinates and of the centred
   superpoints, then interleaved self/cross attention.
4. ``img_pyramid`` (:class:`FeaturePyramid`): ``num_levels`` maps (``img_grid`` halved per level),
   flattened row-major and concatenated; image and point features are L2-normalised.
5. patches and ground truth: superpixels are the grid blocks sampled every ``patch_stride``
   pixels (2D3D-MATR's ``patchify``), superpoints own their nearest fine points
   (``point_to_node_partition``); with a ``transform`` the coarse ground truth is 2D3D-MATR's
   overlap rule (:func:`node_correspondences`): a patch pair is listed when some patch points
   have their nearest neighbour in the other patch within ``matching_radius_3d`` and
   ``matching_radius_2d`` pixels; the overlap of a side is the fraction of its points that do.
6. evaluation only: ``coarse_matching`` (:class:`SuperPointMatchingMutualTopk`,
   ``forward(src_feats, tgt_feats, src_masks=None, tgt_masks=None)`` with the image as ``src``)
   -> ``(img_node_corr_indices, pcd_node_corr_indices, node_corr_scores)``, then the fine stage
   (:func:`fine_correspondences`): mutual nearest fine features between the pixels of each
   matched superpixel and the points of its superpoint, cosine above ``fine_threshold``.

Loss (:class:`Matr2D3DHostLoss`, 2D3D-MATR's ``OverallLoss``): the coarse circle loss on the
feature distances ``sqrt(2 - 2 <f_img, f_pcd>)`` with overlap-weighted positives (min overlap
> 0.3) and negatives (max overlap < 0.2), plus the fine circle loss on the point-level ground
truth of the data dict. (2D3D-MATR reads the min overlaps where it means the max ones for its
negatives; here the max is used.) A focal loss on a dual-softmax score would also train, but
the circle loss is what the host family uses, and it leaves the coarse matcher score-free in
training: exactly the situation the adapter's design handles.

Conventions (2D3D-MATR's): one sample, no batch dimension (``data_dict['batch_size'] == 1``);
pixels are (h, w) = (row, column) in the host's tensors (``img_pixels``, ``img_corr_pixels``,
``pcd_pixels_f``); ``transform`` maps the point cloud into the camera frame; depth is stored in
sensor units (``depth_scale`` per metre, 1000 as 7-Scenes and RGB-D Scenes). The image sides
must be divisible by the superpixel grid. Nothing of the caller's data is modified.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffreg_plugin._checks import check_int, check_positive, check_tensor
from diffreg_plugin.adapters.matr2d3d_geometry import (
    depth_to_metres,
    mutual_topk_mask,
    patch_pixel_indices,
    superpixel_grids,
)
from diffreg_plugin.attention import InterleavedTransformer
from diffreg_plugin.config import Config
from diffreg_plugin.hosts.eloftr import TinyCNN, timm_body
from diffreg_plugin.hosts.lepard import PointEncoder as _KnnPointEncoder
from diffreg_plugin.hosts.lepard import farthest_point_sampling

__all__ = [
    "FeaturePyramid",
    "FusionTransformer",
    "ImageEncoder",
    "Matr2D3DHost",
    "Matr2D3DHostConfig",
    "Matr2D3DHostLoss",
    "PointEncoder",
    "SuperPointMatchingMutualTopk",
    "back_project",
    "circle_loss",
    "create_meshgrid",
    "fine_correspondences",
    "make_matr2d3d_batch",
    "make_synthetic_scene",
    "node_correspondences",
    "point_correspondences",
    "point_to_node_partition",
    "render",
]


# ----- geometry (2D3D-MATR's vision3d ops, written for this host) ---------------------------------
def back_project(
    depth: Tensor, intrinsics: Tensor, scale: float = 1000.0, limit: Optional[float] = 6.0
) -> tuple[Tensor, Tensor]:
    """Per-pixel camera-frame points of a depth map.

    Args:
        depth: (H, W) or (1, H, W) in sensor units. intrinsics: (3, 3).
        scale: sensor units per metre. limit: farther pixels are invalid (metres).

    Returns:
        points (H * W, 3) row-major (0 where invalid) and masks (H * W,) bool.
    """
    z = depth_to_metres(depth, scale, limit)
    H, W = z.shape
    K = check_tensor("intrinsics", intrinsics, (3, 3), floating=True).to(z.dtype)
    v, u = torch.meshgrid(
        torch.arange(H, device=z.device, dtype=z.dtype),
        torch.arange(W, device=z.device, dtype=z.dtype),
        indexing="ij",
    )
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return torch.stack([x, y, z], -1).reshape(-1, 3), (z > 0).reshape(-1)


def render(
    points: Tensor, intrinsics: Tensor, transform: Optional[Tensor] = None, eps: float = 1e-8
) -> Tensor:
    """Pixels (h, w) of points (N, 3), after the (4, 4) ``transform`` into the camera frame."""
    if transform is not None:
        points = points @ transform[:3, :3].T.to(points.dtype) + transform[:3, 3].to(points.dtype)
    z = points[:, 2].clamp_min(eps)
    K = intrinsics.to(points.dtype)
    w = K[0, 0] * points[:, 0] / z + K[0, 2]
    h = K[1, 1] * points[:, 1] / z + K[1, 2]
    return torch.stack([h, w], -1)


def create_meshgrid(height: int, width: int, normalized: bool = False) -> Tensor:
    """(height * width, 2) grid coordinates (h, w), row-major; normalised = linspace(0, 1)."""
    if normalized:
        hs, ws = torch.linspace(0.0, 1.0, height), torch.linspace(0.0, 1.0, width)
    else:
        hs, ws = torch.arange(height).float(), torch.arange(width).float()
    return torch.cartesian_prod(hs, ws)


def point_to_node_partition(
    points: Tensor, nodes: Tensor, point_limit: Optional[int] = None, chunk: int = 4096
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Every point belongs to its nearest node; each node keeps its ``point_limit`` nearest.

    Args:
        points: (N, 3). nodes: (M, 3). point_limit: points kept per node (None = all).

    Returns:
        point_to_node (N,), node_sizes (M,) int64 (all owned points), node_masks (M,) bool
        (owns a point), node_knn_indices (M, K) (N = padding), node_knn_masks (M, K) bool.
    """
    N, M = points.shape[0], nodes.shape[0]
    device = points.device
    with torch.no_grad():
        if N == 0 or M == 0:
            empty = torch.zeros(M, 0, dtype=torch.int64, device=device)
            owner = torch.zeros(N, dtype=torch.int64, device=device)
            sizes = torch.zeros(M, dtype=torch.int64, device=device)
            return owner, sizes, sizes > 0, empty, empty.bool()
        d2 = torch.cat([torch.cdist(points[i : i + chunk], nodes) for i in range(0, N, chunk)]) ** 2
        owner = d2.argmin(1)
        sizes = torch.bincount(owner, minlength=M)
        K = int(sizes.max())
        if point_limit is not None:
            K = min(K, int(point_limit))
        # each node ranks its own points by distance; others are pushed to infinity
        own = torch.full((M, N), float("inf"), dtype=d2.dtype, device=device)
        own[owner, torch.arange(N, device=device)] = d2[torch.arange(N, device=device), owner]
        near, idx = own.topk(K, dim=1, largest=False)
        masks = torch.isfinite(near)
        idx = idx.masked_fill(~masks, N)
    return owner, sizes, sizes > 0, idx, masks


@torch.no_grad()
def node_correspondences(
    img_masks: Tensor,
    img_knn_points: Tensor,
    img_knn_pixels: Tensor,
    img_knn_masks: Tensor,
    pcd_masks: Tensor,
    pcd_knn_points: Tensor,
    pcd_knn_pixels: Tensor,
    pcd_knn_masks: Tensor,
    transform: Tensor,
    pos_radius_2d: float,
    pos_radius_3d: float,
    chunk: int = 256,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """2D3D-MATR's coarse ground truth: overlapping superpixel / superpoint pairs.

    A pixel of a superpixel overlaps a superpoint when its nearest point (3D) among the
    superpoint's points lies within ``pos_radius_3d`` and projects within ``pos_radius_2d``
    pixels; likewise for the superpoint's points. A pair is listed when both sides overlap; the
    overlap of a side is the fraction of its (valid) points that overlap. Only pairs whose
    enclosing spheres (inflated by ``pos_radius_3d``) intersect are examined.

    Args:
        img_masks: (M,) valid superpixels. img_knn_points: (M, Ki, 3) camera frame.
        img_knn_pixels: (M, Ki, 2). img_knn_masks: (M, Ki).
        pcd_masks: (N,). pcd_knn_points: (N, Kc, 3) cloud frame. pcd_knn_pixels: (N, Kc, 2)
            (projected with the ground truth). pcd_knn_masks: (N, Kc).
        transform: (4, 4) cloud -> camera. pos_radius_2d: pixels. pos_radius_3d: metres.
        chunk: candidate pairs per block (bounds the memory).

    Returns:
        img_indices (C,), pcd_indices (C,) int64, img_overlaps (C,), pcd_overlaps (C,).
    """
    pcd_knn_points = pcd_knn_points @ transform[:3, :3].T + transform[:3, 3]
    img_centres, img_radii = _enclosing_spheres(img_knn_points, img_knn_masks)
    pcd_centres, pcd_radii = _enclosing_spheres(pcd_knn_points, pcd_knn_masks)
    gap = torch.cdist(img_centres, pcd_centres)
    near = (img_radii[:, None] + pcd_radii[None, :] + pos_radius_3d - gap) > 0
    near &= img_masks[:, None] & pcd_masks[None, :]
    # exact 2D prefilter (no result changes): pixel boxes farther apart than the 2D radius
    # cannot hold a pair within it
    near &= _box_gap(img_knn_pixels, img_knn_masks, pcd_knn_pixels, pcd_knn_masks) < pos_radius_2d
    cand_img, cand_pcd = torch.nonzero(near, as_tuple=True)
    img_ratio, pcd_ratio = [], []
    for s in range(0, cand_img.shape[0], chunk):
        ci, cp = cand_img[s : s + chunk], cand_pcd[s : s + chunk]
        ip, ix, im = img_knn_points[ci], img_knn_pixels[ci], img_knn_masks[ci]
        pp, px, pm = pcd_knn_points[cp], pcd_knn_pixels[cp], pcd_knn_masks[cp]
        d3 = torch.cdist(ip, pp)  # (C, Ki, Kc)
        # invalid entries can never be the nearest neighbour
        d3 = d3.masked_fill(~(im[:, :, None] & pm[:, None, :]), float("inf"))
        ratios = []
        for dist, own_px, other_px, own_m, dim in ((d3, ix, px, im, 2), (d3, px, ix, pm, 1)):
            best, arg = dist.min(dim)
            partner = other_px.gather(1, arg[..., None].expand(-1, -1, 2))
            ok = (best < pos_radius_3d) & ((own_px - partner).norm(dim=-1) < pos_radius_2d)
            ok &= own_m
            ratios.append(ok.sum(1).float() / own_m.sum(1).clamp_min(1).float())
        img_ratio.append(ratios[0])
        pcd_ratio.append(ratios[1])
    if not img_ratio:
        empty = torch.zeros(0, dtype=torch.int64, device=img_masks.device)
        return empty, empty.clone(), empty.float(), empty.float()
    img_ratio_t, pcd_ratio_t = torch.cat(img_ratio), torch.cat(pcd_ratio)
    keep = (img_ratio_t > 0) & (pcd_ratio_t > 0)
    return cand_img[keep], cand_pcd[keep], img_ratio_t[keep], pcd_ratio_t[keep]


def _box_gap(px0: Tensor, m0: Tensor, px1: Tensor, m1: Tensor) -> Tensor:
    """(M, N) distance between the pixel bounding boxes of the valid entries (inf if empty)."""
    boxes = []
    for px, m in ((px0, m0), (px1, m1)):
        lo = px.masked_fill(~m[..., None], float("inf")).amin(1)
        hi = px.masked_fill(~m[..., None], float("-inf")).amax(1)
        boxes.append((lo, hi))
    (lo0, hi0), (lo1, hi1) = boxes
    gap = torch.maximum(lo1[None] - hi0[:, None], lo0[:, None] - hi1[None]).clamp_min(0.0)
    return torch.nan_to_num(gap.norm(dim=-1), nan=float("inf"))


def _enclosing_spheres(points: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    w = masks[..., None].to(points.dtype)
    centres = (points * w).sum(1) / w.sum(1).clamp_min(1.0)
    radii = (
        ((points - centres[:, None]).norm(dim=-1) * masks).amax(1)
        if points.shape[1]
        else (centres.new_zeros(centres.shape[0]))
    )
    return centres, radii


@torch.no_grad()
def point_correspondences(
    depth_m: Tensor,
    points: Tensor,
    intrinsics: Tensor,
    transform: Tensor,
    matching_radius_2d: float = 8.0,
    matching_radius_3d: float = 0.0375,
    chunk: int = 4096,
) -> tuple[Tensor, Tensor]:
    """Point-level ground truth: mutual nearest neighbours in 3D within both radii.

    The valid pixels are back-projected with their depth, the cloud is moved into the camera;
    a pixel and a point match when they are mutual nearest neighbours, closer than
    ``matching_radius_3d`` and the point projects within ``matching_radius_2d`` pixels.

    Args:
        depth_m: (H, W) metres, 0 = invalid. points: (N, 3) cloud frame. intrinsics: (3, 3).
        transform: (4, 4) cloud -> camera.

    Returns:
        img_corr_pixels (K, 2) int64 (h, w) and pcd_corr_indices (K,) int64.
    """
    H, W = depth_m.shape
    cam, valid = back_project(depth_m, intrinsics, scale=1.0, limit=None)
    pix = torch.nonzero(valid, as_tuple=True)[0]
    cloud = points @ transform[:3, :3].T.to(points.dtype) + transform[:3, 3].to(points.dtype)
    empty = torch.zeros(0, dtype=torch.int64, device=points.device)
    if pix.numel() == 0 or points.shape[0] == 0:
        return torch.zeros(0, 2, dtype=torch.int64, device=points.device), empty
    img_pts = cam[pix].to(cloud.dtype)
    to_point, to_point_d = [], []
    best_pix = torch.full((cloud.shape[0],), float("inf"), dtype=cloud.dtype, device=cloud.device)
    best_pix_arg = torch.zeros(cloud.shape[0], dtype=torch.int64, device=cloud.device)
    for s in range(0, img_pts.shape[0], chunk):
        d = torch.cdist(img_pts[s : s + chunk], cloud)
        dmin, darg = d.min(1)
        to_point.append(darg)
        to_point_d.append(dmin)
        cmin, carg = d.min(0)
        better = cmin < best_pix
        best_pix = torch.where(better, cmin, best_pix)
        best_pix_arg = torch.where(better, carg + s, best_pix_arg)
    nn_point, nn_dist = torch.cat(to_point), torch.cat(to_point_d)
    i = torch.arange(img_pts.shape[0], device=cloud.device)
    mutual = best_pix_arg[nn_point] == i
    rc = torch.stack([torch.div(pix, W, rounding_mode="floor"), pix % W], -1)
    proj = render(cloud[nn_point], intrinsics)
    ok = mutual & (nn_dist < matching_radius_3d)
    ok &= (proj - rc.to(proj.dtype)).norm(dim=-1) < matching_radius_2d
    return rc[ok], nn_point[ok]


# ----- the networks -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Matr2D3DHostConfig(Config):
    """Options of :class:`Matr2D3DHost` (2D3D-MATR's values in brackets).

    d_model: coarse feature width [256]. fine_dim: fine feature width [128].
    image_backbone: "tiny" or a timm CNN name (``pretrained=False``) [a ResNet-FPN].
    n_heads, n_layers: the fusion transformer (alternating self/cross layers) [4, 6].
    fourier_freqs: Fourier frequencies of the positional codes [10].
    img_grid: the finest superpixel grid [24 x 32]; num_levels: pyramid levels [3].
    patch_stride: pixel sampling step in a superpixel [2].
    knn / fine_knn: raw neighbours of a superpoint / of a fine point in the point encoder.
    input_features: the point encoder's "ppf" (rotation-invariant) or "xyz" inputs.
    pcd_num_points_in_patch: points kept per superpoint [128]; pcd_min_node_size [5].
    matching_radius_3d, matching_radius_2d: ground-truth radii, metres and pixels [3.75 cm, 8].
    num_correspondences, topk, similarity_threshold: the coarse matcher [96, 3, 0.75].
    fine_threshold: cosine threshold of the fine mutual matches [0.75].
    depth_scale, depth_limit: sensor units per metre and the farthest valid depth [1000, 6].
    """

    d_model: int = 96
    fine_dim: int = 32
    image_backbone: str = "tiny"
    n_heads: int = 4
    n_layers: int = 4
    fourier_freqs: int = 10
    img_grid: tuple[int, int] = (12, 16)
    num_levels: int = 3
    patch_stride: int = 2
    knn: int = 32
    fine_knn: int = 8
    input_features: str = "ppf"
    pcd_num_points_in_patch: int = 64
    pcd_min_node_size: int = 5
    matching_radius_3d: float = 0.0375
    matching_radius_2d: float = 8.0
    num_correspondences: int = 32
    topk: int = 3
    similarity_threshold: Optional[float] = 0.75
    fine_threshold: float = 0.75
    depth_scale: float = 1000.0
    depth_limit: Optional[float] = 6.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.d_model < 1 or self.fine_dim < 1 or self.d_model % self.n_heads:
            raise ValueError(
                f"d_model={self.d_model} must be divisible by n_heads={self.n_heads}; widths >= 1"
            )
        for name in ("n_layers", "fourier_freqs"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected an int >= 0")
        counts = ("num_levels", "patch_stride", "knn", "fine_knn", "pcd_num_points_in_patch",
                  "num_correspondences", "topk")  # fmt: skip
        for name in counts:
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {getattr(self, name)}")
        superpixel_grids(self.img_grid, self.num_levels)
        step = 2 ** (self.num_levels - 1)
        if self.img_grid[0] % step or self.img_grid[1] % step:
            raise ValueError(
                f"img_grid: {tuple(self.img_grid)} must be divisible by 2**(num_levels - 1) = "
                f"{step} (each pyramid level halves it exactly)"
            )
        for name in ("matching_radius_3d", "matching_radius_2d", "depth_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a float > 0")
        if self.input_features not in ("ppf", "xyz"):
            raise ValueError(
                f"input_features: expected 'ppf' or 'xyz', got {self.input_features!r}"
            )


class ImageEncoder(nn.Module):
    """(1, 1, H, W) image -> [fine (1, fine_dim, H, W), coarse (1, d_model, H/8, W/8)].

    2D3D-MATR's ``ImageBackbone`` returns its maps finest first; the model reads ``[0]`` (fine)
    and ``[-1]`` (stride 8). The image is standardised first (zero mean, unit variance). The
    body is ``"tiny"`` (a 6-conv CNN, 0.29 M parameters) or a timm CNN built with
    ``pretrained=False`` and cut after its stride-8 stage (e.g. ``"resnet18"``: 0.68 M).

    Args:
        name: "tiny" or a timm model name. d_model: coarse width. fine_dim: fine width.
    """

    def __init__(self, name: str = "tiny", d_model: int = 96, fine_dim: int = 32) -> None:
        super().__init__()
        if name == "tiny":
            self.body: nn.Module = TinyCNN()  # the ELoFTR-style host's, (1, 1, H, W) in
            c2, c8 = 32, 128
            self._picks = (0, 2)
        else:
            self.body, (c2, c8) = timm_body(name, (2, 8), "image_backbone")
            self._picks = (0, 1)
        self.coarse = nn.Conv2d(c8, d_model, 1)
        self.fine = nn.Conv2d(c2, fine_dim, 1)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = (x - x.mean(dim=(1, 2, 3), keepdim=True)) / (x.std(dim=(1, 2, 3), keepdim=True) + 1e-5)
        maps = self.body(x)
        fine = F.interpolate(
            self.fine(maps[self._picks[0]]), size=x.shape[2:], mode="bilinear", align_corners=True
        )
        return [fine, self.coarse(maps[self._picks[1]])]


class PointEncoder(nn.Module):
    """2D3D-MATR's ``pcd_backbone`` interface: ``forward(feats, data_dict) -> [fine, coarse]``.

    Superpoints (``data_dict['points'][-1]``): the kNN PointNet-style encoder of the Lepard
    reference host (:class:`~diffreg_plugin.hosts.lepard.PointEncoder`, ``knn`` neighbours
    among the fine points, rotation-invariant "ppf" or "xyz" inputs). Fine points
    (``data_dict['points'][0]``): a lighter PointNet over each point's ``fine_knn`` nearest
    neighbours (offsets scaled by the cloud's mean neighbour distance, and their lengths; shared
    MLP, max-pool), standardised over the cloud (the Lepard encoder at every fine point cost
    about 5 times more here). ``feats`` (N, 1) (2D3D-MATR feeds ones) is accepted for the
    signature and not used.

    Returns:
        [fine (N, fine_dim), coarse (Nc, d_model)].
    """

    def __init__(
        self, d_model: int = 96, fine_dim: int = 32, knn: int = 32, fine_knn: int = 8,
        input_features: str = "ppf",
    ) -> None:  # fmt: skip
        super().__init__()
        self.coarse = _KnnPointEncoder(d_model, knn, input_features)
        self.fine_knn = int(fine_knn)
        self.fine_mlp = nn.Sequential(
            nn.Linear(4, fine_dim), nn.ReLU(), nn.Linear(fine_dim, fine_dim), nn.ReLU(),
            nn.Linear(fine_dim, fine_dim),
        )  # fmt: skip
        self.fine_out = nn.Linear(fine_dim, fine_dim)

    def forward(self, feats: Tensor, data_dict: Mapping[str, Any]) -> list[Tensor]:
        points = data_dict["points"]
        fine_pts, nodes = points[0], points[-1]
        ones_f = torch.ones(1, fine_pts.shape[0], dtype=torch.bool, device=fine_pts.device)
        ones_c = torch.ones(1, nodes.shape[0], dtype=torch.bool, device=nodes.device)
        coarse = self.coarse.encode(fine_pts[None], ones_f, nodes[None], ones_c)[0]
        return [self.encode_fine(fine_pts), coarse]

    def encode_fine(self, points: Tensor) -> Tensor:
        """(N, 3) -> (N, fine_dim) local features."""
        N = points.shape[0]
        k = min(self.fine_knn + 1, N)
        if N == 0:
            return (
                points.new_zeros(0, self.fine_out.out_features) + 0.0 * self.fine_out.weight.sum()
            )
        with torch.no_grad():
            idx = torch.cdist(points, points).topk(k, dim=1, largest=False).indices  # self first
            off = points[idx] - points[:, None, :]
            r = off.norm(dim=-1, keepdim=True)
            scale = r[:, 1:].mean().clamp_min(1e-9) if k > 1 else r.new_ones(())
            inputs = torch.cat([off, r], -1) / scale
        h = self.fine_mlp(inputs.to(self.fine_out.weight.dtype)).amax(1)
        h = (h - h.mean(0)) / (h.std(0, unbiased=False) + 1e-5) if N > 1 else h
        return self.fine_out(h)


def _fourier(x: Tensor, n_freqs: int) -> Tensor:
    """[x, sin(2^k x), cos(2^k x)] for k < n_freqs (2D3D-MATR: no pi, input kept)."""
    freqs = 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)
    angles = (x[..., None] * freqs).flatten(-2)
    return torch.cat([x, torch.sin(angles), torch.cos(angles)], dim=-1)


class FusionTransformer(nn.Module):
    """2D3D-MATR's ``CrossModalFusionModule`` interface over interleaved self/cross attention.

    ``forward(img_feats (1, L, Ci), img_pixels (1, L, 2), pcd_feats (1, N, Cp), pcd_points
    (1, N, 3), img_masks=None, pcd_masks=None) -> (img (1, L, C), pcd (1, N, C))``.
    """

    def __init__(
        self, img_input_dim: int, pcd_input_dim: int, d_model: int, n_heads: int, n_layers: int,
        fourier_freqs: int = 10,
    ) -> None:  # fmt: skip
        super().__init__()
        self.fourier_freqs = fourier_freqs
        self.img_in_proj = nn.Linear(img_input_dim, d_model)
        self.pcd_in_proj = nn.Linear(pcd_input_dim, d_model)
        self.img_emb_proj = nn.Linear(2 + 4 * fourier_freqs, d_model)
        self.pcd_emb_proj = nn.Linear(3 + 6 * fourier_freqs, d_model)
        self.layers = InterleavedTransformer(d_model, n_heads, n_layers)
        self.out_proj = nn.Linear(d_model, d_model)

    def forward(
        self,
        img_feats: Tensor,
        img_pixels: Tensor,
        pcd_feats: Tensor,
        pcd_points: Tensor,
        img_masks: Optional[Tensor] = None,
        pcd_masks: Optional[Tensor] = None,
    ) -> tuple[Tensor, Tensor]:
        img = self.img_in_proj(img_feats) + self.img_emb_proj(
            _fourier(img_pixels, self.fourier_freqs)
        )
        centred = pcd_points - pcd_points.mean(dim=1, keepdim=True)
        pcd = self.pcd_in_proj(pcd_feats) + self.pcd_emb_proj(_fourier(centred, self.fourier_freqs))
        img, pcd = self.layers(img, pcd, img_masks, pcd_masks)
        return self.out_proj(img), self.out_proj(pcd)


class FeaturePyramid(nn.Module):
    """(1, C, h, w) -> ``num_levels`` maps, each halving the previous (2D3D-MATR's pyramid)."""

    def __init__(self, d_model: int, num_levels: int = 3) -> None:
        super().__init__()
        self.latent = nn.ModuleList(nn.Conv2d(d_model, d_model, 1) for _ in range(num_levels))
        self.down = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(d_model, d_model, 3, 2, 1), nn.GroupNorm(1, d_model), nn.LeakyReLU(0.1)
            )
            for _ in range(num_levels - 1)
        )

    def forward(self, feats: Tensor) -> list[Tensor]:
        maps = [feats]
        for down in self.down:
            maps.append(down(maps[-1]))
        return [latent(x) for latent, x in zip(self.latent, maps)]


class SuperPointMatchingMutualTopk(nn.Module):
    """vision3d's coarse matcher interface: mutual top-k on feature distances.

    ``forward(src_feats (M, C), tgt_feats (N, C), src_masks=None, tgt_masks=None) ->
    (src_corr_indices, tgt_corr_indices, corr_scores)``: distances ``sqrt(2 - 2 <x, y> + eps)``
    (features L2-normalised), the pairs among the ``k`` nearest of both sides (``mutual``), then
    those closer than ``threshold``, or the ``num_correspondences`` closest when fewer are;
    scores are the distances (lower = better). Masked items never match.
    """

    def __init__(
        self, num_correspondences: int, k: int, threshold: Optional[float] = None,
        mutual: bool = True, eps: float = 1e-8,
    ) -> None:  # fmt: skip
        super().__init__()
        self.num_correspondences = int(num_correspondences)
        self.k = int(k)
        self.threshold = threshold
        self.mutual = mutual
        self.eps = eps

    def forward(
        self,
        src_feats: Tensor,
        tgt_feats: Tensor,
        src_masks: Optional[Tensor] = None,
        tgt_masks: Optional[Tensor] = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        dist = torch.sqrt((2.0 - 2.0 * src_feats @ tgt_feats.T).clamp_min(0.0) + self.eps)
        chosen = mutual_topk_mask(-dist, self.k, self.mutual, src_masks, tgt_masks)
        src, tgt = torch.nonzero(chosen, as_tuple=True)
        scores = dist[src, tgt]
        if self.threshold is not None:
            wanted = min(self.num_correspondences, scores.numel())
            keep = scores <= self.threshold
            if int(keep.sum()) < wanted:
                scores, top = scores.topk(wanted, largest=False)
                src, tgt = src[top], tgt[top]
            else:
                src, tgt, scores = src[keep], tgt[keep], scores[keep]
        return src, tgt, scores

    def extra_repr(self) -> str:
        return (
            f"num_correspondences={self.num_correspondences}, k={self.k}, "
            f"threshold={self.threshold}, mutual={self.mutual}"
        )


def fine_correspondences(
    img_node_corr_indices: Tensor,
    pcd_node_corr_indices: Tensor,
    img_node_knn_indices: Sequence[Tensor],
    level_offsets: Sequence[int],
    pcd_node_knn_indices: Tensor,
    pcd_node_knn_masks: Tensor,
    img_feats_f: Tensor,
    pcd_feats_f: Tensor,
    threshold: float = 0.75,
) -> tuple[Tensor, Tensor]:
    """2D3D-MATR's fine stage: mutual nearest fine features inside each coarse pair.

    Args:
        img_node_corr_indices, pcd_node_corr_indices: (P,) coarse pairs (global superpixel index).
        img_node_knn_indices: per level, (h*w, K_l) pixel indices of the superpixels.
        level_offsets: the first global index of each level.
        pcd_node_knn_indices: (Nc, Kc) point indices (N = padding); pcd_node_knn_masks (Nc, Kc).
        img_feats_f: (H*W, C) normalised. pcd_feats_f: (N, C) normalised.
        threshold: cosine similarity of a fine match, strictly above.

    Returns:
        img_corr_indices (K,) pixel indices and pcd_corr_indices (K,) point indices, unique pairs.
    """
    device = img_feats_f.device
    padded = torch.cat([pcd_feats_f, torch.zeros_like(pcd_feats_f[:1])], 0)
    found_img, found_pcd = [], []
    bounds = torch.tensor(list(level_offsets[1:]), dtype=torch.int64, device=device)
    levels = torch.bucketize(img_node_corr_indices, bounds, right=True)
    for level, knn in enumerate(img_node_knn_indices):
        sel = levels == level
        if not bool(sel.any()):
            continue
        img_knn = knn.to(device)[img_node_corr_indices[sel] - level_offsets[level]]  # (P, Ki)
        pcd_knn = pcd_node_knn_indices[pcd_node_corr_indices[sel]]  # (P, Kc)
        pcd_ok = pcd_node_knn_masks[pcd_node_corr_indices[sel]]
        sim = img_feats_f[img_knn] @ padded[pcd_knn].transpose(1, 2)  # (P, Ki, Kc)
        sim = sim.masked_fill(~pcd_ok[:, None, :], float("-inf"))
        row_best = sim == sim.amax(2, keepdim=True)
        col_best = sim == sim.amax(1, keepdim=True)
        b, r, c = torch.nonzero(row_best & col_best & (sim > threshold), as_tuple=True)
        found_img.append(img_knn[b, r])
        found_pcd.append(pcd_knn[b, c])
    if not found_img:
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return empty, empty.clone()
    n = pcd_feats_f.shape[0]
    pairs = torch.unique(torch.cat(found_img) * n + torch.cat(found_pcd))
    return torch.div(pairs, n, rounding_mode="floor"), pairs % n


class Matr2D3DHost(nn.Module):
    """The reference 2D3D-MATR-style model (see the module docstring).

    Args:
        config: a :class:`Matr2D3DHostConfig` (default: its defaults).
        **overrides: config options, e.g. ``Matr2D3DHost(d_model=48, img_grid=(6, 8))``.
    """

    def __init__(self, config: Optional[Matr2D3DHostConfig] = None, **overrides: Any) -> None:
        super().__init__()
        config = config if config is not None else Matr2D3DHostConfig()
        if not isinstance(config, Matr2D3DHostConfig):
            raise TypeError(f"config: expected Matr2D3DHostConfig, got {type(config).__name__}")
        self.config = config.replace(**overrides) if overrides else config
        cfg = self.config
        # 2D3D-MATR's attribute names (read by the adapter)
        self.matching_radius_2d = cfg.matching_radius_2d
        self.matching_radius_3d = cfg.matching_radius_3d
        self.pcd_num_points_in_patch = cfg.pcd_num_points_in_patch
        self.img_h_c, self.img_w_c = cfg.img_grid
        self.img_num_levels_c = cfg.num_levels
        self.pcd_min_node_size = cfg.pcd_min_node_size
        self.img_backbone = ImageEncoder(cfg.image_backbone, cfg.d_model, cfg.fine_dim)
        self.pcd_backbone = PointEncoder(
            cfg.d_model, cfg.fine_dim, cfg.knn, cfg.fine_knn, cfg.input_features
        )
        self.transformer = FusionTransformer(
            cfg.d_model, cfg.d_model, cfg.d_model, cfg.n_heads, cfg.n_layers, cfg.fourier_freqs
        )
        self.img_pyramid = FeaturePyramid(cfg.d_model, cfg.num_levels)
        self.coarse_matching = SuperPointMatchingMutualTopk(
            cfg.num_correspondences, k=cfg.topk, threshold=cfg.similarity_threshold
        )

    def forward(self, data_dict: Mapping[str, Any]) -> dict[str, Any]:
        """One sample (batch size 1) -> 2D3D-MATR's output dict.

        Args:
            data_dict: from :func:`make_matr2d3d_batch`: ``image`` (1, H, W), ``depth``
                (1, H, W), ``intrinsics`` (3, 3), ``points`` [fine (N, 3), superpoints
                (Nc, 3)], ``feats`` (N, 1); ``transform`` (4, 4) for the ground truth.

        Returns:
            output dict with 2D3D-MATR's keys: ``img_points``/``img_pixels``/``img_masks`` (and
            ``_f``), ``pcd_points``, ``pcd_points_c``, ``pcd_points_f``, ``pcd_pixels_f``,
            ``img_feats_c`` (L, C), ``pcd_feats_c`` (Nc, C), ``img_feats_f``, ``pcd_feats_f``,
            ``img_num_nodes``, ``pcd_num_nodes``, with a transform the ``gt_*`` keys, and in
            evaluation ``img_node_corr_indices``, ``pcd_node_corr_indices``,
            ``img_node_corr_levels`` and the fine ``img_corr_*`` / ``pcd_corr_*`` /
            ``corr_scores``.
        """
        cfg = self.config
        for key in ("image", "depth", "intrinsics", "points", "feats"):
            if key not in data_dict:
                raise KeyError(f"data_dict[{key!r}] is missing; build it with make_matr2d3d_batch")
        if data_dict.get("batch_size", 1) != 1:
            raise ValueError("data_dict['batch_size']: only a batch size of 1 is supported")
        out: dict[str, Any] = {}
        image = data_dict["image"].detach()
        image = image[None] if image.dim() == 3 else image[None, None]  # (1, 1, H, W)
        H, W = image.shape[-2:]
        intrinsics = data_dict["intrinsics"].detach().reshape(3, 3)
        transform = data_dict.get("transform")
        transform = None if transform is None else transform.detach().reshape(4, 4)
        img_points, img_masks = back_project(
            data_dict["depth"].detach().reshape(H, W), intrinsics, cfg.depth_scale, cfg.depth_limit
        )
        img_pixels = create_meshgrid(H, W).to(img_points)
        out.update(img_points=img_points, img_pixels=img_pixels, img_masks=img_masks)
        out.update(img_points_f=img_points, img_pixels_f=img_pixels, img_masks_f=img_masks)
        pcd_points_f = data_dict["points"][0].detach()
        pcd_points_c = data_dict["points"][-1].detach()
        out.update(pcd_points=pcd_points_f, pcd_points_c=pcd_points_c, pcd_points_f=pcd_points_f)
        if transform is not None:
            out["pcd_pixels_f"] = render(pcd_points_f, intrinsics, transform)

        # 2. backbones
        img_feats_list = self.img_backbone(image)
        img_feats_x, img_feats_f = img_feats_list[-1], img_feats_list[0]
        pcd_feats_list = self.pcd_backbone(data_dict["feats"].detach(), data_dict)
        pcd_feats_c, pcd_feats_f = pcd_feats_list[-1], pcd_feats_list[0]

        # 3. fusion on the finest superpixel grid, then the pyramid
        h_c, w_c = cfg.img_grid
        img_feats_c = F.interpolate(
            img_feats_x, size=(h_c, w_c), mode="bilinear", align_corners=True
        )
        img_feats_c = img_feats_c[0].flatten(1).T  # (h*w, C)
        img_pixels_c = create_meshgrid(h_c, w_c, normalized=True).to(img_feats_c)
        img_feats_c, pcd_feats_c = self.transformer(
            img_feats_c[None], img_pixels_c[None], pcd_feats_c[None], pcd_points_c[None]
        )
        img_map = img_feats_c.transpose(1, 2).reshape(1, -1, h_c, w_c)
        levels = self.img_pyramid(img_map)
        img_feats_c = torch.cat([x[0].flatten(1).T for x in levels], 0)
        out["img_feats_c"] = F.normalize(img_feats_c, p=2, dim=1)
        out["pcd_feats_c"] = F.normalize(pcd_feats_c[0], p=2, dim=1)

        # 4. patches and the coarse ground truth
        _, sizes, node_masks, pcd_knn, pcd_knn_masks = point_to_node_partition(
            pcd_points_f, pcd_points_c, cfg.pcd_num_points_in_patch
        )
        pcd_node_masks = node_masks & (sizes > cfg.pcd_min_node_size)
        grids = superpixel_grids(cfg.img_grid, cfg.num_levels)
        if transform is not None:  # the partition pads with index N: far away, never matching
            pad_px = torch.cat([out["pcd_pixels_f"], out["pcd_pixels_f"].new_full((1, 2), 1e10)])
            pad_pts = torch.cat([pcd_points_f, pcd_points_f.new_full((1, 3), 1e10)])
        img_knn_all, img_node_masks, offsets, node_levels = [], [], [], []
        gt: dict[str, list] = {k: [] for k in ("img", "pcd", "img_ov", "pcd_ov", "lvl")}
        total = 0
        for level, hw in enumerate(grids):
            idx = patch_pixel_indices((H, W), hw, cfg.patch_stride, img_points.device)
            knn_masks = img_masks[idx]
            masks = knn_masks.any(1)
            img_knn_all.append(idx)
            img_node_masks.append(masks)
            offsets.append(total)
            node_levels.append(torch.full((idx.shape[0],), level, dtype=torch.int64))
            if transform is not None:
                ii, pp, io, po = node_correspondences(
                    masks, img_points[idx], img_pixels[idx], knn_masks, pcd_node_masks,
                    pad_pts[pcd_knn], pad_px[pcd_knn], pcd_knn_masks, transform,
                    cfg.matching_radius_2d, cfg.matching_radius_3d,
                )  # fmt: skip
                gt["img"].append(ii + total)
                gt["pcd"].append(pp)
                gt["img_ov"].append(io)
                gt["pcd_ov"].append(po)
                gt["lvl"].append(torch.full_like(ii, level))
            total += idx.shape[0]
        img_node_masks_t = torch.cat(img_node_masks)
        node_levels_t = torch.cat(node_levels).to(img_points.device)
        out["img_num_nodes"] = total
        out["pcd_num_nodes"] = pcd_points_c.shape[0]
        if transform is not None:
            io, po = torch.cat(gt["img_ov"]), torch.cat(gt["pcd_ov"])
            out.update(
                gt_img_node_corr_indices=torch.cat(gt["img"]),
                gt_pcd_node_corr_indices=torch.cat(gt["pcd"]),
                gt_img_node_corr_overlaps=io, gt_pcd_node_corr_overlaps=po,
                gt_img_node_corr_levels=torch.cat(gt["lvl"]),
                gt_node_corr_min_overlaps=torch.minimum(io, po),
                gt_node_corr_max_overlaps=torch.maximum(io, po),
            )  # fmt: skip

        # 5. fine features
        img_feats_f = F.normalize(img_feats_f[0].flatten(1).T, p=2, dim=1)  # (H*W, Cf)
        pcd_feats_f = F.normalize(pcd_feats_f, p=2, dim=1)
        out["img_feats_f"] = img_feats_f
        out["pcd_feats_f"] = pcd_feats_f

        # 6. evaluation: coarse matching, then the fine stage reads its output
        if not self.training:
            img_node_corr, pcd_node_corr, _ = self.coarse_matching(
                out["img_feats_c"], out["pcd_feats_c"], img_node_masks_t, pcd_node_masks
            )
            out["img_node_corr_indices"] = img_node_corr
            out["pcd_node_corr_indices"] = pcd_node_corr
            out["img_node_corr_levels"] = node_levels_t[img_node_corr]
            img_corr, pcd_corr = fine_correspondences(
                img_node_corr, pcd_node_corr, img_knn_all, offsets, pcd_knn, pcd_knn_masks,
                img_feats_f, pcd_feats_f, cfg.fine_threshold,
            )  # fmt: skip
            out["img_corr_points"] = img_points[img_corr]
            out["img_corr_pixels"] = img_pixels[img_corr]
            out["img_corr_indices"] = img_corr
            out["pcd_corr_points"] = pcd_points_f[pcd_corr]
            if transform is not None:
                out["pcd_corr_pixels"] = out["pcd_pixels_f"][pcd_corr]
            out["pcd_corr_indices"] = pcd_corr
            out["corr_scores"] = (img_feats_f[img_corr] * pcd_feats_f[pcd_corr]).sum(1)
        return out


# ----- the loss -----------------------------------------------------------------------------------
def circle_loss(
    feat_dists: Tensor,
    pos_masks: Tensor,
    neg_masks: Tensor,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 24.0,
    pos_scales: Optional[Tensor] = None,
) -> Tensor:
    """Circle loss (Sun et al. 2020) over a distance matrix, per row and per column.

    For an anchor, ``softplus(LSE_pos(s (d - m_p) a_p) + LSE_neg(s (m_n - d) a_n)) / s`` with
    the detached weights ``a_p = relu(d - o_p)`` (times ``pos_scales``) and ``a_n = relu(o_n - d)``;
    anchors need a positive and a negative. The mean over row anchors and column anchors, halved.

    Args:
        feat_dists: (M, N) distances. pos_masks, neg_masks: (M, N) bool.
        pos_scales: (M, N) optional positive weights (2D3D-MATR: sqrt of the overlap).

    Returns:
        Scalar; 0 (still connected to ``feat_dists``) when no anchor qualifies.
    """
    big = 1e5
    a_p = torch.relu(feat_dists - pos_optimal - big * (~pos_masks).float())
    if pos_scales is not None:
        a_p = a_p * pos_scales
    a_n = torch.relu(neg_optimal - feat_dists - big * (~neg_masks).float())
    a_p, a_n = a_p.detach(), a_n.detach()
    pos = log_scale * (feat_dists - pos_margin) * a_p
    neg = log_scale * (neg_margin - feat_dists) * a_n
    total = feat_dists.sum() * 0.0
    for dim in (1, 0):
        anchors = (pos_masks.sum(dim) > 0) & (neg_masks.sum(dim) > 0)
        if bool(anchors.any()):
            term = F.softplus(torch.logsumexp(pos, dim) + torch.logsumexp(neg, dim)) / log_scale
            total = total + term[anchors].mean() / 2
    return total


class Matr2D3DHostLoss(nn.Module):
    """2D3D-MATR's ``OverallLoss`` interface: ``forward(data_dict, output_dict) -> dict``.

    Returns ``{'loss', 'c_loss', 'f_loss', 'f_recall'}``: the weighted coarse circle loss on the
    superpixel / superpoint feature distances (positives: min overlap > ``positive_overlap``,
    weighted by the square root of the overlap; negatives: max overlap < ``negative_overlap``)
    plus the fine circle loss on at most ``max_correspondences`` point-level ground-truth pairs
    (``data_dict['img_corr_pixels']``, ``data_dict['pcd_corr_indices']``): positives within
    ``positive_radius_3d`` and ``positive_radius_2d``, negatives beyond either negative radius.
    Defaults are 2D3D-MATR's. The subsampling of fine pairs draws from a private generator.
    """

    def __init__(
        self,
        positive_margin: float = 0.1,
        negative_margin: float = 1.4,
        positive_optimal: float = 0.1,
        negative_optimal: float = 1.4,
        coarse_log_scale: float = 40.0,
        fine_log_scale: float = 24.0,
        positive_overlap: float = 0.3,
        negative_overlap: float = 0.2,
        max_correspondences: int = 256,
        positive_radius_3d: float = 0.0375,
        negative_radius_3d: float = 0.1,
        positive_radius_2d: float = 8.0,
        negative_radius_2d: float = 12.0,
        coarse_weight: float = 1.0,
        fine_weight: float = 1.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.margins = (positive_margin, negative_margin, positive_optimal, negative_optimal)
        self.coarse_log_scale = float(coarse_log_scale)
        self.fine_log_scale = float(fine_log_scale)
        self.positive_overlap = float(positive_overlap)
        self.negative_overlap = float(negative_overlap)
        self.max_correspondences = int(max_correspondences)
        self.radii = (
            positive_radius_3d,
            negative_radius_3d,
            positive_radius_2d,
            negative_radius_2d,
        )
        self.weight_c_loss = float(coarse_weight)
        self.weight_f_loss = float(fine_weight)
        self.seed = int(seed)
        self._generator: Optional[torch.Generator] = None

    def forward(self, data_dict: Mapping[str, Any], output_dict: Mapping[str, Any]) -> dict:
        c_loss = self.coarse_loss(output_dict) * self.weight_c_loss
        f_loss, f_recall = self.fine_loss(data_dict, output_dict)
        f_loss = f_loss * self.weight_f_loss
        return {"loss": c_loss + f_loss, "c_loss": c_loss, "f_loss": f_loss, "f_recall": f_recall}

    def coarse_loss(self, output_dict: Mapping[str, Any]) -> Tensor:
        """The coarse circle loss; needs the ``gt_*`` keys (a ``transform`` in the data)."""
        for key in ("gt_img_node_corr_indices", "gt_node_corr_min_overlaps"):
            if key not in output_dict:
                raise KeyError(f"output_dict[{key!r}] is missing: the loss needs the ground truth")
        img, pcd = output_dict["img_feats_c"], output_dict["pcd_feats_c"]
        dists = torch.sqrt((2.0 - 2.0 * img @ pcd.T).clamp_min(0.0) + 1e-8)  # (L, Nc)
        i, j = output_dict["gt_img_node_corr_indices"], output_dict["gt_pcd_node_corr_indices"]
        min_ov = torch.zeros_like(dists).index_put((i, j), output_dict["gt_node_corr_min_overlaps"])
        max_ov = torch.zeros_like(dists).index_put((i, j), output_dict["gt_node_corr_max_overlaps"])
        pos = min_ov > self.positive_overlap
        neg = max_ov < self.negative_overlap
        return circle_loss(
            dists, pos, neg, *self.margins, log_scale=self.coarse_log_scale,
            pos_scales=torch.sqrt(min_ov * pos),
        )  # fmt: skip

    def fine_loss(
        self, data_dict: Mapping[str, Any], output_dict: Mapping[str, Any]
    ) -> tuple[Tensor, Tensor]:
        """The fine circle loss and the fine feature-match recall (0-dim tensors)."""
        img_feats, pcd_feats = output_dict["img_feats_f"], output_dict["pcd_feats_f"]
        zero = img_feats.sum() * 0.0 + pcd_feats.sum() * 0.0
        pixels, pcd_idx = data_dict.get("img_corr_pixels"), data_dict.get("pcd_corr_indices")
        if (
            pixels is None
            or pcd_idx is None
            or pcd_idx.numel() == 0
            or "transform" not in data_dict
        ):
            return zero, zero.detach()
        if pcd_idx.shape[0] > self.max_correspondences:
            sel = torch.randperm(pcd_idx.shape[0], generator=self._rng())[
                : self.max_correspondences
            ]
            sel = sel.to(pcd_idx.device)
            pixels, pcd_idx = pixels[sel], pcd_idx[sel]
        W = int(data_dict.get("image_w", output_dict["img_pixels_f"][:, 1].max().item() + 1))
        img_idx = pixels[:, 0].long() * W + pixels[:, 1].long()
        T = data_dict["transform"].reshape(4, 4)
        pts = output_dict["pcd_points_f"][pcd_idx]
        pts = pts @ T[:3, :3].T + T[:3, 3]
        d3 = torch.cdist(output_dict["img_points_f"][img_idx], pts)
        d2 = torch.cdist(pixels.to(pts.dtype), output_dict["pcd_pixels_f"][pcd_idx])
        p3, n3, p2, n2 = self.radii
        pos = (d3 < p3) & (d2 < p2)
        neg = (d3 > n3) | (d2 > n2)
        fd = torch.sqrt(
            (2.0 - 2.0 * img_feats[img_idx] @ pcd_feats[pcd_idx].T).clamp_min(0.0) + 1e-8
        )
        loss = circle_loss(fd, pos, neg, *self.margins, log_scale=self.fine_log_scale)
        with torch.no_grad():
            has = pos.any(1)
            hit = pos[torch.arange(fd.shape[0], device=fd.device), fd.argmin(1)] & has
            recall = hit.sum().float() / has.sum().clamp_min(1).float()
        return loss, recall

    def _rng(self) -> torch.Generator:
        if self._generator is None:
            self._generator = torch.Generator().manual_seed(self.seed)
        return self._generator


# ----- data ---------------------------------------------------------------------------------------
def make_matr2d3d_batch(
    image: Tensor,
    depth: Tensor,
    intrinsics: Tensor,
    points: Tensor,
    transform: Optional[Tensor] = None,
    *,
    num_nodes: int = 64,
    depth_scale: float = 1000.0,
    depth_limit: Optional[float] = 6.0,
    matching_radius_2d: float = 8.0,
    matching_radius_3d: float = 0.0375,
    max_points: Optional[int] = None,
    generator: Optional[torch.Generator] = None,
) -> dict[str, Any]:
    """One 2D3D-MATR sample as its collate function gives it (batch size 1).

    Args:
        image: (H, W) grey, (1, H, W) grey or (3, H, W) RGB; floats in [0, 1] or uint8.
        depth: (H, W) depth in metres of the image's pixels (0 = no measurement).
        intrinsics: (3, 3) camera matrix of the image.
        points: (N, 3) the point cloud, in its own frame.
        transform: (4, 4) point cloud -> camera (the ground-truth pose); None = no ground truth.
        num_nodes: superpoints, chosen by farthest point sampling.
        depth_scale: the stored depth is ``depth * depth_scale`` (sensor units, 2D3D-MATR: mm).
        depth_limit: metres; farther depth is invalid for the point-level ground truth.
        matching_radius_2d, matching_radius_3d: the ground-truth radii (pixels, metres).
        max_points: keep at most this many points (a random subset from ``generator``).
        generator: random generator of the subset.

    Returns:
        ``image`` (1, H, W) float32, mean-subtracted as 2D3D-MATR's dataset; ``depth`` (1, H, W)
        in sensor units; ``intrinsics`` (3, 3); ``points`` [fine (N, 3), superpoints (Nc, 3)];
        ``feats`` (N, 1) ones; ``lengths``; ``batch_size`` 1; ``image_h``, ``image_w``; with a
        transform also ``transform`` (4, 4) and the point-level ground truth
        ``img_corr_pixels`` (K, 2) int64 (h, w), ``img_corr_indices`` (K,) = h * W + w and
        ``pcd_corr_indices`` (K,).
    """
    gray = _gray(image)
    H, W = gray.shape
    check_tensor("depth", depth, (H, W), floating=True)
    check_tensor("intrinsics", intrinsics, (3, 3), floating=True, finite=True)
    check_tensor("points", points, (None, 3), floating=True, finite=True)
    if transform is not None:
        check_tensor("transform", transform, (4, 4), floating=True, finite=True)
    check_int("num_nodes", num_nodes)
    positives = {
        "depth_scale": depth_scale,
        "matching_radius_2d": matching_radius_2d,
        "matching_radius_3d": matching_radius_3d,
    }
    for name, value in positives.items():
        check_positive(name, value)
    pts = points.detach().float()
    if max_points is not None and pts.shape[0] > max_points:
        pts = pts[torch.randperm(pts.shape[0], generator=generator)[:max_points].to(pts.device)]
    if pts.shape[0] == 0:
        raise ValueError("points: the point cloud is empty")
    idx, valid = farthest_point_sampling(pts[None], int(num_nodes))
    nodes = pts[idx[0, valid[0]]]
    depth = depth.detach().float()
    data: dict[str, Any] = {
        "image": (gray - gray.mean())[None],
        "depth": (depth * float(depth_scale))[None],
        "intrinsics": intrinsics.detach().float(),
        "points": [pts, nodes],
        "feats": torch.ones(pts.shape[0], 1),
        "lengths": torch.tensor([pts.shape[0]]),
        "batch_size": 1,
        "image_h": H,
        "image_w": W,
    }
    if transform is not None:
        T = transform.detach().float()
        z = depth_to_metres(depth, 1.0, depth_limit)
        pixels, pcd_idx = point_correspondences(
            z, pts, data["intrinsics"], T, matching_radius_2d, matching_radius_3d
        )
        data.update(
            transform=T, img_corr_pixels=pixels, img_corr_indices=pixels[:, 0] * W + pixels[:, 1],
            pcd_corr_indices=pcd_idx,
        )  # fmt: skip
    return data


def _gray(image: Tensor) -> Tensor:
    if not isinstance(image, Tensor):
        raise TypeError(
            f"image: expected a tensor (H, W), (1, H, W) or (3, H, W), got {type(image).__name__}"
        )
    x = image.detach()
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    if x.dim() == 3 and x.shape[0] == 3:
        x = 0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2]
    elif x.dim() == 3 and x.shape[0] == 1:
        x = x[0]
    if x.dim() != 2:
        raise ValueError(
            f"image: expected (H, W), (1, H, W) or (3, H, W), got {tuple(image.shape)}"
        )
    return x


def make_synthetic_scene(
    height: int = 96,
    width: int = 128,
    *,
    num_points: int = 2048,
    keep_fraction: float = 0.6,
    margin: float = 0.25,
    max_angle_deg: float = 30.0,
    noise: float = 0.003,
    generator: Optional[torch.Generator] = None,
) -> dict[str, Tensor]:
    """A ray-cast RGB-D view of a room corner with a ball, and a partial point cloud of it.

    The camera sees a back wall, a floor and a sphere; intensity is a smooth pattern of the 3D
    position (so a surface point looks the same wherever it projects). The point cloud is cast
    over a field of view ``margin`` wider on every side than the image (so part of it falls
    outside the image, as a cloud fused from other frames does), cut by a random half-space
    (about ``keep_fraction`` of it stays), subsampled to ``num_points``, noised and moved into
    its own frame by a random rigid motion; ``transform`` maps it back into the camera.

    Returns:
        ``image`` (H, W) in [0, 1], ``depth`` (H, W) metres, ``intrinsics`` (3, 3),
        ``points`` (num_points, 3), ``transform`` (4, 4).
    """
    from diffreg_plugin.hosts.lepard import random_transform

    if not 0.0 < keep_fraction <= 1.0 or margin < 0:
        raise ValueError("keep_fraction must lie in (0, 1] and margin must be >= 0")
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    f = 0.9 * width
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    pad_h, pad_w = round(margin * height), round(margin * width)
    v, u = torch.meshgrid(
        torch.arange(-pad_h, height + pad_h).float(),
        torch.arange(-pad_w, width + pad_w).float(),
        indexing="ij",
    )
    rays = torch.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, torch.ones_like(u)], -1)  # z = 1
    wall = 2.0 + 0.6 * float(torch.rand((), generator=g))
    tilt = 0.3 * (float(torch.rand((), generator=g)) - 0.5)
    t_wall = wall / (1.0 + tilt * rays[..., 0])  # plane z + tilt * x = wall
    floor = 0.5 + 0.3 * float(torch.rand((), generator=g))  # plane y = floor (image down)
    t_floor = torch.where(rays[..., 1] > 1e-3, floor / rays[..., 1].clamp_min(1e-3), torch.inf)
    c = torch.tensor([0.4 * (float(torch.rand((), generator=g)) - 0.5), 0.1, 0.7 * wall])
    r = 0.25 + 0.1 * float(torch.rand((), generator=g))
    b = (rays * c).sum(-1)
    rr = (rays * rays).sum(-1)
    disc = b * b - rr * ((c * c).sum() - r * r)
    t_ball = torch.where(disc > 0, (b - disc.clamp_min(0).sqrt()) / rr, torch.inf)
    wide_depth = torch.minimum(torch.minimum(t_wall, t_floor), t_ball)
    X = rays * wide_depth[..., None]
    crop = (slice(pad_h, pad_h + height), slice(pad_w, pad_w + width))
    phase = torch.rand(3, generator=g) * 6.0
    Xc = X[crop]
    image = 0.5 + 0.2 * torch.sin(9.0 * Xc[..., 0] + phase[0]) * torch.cos(
        7.0 * Xc[..., 1] + phase[1]
    )
    image = image + 0.2 * torch.sin(11.0 * Xc[..., 2] + 5.0 * Xc[..., 0] + phase[2])
    image = image.clamp(0.0, 1.0)
    cam = X.reshape(-1, 3)
    normal = torch.randn(3, generator=g)
    side = (cam - cam.mean(0)) @ normal
    inside = side <= torch.quantile(side, keep_fraction)
    pick = torch.nonzero(inside).squeeze(1)
    pick = pick[torch.randperm(pick.numel(), generator=g)[:num_points]]
    pts_cam = cam[pick] + noise * torch.randn(pick.numel(), 3, generator=g)
    T = random_transform(max_angle_deg, 0.5, generator=g)  # camera -> cloud frame
    points = pts_cam @ T[:3, :3].T + T[:3, 3]
    return {
        "image": image,
        "depth": wide_depth[crop].contiguous(),
        "intrinsics": K,
        "points": points,
        "transform": torch.linalg.inv(T),
    }
