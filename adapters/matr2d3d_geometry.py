"""2D3D-MATR's coarse geometry: superpixel grids and patches, depth, node masks, correspondences.

The pieces of 2D3D-MATR's data pipeline and matcher that the ``matr2d3d`` adapter and the
reference host share: the multi-level superpixel grids and the pixels of each patch, the
superpixel layout of an image, depth maps in metres, which points fall in which superpoint
node, the coarse ground-truth correspondence matrix, and the mutual top-k selection of
correspondences.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, Optional

import torch
from torch import Tensor

from diffreg_plugin._checks import check_int, check_int_pair, check_tensor

__all__ = [
    "MATR_GRID",
    "MATR_NUM_LEVELS",
    "SuperpixelLayout",
    "depth_to_metres",
    "mutual_topk_mask",
    "node_correspondence_matrix",
    "patch_pixel_indices",
    "point_node_masks",
    "select_correspondences",
    "superpixel_depth",
    "superpixel_grids",
    "superpixel_layout",
]

MATR_GRID = (24, 32)
MATR_NUM_LEVELS = 3


# ----- superpixels --------------------------------------------------------------------------------
def superpixel_grids(grid: Sequence[int], num_levels: int) -> tuple[tuple[int, int], ...]:
    """The (h, w) of every pyramid level: the finest ``grid`` halved per level (2D3D-MATR).

    Raises:
        ValueError: a level would be empty, or the arguments are not positive ints.
    """
    h, w = check_int_pair("grid", grid)
    levels = check_int("num_levels", num_levels, 1)
    out = []
    for _ in range(levels):
        if h < 1 or w < 1:
            raise ValueError(f"grid: {tuple(grid)} cannot be halved {levels - 1} times")
        out.append((h, w))
        h, w = h // 2, w // 2
    return tuple(out)


def patch_pixel_indices(
    image_size: Sequence[int],
    grid: Sequence[int],
    stride: int = 2,
    device: Optional[torch.device] = None,
) -> Tensor:
    """Pixel indices of each superpixel, as 2D3D-MATR's ``patchify`` samples them.

    The image (H, W) is cut into ``grid`` = (h, w) blocks of (H / h, W / w) pixels; a block keeps
    every ``stride``-th row and column of its pixels.

    Args:
        image_size: (H, W); H divisible by h and W by w.
        grid: (h, w).
        stride: sampling step inside a block, >= 1 (2D3D-MATR: 2).
        device: of the result.

    Returns:
        (h * w, K) int64 indices into the row-major H * W pixels; superpixel ``r * w + c`` is
        block row r, column c (the order of the host's flattened feature maps).
    """
    H, W = check_int_pair("image_size", image_size)
    h, w = check_int_pair("grid", grid)
    stride = check_int("stride", stride, 1)
    if H % h or W % w:
        raise ValueError(
            f"image_size: ({H}, {W}) must be divisible by the superpixel grid ({h}, {w})"
        )
    idx = torch.arange(H * W, device=device).view(h, H // h, w, W // w).permute(0, 2, 1, 3)
    if stride > 1:
        idx = idx[..., ::stride, ::stride]
    return idx.reshape(h * w, -1)


class SuperpixelLayout(NamedTuple):
    """Where a host's superpixels lie (see :func:`superpixel_layout`).

    grids: (h, w) per level. indices: per level, (h*w, K_l) pixel indices (row-major H*W).
    offsets: index of the first superpixel of every level. centres: (L, 2) pixel centres
    (x, y). levels: (L,) int64 level of each superpixel. image_size: (H, W).
    """

    grids: tuple[tuple[int, int], ...]
    indices: tuple[Tensor, ...]
    offsets: tuple[int, ...]
    centres: Tensor
    levels: Tensor
    image_size: tuple[int, int]

    @property
    def num_superpixels(self) -> int:
        return int(self.levels.shape[0])


def superpixel_layout(
    image_size: Sequence[int],
    grid: Sequence[int] = MATR_GRID,
    num_levels: int = MATR_NUM_LEVELS,
    stride: int = 2,
    device: Optional[torch.device] = None,
    dtype: torch.dtype = torch.float32,
) -> SuperpixelLayout:
    """The superpixels of a 2D3D-MATR-style pyramid: pixel samples, centres and levels.

    The centre of a superpixel is the mean pixel ``(x, y)`` of its samples, in the pixel frame of
    the intrinsics (pixel (row v, column u) has coordinates x = u, y = v).

    Args:
        image_size: (H, W).
        grid: the finest grid (h, w); level i has (h // 2**i, w // 2**i) cells.
        num_levels: pyramid levels.
        stride: the sampling step inside a block.
        device, dtype: of the index and centre tensors.
    """
    H, W = check_int_pair("image_size", image_size)
    grids = superpixel_grids(grid, num_levels)
    indices, offsets, centres, levels = [], [], [], []
    total = 0
    for level, hw in enumerate(grids):
        idx = patch_pixel_indices((H, W), hw, stride, device)
        uv = torch.stack([idx % W, torch.div(idx, W, rounding_mode="floor")], dim=-1)
        indices.append(idx)
        offsets.append(total)
        centres.append(uv.to(dtype).mean(1))
        levels.append(torch.full((idx.shape[0],), level, dtype=torch.int64, device=device))
        total += idx.shape[0]
    return SuperpixelLayout(
        tuple(grids), tuple(indices), tuple(offsets), torch.cat(centres), torch.cat(levels),
        (H, W),
    )  # fmt: skip


def depth_to_metres(depth: Tensor, scale: float = 1000.0, limit: Optional[float] = 6.0) -> Tensor:
    """Sensor depth to metres as 2D3D-MATR's ``back_project``: ``depth / scale``, 0 past ``limit``.

    Args:
        depth: (H, W) or (1, H, W) depth in sensor units (0 = no measurement).
        scale: sensor units per metre (7-Scenes / RGB-D Scenes: 1000).
        limit: metres; farther pixels count as invalid. None = no limit.

    Returns:
        (H, W) metres, 0 where invalid.
    """
    if not isinstance(depth, Tensor):
        raise TypeError(f"depth: expected a (H, W) tensor, got {type(depth).__name__}")
    if depth.dim() == 3 and depth.shape[0] == 1:
        depth = depth[0]
    check_tensor("depth", depth, (None, None), floating=True)
    z = depth / float(scale)
    z = torch.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0.0)
    if limit is not None:
        z = z.masked_fill(z > float(limit), 0.0)
    return z


def superpixel_depth(
    depth_m: Tensor, layout: SuperpixelLayout, valid: Optional[Tensor] = None
) -> tuple[Tensor, Tensor]:
    """Mean valid depth and validity of every superpixel.

    Args:
        depth_m: (H, W) or (H * W,) depth in metres, 0 = invalid.
        layout: the superpixels (:func:`superpixel_layout`).
        valid: (H * W,) or (H, W) bool pixel validity; default ``depth_m > 0``.

    Returns:
        depth (L,) in metres (0 where no sample is valid) and mask (L,) bool: True where some
        sample pixel is valid (2D3D-MATR's ``img_node_masks``).
    """
    H, W = layout.image_size
    flat = depth_m.reshape(-1)
    if flat.numel() != H * W:
        raise ValueError(f"depth_m: expected {H} x {W} pixels, got shape {tuple(depth_m.shape)}")
    ok = (flat > 0) if valid is None else valid.reshape(-1).to(torch.bool)
    if ok.numel() != H * W:
        raise ValueError(f"valid: expected {H} x {W} pixels, got shape {tuple(valid.shape)}")
    depths, masks = [], []
    for idx in layout.indices:
        idx = idx.to(flat.device)
        v = ok[idx]
        count = v.sum(1)
        depths.append((flat[idx] * v).sum(1) / count.clamp_min(1).to(flat.dtype))
        masks.append(count > 0)
    return torch.cat(depths), torch.cat(masks)


# ----- superpoints -------------------------------------------------------------------------------
def point_node_masks(
    points: Tensor, nodes: Tensor, min_node_size: int = 5, chunk: int = 4096
) -> Tensor:
    """2D3D-MATR's ``pcd_node_masks``: superpoints with more than ``min_node_size`` points.

    Every fine point belongs to its nearest superpoint (vision3d's ``point_to_node_partition``).

    Args:
        points: (N, 3) fine points. nodes: (Nc, 3) superpoints.
        min_node_size: a superpoint is valid when strictly more points belong to it.
        chunk: points per distance block (bounds the memory to chunk x Nc).

    Returns:
        (Nc,) bool.
    """
    check_tensor("points", points, (None, 3), floating=True)
    check_tensor("nodes", nodes, (None, 3), floating=True)
    Nc = nodes.shape[0]
    if Nc == 0 or points.shape[0] == 0:
        return torch.zeros(Nc, dtype=torch.bool, device=nodes.device)
    with torch.no_grad():
        p, c = points.detach(), nodes.detach().to(points.dtype)
        owner = torch.cat(
            [torch.cdist(p[i : i + chunk], c).argmin(1) for i in range(0, len(p), chunk)]
        )
        sizes = torch.bincount(owner, minlength=Nc)
    return sizes > int(min_node_size)


def node_correspondence_matrix(
    pcd_indices: Tensor,
    img_indices: Tensor,
    num_pcd: int,
    num_img: int,
    overlaps: Optional[Tensor] = None,
    min_overlap: Optional[float] = None,
    device: Optional[torch.device] = None,
) -> Tensor:
    """Dense (Nc, L) ground truth from 2D3D-MATR's node correspondence lists.

    Args:
        pcd_indices: (C,) ``gt_pcd_node_corr_indices``, in [0, num_pcd).
        img_indices: (C,) ``gt_img_node_corr_indices``, in [0, num_img).
        num_pcd, num_img: Nc and L.
        overlaps: (C,) ``gt_node_corr_min_overlaps``; with ``min_overlap`` only pairs whose
            overlap is strictly above it count (2D3D-MATR's coarse loss: 0.3).
        min_overlap: the overlap threshold; None = every listed pair.
        device: of the result (default: that of ``pcd_indices``).

    Returns:
        (Nc, L) bool, rows = superpoints, columns = superpixels.

    Raises:
        ValueError / TypeError: wrong shapes, dtypes or indices out of range, naming the key.
    """
    names = ("gt_pcd_node_corr_indices", "gt_img_node_corr_indices")
    for name, idx in zip(names, (pcd_indices, img_indices)):
        if not isinstance(idx, Tensor):
            raise TypeError(
                f"output_dict[{name!r}]: expected a (C,) tensor, got {type(idx).__name__}"
            )
        if idx.dim() != 1:
            raise ValueError(f"output_dict[{name!r}]: expected shape (C,), got {tuple(idx.shape)}")
        if idx.dtype == torch.bool or idx.is_floating_point() or idx.is_complex():
            raise ValueError(f"output_dict[{name!r}]: expected an integer tensor, got {idx.dtype}")
    if pcd_indices.shape != img_indices.shape:
        raise ValueError(
            f"output_dict[{names[0]!r}] and [{names[1]!r}]: lengths differ "
            f"({pcd_indices.shape[0]} vs {img_indices.shape[0]})"
        )
    device = pcd_indices.device if device is None else device
    target = torch.zeros(num_pcd, num_img, dtype=torch.bool, device=device)
    if pcd_indices.numel() == 0:
        return target
    rows, cols = pcd_indices.to(device).long(), img_indices.to(device).long()
    for name, idx, size in zip(names, (rows, cols), (num_pcd, num_img)):
        if int(idx.min()) < 0 or int(idx.max()) >= size:
            raise ValueError(
                f"output_dict[{name!r}]: indices must lie in [0, {size}), got "
                f"[{int(idx.min())}, {int(idx.max())}]"
            )
    if overlaps is not None and min_overlap is not None:
        check_tensor("output_dict['gt_node_corr_min_overlaps']", overlaps, (rows.shape[0],))
        keep = overlaps.to(device) > float(min_overlap)
        rows, cols = rows[keep], cols[keep]
    target[rows, cols] = True
    return target


# ----- selection ----------------------------------------------------------------------------------
def mutual_topk_mask(
    scores: Tensor,
    k: int,
    mutual: bool = True,
    row_mask: Optional[Tensor] = None,
    col_mask: Optional[Tensor] = None,
) -> Tensor:
    """vision3d's mutual top-k selection on a score matrix where larger is better.

    An entry is selected when it is among the ``k`` best of its row and (``mutual``) / or (not
    ``mutual``) among the ``k`` best of its column; only valid rows and columns compete (the host
    drops masked superpoints before its selection).

    Args:
        scores: (M, N). k: >= 1 (clamped to the valid counts). mutual: and / or of the two sides.
        row_mask: (M,) bool; col_mask: (N,) bool; None = all valid.

    Returns:
        (M, N) bool.
    """
    M, N = scores.shape
    device = scores.device
    rows = torch.ones(M, dtype=torch.bool, device=device) if row_mask is None else row_mask
    cols = torch.ones(N, dtype=torch.bool, device=device) if col_mask is None else col_mask
    valid = rows[:, None] & cols[None, :]
    n_rows, n_cols = int(rows.sum()), int(cols.sum())
    if n_rows == 0 or n_cols == 0:
        return torch.zeros(M, N, dtype=torch.bool, device=device)
    s = scores.masked_fill(~valid, float("-inf"))
    best_in_row = torch.zeros(M, N, dtype=torch.bool, device=device)
    best_in_row.scatter_(1, s.topk(min(k, n_cols), dim=1).indices, True)
    best_in_col = torch.zeros(M, N, dtype=torch.bool, device=device)
    best_in_col.scatter_(0, s.topk(min(k, n_rows), dim=0).indices, True)
    chosen = (best_in_row & best_in_col) if mutual else (best_in_row | best_in_col)
    return chosen & valid


def select_correspondences(
    scores: Tensor,
    k: int,
    mutual: bool = True,
    num_correspondences: Optional[int] = None,
    threshold: Optional[float] = None,
    row_mask: Optional[Tensor] = None,
    col_mask: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """The host's coarse selection applied to a score matrix where larger is better.

    Mutual top-k (:func:`mutual_topk_mask`), then, with a ``threshold``, the pairs scoring above
    it, or the ``num_correspondences`` best candidates when fewer pass (vision3d's fallback).

    Args:
        scores: (M, N) e.g. the head's refined matrix (rows = superpoints).
        k, mutual, row_mask, col_mask: see :func:`mutual_topk_mask`.
        num_correspondences: the fallback count (required with a threshold).
        threshold: keep scores strictly above it; None = keep every mutual top-k pair.

    Returns:
        rows (K,), cols (K,) int64 and their scores (K,). Without the fallback, pairs are sorted
        by column then row (the host's order: image index first); the fallback sorts by score.
    """
    chosen = mutual_topk_mask(scores, k, mutual, row_mask, col_mask)
    cols, rows = torch.nonzero(chosen.T, as_tuple=True)
    values = scores[rows, cols]
    if threshold is not None:
        if num_correspondences is None:
            raise ValueError("num_correspondences: required with a threshold (the fallback count)")
        wanted = min(int(num_correspondences), values.numel())
        keep = values > threshold
        if int(keep.sum()) < wanted:
            values, top = values.topk(wanted)
            rows, cols = rows[top], cols[top]
        else:
            rows, cols, values = rows[keep], cols[keep], values[keep]
    return rows, cols, values


# ----- the adapter -------------------------------------------------------------------------------
