"""A small Efficient-LoFTR-style reference host for the 2D benchmarks (trains on 2 CPU cores).

It has ELoFTR's interfaces (zju3dv/EfficientLoFTR), module names and batch-dict keys, so the
``eloftr`` adapter attaches to it exactly as to ELoFTR itself::

    host, loss_fn = ELoFTRHost(), ELoFTRHostLoss()
    drp.wrap(host, "eloftr", head, loss_module=loss_fn)     # before building the optimizer
    spvs_coarse(data, host.config)                          # GT, before the matcher (training)
    host(data)                                              # returns None; results in data
    loss_fn(data)                                           # data['loss'], data['loss_scalars']

``ELoFTRHost.forward(data)`` runs ELoFTR's stages in ELoFTR's order:

1. ``backbone`` (:class:`Backbone`): per-image standardisation (over valid pixels), then a timm
   CNN (``features_only=True``, ``pretrained=False``; default ``resnet18`` truncated at stride 8,
   or ``"tiny"``, a 6-conv CNN) giving features at strides 2, 4 and 8; the stride-8 map is
   projected to ``d_model``. Frozen local weights come from ``weights_path``.
2. ``loftr_coarse`` (:class:`CoarseTransformer`): ELoFTR's aggregated attention
   (:class:`~diffreg_plugin.aggregated_attention.AggregatedTransformer`), self/cross layers,
   2D RoPE in the self layers; ``(B, C, h, w)`` maps in and out, as in ELoFTR.
3. ``coarse_matching`` (:class:`CoarseMatching`, ELoFTR's interface, the adapter's tap):
   ``forward(feat_c0, feat_c1, data, mask_c0=None, mask_c1=None)`` returns None and writes
   ``data['conf_matrix']``: the dual softmax of ``<f0, f1> / sqrt(C) / T`` with a learnable
   temperature ``T`` that starts at 0.5 (ELoFTR: fixed 0.1 on ``<f0, f1> / C``; a 2D feasibility
   run on this machine learned nothing useful at 0.1 with these small widths and did at 0.5),
   then ``get_coarse_match(conf_matrix, data)`` returns ``b_ids, i_ids, j_ids, m_bids, mkpts0_c,
   mkpts1_c, mconf``: threshold, border removal, mutual nearest neighbour, and in training
   ELoFTR's padding of the fine-stage samples with ground-truth matches.
4. ``fine_preprocess`` (:class:`FinePreprocess`): an FPN from the coarse transformer's output and
   the backbone's stride-4 / stride-2 maps to a fine map at ``resolution[1]`` (2 or 4), then a
   ``W x W`` window (W odd) around the coarse keypoint of every coarse match, in both images.
5. ``fine_matching`` (:class:`FineMatching`): a small self/cross transformer over the two
   windows (2D RoPE on the window offsets), the centre feature of window 0 correlated with window
   1, softmax, expectation (soft-argmax) -> ``data['expec_f']`` (M, 2) in window units [-1, 1],
   ``mkpts0_f = mkpts0_c`` and ``mkpts1_f = mkpts1_c + expec_f * (W // 2) * stride_f``
   (LoFTR's refinement; ELoFTR's two-stage variant does the same in spirit). Coarse matches
   alone carry the 8 px cell quantisation; this stage removes it.

Supervision: :func:`spvs_coarse` (ELoFTR's name) writes ``conf_matrix_gt`` (B, L0, L1) and
``spv_b_ids / spv_i_ids / spv_j_ids`` (mutual nearest cells under the ground-truth warp) plus
``spv_w_pt0_i`` (the warped coarse keypoints of image 0), ``spv_pt1_i`` and ``spv_valid0``, from
a homography ``data['H_0to1']`` (B, 3, 3) or from depth and pose (``depth0/depth1`` (B, H, W),
``K0/K1`` (B, 3, 3), ``T_0to1`` (B, 3|4, 4), ``T_1to0`` optional). :func:`spvs_fine` writes
``expec_f_gt`` after the matcher ran; :class:`ELoFTRHostLoss` calls it when missing.

Loss (:class:`ELoFTRHostLoss`, ELoFTR's ``LoFTRLoss`` interface): ``forward(data)`` writes
``data['loss'] = coarse_weight * focal(conf_matrix, conf_matrix_gt) + fine_weight * L2`` and
``data['loss_scalars']`` (``loss_c``, ``loss_f``, ``loss``; detached, on the CPU).

Conventions: images (B, 1, H, W) with H and W multiples of 32 (as ELoFTR; pad with
:func:`pad_to_multiple`, which also gives the coarse padding masks ``data['mask0'/'mask1']``
(B, H/8, W/8), True = valid, padding at the bottom/right as ELoFTR's loaders do). Pixel
coordinates ``(x, y)`` (column, row); coarse cell ``i`` of an ``(h, w)`` grid has its keypoint
at pixel ``8 * (i % w, i // w)`` (ELoFTR's, no half-cell offset). The host writes into the batch
dict it is given and never modifies the caller's tensors. Randomness (the training-time sampling
of fine-stage matches) comes from a private generator seeded by ``config.seed``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any, Callable, Iterable, Mapping, MutableMapping, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffreg_plugin._checks import check_int, check_tensor
from diffreg_plugin.aggregated_attention import AggregatedTransformer
from diffreg_plugin.attention import InterleavedTransformer
from diffreg_plugin.config import Config
from diffreg_plugin.losses import focal_loss
from diffreg_plugin.positional import rope_2d
from diffreg_plugin.projections import dual_softmax
from diffreg_plugin.wrap import clip_grad_norm_

__all__ = [
    "SIZE_MULTIPLE",
    "Backbone",
    "CoarseMatching",
    "CoarseTransformer",
    "ELoFTRHost",
    "ELoFTRHostConfig",
    "ELoFTRHostLoss",
    "FineMatching",
    "FinePreprocess",
    "match_pair",
    "pad_to_multiple",
    "spvs_coarse",
    "spvs_fine",
    "train_host",
    "training_step",
    "warp_kpts",
]

SIZE_MULTIPLE = 32
"""Image sides must be multiples of this (ELoFTR's rule: stride 8 times aggregation 4)."""
COARSE_STRIDE = 8


# ----- configuration ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ELoFTRHostConfig(Config):
    """Options of :class:`ELoFTRHost`, its supervision and its loss.

    backbone: a timm model name with features at strides 2, 4 and 8 (``features_only``, built
        with ``pretrained=False``, ``in_chans=1``; resnet18 by default), or ``"tiny"``.
    weights_path: a local state dict for the timm body (keys of the truncated model; extra
        keys such as later stages or a classifier are ignored; a 3-channel stem is summed to
        1 channel); None = random initialisation. Nothing is ever downloaded.
    freeze_backbone: freeze the body (requires_grad False, BatchNorm kept in eval mode).
    d_model, n_heads, n_layers: the coarse transformer (self, cross, self, ...); head width
        d_model / n_heads divisible by 4 (RoPE).
    agg_size: ELoFTR's aggregation size (4 in ELoFTR at 640 px; 1 = full attention, the right
        choice for the 20 x 20 coarse grids of 160 px images).
    rope_base: RoPE frequency base of the self layers.
    thr: coarse confidence threshold (ELoFTR 0.2). border_rm: cells removed at each border
        (ELoFTR 2 at 640 px; 1 here, where a 20 x 20 grid would lose 36 % of its cells).
    temperature: initial dual-softmax temperature on ``<f0, f1> / sqrt(C)``;
        learn_temperature: make it a parameter (log-parametrised).
    train_coarse_percent, train_pad_num_gt_min: ELoFTR's fine-stage training samples (a share
        of ``B * max(L0, L1)`` predicted matches, at least this many ground-truth pads).
    resolution: (coarse, fine) strides; coarse is 8, fine 2 or 4.
    fine_dim: fine feature width; fine_window: the odd window side W; fine_layers / fine_heads:
        the window transformer (0 layers = plain correlation of the FPN features).
    focal_alpha, focal_gamma: the coarse focal loss; coarse_weight, fine_weight: loss weights;
        fine_correct_thr: fine GT with ``|expec_f_gt|_inf`` at or above this is not supervised
        (ELoFTR's ``fine_correct_thr``; 1 = the window's border).
    seed: seed of the private generator of the training-time sampling.
    """

    backbone: str = "resnet18"
    weights_path: Optional[str] = None
    freeze_backbone: bool = False
    d_model: int = 128
    n_heads: int = 4
    n_layers: int = 4
    agg_size: int = 1
    rope_base: float = 100.0
    thr: float = 0.2
    border_rm: int = 1
    temperature: float = 0.5
    learn_temperature: bool = True
    train_coarse_percent: float = 0.2
    train_pad_num_gt_min: int = 32
    resolution: tuple[int, int] = (8, 2)
    fine_dim: int = 64
    fine_window: int = 7
    fine_layers: int = 2
    fine_heads: int = 4
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    coarse_weight: float = 1.0
    fine_weight: float = 1.0
    fine_correct_thr: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, low in (
            ("d_model", 4), ("n_heads", 1), ("n_layers", 0), ("agg_size", 1), ("border_rm", 0),
            ("train_pad_num_gt_min", 0), ("fine_dim", 4), ("fine_window", 3),
            ("fine_layers", 0), ("fine_heads", 1),
        ):  # fmt: skip
            check_int(name, getattr(self, name), low)
        if self.d_model % self.n_heads or (self.d_model // self.n_heads) % 4:
            raise ValueError(
                f"d_model={self.d_model}, n_heads={self.n_heads}: the head width must be an "
                "integer divisible by 4 (2D RoPE)"
            )
        if self.fine_dim % self.fine_heads or self.fine_dim % 4:
            raise ValueError(
                f"fine_dim={self.fine_dim} must be divisible by fine_heads={self.fine_heads} "
                "and by 4 (2D RoPE)"
            )
        if self.fine_window % 2 == 0:
            raise ValueError(f"fine_window: expected an odd int, got {self.fine_window}")
        if tuple(self.resolution)[0] != COARSE_STRIDE or tuple(self.resolution)[1] not in (2, 4):
            raise ValueError(f"resolution: expected (8, 2) or (8, 4), got {self.resolution!r}")
        for name in ("temperature", "rope_base", "focal_gamma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        for name in ("coarse_weight", "fine_weight", "focal_alpha", "thr"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if not 0 < self.train_coarse_percent <= 1:
            raise ValueError(
                f"train_coarse_percent: expected in (0, 1], got {self.train_coarse_percent}"
            )
        if not self.fine_correct_thr > 0:
            raise ValueError(f"fine_correct_thr: expected > 0, got {self.fine_correct_thr}")
        if self.weights_path is not None and not isinstance(self.weights_path, (str, os.PathLike)):
            raise TypeError(f"weights_path: expected a path or None, got {self.weights_path!r}")

    @property
    def fine_stride(self) -> int:
        return int(self.resolution[1])


def _config(config: Optional[ELoFTRHostConfig]) -> ELoFTRHostConfig:
    if config is None:
        return ELoFTRHostConfig()
    if not isinstance(config, ELoFTRHostConfig):
        raise TypeError(f"config: expected an ELoFTRHostConfig or None, got {type(config)}")
    return config


# ----- small helpers ------------------------------------------------------------------------------
def _hw(value: Any, name: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"data[{name!r}]: expected a size (h, w), got {value!r}") from None
    return h, w


def _bool_mask(data: Mapping[str, Any], key: str, hw: tuple[int, int], B: int) -> Optional[Tensor]:
    """data[key] (B, h, w) coarse padding mask as bool, or None when absent.

    Raises:
        TypeError: not a tensor. ValueError: another shape than (B, h, w) (e.g. a mask at the
            image resolution, or flattened), naming the key and the expected coarse shape.
    """
    mask = data.get(key)
    if mask is None:
        return None
    name = f"data[{key!r}]"
    if not isinstance(mask, Tensor):
        raise TypeError(
            f"{name}: expected the coarse padding mask, a tensor (B, H/8, W/8) = "
            f"{(B, hw[0], hw[1])}, got {type(mask).__name__}"
        )
    if tuple(mask.shape) != (B, hw[0], hw[1]):
        hint = ""
        if mask.dim() == 3 and tuple(mask.shape[1:]) == (
            hw[0] * COARSE_STRIDE,
            hw[1] * COARSE_STRIDE,
        ):
            hint = (
                " (this is a mask at the image resolution: the host reads one value per 8 x 8 "
                "cell; pad_to_multiple() returns the coarse mask)"
            )
        raise ValueError(
            f"{name}: expected the coarse padding mask (B, H/8, W/8) = {(B, hw[0], hw[1])} "
            f"(bool or 0/1, True = valid), got {tuple(mask.shape)}{hint}"
        )
    return mask.bool()


def pad_to_multiple(image: Tensor, multiple: int = SIZE_MULTIPLE) -> tuple[Tensor, Tensor]:
    """Zero-pad images at the bottom/right to sides that are multiples of ``multiple``.

    Args:
        image: (B, 1, H, W).
        multiple: a multiple of 8 (the coarse stride).

    Returns:
        The padded images (B, 1, H', W') and the coarse padding mask (B, H'/8, W'/8) bool
        (True = a cell whose 8 x 8 block holds at least one real pixel), ELoFTR's
        ``data['mask0']`` layout.
    """
    check_tensor("image", image, (None, 1, None, None), floating=True)
    if isinstance(multiple, bool) or not isinstance(multiple, int) or multiple % COARSE_STRIDE:
        raise ValueError(f"multiple: expected a positive multiple of 8, got {multiple!r}")
    B, _, H, W = image.shape
    Hp, Wp = -(-H // multiple) * multiple, -(-W // multiple) * multiple
    padded = F.pad(image, (0, Wp - W, 0, Hp - H))
    valid = torch.zeros(B, 1, Hp, Wp, device=image.device)
    valid[:, :, :H, :W] = 1.0
    mask = F.max_pool2d(valid, COARSE_STRIDE)[:, 0] > 0
    return padded, mask


def _standardise(image: Tensor, mask: Optional[Tensor]) -> Tensor:
    """Per-image zero mean / unit variance over the valid pixels; padding stays 0."""
    if mask is None:
        mean = image.mean(dim=(1, 2, 3), keepdim=True)
        std = image.std(dim=(1, 2, 3), keepdim=True, unbiased=False)
        return (image - mean) / (std + 1e-5)
    valid = mask.to(image.dtype).repeat_interleave(COARSE_STRIDE, 1)
    valid = valid.repeat_interleave(COARSE_STRIDE, 2)[:, None]
    count = valid.sum(dim=(1, 2, 3), keepdim=True).clamp_min(1.0)
    mean = (image * valid).sum(dim=(1, 2, 3), keepdim=True) / count
    var = (((image - mean) * valid) ** 2).sum(dim=(1, 2, 3), keepdim=True) / count
    return (image - mean) / (var.sqrt() + 1e-5) * valid


# ----- 1. backbone --------------------------------------------------------------------------------
def _conv_bn_relu(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()
    )


class TinyCNN(nn.Module):
    """Two 3x3 conv-BN-ReLU per stage, strides 2, 4, 8: (N, 1, H, W) -> [s2, s4, s8] maps."""

    def __init__(self, widths: Sequence[int] = (32, 64, 128)) -> None:
        super().__init__()
        c = [1, *widths]
        self.stages = nn.ModuleList(
            nn.Sequential(_conv_bn_relu(c[i], c[i + 1], 2), _conv_bn_relu(c[i + 1], c[i + 1], 1))
            for i in range(3)
        )
        self.channels = tuple(widths)

    def forward(self, x: Tensor) -> list[Tensor]:
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out


def timm_body(
    name: str, strides: Sequence[int], argument: str = "backbone"
) -> tuple[nn.Module, tuple[int, ...]]:
    """A timm ``features_only`` CNN (``pretrained=False``, one input channel) whose outputs
    are the maps of ``strides`` (e.g. (2, 4, 8)), and their channel counts.

    Raises a ValueError naming ``argument`` for an unknown model or missing strides.
    """
    import timm  # a core dependency, imported here to keep module import light

    try:
        probe = timm.create_model(name, features_only=True, pretrained=False, in_chans=1)
    except Exception as exc:  # unknown name, or no feature extraction for this architecture
        raise ValueError(f"{argument}: cannot build timm model {name!r}: {exc}") from exc
    found = list(probe.feature_info.reduction())
    if not all(s in found for s in strides):
        need = ", ".join(str(s) for s in strides)
        raise ValueError(
            f"{argument}: timm model {name!r} has feature strides {found}; need {need}"
        )
    body = timm.create_model(
        name, features_only=True, pretrained=False, in_chans=1,
        out_indices=tuple(found.index(s) for s in strides),
    )  # fmt: skip
    return body, tuple(int(c) for c in body.feature_info.channels())


def _load_body_weights(body: nn.Module, path: Union[str, os.PathLike]) -> None:
    """Strictly load a local state dict into the truncated body (see ELoFTRHostConfig)."""
    if not os.path.isfile(path):
        raise ValueError(f"weights_path: no such file {os.fspath(path)!r}")
    state = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    if (
        isinstance(state, Mapping)
        and "state_dict" in state
        and isinstance(state["state_dict"], Mapping)
    ):
        state = state["state_dict"]
    if not isinstance(state, Mapping):
        raise ValueError(f"weights_path: expected a state dict, got {type(state).__name__}")
    own = body.state_dict()
    missing = [k for k in own if k not in state]
    if missing:
        raise ValueError(
            f"weights_path: {len(missing)} keys of the backbone are missing, e.g. {missing[:3]}"
        )
    picked = {}
    for key, target in own.items():
        value = state[key]
        if value.shape != target.shape:
            # A 3-channel (RGB) stem on a 1-channel input: sum over the input channels (timm).
            if (
                value.dim() == 4
                and target.dim() == 4
                and value.shape[1] == 3
                and target.shape[1] == 1
            ):
                value = value.sum(dim=1, keepdim=True)
            else:
                raise ValueError(
                    f"weights_path: {key!r} has shape {tuple(value.shape)}, the backbone "
                    f"expects {tuple(target.shape)}"
                )
        picked[key] = value
    body.load_state_dict(picked, strict=True)


class Backbone(nn.Module):
    """Standardised image -> ELoFTR's ``{'feats_c', 'feats_x2', 'feats_x1'}``.

    ``feats_c`` (N, d_model, H/8, W/8), ``feats_x2`` (N, C4, H/4, W/4) and ``feats_x1``
    (N, C2, H/2, W/2) (ELoFTR's names: x2 is the 1/4 map, x1 the 1/2 map).

    Args:
        name: timm model name or "tiny".
        d_model: width of ``feats_c``.
        weights_path: local weights of the timm body (None = random).
        freeze: freeze the body.
    """

    def __init__(
        self,
        name: str = "resnet18",
        d_model: int = 128,
        weights_path: Optional[Union[str, os.PathLike]] = None,
        freeze: bool = False,
    ) -> None:
        super().__init__()
        if name == "tiny":
            self.body: nn.Module = TinyCNN()
            channels = self.body.channels
        else:
            self.body, channels = timm_body(name, (2, 4, 8))
        if weights_path is not None:
            _load_body_weights(self.body, weights_path)
        self.channels = tuple(int(c) for c in channels)  # at strides 2, 4, 8
        self.frozen = bool(freeze)
        if self.frozen:
            self.body.requires_grad_(False)
            self.body.eval()
        self.proj = nn.Conv2d(self.channels[2], d_model, 1)

    def train(self, mode: bool = True) -> Backbone:
        super().train(mode)
        if self.frozen:
            self.body.eval()  # frozen BatchNorm statistics stay as loaded
        return self

    def forward(self, image: Tensor) -> dict[str, Tensor]:
        x2, x4, x8 = self.body(image)
        return {"feats_c": self.proj(x8), "feats_x2": x4, "feats_x1": x2}


# ----- 2. coarse transformer ----------------------------------------------------------------------
class CoarseTransformer(nn.Module):
    """ELoFTR's ``loftr_coarse``: (B, C, h, w) maps in and out, aggregated attention, RoPE."""

    def __init__(self, config: ELoFTRHostConfig) -> None:
        super().__init__()
        self.encoder = AggregatedTransformer(
            config.d_model, config.n_heads, config.n_layers, agg_size=config.agg_size,
            rope_base=config.rope_base,
        )  # fmt: skip

    def forward(
        self,
        feat0: Tensor,
        feat1: Tensor,
        mask0: Optional[Tensor] = None,
        mask1: Optional[Tensor] = None,
    ) -> tuple[Tensor, Tensor]:
        """feat0 (B, C, h0, w0), feat1 (B, C, h1, w1); masks (B, h, w) bool or None."""
        (B, C, h0, w0), (h1, w1) = feat0.shape, feat1.shape[-2:]
        t0 = feat0.flatten(2).transpose(1, 2)
        t1 = feat1.flatten(2).transpose(1, 2)
        m0 = None if mask0 is None else mask0.reshape(B, -1).bool()
        m1 = None if mask1 is None else mask1.reshape(B, -1).bool()
        t0, t1 = self.encoder(t0, t1, (h0, w0), (h1, w1), m0, m1)
        return (
            t0.transpose(1, 2).reshape(B, C, h0, w0),
            t1.transpose(1, 2).reshape(B, C, h1, w1),
        )


# ----- 3. coarse matching -------------------------------------------------------------------------
def _border_keep(
    hw: tuple[int, int], B: int, bd: int, mask: Optional[Tensor], device: torch.device
) -> Tensor:
    """(B, L) bool: cells at least ``bd`` cells inside each item's valid region."""
    h, w = hw
    ys = torch.arange(h, device=device).repeat_interleave(w)
    xs = torch.arange(w, device=device).repeat(h)
    if mask is None:
        hv = torch.full((B,), h, device=device)
        wv = torch.full((B,), w, device=device)
    else:  # ELoFTR: valid rows / columns of the padded (bottom/right) mask
        hv = mask.sum(1).max(-1).values
        wv = mask.sum(-1).max(-1).values
    keep = (ys[None] >= bd) & (xs[None] >= bd)
    keep = keep & (ys[None] < (hv - bd)[:, None]) & (xs[None] < (wv - bd)[:, None])
    if mask is not None:
        keep = keep & mask.reshape(B, -1)
    return keep


class CoarseMatching(nn.Module):
    """ELoFTR's ``CoarseMatching``: dual-softmax confidence and mutual-nearest coarse matches.

    Attributes ``thr`` and ``border_rm`` are read by :meth:`get_coarse_match` at every call (the
    adapter may set ``thr`` for one call). The temperature is ``exp(log_temperature)``.

    Args:
        config: an :class:`ELoFTRHostConfig` (thr, border_rm, temperature, learn_temperature,
            train_coarse_percent, train_pad_num_gt_min, seed).
    """

    def __init__(self, config: Optional[ELoFTRHostConfig] = None) -> None:
        super().__init__()
        config = _config(config)
        self.thr = float(config.thr)
        self.border_rm = int(config.border_rm)
        self.train_coarse_percent = float(config.train_coarse_percent)
        self.train_pad_num_gt_min = int(config.train_pad_num_gt_min)
        log_t = torch.tensor(math.log(config.temperature))
        if config.learn_temperature:
            self.log_temperature = nn.Parameter(log_t)
        else:
            self.register_buffer("log_temperature", log_t)
        self._seed = int(config.seed)
        self._generator: Optional[torch.Generator] = None

    @property
    def temperature(self) -> float:
        return float(self.log_temperature.detach().exp())

    def _rng(self) -> torch.Generator:
        if self._generator is None:  # lazily: a private CPU stream, never the global one
            self._generator = torch.Generator().manual_seed(self._seed)
        return self._generator

    def forward(
        self,
        feat_c0: Tensor,
        feat_c1: Tensor,
        data: MutableMapping[str, Any],
        mask_c0: Optional[Tensor] = None,
        mask_c1: Optional[Tensor] = None,
    ) -> None:
        """Write ``data['conf_matrix']`` (B, L0, L1) and the coarse matches into ``data``.

        Args:
            feat_c0: (B, L0, C) coarse features of image 0 (not normalised).
            feat_c1: (B, L1, C).
            data: the batch dict; needs ``hw0_i``, ``hw0_c``, ``hw1_c`` (and the ``spv_*``
                ground truth in training, for the fine-stage padding).
            mask_c0: (B, L0) validity (bool or 0/1), None = all valid.
            mask_c1: (B, L1).
        """
        sizes: dict = {}
        check_tensor("feat_c0", feat_c0, ("B", None, "C"), sizes=sizes, floating=True)
        check_tensor("feat_c1", feat_c1, ("B", None, "C"), sizes=sizes, floating=True)
        m0 = None if mask_c0 is None else mask_c0.bool()
        m1 = None if mask_c1 is None else mask_c1.bool()
        C = feat_c0.shape[-1]
        sim = torch.einsum("blc,bsc->bls", feat_c0, feat_c1) / math.sqrt(C)
        sim = sim / self.log_temperature.exp().to(sim.dtype)
        # The masked dual softmax is exactly 0 at padded cells (no -INF fill needed).
        conf = dual_softmax(sim, m0, m1, temperature=1.0)
        data["conf_matrix"] = conf
        data.update(**self.get_coarse_match(conf, data))

    @torch.no_grad()
    def get_coarse_match(self, conf_matrix: Tensor, data: Mapping[str, Any]) -> dict[str, Tensor]:
        """Coarse matches from a confidence matrix (ELoFTR's method, same keys).

        Threshold ``conf > thr``, remove ``border_rm`` cells at each border of the valid region
        (``data['mask0'/'mask1']`` (B, h, w) when padded), keep mutual nearest neighbours. In
        training mode, the fine stage's samples are a random subset of the predictions (at most
        ``train_coarse_percent * B * max(L0, L1) - train_pad_num_gt_min``) followed by random
        ground-truth matches (``spv_*``, confidence 0); without ground truth in ``data`` only
        the predictions are used.

        Args:
            conf_matrix: (B, L0, L1).
            data: needs ``hw0_i``, ``hw0_c``, ``hw1_c``; optional ``mask0/mask1``,
                ``scale0/scale1`` (B, 2), ``spv_b_ids/spv_i_ids/spv_j_ids``.

        Returns:
            ``b_ids, i_ids, j_ids`` (M',) int64 (the fine stage's samples), ``m_bids`` (M,),
            ``mkpts0_c, mkpts1_c`` (M, 2) pixels, ``mconf`` (M,): the predictions only
            (M' = M outside training).
        """
        check_tensor("conf_matrix", conf_matrix, (None, None, None), floating=True)
        B, L0, L1 = conf_matrix.shape
        hw0, hw1 = _hw(data["hw0_c"], "hw0_c"), _hw(data["hw1_c"], "hw1_c")
        if hw0[0] * hw0[1] != L0 or hw1[0] * hw1[1] != L1:
            raise ValueError(
                f"conf_matrix: shape {tuple(conf_matrix.shape)} does not match the coarse grids "
                f"hw0_c={hw0}, hw1_c={hw1}"
            )
        device = conf_matrix.device
        m0 = _bool_mask(data, "mask0", hw0, B)
        m1 = _bool_mask(data, "mask1", hw1, B)
        keep0 = _border_keep(hw0, B, self.border_rm, m0, device)
        keep1 = _border_keep(hw1, B, self.border_rm, m1, device)
        mask = (conf_matrix > self.thr) & keep0[:, :, None] & keep1[:, None, :]
        mask = (
            mask
            & (conf_matrix == conf_matrix.max(dim=2, keepdim=True).values)
            & (conf_matrix == conf_matrix.max(dim=1, keepdim=True).values)
        )
        mask_v, all_j = mask.max(dim=2)  # at most one True per row (ties aside)
        b_ids, i_ids = torch.where(mask_v)
        j_ids = all_j[b_ids, i_ids]
        mconf = conf_matrix[b_ids, i_ids, j_ids]

        if self.training and "spv_b_ids" in data:
            b_ids, i_ids, j_ids, mconf = self._pad_with_gt(
                b_ids, i_ids, j_ids, mconf, data, B, L0, L1
            )

        scale = float(_hw(data["hw0_i"], "hw0_i")[0]) / hw0[0]
        scale0 = scale * data["scale0"][b_ids] if "scale0" in data else scale
        scale1 = scale * data["scale1"][b_ids] if "scale1" in data else scale
        pts0 = torch.stack([i_ids % hw0[1], i_ids // hw0[1]], dim=1).to(conf_matrix.dtype)
        pts1 = torch.stack([j_ids % hw1[1], j_ids // hw1[1]], dim=1).to(conf_matrix.dtype)
        pred = mconf != 0
        return {
            "b_ids": b_ids,
            "i_ids": i_ids,
            "j_ids": j_ids,
            "m_bids": b_ids[pred],
            "mkpts0_c": (pts0 * scale0)[pred],
            "mkpts1_c": (pts1 * scale1)[pred],
            "mconf": mconf[pred],
        }

    def _pad_with_gt(
        self, b_ids: Tensor, i_ids: Tensor, j_ids: Tensor, mconf: Tensor,
        data: Mapping[str, Any], B: int, L0: int, L1: int,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
        """ELoFTR's training-time sampling: predictions first, then ground-truth pads."""
        device = mconf.device
        gt = [data["spv_b_ids"], data["spv_i_ids"], data["spv_j_ids"]]
        n_gt = int(gt[0].numel())
        m0 = data.get("mask0")
        if m0 is None:
            n_cand = B * max(L0, L1)
        else:  # per item: the smaller valid grid (ELoFTR's compute_max_candidates)
            c0 = m0.reshape(B, -1).bool().sum(1)
            c1 = data["mask1"].reshape(B, -1).bool().sum(1)
            n_cand = int(torch.minimum(c0, c1).sum())
        n_train = max(int(n_cand * self.train_coarse_percent), self.train_pad_num_gt_min + 1)
        n_pad_min = self.train_pad_num_gt_min if n_gt else 0
        g = self._rng()
        n_pred = int(b_ids.numel())
        if n_pred <= n_train - n_pad_min:
            pred_idx = torch.arange(n_pred)
        else:
            pred_idx = torch.randint(n_pred, (n_train - n_pad_min,), generator=g)
        n_pad = max(n_train - n_pred, n_pad_min) if n_gt else 0
        pad_idx = torch.randint(max(n_gt, 1), (n_pad,), generator=g)
        pred_idx, pad_idx = pred_idx.to(device), pad_idx.to(device)
        zeros = torch.zeros(n_pad, dtype=mconf.dtype, device=device)  # pads: confidence 0
        return (
            torch.cat([b_ids[pred_idx], gt[0].to(device)[pad_idx]]),
            torch.cat([i_ids[pred_idx], gt[1].to(device)[pad_idx]]),
            torch.cat([j_ids[pred_idx], gt[2].to(device)[pad_idx]]),
            torch.cat([mconf[pred_idx], zeros]),
        )


# ----- 4. fine preprocess -------------------------------------------------------------------------
def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_in, 3, 1, 1, bias=False), nn.BatchNorm2d(c_in), nn.LeakyReLU(),
        nn.Conv2d(c_in, c_out, 3, 1, 1, bias=False),
    )  # fmt: skip


def _window_offsets(W: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """(W*W,) row-major offsets (dx, dy) in [-W//2, W//2]."""
    r = W // 2
    d = torch.arange(-r, r + 1, device=device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    return dx.reshape(-1), dy.reshape(-1)


def _gather_windows(fmap: Tensor, b_ids: Tensor, cx: Tensor, cy: Tensor, W: int) -> Tensor:
    """(B, C, Hf, Wf) map -> (M, W*W, C) windows centred on (cx, cy) (zeros outside)."""
    r = W // 2
    padded = F.pad(fmap, (r, r, r, r)).permute(0, 2, 3, 1)  # (B, Hf+2r, Wf+2r, C)
    dx, dy = _window_offsets(W, fmap.device)
    xs = cx[:, None] + r + dx[None]
    ys = cy[:, None] + r + dy[None]
    return padded[b_ids[:, None], ys, xs]


class FinePreprocess(nn.Module):
    """ELoFTR's ``fine_preprocess``: FPN to the fine map, then windows around coarse matches.

    ``forward(feat_c0, feat_c1, data) -> (feat_f0_unfold, feat_f1_unfold)``, both
    (M', W*W, fine_dim), for the samples ``data['b_ids'/'i_ids'/'j_ids']``; the window of a
    sample is centred on its coarse keypoint (fine index ``(8 / stride_f) * (x_c, y_c)``).
    Writes ``data['W']`` (ELoFTR). Consumes ``data['feats_x2'/'feats_x1']`` (or the per-image
    ``*_0/*_1`` keys) and deletes them, as ELoFTR.
    """

    def __init__(
        self, config: Optional[ELoFTRHostConfig] = None, channels: Sequence[int] = (64, 64, 128)
    ) -> None:
        super().__init__()
        config = _config(config)
        self.W = int(config.fine_window)
        self.fine_stride = config.fine_stride
        d, c2, c4 = config.fine_dim, int(channels[0]), int(channels[1])
        self.coarse_conv = nn.Conv2d(config.d_model, d, 1, bias=False)
        self.x4_conv = nn.Conv2d(c4, d, 1, bias=False)
        self.x4_block = _conv_block(d, d)
        if self.fine_stride == 2:
            self.x2_conv = nn.Conv2d(c2, d, 1, bias=False)
            self.x2_block = _conv_block(d, d)

    def inter_fpn(self, feat_c: Tensor, x4: Tensor, x2: Tensor) -> Tensor:
        """feat_c (N, d_model, h, w), x4 (N, C4, 2h, 2w), x2 (N, C2, 4h, 4w) -> fine map."""
        c = F.interpolate(
            self.coarse_conv(feat_c), scale_factor=2.0, mode="bilinear", align_corners=False
        )
        x = self.x4_block(self.x4_conv(x4) + c)
        if self.fine_stride == 4:
            return x
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.x2_block(self.x2_conv(x2) + x)

    def forward(
        self, feat_c0: Tensor, feat_c1: Tensor, data: MutableMapping[str, Any]
    ) -> tuple[Tensor, Tensor]:
        """feat_c0 (B, L0, d_model), feat_c1 (B, L1, d_model) (already / sqrt(C), as ELoFTR)."""
        data["W"] = self.W
        hw0, hw1 = _hw(data["hw0_c"], "hw0_c"), _hw(data["hw1_c"], "hw1_c")
        B = feat_c0.shape[0]
        map0 = feat_c0.transpose(1, 2).reshape(B, -1, *hw0)
        map1 = feat_c1.transpose(1, 2).reshape(B, -1, *hw1)
        if "feats_x2" in data:  # one backbone pass over both images (same size)
            x4, x2 = data.pop("feats_x2"), data.pop("feats_x1")
            fine = self.inter_fpn(torch.cat([map0, map1]), x4, x2)
            fine0, fine1 = fine[:B], fine[B:]
        else:
            x4_0, x2_0 = data.pop("feats_x2_0"), data.pop("feats_x1_0")
            x4_1, x2_1 = data.pop("feats_x2_1"), data.pop("feats_x1_1")
            fine0, fine1 = self.inter_fpn(map0, x4_0, x2_0), self.inter_fpn(map1, x4_1, x2_1)
        k = COARSE_STRIDE // self.fine_stride
        b_ids, i_ids, j_ids = data["b_ids"], data["i_ids"], data["j_ids"]
        w0 = _gather_windows(fine0, b_ids, (i_ids % hw0[1]) * k, (i_ids // hw0[1]) * k, self.W)
        w1 = _gather_windows(fine1, b_ids, (j_ids % hw1[1]) * k, (j_ids // hw1[1]) * k, self.W)
        return w0, w1


# ----- 5. fine matching ---------------------------------------------------------------------------
class FineMatching(nn.Module):
    """Sub-pixel refinement: window transformer, centre correlation, soft-argmax.

    ``forward(feat_f0, feat_f1, data)`` with (M', W*W, C) windows writes ``expec_f`` (M', 2)
    (expected offset of the centre of window 0 inside window 1, x and y in [-1, 1] window
    units), ``std_f`` (M',), ``mkpts0_f = mkpts0_c`` and ``mkpts1_f`` (M, 2) for the first
    ``M = len(data['mconf'])`` samples (the predictions; the rest are training pads).
    """

    def __init__(self, config: Optional[ELoFTRHostConfig] = None) -> None:
        super().__init__()
        config = _config(config)
        self.W = int(config.fine_window)
        self.fine_stride = config.fine_stride
        self.transformer = (
            InterleavedTransformer(config.fine_dim, config.fine_heads, config.fine_layers)
            if config.fine_layers
            else None
        )
        dx, dy = _window_offsets(self.W, torch.device("cpu"))
        grid = torch.stack([dx, dy], -1).to(torch.float32)
        self.register_buffer("grid", grid / (self.W // 2), persistent=False)  # (WW, 2) in [-1, 1]
        self.register_buffer(
            "pe", rope_2d(grid[None], config.fine_dim, base=100.0), persistent=False
        )  # (1, WW, C, 2): the same window layout on both sides

    def forward(self, feat_f0: Tensor, feat_f1: Tensor, data: MutableMapping[str, Any]) -> None:
        check_tensor("feat_f0", feat_f0, (None, self.W * self.W, None), floating=True)
        check_tensor("feat_f1", feat_f1, tuple(feat_f0.shape), floating=True)
        M, WW, C = feat_f0.shape
        if self.transformer is not None and M > 0:
            pe = self.pe.to(feat_f0.dtype).expand(M, -1, -1, -1)
            feat_f0, feat_f1 = self.transformer(feat_f0, feat_f1, pe0=pe, pe1=pe)
        centre = feat_f0[:, WW // 2]  # (M, C): the feature at the coarse keypoint of image 0
        sim = torch.einsum("mc,mrc->mr", centre, feat_f1) / math.sqrt(C)
        heat = torch.softmax(sim, dim=1)
        grid = self.grid.to(heat.dtype)
        expec = heat @ grid  # (M, 2)
        var = heat @ grid.square() - expec.square()
        std = var.clamp_min(1e-10).sum(-1).sqrt()
        data["expec_f"] = expec
        data["std_f"] = std
        n = int(data["mconf"].shape[0])
        offset = expec[:n].detach() * (self.W // 2) * self.fine_stride
        if "scale1" in data:
            offset = offset * data["scale1"][data["b_ids"][:n]]
        data["mkpts0_f"] = data["mkpts0_c"]
        data["mkpts1_f"] = data["mkpts1_c"] + offset.to(data["mkpts1_c"].dtype)


# ----- the host -----------------------------------------------------------------------------------
def _check_channels(name: str, image: Any, shape: str) -> None:
    """A clear error for colour images and images without the batch/channel dims."""
    if not isinstance(image, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor {shape}, got {type(image).__name__}")
    if image.dim() == 4 and image.shape[1] in (3, 4):
        raise ValueError(
            f"{name}: expected a grayscale image {shape}, got {tuple(image.shape)} "
            f"({image.shape[1]} channels); convert colour images to gray first, e.g. "
            "0.299 R + 0.587 G + 0.114 B"
        )


def _check_image(name: str, image: Any) -> Tensor:
    """Validate one batch of images for :meth:`ELoFTRHost.forward`.

    Raises:
        TypeError: not a tensor. ValueError: naming ``data[name]``: not (B, 1, H, W) (colour
            images get a conversion hint), an integer dtype, B = 0, sides that are not
            positive multiples of 32, or NaN / Inf pixels (skipped while tracing).
    """
    label = f"data[{name!r}]"
    _check_channels(label, image, "(B, 1, H, W)")
    check_tensor(label, image, (None, 1, None, None), floating=True)
    if image.shape[0] == 0:
        raise ValueError(
            f"{label}: expected a batch of at least one image, got {tuple(image.shape)}"
        )
    H, W = image.shape[-2:]
    if H % SIZE_MULTIPLE or W % SIZE_MULTIPLE or H == 0 or W == 0:
        raise ValueError(
            f"{label}: image sides must be positive multiples of {SIZE_MULTIPLE} "
            f"(ELoFTR's rule), got {H} x {W}; pad with pad_to_multiple(), which also returns "
            "the padding mask for data['mask0'/'mask1'] (match_pair() does both)"
        )
    check_tensor(label, image, (None, 1, None, None), finite=True)
    return image


class ELoFTRHost(nn.Module):
    """The reference ELoFTR-style matcher (see the module docstring).

    Args:
        config: an :class:`ELoFTRHostConfig`; None = defaults.
        **overrides: option overrides (``ELoFTRHost(d_model=64)``).
    """

    def __init__(self, config: Optional[ELoFTRHostConfig] = None, **overrides: Any) -> None:
        super().__init__()
        config = _config(config)
        if overrides:
            config = config.replace(**overrides)
        self.config = config
        self.backbone = Backbone(
            config.backbone, config.d_model, config.weights_path, config.freeze_backbone
        )
        self.loftr_coarse = CoarseTransformer(config)
        self.coarse_matching = CoarseMatching(config)
        self.fine_preprocess = FinePreprocess(config, self.backbone.channels)
        self.fine_matching = FineMatching(config)

    def forward(self, data: MutableMapping[str, Any]) -> None:
        """Match a batch; returns None, every result is written into ``data`` (ELoFTR).

        Args:
            data: ``image0``/``image1`` (B, 1, H, W) floating, grayscale (sides multiples of
                32; the two images may differ in size, not in B); optional ``mask0``/``mask1``
                (B, H/8, W/8) coarse padding masks (bool or 0/1, True = valid; both or neither).

        Input handling: the images are cast to the dtype of the host's parameters (float64 or
        half images work with a float32 host; the caller's tensors are not modified) and
        standardised per image, so any intensity range works (a constant image becomes all
        zeros). Raises a ValueError (TypeError for a non-tensor) naming the key and the
        expected shape for: colour images (B, 3|4, H, W), missing batch/channel dims, integer
        dtypes, B = 0, mismatched batch sizes, sides that are not multiples of 32, NaN / Inf
        pixels, masks of another shape than (B, H/8, W/8) (e.g. at the image resolution) and one
        mask without the other. Documented outcomes, never NaN: a constant or textureless image,
        or an item whose mask is all False, gives no coarse matches (empty ``mkpts*``, ``mconf``
        of shape (0, 2) / (0,)); so do grids with no cell inside ``border_rm`` (e.g. 32 x 32
        images have 4 x 4 grids, 2 x 2 cells after border removal).

        Writes ``bs``, ``hw0_i``, ``hw1_i``, ``hw0_c``, ``hw1_c``, ``hw0_f``, ``hw1_f``,
        ``conf_matrix`` (B, L0, L1), the coarse matches (see
        :meth:`CoarseMatching.get_coarse_match`), ``W``, ``expec_f``, ``std_f``, ``mkpts0_f``,
        ``mkpts1_f``.
        """
        image0 = _check_image("image0", data.get("image0"))
        image1 = _check_image("image1", data.get("image1"))
        B = image0.shape[0]
        if image1.shape[0] != B:
            raise ValueError(
                f"data['image1']: expected batch size {B} (that of data['image0']), got "
                f"{image1.shape[0]}"
            )
        dtype = self.backbone.proj.weight.dtype
        image0, image1 = image0.to(dtype), image1.to(dtype)  # copies only when the dtype differs
        data.update({"bs": B, "hw0_i": image0.shape[2:], "hw1_i": image1.shape[2:]})
        hw0_c = (image0.shape[2] // COARSE_STRIDE, image0.shape[3] // COARSE_STRIDE)
        hw1_c = (image1.shape[2] // COARSE_STRIDE, image1.shape[3] // COARSE_STRIDE)
        mask_c0 = _bool_mask(data, "mask0", hw0_c, B)
        mask_c1 = _bool_mask(data, "mask1", hw1_c, B)
        if (mask_c0 is None) != (mask_c1 is None):
            raise ValueError("data['mask0'/'mask1']: give both padding masks or neither")
        x0, x1 = _standardise(image0, mask_c0), _standardise(image1, mask_c1)

        # 1. backbone (one pass when the sizes agree: BatchNorm sees both images, as ELoFTR)
        if data["hw0_i"] == data["hw1_i"]:
            ret = self.backbone(torch.cat([x0, x1]))
            feat_c0, feat_c1 = ret["feats_c"].split(B)
            data.update({"feats_x2": ret["feats_x2"], "feats_x1": ret["feats_x1"]})
        else:
            ret0, ret1 = self.backbone(x0), self.backbone(x1)
            feat_c0, feat_c1 = ret0["feats_c"], ret1["feats_c"]
            data.update({
                "feats_x2_0": ret0["feats_x2"], "feats_x1_0": ret0["feats_x1"],
                "feats_x2_1": ret1["feats_x2"], "feats_x1_1": ret1["feats_x1"],
            })  # fmt: skip
        mul = COARSE_STRIDE // self.config.fine_stride
        data.update({
            "hw0_c": feat_c0.shape[2:], "hw1_c": feat_c1.shape[2:],
            "hw0_f": [feat_c0.shape[2] * mul, feat_c0.shape[3] * mul],
            "hw1_f": [feat_c1.shape[2] * mul, feat_c1.shape[3] * mul],
        })  # fmt: skip

        # 2. coarse transformer
        feat_c0, feat_c1 = self.loftr_coarse(feat_c0, feat_c1, mask_c0, mask_c1)
        feat_c0 = feat_c0.flatten(2).transpose(1, 2)
        feat_c1 = feat_c1.flatten(2).transpose(1, 2)

        # 3. coarse matching (the adapter's tap)
        self.coarse_matching(
            feat_c0, feat_c1, data,
            mask_c0=None if mask_c0 is None else mask_c0.reshape(B, -1),
            mask_c1=None if mask_c1 is None else mask_c1.reshape(B, -1),
        )  # fmt: skip

        # 4-5. fine refinement (features / sqrt(C) as ELoFTR: fp16 headroom)
        scale = feat_c0.shape[-1] ** 0.5
        feat_f0, feat_f1 = self.fine_preprocess(feat_c0 / scale, feat_c1 / scale, data)
        self.fine_matching(feat_f0, feat_f1, data)


# ----- supervision --------------------------------------------------------------------------------
def _grid_points(hw: tuple[int, int], stride: float, B: int, device: torch.device) -> Tensor:
    """(B, h*w, 2) float64 keypoints ``stride * (i % w, i // w)``."""
    h, w = hw
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=torch.float64),
        torch.arange(w, device=device, dtype=torch.float64),
        indexing="ij",
    )
    return (torch.stack([xs, ys], -1).reshape(1, h * w, 2) * stride).expand(B, -1, -1)


def _transform(T: Tensor, name: str) -> Tensor:
    if not isinstance(T, Tensor) or T.dim() != 3 or T.shape[1] not in (3, 4) or T.shape[2] != 4:
        got = tuple(T.shape) if isinstance(T, Tensor) else type(T).__name__
        raise ValueError(f"data[{name!r}]: expected (B, 4, 4) or (B, 3, 4), got {got}")
    return T.double()


@torch.no_grad()
def warp_kpts(
    kpts0: Tensor, depth0: Tensor, depth1: Tensor, T_0to1: Tensor, K0: Tensor, K1: Tensor
) -> tuple[Tensor, Tensor]:
    """Warp pixels of image 0 into image 1 with depth and pose (ELoFTR's ``warp_kpts``).

    Depth is read at the rounded pixel; a point is valid when its depth is non-zero, it lands
    strictly inside image 1 and image 1's depth there agrees within 20 % (ELoFTR's check).

    Args:
        kpts0: (B, L, 2) pixels (x, y).
        depth0: (B, H0, W0), 0 = unknown. depth1: (B, H1, W1).
        T_0to1: (B, 3|4, 4), ``X1 = R X0 + t``. K0, K1: (B, 3, 3).

    Returns:
        valid (B, L) bool and the warped points (B, L, 2) float64.
    """
    kp = kpts0.double()
    B, L, _ = kp.shape
    H0, W0 = depth0.shape[-2:]
    H1, W1 = depth1.shape[-2:]
    bidx = torch.arange(B, device=kp.device)[:, None].expand(B, L)
    xi = kp[..., 0].round().long()
    yi = kp[..., 1].round().long()
    inside0 = (xi >= 0) & (xi < W0) & (yi >= 0) & (yi < H0)
    z0 = depth0.double()[bidx, yi.clamp(0, H0 - 1), xi.clamp(0, W0 - 1)]
    z0 = torch.where(inside0, z0, torch.zeros_like(z0))
    homog = torch.cat([kp, torch.ones_like(kp[..., :1])], -1) * z0[..., None]
    cam0 = torch.linalg.solve(K0.double(), homog.transpose(1, 2))  # (B, 3, L)
    T = T_0to1.double()
    cam1 = T[:, :3, :3] @ cam0 + T[:, :3, 3:]
    z1_computed = cam1[:, 2]
    proj = (K1.double() @ cam1).transpose(1, 2)
    w = proj[..., :2] / (proj[..., 2:] + 1e-4)  # ELoFTR's guard against zero depth
    covisible = (w[..., 0] > 0) & (w[..., 0] < W1 - 1) & (w[..., 1] > 0) & (w[..., 1] < H1 - 1)
    wl = w.long().clamp(min=0)
    z1 = depth1.double()[bidx, wl[..., 1].clamp(max=H1 - 1), wl[..., 0].clamp(max=W1 - 1)]
    consistent = ((z1 - z1_computed) / torch.where(z1 == 0, torch.ones_like(z1), z1)).abs() < 0.2
    valid = (z0 != 0) & covisible & consistent & (z1 != 0)
    return valid, w


def _nearest_cells(
    w_pt: Tensor, valid: Tensor, stride: Tensor, hw: tuple[int, int], mask: Optional[Tensor]
) -> tuple[Tensor, Tensor]:
    """Warped pixels (B, L, 2) -> the nearest cell index of the other grid and its validity."""
    h, w = hw
    c = (w_pt / stride).round()
    finite = torch.isfinite(c).all(-1)
    c = torch.where(finite[..., None], c, torch.zeros_like(c)).long()
    ok = valid & finite & (c[..., 0] >= 0) & (c[..., 0] < w) & (c[..., 1] >= 0) & (c[..., 1] < h)
    idx = torch.where(ok, c[..., 0] + c[..., 1] * w, torch.zeros_like(c[..., 0]))
    if mask is not None:
        ok = ok & torch.gather(mask.reshape(mask.shape[0], -1), 1, idx)
    return idx, ok


def _scales(data: Mapping[str, Any], key: str, B: int, device: torch.device) -> Tensor:
    """(B, 1, 2) per-item scale (original / resized) from data[key], else ones."""
    if key not in data:
        return torch.ones(B, 1, 2, dtype=torch.float64, device=device)
    s = data[key].double().to(device)
    return s.reshape(B, 1, -1) * torch.ones(1, 1, 2, dtype=torch.float64, device=device)


@torch.no_grad()
def spvs_coarse(data: MutableMapping[str, Any], config: Optional[ELoFTRHostConfig] = None) -> None:
    """Coarse ground truth (ELoFTR's ``spvs_coarse``), from a homography or depth and pose.

    Every coarse keypoint of image 0 (``8 * (x_c, y_c)``, times ``data['scale0']`` when
    present) is warped into image 1 and rounded to the nearest cell; the same from image 1 to
    image 0; a pair ``(i, j)`` is a match when the two agree (mutual nearest). Cells that warp
    outside the other grid, into its padding (``data['mask0'/'mask1']``), or (depth) onto
    invalid depth are left unmatched. Unlike ELoFTR, cell 0 is kept (ELoFTR drops it because it
    sends invalid points there).

    Ground truth, in order of preference: ``data['H_0to1']`` (B, 3, 3) mapping pixels of image 0
    to image 1 (``data['H_1to0']`` optional); else ``depth0``/``depth1`` (B, H, W), ``K0``/``K1``
    (B, 3, 3), ``T_0to1`` (B, 3|4, 4) and optionally ``T_1to0`` (default: its inverse).

    Writes:
        ``conf_matrix_gt`` (B, L0, L1) float32 0/1; ``spv_b_ids``, ``spv_i_ids``,
        ``spv_j_ids`` (K,) int64; ``spv_w_pt0_i`` (B, L0, 2) float32, the warped keypoints of
        image 0 in image 1's pixels; ``spv_pt1_i`` (B, L1, 2) image 1's keypoints;
        ``spv_valid0`` (B, L0) bool, where the warp is defined (used by :func:`spvs_fine`).

    Args:
        data: the batch dict (``image0``/``image1`` (B, 1, H, W) and the ground truth).
        config: the host's config (its coarse stride); None = defaults.
    """
    _config(config)
    image0, image1 = data["image0"], data["image1"]
    check_tensor("data['image0']", image0, (None, 1, None, None))
    check_tensor("data['image1']", image1, (image0.shape[0], 1, None, None))
    device = image0.device
    B, _, H0, W0 = image0.shape
    H1, W1 = image1.shape[-2:]
    s = COARSE_STRIDE
    hw0, hw1 = (H0 // s, W0 // s), (H1 // s, W1 // s)
    sc0 = _scales(data, "scale0", B, device) * s
    sc1 = _scales(data, "scale1", B, device) * s
    pt0 = _grid_points(hw0, 1.0, B, device) * sc0
    pt1 = _grid_points(hw1, 1.0, B, device) * sc1
    m0 = _bool_mask(data, "mask0", hw0, B)
    m1 = _bool_mask(data, "mask1", hw1, B)
    if data.get("H_0to1") is not None:
        H = data["H_0to1"]
        check_tensor("data['H_0to1']", H, (B, 3, 3), floating=True)
        H = H.double().to(device)
        H_inv = (
            data["H_1to0"].double().to(device)
            if data.get("H_1to0") is not None
            else torch.linalg.inv(H)
        )

        def _apply(Hm: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
            q = torch.cat([p, torch.ones_like(p[..., :1])], -1) @ Hm.transpose(1, 2)
            ok = q[..., 2] > 1e-12  # points sent behind the camera / to infinity are invalid
            z = torch.where(ok, q[..., 2], torch.ones_like(q[..., 2]))
            return q[..., :2] / z[..., None], ok

        w_pt0, ok0 = _apply(H, pt0)
        w_pt1, ok1 = _apply(H_inv, pt1)
    elif all(k in data for k in ("depth0", "depth1", "K0", "K1", "T_0to1")):
        T01 = _transform(data["T_0to1"], "T_0to1")
        if data.get("T_1to0") is not None:
            T10 = _transform(data["T_1to0"], "T_1to0")
        else:
            full = torch.eye(4, dtype=torch.float64, device=T01.device).repeat(B, 1, 1)
            full[:, :3] = T01[:, :3]
            T10 = torch.linalg.inv(full)
        ok0, w_pt0 = warp_kpts(pt0, data["depth0"], data["depth1"], T01, data["K0"], data["K1"])
        ok1, w_pt1 = warp_kpts(pt1, data["depth1"], data["depth0"], T10, data["K1"], data["K0"])
    else:
        raise ValueError(
            "data: spvs_coarse needs 'H_0to1' (B, 3, 3), or 'depth0', 'depth1', 'K0', 'K1' and "
            "'T_0to1' for depth-and-pose supervision"
        )
    if m0 is not None:
        ok0 = ok0 & m0.reshape(B, -1)
    if m1 is not None:
        ok1 = ok1 & m1.reshape(B, -1)
    near1, okn1 = _nearest_cells(w_pt0, ok0, sc1, hw1, m1)  # image 0 cell -> image 1 cell
    near0, okn0 = _nearest_cells(w_pt1, ok1, sc0, hw0, m0)  # image 1 cell -> image 0 cell
    loop = torch.gather(near0, 1, near1)
    back_ok = torch.gather(okn0, 1, near1)
    L0 = hw0[0] * hw0[1]
    correct = okn1 & back_ok & (loop == torch.arange(L0, device=device)[None])
    b_ids, i_ids = torch.where(correct)
    j_ids = near1[b_ids, i_ids]
    conf_gt = torch.zeros(B, L0, hw1[0] * hw1[1], device=device)
    conf_gt[b_ids, i_ids, j_ids] = 1.0
    data.update({
        "conf_matrix_gt": conf_gt,
        "spv_b_ids": b_ids, "spv_i_ids": i_ids, "spv_j_ids": j_ids,
        "spv_w_pt0_i": w_pt0.float(), "spv_pt1_i": pt1.float(), "spv_valid0": ok0,
    })  # fmt: skip


@torch.no_grad()
def spvs_fine(data: MutableMapping[str, Any], config: Optional[ELoFTRHostConfig] = None) -> None:
    """Fine ground truth for the samples ``b_ids / i_ids / j_ids`` of the last forward.

    ``expec_f_gt = (w(p0) - p1) / ((W // 2) * stride_f * scale1)``: where the coarse keypoint
    ``p0`` of image 0 truly lands, relative to the centre ``p1`` of window 1, in the window
    units of ``data['expec_f']``. Needs :func:`spvs_coarse`'s ``spv_w_pt0_i``, ``spv_pt1_i``
    and ``spv_valid0``.

    Writes:
        ``expec_f_gt`` (M', 2) float32 and ``spv_fine_valid`` (M',) bool (defined warp and
        ``|expec_f_gt|_inf < fine_correct_thr``).
    """
    config = _config(config)
    for key in ("spv_w_pt0_i", "spv_pt1_i", "spv_valid0", "b_ids", "i_ids", "j_ids"):
        if key not in data:
            raise ValueError(
                f"data: spvs_fine needs {key!r} (run spvs_coarse before the host's forward)"
            )
    b, i, j = data["b_ids"], data["i_ids"], data["j_ids"]
    w_pt0 = data["spv_w_pt0_i"][b, i].double()
    pt1 = data["spv_pt1_i"][b, j].double()
    scale = (config.fine_window // 2) * config.fine_stride
    if "scale1" in data:
        unit = scale * data["scale1"][b].double().reshape(b.shape[0], -1)
    else:
        unit = torch.full_like(pt1, float(scale))
    gt = (w_pt0 - pt1) / unit
    finite = torch.isfinite(gt).all(-1)
    gt = torch.where(finite[:, None], gt, torch.zeros_like(gt))
    valid = data["spv_valid0"][b, i] & finite
    valid = valid & (gt.abs().amax(-1) < config.fine_correct_thr)
    data["expec_f_gt"] = gt.float()
    data["spv_fine_valid"] = valid


# ----- loss ---------------------------------------------------------------------------------------
class ELoFTRHostLoss(nn.Module):
    """ELoFTR's ``LoFTRLoss`` interface: ``forward(data)`` writes ``loss`` and ``loss_scalars``.

    ``loss = coarse_weight * focal(conf_matrix, conf_matrix_gt, masks) + fine_weight * L2``:
    the focal loss of :func:`diffreg_plugin.losses.focal_loss` (mean over ground-truth matches
    plus mean over the other valid entries; ELoFTR's dense supervision), and the mean squared
    error of ``expec_f`` against ``expec_f_gt`` over ``spv_fine_valid`` samples (ELoFTR's
    ``_compute_local_loss_l2``; 0, still in the graph, when there are none). The fine GT is
    computed here with :func:`spvs_fine` when ``data`` lacks it.

    Args:
        config: the host's config (loss weights, focal parameters, window); None = defaults.
    """

    def __init__(self, config: Optional[ELoFTRHostConfig] = None) -> None:
        super().__init__()
        self.config = _config(config)

    def forward(self, data: MutableMapping[str, Any]) -> None:
        cfg = self.config
        for key in ("conf_matrix", "conf_matrix_gt"):
            if key not in data:
                raise ValueError(f"data[{key!r}]: missing (run spvs_coarse, then the host)")
        conf = data["conf_matrix"]
        B = conf.shape[0]
        m0 = data.get("mask0")
        m1 = data.get("mask1")
        m0 = None if m0 is None else m0.reshape(B, -1).bool()
        m1 = None if m1 is None else m1.reshape(B, -1).bool()
        loss_c = focal_loss(
            conf, data["conf_matrix_gt"], m0, m1, alpha=cfg.focal_alpha, gamma=cfg.focal_gamma
        )
        expec = data.get("expec_f")
        if expec is None:
            raise ValueError("data['expec_f']: missing (the host's fine stage did not run)")
        if "expec_f_gt" not in data or data["expec_f_gt"].shape[0] != expec.shape[0]:
            spvs_fine(data, cfg)
        gt, valid = data["expec_f_gt"].to(expec), data["spv_fine_valid"]
        sq = ((expec - gt) ** 2).sum(-1)
        loss_f = torch.where(valid, sq, torch.zeros_like(sq)).sum() / valid.sum().clamp_min(1)
        loss = cfg.coarse_weight * loss_c + cfg.fine_weight * loss_f
        data["loss"] = loss
        data["loss_scalars"] = {
            "loss_c": loss_c.detach().clone().cpu(),
            "loss_f": loss_f.detach().clone().cpu(),
            "loss": loss.detach().clone().cpu(),
        }


# ----- training and inference helpers -------------------------------------------------------------
def training_step(
    host: ELoFTRHost,
    loss_fn: nn.Module,
    data: MutableMapping[str, Any],
    optimizer: Optional[torch.optim.Optimizer] = None,
    clip: Optional[float] = 1.0,
) -> dict[str, float]:
    """One step in ELoFTR's Lightning order: spvs_coarse -> host -> (spvs_fine) loss -> update.

    Args:
        host: the matcher (wrapped or not).
        loss_fn: its loss module (``forward(data)`` writing ``data['loss']``).
        data: a batch (images and ground truth); written into.
        optimizer: when given, ``zero_grad``, ``backward``, clip, ``step``.
        clip: gradient-norm clip (None = none).

    Returns:
        ``data['loss_scalars']`` as floats.
    """
    spvs_coarse(data, host.config)
    host(data)
    loss_fn(data)
    if optimizer is not None:
        optimizer.zero_grad(set_to_none=True)
        data["loss"].backward()
        if clip is not None:  # a wrapped host's head apart from the host (see clip_grad_norm_)
            params = [p for g in optimizer.param_groups for p in g["params"]]
            clip_grad_norm_(host, clip, params)
        optimizer.step()
    return {k: float(v) for k, v in data["loss_scalars"].items()}


def train_host(
    host: ELoFTRHost,
    loss_fn: nn.Module,
    batches: Union[Iterable[MutableMapping[str, Any]], Callable[[int], MutableMapping[str, Any]]],
    steps: int,
    lr: float = 1e-3,
    weight_decay: float = 1e-2,
    warmup: int = 30,
    clip: Optional[float] = 1.0,
    callback: Optional[Callable[[int, dict], None]] = None,
) -> list[dict[str, float]]:
    """The recipe that worked on this machine: AdamW, linear warm-up, cosine decay, clipping.

    Build (and wrap) the host before calling: the optimizer is created here from
    ``host.parameters()`` (the diffusion head included when wrapped) plus ``loss_fn``'s.

    Args:
        host, loss_fn: the matcher and its loss module.
        batches: an iterable of batches, or a function ``step -> batch``.
        steps: optimisation steps.
        lr, weight_decay: AdamW. warmup: linear warm-up steps. clip: gradient-norm clip.
        callback: called as ``callback(step, scalars)`` after each step.

    Returns:
        The loss scalars of every step (also ``'time_s'``, the step's wall-clock).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps: expected an int >= 0, got {steps!r}")
    params = [p for p in list(host.parameters()) + list(loss_fn.parameters()) if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    warm = max(int(warmup), 0)

    def factor(k: int) -> float:
        if k < warm:
            return (k + 1) / warm
        return 0.5 * (1.0 + math.cos(math.pi * (k - warm) / max(steps - warm, 1)))

    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    source = batches if callable(batches) else iter(batches)
    host.train()
    loss_fn.train()
    history = []
    for k in range(steps):
        data = source(k) if callable(source) else next(source)
        start = time.perf_counter()
        scalars = training_step(host, loss_fn, data, optimizer, clip)
        schedule.step()
        scalars["time_s"] = time.perf_counter() - start
        history.append(scalars)
        if callback is not None:
            callback(k, scalars)
    return history


@torch.no_grad()
def match_pair(
    host: ELoFTRHost,
    image0: Tensor,
    image1: Tensor,
    threshold: Optional[float] = None,
) -> dict[str, Tensor]:
    """Inference on one pair (the host in eval mode for the call; restored after).

    Args:
        host: the matcher.
        image0, image1: grayscale (H, W), (1, H, W) or (1, 1, H, W), floating, any size of at
            least 1 x 1: padded to multiples of 32 with the padding masks set (matches never
            fall in the padding).
        threshold: coarse threshold for this call, a finite number (None =
            ``coarse_matching.thr``).

    Returns:
        The batch dict after the forward: ``mkpts0_f``, ``mkpts1_f`` (M, 2), ``mconf`` (M,),
        ``mkpts0_c``, ``mkpts1_c``, ``conf_matrix``, ...

    Raises:
        ValueError / TypeError naming ``image0`` / ``image1`` / ``threshold``: colour images
        (3 or 4 channels, with a conversion hint), a batch of more than one pair, an integer
        dtype, an empty side, NaN / Inf pixels; a threshold that is not a finite number.

    Documented outcomes (no error, no NaN): images smaller than a few coarse cells (anything
    under 8 x 8 pixels is one cell; with ``border_rm=1`` a side needs at least 3 cells, 17+
    pixels) and constant images give no matches: ``mkpts*`` (0, 2), ``mconf`` (0,).
    """
    if threshold is not None and (
        isinstance(threshold, bool)
        or not isinstance(threshold, (int, float))
        or not math.isfinite(threshold)
    ):
        raise ValueError(f"threshold: expected a finite number or None, got {threshold!r}")
    images = []
    for name, img in (("image0", image0), ("image1", image1)):
        if isinstance(img, Tensor) and img.dim() == 2:
            img = img[None, None]
        if isinstance(img, Tensor) and img.dim() == 3:
            img = img[None]
        _check_channels(name, img, "(H, W), (1, H, W) or (1, 1, H, W)")
        check_tensor(name, img, (1, 1, None, None), floating=True)
        if img.shape[-2] == 0 or img.shape[-1] == 0:
            raise ValueError(
                f"{name}: expected an image of at least 1 x 1 pixels, got {tuple(img.shape)}"
            )
        check_tensor(name, img, (1, 1, None, None), finite=True)
        images.append(img)
    was_training = host.training
    saved_thr = host.coarse_matching.thr
    host.eval()
    try:
        if threshold is not None:
            host.coarse_matching.thr = float(threshold)
        (p0, m0), (p1, m1) = (pad_to_multiple(img) for img in images)
        data: dict[str, Any] = {"image0": p0, "image1": p1}
        if not (bool(m0.all()) and bool(m1.all())):
            data.update({"mask0": m0, "mask1": m1})
        host(data)
    finally:
        host.coarse_matching.thr = saved_thr
        host.train(was_training)
    return data
