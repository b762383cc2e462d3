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
import numbers
from collections.abc import Mapping, MutableMapping, Sequence
from typing import Any, NamedTuple, Optional, Union

import torch
from diffreg_plugin.adapters.matr2d3d_geometry import (
    MATR_GRID,
    MATR_NUM_LEVELS,
    SuperpixelLayout,
    depth_to_metres,
    node_correspondence_matrix,
    point_node_masks,
    select_correspondences,
    superpixel_depth,
    superpixel_grids,
    superpixel_layout,
)
from torch import Tensor, nn

from diffreg_plugin._checks import (
    check_int,
    check_int_pair,
    check_positive,
    check_real,
    check_tensor,
)
from diffreg_plugin.adapter import (
    Adapter,
    HostCheckError,
    TapData,
    bind_arguments,
    resolve_submodule,
)
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.registry import ADAPTERS
from diffreg_plugin.sampling import SampleOutput

__all__ = ["MATR_COARSE_MATCHING_PARAMS", "Matr2D3DAdapter"]

#: The parameters of vision3d's ``SuperPointMatchingMutualTopk.forward``, in order (2D3D-MATR
#: passes the image side as ``src`` and the point cloud as ``tgt``).
MATR_COARSE_MATCHING_PARAMS = ("src_feats", "tgt_feats", "src_masks", "tgt_masks")
#: The finest superpixel grid and the number of pyramid levels (fixed in 2D3D-MATR).
_SCORES = ("distance", "probability")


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
            min_overlap = check_real("min_overlap", min_overlap)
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
        self.grid = None if grid is None else check_int_pair("grid", grid)
        self.num_levels = None if num_levels is None else check_int("num_levels", num_levels, 1)
        if self.grid is not None:
            superpixel_grids(self.grid, self.num_levels or MATR_NUM_LEVELS)  # fail early
        self.patch_stride = check_int("patch_stride", patch_stride, 1)
        self.min_node_size = (
            None if min_node_size is None else check_int("min_node_size", min_node_size, 0)
        )
        self.depth_key = depth_key
        self.depth_scale = check_positive("depth_scale", depth_scale)
        self.depth_limit = (
            None if depth_limit is None else check_positive("depth_limit", depth_limit)
        )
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
