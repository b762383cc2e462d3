"""Adapter for ``kornia.feature.LoFTR``.

kornia's LoFTR keeps its batch dict private: ``forward(data)`` builds an internal ``_data`` (the
caller's dict is never modified), calls ``coarse_matching(feat_c0, feat_c1, _data, mask_c0=...,
mask_c1=...)``, which writes ``_data['conf_matrix']`` and the coarse matches of its
``get_coarse_match``, and returns only ``keypoints0/1``, ``confidence`` and ``batch_indexes``.
It has no loss module. The adapter therefore uses three taps:

- ``coarse_matching``: reads the condition (as the ``eloftr`` adapter: coarse features not
  detached, bool masks, cell positions ``stride_c * (i % w, i // w)`` normalised to [0, 1), the
  host's matrix as ``prior``, ``extras`` with ``hw0_c``/``hw1_c``) and, at evaluation, writes the
  refined matrix back and re-derives the matches with kornia's own ``get_coarse_match``, so the
  fine stage and the returned keypoints use them;
- ``loftr_coarse`` (runs just before): tells the adapter whether the host is training;
- the host itself (``""``, after its forward): sees the caller's dict, where the ground truth
  lives, and computes the training loss.

Training recipe (random weights offline: ``LoFTR(pretrained=None)``; or load your own)::

    import diffreg_plugin as drp
    from diffreg_plugin.adapters.kornia_loftr import set_train_mode

    matcher = kornia.feature.LoFTR(pretrained=None)
    head = drp.create_denoiser("generic", feat_dim=256, d_model=64, n_layers=4)
    drp.wrap(matcher, "kornia_loftr", head)
    optimizer = torch.optim.AdamW(matcher.parameters(), lr=1e-4)  # after wrap: sees the head

    set_train_mode(matcher)            # see below
    out = matcher(batch)               # image0/1 + depth0/1, K0/1, T_0to1 (or conf_matrix_gt)
    loss = drp.add_diffusion_loss(matcher, my_loss(out, batch))  # + loss_weight * diffusion
    loss.backward(); optimizer.step(); optimizer.zero_grad()
    # without a loss of your own: loss = drp.pop_diffusion_loss(matcher) (unweighted)

    matcher.eval()
    with torch.no_grad():
        out = matcher({"image0": img0, "image1": img1})   # coarse matches refined by the head

Why :func:`set_train_mode`: in training mode kornia's ``CoarseMatching`` pads its matches with
ground-truth matches it reads from the private ``_data`` (``spv_b_ids``, ...), which a caller
cannot fill, and it needs more cells than small images have; ``FineMatching`` raises when no
match is found. ``set_train_mode(matcher)`` is ``matcher.train()`` with those two modules (which
have no parameters) kept in evaluation mode: the backbone, both transformers, the fine
preprocessing and the head train. The adapter follows the host's mode, not theirs.

Ground truth, first found wins (``None`` everywhere = no diffusion loss for that batch):

1. ``gt_fn(data, hw0_c, hw1_c)``, an adapter option: your callable on the caller's dict,
   returning (B, L0, L1) with ``L = h * w`` of the coarse grids, or None;
2. ``data['conf_matrix_gt']`` (``gt_key``) in the caller's dict, (B, L0, L1);
3. kornia's own ``kornia.feature.loftr.utils.supervision.spvs_coarse`` when the dict has
   ``image0``, ``image1``, ``depth0``, ``depth1`` (N, H, W), ``K0``, ``K1`` (N, 3, 3) and
   ``T_0to1`` (N, 4, 4) (``T_1to0`` is its inverse when missing; ``scale0``/``scale1`` and
   full-resolution ``mask0``/``mask1`` are honoured). It runs on a copy: the caller's dict is
   not modified. Image sides must be multiples of 8 (spvs_coarse floors, kornia's backbone rounds
   up).

Evaluation: ``eval_mode="replace"`` refines the coarse matches (threshold: kornia's ``thr``,
0.2 by default; ``threshold=`` overrides it, and the refined matrix of a Sinkhorn/softmax head is
a probability like kornia's dual-softmax). ``eval_mode="shadow"`` leaves kornia's output alone;
the refined matrix is in ``get_state(matcher).last_sample.matrix`` and its coarse matches (from
``get_coarse_match`` on a copy of ``_data``: ``b_ids``, ``mkpts0_c``, ``mkpts1_c``, ``mconf``,
...) in ``get_state(matcher).adapter.last_shadow``.

Reliability: the taps run after kornia's backbone, so what kornia rejects fails inside kornia
first: a colour image (kornia's LoFTR takes (B, 1, H, W)), images of different batch sizes
(kornia's ValueError), coarse masks instead of full-resolution ``mask0``/``mask1`` (B, H, W),
or float64 images with a float32 matcher. What reaches the taps is checked as by the ``eloftr``
adapter (coarse features, grid sizes, masks, the host's matrix, NaN features with a pointer to
the images, a ground truth that is not (B, L0, L1): a ValueError naming the argument or key and
the expected shape). Documented outcomes: sides that are not multiples of 8 work (kornia rounds
the coarse grid up; a given ``conf_matrix_gt`` must use those grids, ``ceil(H / 8) * ceil(W / 8)``
cells; kornia's ``spvs_coarse`` from depth and pose needs multiples of 8 and says so); tiny images
(a single coarse cell, e.g. 5 x 5 pixels) and constant images run without NaN and may give no
matches (empty ``keypoints0/1`` (0, 2)).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Callable, Optional

import torch
from diffreg_plugin.adapters.eloftr import (
    COARSE_MATCHING_PARAMS,
    _coarse_mask,
    _CoarseMatchingAdapter,
    coarse_grid_positions,
)
from torch import Tensor, nn

from diffreg_plugin.adapter import HostCheckError, TapData, bind_arguments, host_condition
from diffreg_plugin.registry import ADAPTERS

__all__ = ["KorniaLoFTRAdapter", "set_train_mode", "supervise_coarse"]

_SPVS_KEYS = ("image0", "image1", "depth0", "depth1", "K0", "K1", "T_0to1")
GroundTruthFn = Callable[[Mapping, tuple, tuple], Optional[Tensor]]


def set_train_mode(matcher: nn.Module, mode: bool = True) -> nn.Module:
    """``matcher.train(mode)``, keeping kornia's ``coarse_matching`` and ``fine_matching`` in eval.

    Their training branches need ground truth in a dict private to ``LoFTR.forward`` (see the
    module docstring); neither has parameters, so nothing that learns is left out.

    Args:
        matcher: a ``kornia.feature.LoFTR`` (wrapped or not).
        mode: True for training; False is ``matcher.eval()``.

    Returns:
        ``matcher``.
    """
    if not isinstance(matcher, nn.Module):
        raise TypeError(f"matcher: expected a kornia LoFTR module, got {type(matcher).__name__}")
    matcher.train(mode)
    if mode:
        for name in ("coarse_matching", "fine_matching"):
            child = getattr(matcher, name, None)
            if not isinstance(child, nn.Module):
                raise ValueError(f"matcher: {type(matcher).__name__} has no submodule {name!r}")
            child.eval()
    return matcher


@torch.no_grad()
def supervise_coarse(data: Mapping, stride_c: int = 8, stride_f: int = 2) -> Optional[Tensor]:
    """kornia's ``spvs_coarse`` on a copy of ``data``: the ground-truth matrix (B, L0, L1).

    Args:
        data: the caller's dict with image0/1 (N, 1, H, W), depth0/1 (N, H, W), K0/1 (N, 3, 3),
            T_0to1 (N, 4, 4) or (N, 3, 4); optional T_1to0, scale0/scale1 (N, 2) and
            full-resolution mask0/mask1 (N, H, W). Not modified.
        stride_c, stride_f: the host's ``config['resolution']``.

    Returns:
        ``conf_matrix_gt`` (B, h0 * w0, h1 * w1), or None when a needed key is missing.
    """
    if not all(key in data for key in _SPVS_KEYS):
        return None
    from kornia.feature.loftr.utils.supervision import spvs_coarse  # kornia only when used

    batch: dict = {key: data[key] for key in _SPVS_KEYS}
    batch["T_1to0"] = data["T_1to0"] if "T_1to0" in data else _invert_rigid(data["T_0to1"])
    for key in ("scale0", "scale1"):
        if key in data:
            batch[key] = data[key]
    if "mask0" in data or "mask1" in data:  # spvs_coarse reads coarse masks, both of them
        for side in (0, 1):
            image = data[f"image{side}"]
            full = data.get(f"mask{side}")
            if full is None:
                full = torch.ones(image.shape[0], *image.shape[2:], device=image.device)
            batch[f"mask{side}"] = full[..., ::stride_c, ::stride_c].bool()
    spvs_coarse(batch, {"LOFTR": {"RESOLUTION": (stride_c, stride_f)}})
    return batch["conf_matrix_gt"]


@ADAPTERS.register("kornia_loftr")
class KorniaLoFTRAdapter(_CoarseMatchingAdapter):
    """``kornia.feature.LoFTR`` adapter; the diffusion loss goes to your loop.

    See the module docstring for the recipe, the ground truth and the write-back.

    Args:
        gt_fn: ``gt_fn(data, hw0_c, hw1_c) -> (B, L0, L1) or None`` on the caller's dict; takes
            precedence over the other sources of ground truth.
        supervise: compute the ground truth with kornia's ``spvs_coarse`` when the caller's
            dict has depth, intrinsics and poses (and no ``gt_key``).
        stride: pixels per coarse cell; None = kornia's ``stride_c`` (8).
        threshold: threshold of the re-derived matches; None = kornia's ``thr``.
        prior: how to read kornia's ``conf_matrix``: "auto", "probability" or "logits".
        normalize_positions: positions in [0, 1) (True) or in pixels (False).
        gt_key: the key of a ready ground-truth matrix in the caller's dict.
        shadow_key: unused by this adapter (kornia's dict is private); kept for symmetry.

    Attributes:
        last_shadow: in eval_mode "shadow", the refined matrix and its coarse matches of the
            latest forward (a dict), else None.
    """

    name = "kornia_loftr"
    taps = ("loftr_coarse", "coarse_matching", "")
    expected_params = {
        "loftr_coarse": ("feat0", "feat1", "mask0", "mask1"),
        "coarse_matching": COARSE_MATCHING_PARAMS,
        "": ("data",),
    }

    def __init__(
        self, *, gt_fn: Optional[GroundTruthFn] = None, supervise: bool = True, **options: Any
    ) -> None:
        if gt_fn is not None and not callable(gt_fn):
            raise TypeError(f"gt_fn: expected a callable or None, got {type(gt_fn).__name__}")
        super().__init__(**options)
        self.gt_fn = gt_fn
        self.supervise = bool(supervise)
        self.last_shadow: Optional[dict] = None
        # per host forward: the host's mode ("train"/"eval", seen at loftr_coarse) and what the
        # training loss needs at the end of the forward
        self._phase: Optional[str] = None
        self._stash: Optional[dict] = None

    def check_host(self, host: nn.Module) -> None:
        super().check_host(host)
        self._check_coarse_module(host.get_submodule("coarse_matching"), "coarse_matching")
        for name in ("fine_preprocess", "fine_matching"):
            if not isinstance(getattr(host, name, None), nn.Module):
                raise HostCheckError(
                    f"{self.name} adapter: {type(host).__name__} has no submodule {name!r} "
                    "(expected a kornia.feature.LoFTR)"
                )

    def active(self, tap: str, training: bool) -> bool:
        if tap == "loftr_coarse":  # the first tap of every forward
            self._phase = "train" if training else "eval"
            self._stash = None
            return training
        if tap == "":
            return training
        return True

    def extract(
        self, module: nn.Module, args: tuple, kwargs: dict, output: Any
    ) -> Optional[TapData]:
        a = bind_arguments(module, args, kwargs)
        if "feat_c0" in a:
            return self._at_coarse_matching(module, args, kwargs)
        if "feat0" in a:  # loftr_coarse, training only: what coarse_matching will receive
            self._stash = {"feats": tuple(output), "masks": (a.get("mask0"), a.get("mask1"))}
            return None
        return self._at_host_end(module, a.get("data"))

    def _at_coarse_matching(
        self, module: nn.Module, args: tuple, kwargs: dict
    ) -> Optional[TapData]:
        phase, self._phase = self._phase, None
        if phase is None:  # loftr_coarse's hook did not act: training with train_mode="off"
            return None
        cond, _, context = self._coarse_condition(module, args, kwargs)
        if phase == "train":
            if self._stash is not None:
                self._stash["cond"] = cond
            return None  # the loss is computed at the end of the forward, with the ground truth
        return TapData(cond, None, context)

    def _at_host_end(self, host: nn.Module, data: Any) -> Optional[TapData]:
        stash, self._stash = self._stash, None
        if stash is None or not isinstance(data, Mapping):
            return None
        cond = stash.get("cond")
        if cond is None:  # coarse_matching's hook was off (eval_mode="off"): rebuild the grids
            cond = self._condition_from_features(host, data, stash)
        B, L0, L1 = cond.shape
        target = self._ground_truth(host, data, cond.extras["hw0_c"], cond.extras["hw1_c"])
        if target is not None:
            target = self._target(target, B, L0, L1)
        return TapData(cond, target, None)

    # ----- ground truth ------------------------------------------------------------------------
    def _ground_truth(self, host: nn.Module, data: Mapping, hw0_c, hw1_c) -> Optional[Tensor]:
        if self.gt_fn is not None:
            return self.gt_fn(data, hw0_c, hw1_c)
        if data.get(self.gt_key) is not None:
            return data[self.gt_key]
        if not self.supervise:
            return None
        stride_c, stride_f = _resolution(host)
        gt = supervise_coarse(data, stride_c, stride_f)
        expected = (hw0_c[0] * hw0_c[1], hw1_c[0] * hw1_c[1])
        if gt is not None and tuple(gt.shape[1:]) != expected:
            raise ValueError(
                f"{self.name} adapter: spvs_coarse gave a ground truth {tuple(gt.shape)} for "
                f"coarse grids {tuple(hw0_c)} and {tuple(hw1_c)}; use image sides that are "
                f"multiples of {stride_c}"
            )
        return gt

    def _condition_from_features(self, host: nn.Module, data: Mapping, stash: dict):
        feat0, feat1 = stash["feats"]
        B = feat0.shape[0]
        stride = self.stride if self.stride is not None else float(_resolution(host)[0])
        hws, positions, scales = [], [], []
        for side, feat in ((0, feat0), (1, feat1)):
            given = data.get(f"features{side}")
            if isinstance(given, Mapping) and "coarse" in given:
                hw = tuple(int(v) for v in given["coarse"].shape[2:])
            else:
                size = data[f"image{side}"].shape[2:]
                hw = tuple(math.ceil(int(v) / stride) for v in size)
            if hw[0] * hw[1] != feat.shape[1]:
                raise ValueError(
                    f"{self.name} adapter: coarse grid {hw} of side {side} does not match "
                    f"{feat.shape[1]} features"
                )
            pos, pix = coarse_grid_positions(
                hw, stride, B, normalize=self.normalize_positions, device=feat.device,
                dtype=feat.dtype,
            )  # fmt: skip
            hws.append(hw)
            positions.append(pos)
            scales.append(pix)
        masks = [
            _coarse_mask(m, f"mask_c{s}", B, f.shape[1], f.device)
            for s, (m, f) in enumerate(zip(stash["masks"], (feat0, feat1)))
        ]
        extras = {
            "hw0_c": hws[0], "hw1_c": hws[1], "stride": stride,
            "pixel_scale0": scales[0], "pixel_scale1": scales[1],
        }  # fmt: skip
        return host_condition(
            self.HOST_NAMES, feat0, feat1, masks[0], masks[1], pos0=positions[0],
            pos1=positions[1], extras=extras,
        )  # fmt: skip

    # ----- evaluation --------------------------------------------------------------------------
    def write_back(self, sample, tap, module, args, kwargs, output, mode) -> None:
        context = tap.context
        if mode == "shadow":
            matrix = sample.matrix.to(context.data["conf_matrix"].dtype)
            found = self.coarse_matches(module, matrix, dict(context.data), context)
            self.last_shadow = {
                "conf_matrix": matrix,
                **(found if isinstance(found, Mapping) else {}),
            }
            return None
        self.last_shadow = None
        self._write_coarse(sample, context, module, mode)
        return None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.update(_phase=None, _stash=None, last_shadow=None)  # per-forward, with graphs
        return state

    def __repr__(self) -> str:
        return f"KorniaLoFTRAdapter(threshold={self.threshold}, gt_fn={self.gt_fn is not None})"


def _resolution(host: nn.Module) -> tuple[int, int]:
    config = getattr(host, "config", None)
    if isinstance(config, Mapping) and "resolution" in config:
        stride_c, stride_f = config["resolution"]
        return int(stride_c), int(stride_f)
    return 8, 2


def _invert_rigid(T: Tensor) -> Tensor:
    """Inverse of rigid transforms (N, 4, 4) or (N, 3, 4), as (N, 4, 4)."""
    R, t = T[:, :3, :3], T[:, :3, 3:]
    inv = torch.zeros(T.shape[0], 4, 4, dtype=T.dtype, device=T.device)
    inv[:, :3, :3] = R.transpose(1, 2)
    inv[:, :3, 3:] = -R.transpose(1, 2) @ t
    inv[:, 3, 3] = 1
    return inv
