"""Adapter for 2D3D-MATR (minhaolee/2D3DMATR) and hosts with its interface.

2D3D-MATR registers an image with a point cloud. Its ``MATR2D3D.forward(data_dict)`` takes one
unbatched sample (``data_dict['batch_size'] == 1``) and returns a new ``output_dict``:

- ``data_dict`` (the collate function with batch size 1): ``image`` (1, H, W) grey,
  ``depth`` (1, H, W) in sensor units (back-projected with ``scaling_factor=1000`` and
  ``depth_limit=6.0`` m), ``intrinsics`` (3, 3), ``transform`` (4, 4) point cloud -> camera,
  ``points`` (a list of (N_i, 3) tensors, fine to coarse), ``feats`` (N, 1), and the point-level
  ground truth ``img_corr_pixels`` (K, 2) (h, w) / ``pcd_corr_indices`` (K,).
- ``output_dict``: ``img_feats_c`` (L, C) and ``pcd_feats_c`` (Nc, C), both L2-normalised;
  the image superpixels are the cells of a pyramid of grids (24 x 32, 12 x 16, 6 x 8: L = 1008)
  in that order, each flattened row-major; ``pcd_points_c`` (Nc, 3) = ``data_dict['points'][-1]``;
  ``pcd_points_f``, ``img_masks_f`` (H*W,), ...; the coarse ground truth
  ``gt_img_node_corr_indices`` / ``gt_pcd_node_corr_indices`` (C,) (image index first) with
  ``gt_node_corr_min_overlaps`` (C,) (the loss counts a pair as positive above 0.3).
- There is no coarse score during training (the loss is a circle loss on feature distances).
  Only at evaluation does ``coarse_matching`` (vision3d's ``SuperPointMatchingMutualTopk``) run:
  ``coarse_matching(img_feats_c, pcd_feats_c, img_node_masks, pcd_node_masks) ->
  (img_node_corr_indices, pcd_node_corr_indices, node_corr_scores)``; its forward is
  ``forward(src_feats, tgt_feats, src_masks=None, tgt_masks=None)``: mutual top-``k`` on the
  feature distances ``sqrt(2 - 2 <f_img, f_pcd> + eps)``, then a distance ``threshold`` with a
  fallback to the ``num_correspondences`` best pairs; the scores are distances (lower = better).
  The fine stage reads the returned indices right away inside ``forward`` (patch-to-patch
  matching, then PnP-RANSAC outside the model).
- ``OverallLoss.forward(data_dict, output_dict) -> {'loss', 'c_loss', 'f_loss', 'f_recall'}``;
  the loss module is not a submodule of the model: wrap with ``loss_module=<the instance>``.

The adapter uses three taps, split by :meth:`Matr2D3DAdapter.active`:

- training, at the host itself (tap ``""``, a forward hook on the model, so it sees
  ``data_dict`` and the returned ``output_dict``): the condition is read from the output dict
  (features not detached, so the diffusion loss trains both encoders and the fusion
  transformer), and the ground truth is the dense ``gt_*`` matrix;
- evaluation, at ``pcd_backbone`` (``forward(feats, data_dict)``, called before the coarse
  matcher): the data dict is remembered for the coarse call of the same forward (the coarse
  matcher's arguments carry no positions, intrinsics or depth);
- evaluation, at ``coarse_matching``: the head samples and, in "replace" mode, its matrix is
  turned into the host's output format (see :meth:`Matr2D3DAdapter.write_back`), so the fine
  stage uses the refined correspondences. At the end of the host's forward the remembered data
  dict is dropped and, in "shadow" mode, the refined correspondences are added to the output
  dict under ``img_node_corr_indices_diffreg``, ``pcd_node_corr_indices_diffreg`` and
  ``node_corr_scores_diffreg``.

The condition (batch dimension added: B = 1), rows = point-cloud superpoints (the source),
columns = image superpixels:

- ``feats0`` (1, Nc, C) = ``pcd_feats_c``, ``feats1`` (1, L, C) = ``img_feats_c``;
- ``mask0`` = superpoints with more than ``pcd_min_node_size`` (5) fine points, ``mask1`` =
  superpixels with a valid depth pixel among those the host samples (every second pixel): the
  host's own ``pcd_node_masks`` / ``img_node_masks``, recomputed in training from the output
  dict (the host builds them only locally) and read from the coarse call in evaluation;
- ``pos0`` (1, Nc, 3) = ``pcd_points_c`` (point cloud frame); ``pos1`` (1, L, 2) = the
  superpixel centres in pixels ``(x, y)`` = (column, row), the frame of ``K`` (the mean pixel of
  the host's patch samples);
- ``prior`` (evaluation only) = the host's own coarse correspondences as a 0/1 (1, Nc, L) matrix;
- ``extras``: ``K`` (1, 3, 3) from ``data_dict['intrinsics']``; ``image_size`` (H, W);
  ``grids1`` (the (h, w) of every level); ``levels1`` (1, L) int64; and, when the data has a
  depth map (``data_dict['depth']``), ``depth1`` (1, L): the mean valid depth in metres of each
  superpixel (0 where none). Note that 2D3D-MATR itself uses the sensor depth only for ground
  truth and masks; a head that reads ``depth1`` at test time uses privileged input unless the
  key holds an estimate (Diff-Reg used Depth Anything): pass ``depth_key=None`` to leave it out,
  or point ``depth_key`` at an estimated depth map in the data dict.
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Mapping, MutableMapping, Sequence
from typing import Any, NamedTuple, Optional, Union

import torch
from torch import Tensor, nn

from diffreg_plugin._checks import check_tensor
from diffreg_plugin.api import MatchingCondition, SampleOutput
from diffreg_plugin.registry import ADAPTERS

from .base import Adapter, HostCheckError, TapData, bind_arguments, resolve_submodule

__all__ = [
    "MATR_COARSE_MATCHING_PARAMS",
    "MATR_GRID",
    "MATR_NUM_LEVELS",
    "Matr2D3DAdapter",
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

#: The parameters of vision3d's ``SuperPointMatchingMutualTopk.forward``, in order (2D3D-MATR
#: passes the image side as ``src`` and the point cloud as ``tgt``).
MATR_COARSE_MATCHING_PARAMS = ("src_feats", "tgt_feats", "src_masks", "tgt_masks")
#: The finest superpixel grid and the number of pyramid levels (fixed in 2D3D-MATR).
MATR_GRID = (24, 32)
MATR_NUM_LEVELS = 3
_SCORES = ("distance", "probability")


# ----- superpixels --------------------------------------------------------------------------------
def superpixel_grids(grid: Sequence[int], num_levels: int) -> tuple[tuple[int, int], ...]:
    """The (h, w) of every pyramid level: the finest ``grid`` halved per level (2D3D-MATR).

    Raises:
        ValueError: a level would be empty, or the arguments are not positive ints.
    """
    h, w = _int_pair("grid", grid)
    levels = _int("num_levels", num_levels, 1)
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
    H, W = _int_pair("image_size", image_size)
    h, w = _int_pair("grid", grid)
    stride = _int("stride", stride, 1)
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
    H, W = _int_pair("image_size", image_size)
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
class _CoarseCall(NamedTuple):
    """What ``write_back`` needs from the coarse call: features (unbatched) and masks."""

    img_feats: Tensor
    pcd_feats: Tensor
    img_masks: Optional[Tensor]
    pcd_masks: Optional[Tensor]


@ADAPTERS.register("matr2d3d")
class Matr2D3DAdapter(Adapter):
    """Attach a denoising head to 2D3D-MATR (see the module docstring).

    Args:
        tap: the coarse matcher's submodule (2D3D-MATR: ``"coarse_matching"``).
        context_tap: a submodule that receives ``data_dict`` before the coarse matcher runs
            (2D3D-MATR: ``"pcd_backbone"``, ``forward(feats, data_dict)``).
        threshold: probability threshold on the refined matrix when the correspondences are
            re-derived. "auto" = 0.2 when the host's matcher thresholds (its ``threshold`` is not
            None: its distance threshold means nothing for a probability), none when it does not;
            a float = always that; None = never. Below it the host's fallback applies (the
            ``num_correspondences`` best mutual pairs).
        min_overlap: pairs of ``gt_*`` whose ``gt_node_corr_min_overlaps`` is above it are true
            matches (2D3D-MATR's positive overlap, 0.3); None = every listed pair.
        scores: what the returned ``node_corr_scores`` hold: "distance" (default: the host's
            feature distance of each chosen pair, lower = better, as the host's own scores) or
            "probability" (the head's matrix entry, higher = better).
        grid, num_levels: the superpixel pyramid; None = the host's ``img_h_c``, ``img_w_c``
            and ``img_num_levels_c`` (read when wrapping and at every training call).
        patch_stride: pixel sampling step inside a superpixel (2D3D-MATR's ``patchify``: 2).
        min_node_size: a superpoint with at most this many fine points is masked; None = the
            host's ``pcd_min_node_size`` (else 5).
        depth_key: the data-dict key of the depth map for ``extras['depth1']``; None = none.
        depth_scale, depth_limit: sensor units per metre and the farthest valid depth (m), as
            the host's ``back_project(depth, intrinsics, depth_limit=6.0)`` (scale 1000).
        intrinsics_key: the data-dict key of the (3, 3) intrinsics.
        shadow_suffix: eval_mode "shadow" adds the refined correspondences to the output dict
            under the host's key names plus this suffix.
        loss_key: the key reporting the (detached) diffusion loss in the loss dict.

    One adapter instance serves one host.
    """

    name = "matr2d3d"

    def __init__(
        self,
        tap: str = "coarse_matching",
        context_tap: str = "pcd_backbone",
        *,
        threshold: Union[str, float, None] = "auto",
        min_overlap: Optional[float] = 0.3,
        scores: str = "distance",
        grid: Optional[Sequence[int]] = None,
        num_levels: Optional[int] = None,
        patch_stride: int = 2,
        min_node_size: Optional[int] = None,
        depth_key: Optional[str] = "depth",
        depth_scale: float = 1000.0,
        depth_limit: Optional[float] = 6.0,
        intrinsics_key: str = "intrinsics",
        shadow_suffix: str = "_diffreg",
        loss_key: str = "loss_diffreg",
    ) -> None:
        for arg, value in (("tap", tap), ("context_tap", context_tap)):
            if not isinstance(value, str) or not value:
                raise TypeError(f"{arg}: expected a non-empty dotted submodule name, got {value!r}")
        if tap == context_tap:
            raise ValueError(f"context_tap: must differ from tap ({tap!r})")
        if threshold != "auto" and threshold is not None:
            if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real):
                raise TypeError(f"threshold: expected 'auto', None or a float, got {threshold!r}")
            threshold = float(threshold)
        if min_overlap is not None:
            min_overlap = _real("min_overlap", min_overlap)
        if scores not in _SCORES:
            raise ValueError(f"scores: expected one of {_SCORES}, got {scores!r}")
        for arg, value in (
            ("intrinsics_key", intrinsics_key), ("shadow_suffix", shadow_suffix),
            ("loss_key", loss_key),
        ):  # fmt: skip
            if not isinstance(value, str) or not value:
                raise TypeError(f"{arg}: expected a non-empty str, got {value!r}")
        if depth_key is not None and (not isinstance(depth_key, str) or not depth_key):
            raise TypeError(f"depth_key: expected None or a non-empty str, got {depth_key!r}")
        if loss_key == "loss":
            raise ValueError("loss_key: must differ from 'loss' (the host's total)")
        self.taps = ("", context_tap, tap)
        self.expected_params = {tap: MATR_COARSE_MATCHING_PARAMS, context_tap: ("data_dict",)}
        self.threshold = threshold
        self.min_overlap = min_overlap
        self.scores = scores
        self.grid = None if grid is None else _int_pair("grid", grid)
        self.num_levels = None if num_levels is None else _int("num_levels", num_levels, 1)
        if self.grid is not None:
            superpixel_grids(self.grid, self.num_levels or MATR_NUM_LEVELS)  # fail early
        self.patch_stride = _int("patch_stride", patch_stride, 1)
        self.min_node_size = (
            None if min_node_size is None else _int("min_node_size", min_node_size, 0)
        )
        self.depth_key = depth_key
        self.depth_scale = _positive("depth_scale", depth_scale)
        self.depth_limit = None if depth_limit is None else _positive("depth_limit", depth_limit)
        self.intrinsics_key = intrinsics_key
        self.shadow_suffix = shadow_suffix
        self.loss_key = loss_key
        # set by check_host: the submodules (to tell the taps apart) and the host's settings
        self._coarse: Optional[nn.Module] = None
        self._context_module: Optional[nn.Module] = None
        self._host_grid: Optional[tuple[tuple[int, int], int]] = None
        self._host_min_node_size = 5
        # transient, one host forward: the data dict seen by the context tap, shadow results
        self._data: Optional[Mapping] = None
        self._shadow: Optional[dict] = None
        self._layout: Optional[tuple[tuple, SuperpixelLayout]] = None

    @property
    def tap(self) -> str:
        return self.taps[2]

    @property
    def context_tap(self) -> str:
        return self.taps[1]

    # ----- checks ------------------------------------------------------------------------------
    def check_host(self, host: nn.Module) -> None:
        """The taps exist with 2D3D-MATR's signatures; the matcher and the grid are readable.

        Raises:
            HostCheckError: naming the tap, the signature found or the missing attribute.
        """
        super().check_host(host)
        try:
            inspect.signature(host.forward).bind(None)
        except TypeError as exc:
            raise HostCheckError(
                f"{self.name} adapter: {type(host).__name__}.forward"
                f"{inspect.signature(host.forward)} cannot be called as forward(data_dict)"
            ) from exc
        except ValueError:  # no signature to inspect
            pass
        coarse = resolve_submodule(host, self.tap, what=f"{self.name} adapter tap")
        where = f"{self.name} adapter tap {self.tap!r} ({type(coarse).__name__})"
        k = getattr(coarse, "k", None)
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            raise HostCheckError(
                f"{where}: has no int attribute k >= 1 (the top-k of SuperPointMatchingMutualTopk)"
            )
        n = getattr(coarse, "num_correspondences", None)
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise HostCheckError(
                f"{where}: has no int attribute num_correspondences >= 1 (the fallback count)"
            )
        self._host_grid = self._grid_of(host)
        size = getattr(host, "pcd_min_node_size", 5)
        if isinstance(size, bool) or not isinstance(size, numbers.Integral):
            raise HostCheckError(f"{self.name} adapter: host.pcd_min_node_size must be an int")
        self._host_min_node_size = int(size)
        self._coarse = coarse
        self._context_module = resolve_submodule(host, self.context_tap, what="context tap")

    def _grid_of(self, host: nn.Module) -> tuple[tuple[int, int], int]:
        if self.grid is not None:
            grid = self.grid
        else:
            h, w = getattr(host, "img_h_c", None), getattr(host, "img_w_c", None)
            if not all(isinstance(v, numbers.Integral) and v >= 1 for v in (h, w)):
                raise HostCheckError(
                    f"{self.name} adapter: {type(host).__name__} has no int img_h_c / img_w_c "
                    "(the finest superpixel grid); pass grid=(h, w) to the adapter"
                )
            grid = (int(h), int(w))
        levels = self.num_levels
        if levels is None:
            levels = getattr(
                host, "img_num_levels_c", None if self.grid is None else MATR_NUM_LEVELS
            )
            if isinstance(levels, bool) or not isinstance(levels, numbers.Integral) or levels < 1:
                raise HostCheckError(
                    f"{self.name} adapter: {type(host).__name__} has no int img_num_levels_c; "
                    "pass num_levels= to the adapter"
                )
        try:
            superpixel_grids(grid, int(levels))
        except ValueError as exc:
            raise HostCheckError(f"{self.name} adapter: {exc}") from exc
        return grid, int(levels)

    def active(self, tap: str, training: bool) -> bool:
        """Training: the host's output dict only. Evaluation: all three taps."""
        return tap == "" or not training

    # ----- the three conversions ---------------------------------------------------------------
    def extract(
        self, module: nn.Module, args: tuple, kwargs: dict, output: Any
    ) -> Optional[TapData]:
        """Condition and ground truth at the host (training), the data dict, or the matcher.

        Returns:
            Training at the host: TapData(cond, target (1, Nc, L) bool or None without
            ``gt_*`` keys, None). Evaluation at the matcher: TapData(cond, None, context).
            Otherwise None (the context tap remembers the data dict; the host's end of forward
            in evaluation stores shadow results and forgets it).

        Raises:
            TypeError / ValueError: a missing or malformed key, naming it.
            RuntimeError: the matcher ran in evaluation without a data dict seen in the same
                forward (called outside the host's forward).
        """
        if self._coarse is None:
            raise RuntimeError(f"{self.name} adapter: check_host(host) was not called (use wrap)")
        if module is self._context_module:
            data = bind_arguments(module, args, kwargs).get("data_dict")
            self._data = data if isinstance(data, Mapping) else None
            return None
        if module is self._coarse:
            return self._extract_coarse(module, args, kwargs, output)
        if not module.training:  # the host's forward ends: evaluation bookkeeping only
            shadow, self._shadow, self._data = self._shadow, None, None
            if shadow is not None and isinstance(output, MutableMapping):
                output.update(shadow)
            return None
        return self._extract_training(module, args, kwargs, output)

    def _extract_training(self, host: nn.Module, args: tuple, kwargs: dict, output: Any) -> TapData:
        data = _first_argument(host, args, kwargs)
        if not isinstance(output, Mapping):
            raise TypeError(
                f"{self.name} adapter: the host must return 2D3D-MATR's output dict, got "
                f"{type(output).__name__}"
            )
        self._host_grid = self._grid_of(host)
        pcd_feats = _unbatched(output, "pcd_feats_c", 2, "output_dict")
        img_feats = _unbatched(output, "img_feats_c", 2, "output_dict")
        if "pcd_points_c" in output:
            pcd_points = _unbatched(output, "pcd_points_c", 2, "output_dict")
        else:
            pcd_points = _coarse_points(data)
        layout = self._layout_for(data, pcd_feats.device)
        min_size = (
            self.min_node_size if self.min_node_size is not None else self._host_min_node_size
        )
        if "pcd_points_f" in output:
            fine = _unbatched(output, "pcd_points_f", 2, "output_dict")
            pcd_mask = point_node_masks(fine, pcd_points, min_size)
        else:
            pcd_mask = None
        img_mask = None
        if "img_masks_f" in output:
            pixels = output["img_masks_f"]
            if isinstance(pixels, Tensor):
                img_mask = torch.cat([pixels.reshape(-1).bool()[i].any(1) for i in layout.indices])
        elif self.depth_key is not None and self.depth_key in data:
            img_mask = self._depth(data, layout)[1]
        cond = self._condition(
            pcd_feats, img_feats, pcd_mask, img_mask, pcd_points, data, layout, None
        )
        gt_img = output.get("gt_img_node_corr_indices")
        gt_pcd = output.get("gt_pcd_node_corr_indices")
        if gt_img is None or gt_pcd is None:
            return TapData(cond, None, None)
        overlaps = output.get("gt_node_corr_min_overlaps")
        _, M, N = cond.shape
        target = node_correspondence_matrix(
            gt_pcd, gt_img, M, N, overlaps, self.min_overlap, device=cond.device
        )
        return TapData(cond, target[None], None)

    def _extract_coarse(
        self, module: nn.Module, args: tuple, kwargs: dict, output: Any
    ) -> Optional[TapData]:
        a = bind_arguments(module, args, kwargs)
        img_feats = _unbatched({"img_feats_c": a["src_feats"]}, "img_feats_c", 2, "coarse_matching")
        pcd_feats = _unbatched({"pcd_feats_c": a["tgt_feats"]}, "pcd_feats_c", 2, "coarse_matching")
        img_masks = _mask_arg(a["src_masks"], img_feats.shape[0], "img_node_masks (src_masks)")
        pcd_masks = _mask_arg(a["tgt_masks"], pcd_feats.shape[0], "pcd_node_masks (tgt_masks)")
        img_idx, pcd_idx, _ = _triplet(output)
        data = self._data
        if data is None:
            raise RuntimeError(
                f"{self.name} adapter: {self.tap!r} ran in evaluation without a data dict: call "
                f"the host's forward(data_dict) (its {self.context_tap!r} passes it), not the "
                "matcher alone"
            )
        Nc, L = pcd_feats.shape[0], img_feats.shape[0]
        if Nc == 0 or L == 0:
            return None  # nothing to refine; the host's (empty) result stays
        pcd_points = _coarse_points(data)
        if pcd_points.shape[0] != Nc:
            raise ValueError(
                f"{self.name} adapter: data_dict['points'][-1] has {pcd_points.shape[0]} points "
                f"but the matcher got {Nc} superpoint features"
            )
        layout = self._layout_for(data, pcd_feats.device)
        prior = torch.zeros(Nc, L, dtype=pcd_feats.dtype, device=pcd_feats.device)
        prior[pcd_idx.long(), img_idx.long()] = 1.0
        cond = self._condition(
            pcd_feats.detach(), img_feats.detach(), pcd_masks, img_masks, pcd_points, data, layout,
            prior,
        )  # fmt: skip
        return TapData(cond, None, _CoarseCall(img_feats, pcd_feats, img_masks, pcd_masks))

    def _condition(
        self,
        pcd_feats: Tensor,
        img_feats: Tensor,
        pcd_mask: Optional[Tensor],
        img_mask: Optional[Tensor],
        pcd_points: Tensor,
        data: Mapping,
        layout: SuperpixelLayout,
        prior: Optional[Tensor],
    ) -> MatchingCondition:
        """The batched (B = 1) condition; see the module docstring."""
        Nc, L = pcd_feats.shape[0], img_feats.shape[0]
        if L != layout.num_superpixels:
            raise ValueError(
                f"{self.name} adapter: img_feats_c has {L} superpixels but the grid "
                f"{layout.grids} of a {layout.image_size} image has {layout.num_superpixels}; "
                "pass grid= / num_levels= to the adapter"
            )
        check_tensor("pcd_points_c", pcd_points, (Nc, 3), floating=True)
        device, dtype = pcd_feats.device, pcd_feats.dtype
        extras: dict[str, Any] = {
            "image_size": layout.image_size,
            "grids1": layout.grids,
            "levels1": layout.levels.to(device)[None],
        }
        if self.intrinsics_key in data:
            K = data[self.intrinsics_key]
            if not isinstance(K, Tensor) or K.shape[-2:] != (3, 3) or K.numel() != 9:
                got = tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__
                raise ValueError(
                    f"data_dict[{self.intrinsics_key!r}]: expected (3, 3) intrinsics, got {got}"
                )
            extras["K"] = K.detach().reshape(1, 3, 3).to(device=device, dtype=dtype)
        if self.depth_key is not None and self.depth_key in data:
            extras["depth1"] = self._depth(data, layout)[0].to(device=device, dtype=dtype)[None]
        return MatchingCondition(
            pcd_feats[None], img_feats[None],
            None if pcd_mask is None else pcd_mask.to(device)[None],
            None if img_mask is None else img_mask.to(device)[None],
            pos0=pcd_points.detach().to(device=device, dtype=dtype)[None],
            pos1=layout.centres.to(device=device, dtype=dtype)[None],
            prior=None if prior is None else prior[None], extras=extras,
        )  # fmt: skip

    def _layout_for(self, data: Any, device: torch.device) -> SuperpixelLayout:
        if not isinstance(data, Mapping):
            raise TypeError(
                f"{self.name} adapter: the host's input must be 2D3D-MATR's data_dict, got "
                f"{type(data).__name__}"
            )
        size = _image_size(data)
        grid, levels = (
            self._host_grid if self._host_grid is not None else (MATR_GRID, MATR_NUM_LEVELS)
        )
        key = (size, grid, levels, self.patch_stride, str(device))
        if self._layout is None or self._layout[0] != key:
            layout = superpixel_layout(size, grid, levels, self.patch_stride, device)
            self._layout = (key, layout)
        return self._layout[1]

    def _depth(self, data: Mapping, layout: SuperpixelLayout) -> tuple[Tensor, Tensor]:
        depth = data[self.depth_key]
        if not isinstance(depth, Tensor) or depth.shape[-2:] != layout.image_size:
            got = tuple(depth.shape) if isinstance(depth, Tensor) else type(depth).__name__
            raise ValueError(
                f"data_dict[{self.depth_key!r}]: expected a (1, H, W) depth map of the image's "
                f"size {layout.image_size}, got {got}"
            )
        z = depth.detach().reshape(layout.image_size).float()
        z = depth_to_metres(z, self.depth_scale, self.depth_limit)
        return superpixel_depth(z, layout)

    def write_back(
        self,
        sample: SampleOutput,
        tap: TapData,
        module: nn.Module,
        args: tuple,
        kwargs: dict,
        output: Any,
        mode: str,
    ) -> Any:
        """The refined matrix in the host's format: ``(img_indices, pcd_indices, scores)``.

        The correspondences are re-derived with the host's own rule and settings, read from the
        matcher at every call: mutual top-``k`` (its ``k`` and ``mutual``) over the valid
        superpoints and superpixels, then :attr:`threshold` with the fallback to its
        ``num_correspondences`` best pairs. Indices are 1-D int64 (the batch dimension is
        removed again).

        Returns:
            "replace": the new output tuple (so the fine stage uses it). "shadow": None; the
            result is added to the host's output dict at the end of its forward.
        """
        call: _CoarseCall = tap.context
        matrix = sample.matrix[0]
        k = int(module.k)
        mutual = bool(getattr(module, "mutual", True))
        if self.threshold == "auto":
            threshold = 0.2 if getattr(module, "threshold", None) is not None else None
        else:
            threshold = self.threshold
        rows, cols, probs = select_correspondences(
            matrix, k, mutual, int(module.num_correspondences), threshold,
            tap.cond.mask0[0], tap.cond.mask1[0],
        )  # fmt: skip
        host_img, host_pcd, host_scores = _triplet(output)
        if self.scores == "distance":
            eps = float(getattr(module, "eps", 1e-8))
            dots = (call.img_feats[cols] * call.pcd_feats[rows]).sum(-1)
            scores = torch.sqrt((2.0 - 2.0 * dots).clamp_min(0.0) + eps)
        else:
            scores = probs
        img_idx = cols.to(device=host_img.device, dtype=host_img.dtype)
        pcd_idx = rows.to(device=host_pcd.device, dtype=host_pcd.dtype)
        scores = scores.to(device=host_scores.device, dtype=host_scores.dtype)
        if mode == "shadow":
            s = self.shadow_suffix
            self._shadow = {
                "img_node_corr_indices" + s: img_idx, "pcd_node_corr_indices" + s: pcd_idx,
                "node_corr_scores" + s: scores,
            }  # fmt: skip
            return None
        new = (img_idx, pcd_idx, scores) + tuple(output[3:])
        return new if isinstance(output, tuple) else type(output)(new)

    def __getstate__(self) -> dict:
        # copies (deepcopy for an EMA model, pickling) start without one forward's leftovers
        state = dict(self.__dict__)
        state.update(_data=None, _shadow=None, _layout=None)
        return state

    def __repr__(self) -> str:
        return (
            f"Matr2D3DAdapter(tap={self.tap!r}, context_tap={self.context_tap!r}, "
            f"threshold={self.threshold!r}, scores={self.scores!r})"
        )


# ----- helpers ------------------------------------------------------------------------------------
def _first_argument(module: nn.Module, args: tuple, kwargs: dict) -> Any:
    """The host forward's first argument (2D3D-MATR: ``data_dict``)."""
    if args:
        return args[0]
    bound = bind_arguments(module, args, kwargs)
    return next(iter(bound.values()), None)


def _unbatched(source: Mapping, key: str, ndim: int, where: str) -> Tensor:
    """``source[key]`` without a leading batch dimension of 1 (2D3D-MATR is unbatched)."""
    if key not in source:
        raise ValueError(f"{where}[{key!r}] is missing (2D3D-MATR's key)")
    x = source[key]
    if not isinstance(x, Tensor):
        raise TypeError(f"{where}[{key!r}]: expected a tensor, got {type(x).__name__}")
    if x.dim() == ndim + 1 and x.shape[0] == 1:
        x = x[0]
    if x.dim() != ndim:
        raise ValueError(
            f"{where}[{key!r}]: expected {ndim} dims (unbatched) or a leading batch of 1, got "
            f"shape {tuple(x.shape)} (the adapter supports batch size 1, as 2D3D-MATR)"
        )
    return x


def _coarse_points(data: Any) -> Tensor:
    points = data.get("points") if isinstance(data, Mapping) else None
    if not isinstance(points, Sequence) or isinstance(points, Tensor) or not points:
        raise ValueError(
            "data_dict['points']: expected the list of point levels (fine to coarse); its last "
            "entry holds the superpoints"
        )
    return _unbatched({"points[-1]": points[-1]}, "points[-1]", 2, "data_dict")


def _image_size(data: Mapping) -> tuple[int, int]:
    image = data.get("image")
    if isinstance(image, Tensor) and image.dim() >= 2:
        return int(image.shape[-2]), int(image.shape[-1])
    if "image_h" in data and "image_w" in data:
        return int(data["image_h"]), int(data["image_w"])
    raise ValueError("data_dict['image'] is missing: the adapter needs the image size (H, W)")


def _mask_arg(mask: Any, length: int, name: str) -> Optional[Tensor]:
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        raise TypeError(f"{name}: expected a ({length},) bool tensor, got {type(mask).__name__}")
    if mask.dim() == 2 and mask.shape[0] == 1:
        mask = mask[0]
    if mask.shape != (length,):
        raise ValueError(f"{name}: expected shape ({length},), got {tuple(mask.shape)}")
    return mask if mask.dtype == torch.bool else mask != 0


def _triplet(output: Any) -> tuple[Tensor, Tensor, Tensor]:
    if (
        not isinstance(output, (tuple, list))
        or len(output) < 3
        or not all(isinstance(x, Tensor) for x in output[:3])
    ):
        raise TypeError(
            "matr2d3d adapter: coarse_matching must return (img_node_corr_indices, "
            f"pcd_node_corr_indices, node_corr_scores), got {type(output).__name__}"
        )
    return output[0], output[1], output[2]


def _int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return int(value)


def _int_pair(name: str, value: Any) -> tuple[int, int]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"{name}: expected two ints (h, w), got {value!r}")
    return _int(name, value[0], 1), _int(name, value[1], 1)


def _real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite float, got {value!r}")
    return float(value)


def _positive(name: str, value: Any) -> float:
    value = _real(name, value)
    if value <= 0:
        raise ValueError(f"{name}: expected a float > 0, got {value}")
    return value
