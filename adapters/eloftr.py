"""Adapter for Efficient LoFTR / LoFTR (zju3dv) coarse matching.

The host's ``coarse_matching`` module is called as
``coarse_matching(feat_c0, feat_c1, data, mask_c0=..., mask_c1=...)``; it returns None and writes
into the batch dict ``data``: ``conf_matrix`` (B, L0, L1), then, through its own
``get_coarse_match(conf_matrix, data)``, the coarse matches ``b_ids``, ``i_ids``, ``j_ids``,
``m_bids``, ``mkpts0_c``, ``mkpts1_c`` and ``mconf`` that the fine stage reads. The host's loss
module (``LoFTRLoss.forward(data)``) writes ``data['loss']`` and ``data['loss_scalars']`` and
returns None.

Example (inside ELoFTR's Lightning module, after building ``self.matcher`` and ``self.loss``)::

    head = drp.create_denoiser("generic", feat_dim=256, d_model=128, n_layers=4)
    drp.wrap(self.matcher, "eloftr", head, loss_module=self.loss, num_steps=4)
    # build the optimizer afterwards: it must see self.matcher.diffreg_head

What the adapter reads at the tap (it runs after the host's coarse matching wrote its outputs):

- ``feats0`` / ``feats1``: ``feat_c0`` / ``feat_c1`` (B, L, C), not detached, so the diffusion
  loss trains the host's backbone and coarse transformer too.
- ``mask0`` / ``mask1``: ``mask_c0`` / ``mask_c1`` as bool (None = all valid).
- ``pos0`` / ``pos1``: the coarse cells in pixels of the input image, exactly where the host puts
  its coarse keypoints: cell ``i`` of a grid ``(h, w)`` sits at ``stride * (i % w, i // w)``
  (no half-cell offset: ``get_coarse_match`` uses none), times ``data['scale0' / 'scale1']``
  (B, 2) when present (images resized by the data loader). The stride is the adapter's
  ``stride`` option, else ``data['stride_c']``, else ``data['hw0_i'][0] / data['hw0_c'][0]``
  (the host's own formula), else 8. With ``normalize_positions=True`` (default) the pixels are
  divided by the longest side of each image in that frame (``stride * max(w * sx, h * sy)``), so
  positions lie in [0, 1) whatever the resolution; ``extras['pixel_scale0' / 'pixel_scale1']``
  (B,) multiply them back to pixels.
- ``prior``: the host's ``data['conf_matrix']``, detached. The "optimized" ELoFTR config
  (``skip_softmax=True``, threshold 25) keeps raw similarity logits there; a matrix that is not
  in [0, 1] (or any matrix with ``prior="logits"``) is normalised with a masked dual-softmax at
  temperature 1 (the host already divided by its own temperature).
- ``extras``: ``hw0_c``, ``hw1_c`` (ints), ``stride`` (float) and the pixel scales, so an image
  head can rebuild the coarse grids.
- ground truth: ``data['conf_matrix_gt']`` (B, L0, L1), written by ``spvs_coarse`` before the
  matcher runs; missing or None means no diffusion loss for that batch. (A step without a loss
  gives the head no gradient: with ``find_unused_parameters=False`` keep the ground truth in
  every training batch, as ELoFTR's trainer does.)

Training adds ``loss_weight * diffusion loss`` to ``data['loss']`` when the loss module runs and
records ``data['loss_scalars']['loss_diffreg']`` (detached, on the CPU like the host's scalars);
``loss_scalars['loss']`` is updated to the new total. The host's coarse outputs are untouched.

Evaluation, ``eval_mode="replace"``: ``data['conf_matrix']`` becomes the refined matrix and the
coarse matches are re-derived with the module's own ``get_coarse_match``, so the fine stage uses
the refined matches. Threshold: the host's ``thr`` when the host's matrix is a probability (the
head's matrix is one too: Sinkhorn or softmax, in [0, 1]); when the host keeps raw logits its
``thr`` (e.g. 25) means nothing for a probability, so 0.2 (the dual-softmax threshold of the
standard configs) is used. ``threshold=<float>`` overrides both; the host's ``thr`` is set only
for the duration of the call and restored. In validation the host's loss then also reads the
refined matrix. ``eval_mode="shadow"``: the host's values stay, the refined matrix is stored as
``data['conf_matrix_diffreg']``.

Reliability (what the tap checks; it runs after the host's ``coarse_matching``, so an input the
host itself rejects or crashes on, e.g. a colour image in ELoFTR's backbone, fails there first):
``feat_c0``/``feat_c1`` not (B, L, C), or ``feat_c1`` with another B or C than ``feat_c0``;
features with NaN / Inf (the message points at the images); ``data['hw0_c'/'hw1_c']`` missing or
with ``h * w`` different from L; masks that are neither (B, L) nor a (B, h, w) coarse mask with
L cells (e.g. a mask at the image resolution); ``data['conf_matrix']`` missing or not
(B, L0, L1); a NaN in the host's probability matrix; ``data['scale0'/'scale1']`` not (B, 2) or
(B,); a ground truth that is not (B, L0, L1): each raises a ValueError (TypeError for a wrong
type) naming the argument or key and the expected shape. Masks may be bool or 0/1. Documented
outcomes: any grid size works with the ``image2d`` head (also grids smaller than its aggregation
size, e.g. 1 x 1 or 3 x 5 cells); an item whose mask is all False, a constant image or a grid with
no cell inside the host's ``border_rm`` gives no matches and no NaN; an empty grid (L = 0) gives an
empty condition. A float64 host with a float32 head is not supported (cast one of them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, MutableMapping
from typing import Any, NamedTuple, Optional, Sequence

import torch
from torch import Tensor, nn

from diffreg_plugin.adapter import Adapter, HostCheckError, TapData, bind_arguments, host_condition
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.projections import dual_softmax
from diffreg_plugin.registry import ADAPTERS

__all__ = [
    "COARSE_MATCHING_PARAMS",
    "LOGIT_FALLBACK_THRESHOLD",
    "CoarseContext",
    "ELoFTRAdapter",
    "coarse_grid_positions",
    "normalise_prior",
]

COARSE_MATCHING_PARAMS = ("feat_c0", "feat_c1", "data", "mask_c0", "mask_c1")
LOGIT_FALLBACK_THRESHOLD = 0.2
"""Threshold on the refined matrix when the host's ``thr`` is meant for raw logits."""

_PRIOR_KINDS = ("auto", "probability", "logits")


class CoarseContext(NamedTuple):
    """What ``write_back`` needs from ``extract``.

    data: the host's batch dict (ELoFTR's ``data``, kornia's private ``_data``).
    logits_prior: whether the host's ``conf_matrix`` held raw logits (then its ``thr`` is in
        logit units).
    """

    data: MutableMapping
    logits_prior: bool


# ----- helpers shared with the kornia adapter -------------------------------------------------
def coarse_grid_positions(
    hw_c: Sequence[int],
    stride: float,
    batch: int,
    *,
    scale: Optional[Tensor] = None,
    normalize: bool = True,
    device: Optional[torch.device] = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[Tensor, Tensor]:
    """Positions of the cells of a flattened coarse grid, in the host's pixel convention.

    Cell ``i`` of a ``(h, w)`` grid sits at pixel ``stride * (i % w, i // w)``, times ``scale``
    per axis, as in LoFTR's ``get_coarse_match`` (no half-cell offset).

    Args:
        hw_c: the grid size ``(h, w)``.
        stride: pixels per coarse cell (> 0).
        batch: B.
        scale: per-item image scale, (B, 2) as (x, y), (B, 1) or (B,); None = 1.
        normalize: divide by the longest image side in the same pixel frame,
            ``stride * max(w * sx, h * sy)``, so positions lie in [0, 1).
        device, dtype: of the result.

    Returns:
        pos: (B, h * w, 2) as (x, y).
        pixel_scale: (B,), ``pos * pixel_scale[:, None, None]`` gives pixels (ones when
            ``normalize`` is False).
    """
    h, w = int(hw_c[0]), int(hw_c[1])
    if h < 0 or w < 0:
        raise ValueError(f"hw_c: expected a non-negative grid size (h, w), got {tuple(hw_c)}")
    if not (isinstance(stride, (int, float)) and math.isfinite(stride) and stride > 0):
        raise ValueError(f"stride: expected a finite number > 0, got {stride!r}")
    index = torch.arange(h * w, device=device)
    cells = torch.stack([index % max(w, 1), index // max(w, 1)], dim=-1).to(dtype)  # (L, 2)
    pix = (cells * stride).expand(batch, h * w, 2)
    if scale is not None:
        xy = _scale_xy(scale, batch).to(device=pix.device, dtype=dtype)  # (B, 2)
        pix = pix * xy[:, None, :]
    else:
        xy = torch.ones(batch, 2, device=pix.device, dtype=dtype)
    if not normalize:
        return pix.contiguous(), torch.ones(batch, device=pix.device, dtype=dtype)
    extent = torch.stack([w * xy[:, 0], h * xy[:, 1]], dim=-1).amax(-1) * stride  # (B,)
    extent = extent.clamp_min(torch.finfo(dtype).tiny)  # an empty grid: no division by 0
    return pix / extent[:, None, None], extent


def _scale_xy(scale: Tensor, batch: int) -> Tensor:
    if not isinstance(scale, Tensor):
        scale = torch.as_tensor(scale)
    scale = scale.reshape(batch, -1) if scale.numel() else scale.reshape(batch, 0)
    if scale.shape[1] == 1:
        scale = scale.expand(batch, 2)
    if scale.shape[1] != 2:
        raise ValueError(
            f"data['scale0'/'scale1']: expected (B, 2) or (B,) with B={batch}, got "
            f"{tuple(scale.shape)}"
        )
    return scale


def normalise_prior(
    conf: Tensor, mask0: Tensor, mask1: Tensor, kind: str = "auto"
) -> tuple[Tensor, bool]:
    """The host's coarse matrix as a probability matrix for ``cond.prior``.

    Args:
        conf: the host's ``conf_matrix``, (B, L0, L1) (detached by the caller or not).
        mask0, mask1: (B, L0), (B, L1) bool.
        kind: "auto" (logits when any valid entry lies outside [0, 1]), "probability" or
            "logits".

    Returns:
        (prior (B, L0, L1) detached, 0 at invalid entries; whether ``conf`` held logits).
    """
    if kind not in _PRIOR_KINDS:
        raise ValueError(f"prior: expected one of {_PRIOR_KINDS}, got {kind!r}")
    conf = conf.detach()
    valid = mask0[:, :, None] & mask1[:, None, :]
    if kind == "auto":
        inside = conf.masked_fill(~valid, 0.0)  # invalid entries may hold the host's -1e9
        logits = bool(inside.numel()) and bool((inside.amin() < 0) | (inside.amax() > 1))
    else:
        logits = kind == "logits"
    if not logits:
        return conf.masked_fill(~valid, 0.0), False
    # the host masks with a large negative number; any non-finite value is cleaned first
    clean = torch.nan_to_num(conf.float(), nan=0.0, posinf=0.0, neginf=0.0).masked_fill(~valid, 0)
    return dual_softmax(clean, mask0, mask1, temperature=1.0).to(conf.dtype), True


# ----- the shared logic of LoFTR-family adapters ----------------------------------------------
class _CoarseMatchingAdapter(Adapter):
    """Reads and writes the data dict of a LoFTR-style ``coarse_matching`` call."""

    def __init__(
        self,
        *,
        stride: Optional[float] = None,
        threshold: Optional[float] = None,
        prior: str = "auto",
        normalize_positions: bool = True,
        gt_key: str = "conf_matrix_gt",
        shadow_key: str = "conf_matrix_diffreg",
    ) -> None:
        if stride is not None and not (
            isinstance(stride, (int, float)) and not isinstance(stride, bool) and stride > 0
        ):
            raise ValueError(f"stride: expected a number > 0 or None, got {stride!r}")
        if threshold is not None and (
            isinstance(threshold, bool)
            or not isinstance(threshold, (int, float))
            or not math.isfinite(threshold)
        ):
            raise ValueError(f"threshold: expected a finite number or None, got {threshold!r}")
        if prior not in _PRIOR_KINDS:
            raise ValueError(f"prior: expected one of {_PRIOR_KINDS}, got {prior!r}")
        for arg, key in (("gt_key", gt_key), ("shadow_key", shadow_key)):
            if not isinstance(key, str) or not key:
                raise TypeError(f"{arg}: expected a non-empty str, got {key!r}")
        self.stride = None if stride is None else float(stride)
        self.threshold = None if threshold is None else float(threshold)
        self.prior = prior
        self.normalize_positions = bool(normalize_positions)
        self.gt_key = gt_key
        self.shadow_key = shadow_key

    # ----- checks ------------------------------------------------------------------------------
    def _check_coarse_module(self, module: nn.Module, tap: str) -> None:
        if not callable(getattr(module, "get_coarse_match", None)):
            raise HostCheckError(
                f"{self.name} adapter tap {tap!r}: {type(module).__name__} has no "
                "get_coarse_match(conf_matrix, data) method (needed to re-derive the matches)"
            )
        if self.threshold is not None and not hasattr(module, "thr"):
            raise HostCheckError(
                f"{self.name} adapter: threshold={self.threshold} needs the attribute 'thr' on "
                f"{type(module).__name__} (the threshold its get_coarse_match reads)"
            )

    # ----- reading the call --------------------------------------------------------------------
    #: The condition's fields in ELoFTR's names, with what a NaN there points to.
    HOST_NAMES = {
        "feats0": ("feat_c0", "the host's coarse features: check data['image0'] for NaN / Inf "
                   "pixels, or a diverged host"),
        "feats1": ("feat_c1", "the host's coarse features: check data['image1'] for NaN / Inf "
                   "pixels, or a diverged host"),
        "prior": ("data['conf_matrix']", "the host's coarse matrix, at valid entries"),
    }  # fmt: skip

    def _coarse_condition(
        self, module: nn.Module, args: tuple, kwargs: dict
    ) -> tuple[MatchingCondition, Optional[Tensor], CoarseContext]:
        """(cond, target or None, context) from a ``coarse_matching`` call."""
        a = bind_arguments(module, args, kwargs)
        feat_c0, feat_c1, data = a["feat_c0"], a["feat_c1"], a["data"]
        if not isinstance(data, MutableMapping):
            raise TypeError(
                f"{self.name} adapter: coarse_matching's data must be a dict, got "
                f"{type(data).__name__}"
            )
        for name, feat in (("feat_c0", feat_c0), ("feat_c1", feat_c1)):
            if not isinstance(feat, Tensor) or feat.dim() != 3:
                shape = tuple(feat.shape) if isinstance(feat, Tensor) else type(feat).__name__
                raise ValueError(f"{name}: expected coarse features (B, L, C), got {shape}")
        if feat_c1.shape[0] != feat_c0.shape[0] or feat_c1.shape[2] != feat_c0.shape[2]:
            raise ValueError(
                f"feat_c1: expected (B, L1, C) with B={feat_c0.shape[0]} and C="
                f"{feat_c0.shape[2]} (those of feat_c0), got {tuple(feat_c1.shape)}"
            )
        B, L0, L1 = feat_c0.shape[0], feat_c0.shape[1], feat_c1.shape[1]
        hw0_c = _grid_size(data, "hw0_c", L0)
        hw1_c = _grid_size(data, "hw1_c", L1)
        device, dtype = feat_c0.device, feat_c0.dtype
        mask0 = _coarse_mask(a.get("mask_c0"), "mask_c0", B, L0, device)
        mask1 = _coarse_mask(a.get("mask_c1"), "mask_c1", B, L1, device)
        if "conf_matrix" not in data:
            raise ValueError(
                f"{self.name} adapter: {type(module).__name__} did not write data['conf_matrix']"
            )
        conf = data["conf_matrix"]
        if not isinstance(conf, Tensor) or tuple(conf.shape) != (B, L0, L1):
            shape = tuple(conf.shape) if isinstance(conf, Tensor) else type(conf).__name__
            raise ValueError(
                f"data['conf_matrix']: expected shape (B, L0, L1) = {(B, L0, L1)}, got {shape}"
            )
        prior, logits = normalise_prior(conf, mask0, mask1, self.prior)
        stride = self._stride(data, hw0_c)
        pos_dtype = dtype if dtype.is_floating_point else torch.float32
        pos0, pix0 = coarse_grid_positions(
            hw0_c, stride, B, scale=data.get("scale0"), normalize=self.normalize_positions,
            device=device, dtype=pos_dtype,
        )  # fmt: skip
        pos1, pix1 = coarse_grid_positions(
            hw1_c, stride, B, scale=data.get("scale1"), normalize=self.normalize_positions,
            device=device, dtype=pos_dtype,
        )  # fmt: skip
        extras = {
            "hw0_c": hw0_c, "hw1_c": hw1_c, "stride": stride,
            "pixel_scale0": pix0, "pixel_scale1": pix1,
        }  # fmt: skip
        cond = host_condition(
            self.HOST_NAMES, feat_c0, feat_c1, mask0, mask1, pos0=pos0, pos1=pos1, prior=prior,
            extras=extras,
        )  # fmt: skip
        target = self._target(data.get(self.gt_key), B, L0, L1)
        return cond, target, CoarseContext(data, logits)

    def _stride(self, data: Mapping, hw0_c: tuple[int, int]) -> float:
        if self.stride is not None:
            return self.stride
        if "stride_c" in data:
            return float(data["stride_c"])
        if "hw0_i" in data and hw0_c[0] > 0:
            return float(data["hw0_i"][0]) / float(hw0_c[0])  # the host's own formula
        return 8.0

    def _target(self, gt: Any, B: int, L0: int, L1: int) -> Optional[Tensor]:
        if gt is None:
            return None
        if not isinstance(gt, Tensor) or tuple(gt.shape) != (B, L0, L1):
            shape = tuple(gt.shape) if isinstance(gt, Tensor) else type(gt).__name__
            raise ValueError(
                f"data[{self.gt_key!r}]: expected the ground-truth matrix (B, L0, L1) = "
                f"{(B, L0, L1)}, got {shape}"
            )
        return gt

    # ----- writing back ------------------------------------------------------------------------
    def _threshold_for(self, context: CoarseContext) -> Optional[float]:
        """The threshold to apply to the refined matrix; None = the host's own ``thr``."""
        if self.threshold is not None:
            return self.threshold
        return LOGIT_FALLBACK_THRESHOLD if context.logits_prior else None

    def coarse_matches(
        self, module: nn.Module, matrix: Tensor, data: MutableMapping, context: CoarseContext
    ) -> Any:
        """Run the host's ``get_coarse_match(matrix, data)`` with the adapter's threshold.

        Returns what the host returns (a dict for LoFTR/ELoFTR/kornia; None for hosts that
        write into ``data`` themselves).
        """
        thr = self._threshold_for(context)
        if thr is None or not hasattr(module, "thr"):
            return module.get_coarse_match(matrix, data)
        saved = module.thr
        module.thr = thr  # only for this call
        try:
            return module.get_coarse_match(matrix, data)
        finally:
            module.thr = saved

    def _write_coarse(self, sample, context: CoarseContext, module: nn.Module, mode: str) -> None:
        """Replace ``conf_matrix`` and re-derive the matches, or store the matrix (shadow)."""
        data = context.data
        host = data.get("conf_matrix")
        matrix = sample.matrix
        if isinstance(host, Tensor):
            matrix = matrix.to(host.dtype)
        if mode == "shadow":
            data[self.shadow_key] = matrix
            return None
        data["conf_matrix"] = matrix
        found = self.coarse_matches(module, matrix, data, context)
        if isinstance(found, Mapping):
            data.update(found)


@ADAPTERS.register("eloftr")
class ELoFTRAdapter(_CoarseMatchingAdapter):
    """Efficient LoFTR / LoFTR (zju3dv) adapter: tap ``coarse_matching``, loss in ``data``.

    See the module docstring for what is read and written.

    Args:
        tap: dotted name of the CoarseMatching module (``"matcher.coarse_matching"`` when
            wrapping a Lightning module that holds the matcher).
        stride: pixels per coarse cell; None = from ``data`` (``stride_c``, or
            ``hw0_i / hw0_c``), else 8.
        threshold: threshold of the re-derived matches in eval_mode "replace"; None = the
            host's ``thr`` (0.2 when the host keeps raw logits).
        prior: how to read the host's ``conf_matrix``: "auto", "probability" or "logits".
        normalize_positions: positions in [0, 1) (True) or in pixels (False).
        gt_key: the key of the ground-truth matrix in ``data``.
        shadow_key: where eval_mode "shadow" stores the refined matrix.
    """

    name = "eloftr"

    def __init__(self, tap: str = "coarse_matching", **options: Any) -> None:
        if not isinstance(tap, str) or not tap:
            raise TypeError(f"tap: expected a dotted submodule name, got {tap!r}")
        super().__init__(**options)
        self.taps = (tap,)
        self.expected_params = {tap: COARSE_MATCHING_PARAMS}

    def check_host(self, host: nn.Module) -> None:
        super().check_host(host)
        self._check_coarse_module(host.get_submodule(self.taps[0]), self.taps[0])

    def extract(
        self, module: nn.Module, args: tuple, kwargs: dict, output: Any
    ) -> Optional[TapData]:
        cond, target, context = self._coarse_condition(module, args, kwargs)
        return TapData(cond, target, context)

    def write_back(self, sample, tap, module, args, kwargs, output, mode) -> None:
        self._write_coarse(sample, tap.context, module, mode)
        return None

    def inject_loss(self, loss_output, diffusion_loss, weight, args, kwargs) -> Any:
        """Add the weighted loss to ``data['loss']`` (in-place loss modules) or to the output.

        LoFTRLoss returns None and keeps its result in the dict it received; a loss module
        that returns a tensor or a dict with ``'loss'`` is handled by the base class.
        """
        if loss_output is not None:
            return super().inject_loss(loss_output, diffusion_loss, weight, args, kwargs)
        data = args[0] if args else kwargs.get("data", kwargs.get("batch"))
        if not isinstance(data, MutableMapping) or not isinstance(data.get("loss"), Tensor):
            raise TypeError(
                f"{self.name} adapter: the loss module returned None and its first argument "
                "has no tensor 'loss' (expected LoFTRLoss.forward(data) writing data['loss'])"
            )
        data["loss"] = data["loss"] + weight * diffusion_loss
        scalars = data.get("loss_scalars")
        if isinstance(scalars, MutableMapping):
            scalars[self.loss_key] = diffusion_loss.detach().clone().cpu()
            if "loss" in scalars:  # the logged total follows the loss that is optimised
                scalars["loss"] = data["loss"].detach().clone().cpu()
        return None

    def __repr__(self) -> str:
        return f"ELoFTRAdapter(tap={self.taps[0]!r}, threshold={self.threshold})"


# ----- small readers ---------------------------------------------------------------------------
def _grid_size(data: Mapping, key: str, length: int) -> tuple[int, int]:
    if key not in data:
        raise ValueError(f"data[{key!r}]: missing (the host writes the coarse grid size there)")
    hw = data[key]
    try:
        h, w = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise ValueError(f"data[{key!r}]: expected a grid size (h, w), got {hw!r}") from None
    if h * w != length:
        raise ValueError(
            f"data[{key!r}]: grid {(h, w)} has {h * w} cells but the features have {length}"
        )
    return h, w


def _coarse_mask(mask: Any, name: str, batch: int, length: int, device: torch.device) -> Tensor:
    """A (B, L) bool mask from a host mask (None = all valid; (B, h, w) is flattened)."""
    if mask is None:
        return torch.ones(batch, length, dtype=torch.bool, device=device)
    if not isinstance(mask, Tensor):
        raise TypeError(f"{name}: expected a tensor (B, L) or None, got {type(mask).__name__}")
    if mask.numel() == batch * length and mask.dim() != 2:
        mask = mask.reshape(batch, length)  # a (B, h, w) coarse mask
    if tuple(mask.shape) != (batch, length):
        raise ValueError(
            f"{name}: expected shape (B, L) = {(batch, length)}, got {tuple(mask.shape)}"
        )
    return mask.to(device=device, dtype=torch.bool)
