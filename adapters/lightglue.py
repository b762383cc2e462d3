"""Adapter for kornia's LightGlue (``kornia.feature.LightGlue``; cvg/LightGlue's interface).

LightGlue matches two sets of local features: ``forward(data)`` with ``data["image0"]`` /
``data["image1"]`` dicts holding ``keypoints`` (B, M, 2) pixels (x, y), ``descriptors``
(B, M, D) and ``image_size`` (B, 2) as (w, h) (or an ``image`` (B, C, H, W)). After its
``n_layers`` transformer layers, ``log_assignment[n_layers - 1]`` (a ``MatchAssignment``,
``forward(desc0, desc1) -> (scores, sim)``) turns the last layer's descriptors into the log
assignment ``scores`` (B, M + 1, N + 1) (a dual softmax times the two matchabilities, the last
row and column are the log "unmatched" probabilities); ``filter_matches(scores,
filter_threshold)`` reads the mutual maxima above the threshold into ``matches0`` (B, M),
``matches1``, ``matching_scores0/1``, and the lists ``matches`` / ``scores``.

What the adapter reads and writes:

- input tap ``""`` (the host's input, before it runs): the keypoints, image sizes and, in
  training, the ground truth ``data[gt_key]`` (default ``"gt_matches0"``, glue-factory's
  convention: (B, M) int, the index of each keypoint's partner in image 1, negative = none).
- tap ``log_assignment.{n_layers - 1}``: condition ``feats0 = desc0`` (B, M, D), ``feats1 =
  desc1`` (B, N, D) (the last layer's descriptors, in the graph), ``pos0`` / ``pos1`` the
  keypoints normalised as LightGlue does (centred, divided by half the longer image side),
  ``prior = exp(scores[:, :M, :N])`` (the host's assignment without its dustbin).
- evaluation, ``eval_mode="replace"``: the tap returns ``(log refined, sim)`` where ``log
  refined`` is the head's matrix (B, M, N) with a dustbin row and column of ``1 - mass``, so
  LightGlue's own ``filter_matches`` and threshold produce ``matches``, ``scores``,
  ``matches0/1`` and ``matching_scores0/1`` in its format. ``"shadow"``: the host's output is
  kept and the refined values are added to its output dict with the suffix ``shadow_suffix``
  (``log_assignment_diffreg``, ``matches0_diffreg``, ...).

LightGlue's early stopping (``depth_confidence > 0``) takes the assignment of an earlier layer
and its point pruning (``width_confidence > 0``) drops keypoints between layers: the adapter
requires both off (``LightGlue(..., depth_confidence=-1, width_confidence=-1)``) and says so
when wrapping.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
from typing import Any, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin.adapter import Adapter, HostCheckError, TapData, bind_arguments, host_condition
from diffreg_plugin.registry import ADAPTERS
from diffreg_plugin.sampling import SampleOutput

__all__ = [
    "LightGlueAdapter",
    "gt_assignment",
    "gt_matches_from_homography",
    "log_assignment_with_dustbin",
]


def gt_assignment(gt_matches0: Tensor, N: int) -> Tensor:
    """(B, M) partner indices (negative = none) as a 0/1 matrix (B, M, N), float32."""
    B, M = gt_matches0.shape
    target = gt_matches0.new_zeros(B, M, N + 1, dtype=torch.float32)
    index = torch.where(gt_matches0 >= 0, gt_matches0, N).long()
    return target.scatter_(2, index[..., None], 1.0)[..., :N]


def log_assignment_with_dustbin(matrix: Tensor) -> Tensor:
    """A (B, M, N) assignment in [0, 1] as LightGlue's log assignment (B, M + 1, N + 1).

    The last column holds ``log(1 - row mass)``, the last row ``log(1 - column mass)`` (the
    probability of staying unmatched), the corner 0, as ``sigmoid_log_double_softmax`` lays
    them out; entries are clamped to the dtype's smallest normal number before the log, so an
    exact 0 gives a very negative value, never -inf.
    """
    B, M, N = matrix.shape
    tiny = torch.finfo(matrix.dtype).tiny
    full = matrix.new_zeros(B, M + 1, N + 1)
    full[:, :M, :N] = matrix.clamp_min(tiny).log()
    full[:, :M, N] = (1 - matrix.sum(2)).clamp_min(tiny).log()
    full[:, M, :N] = (1 - matrix.sum(1)).clamp_min(tiny).log()
    return full


def gt_matches_from_homography(
    kpts0: Tensor, kpts1: Tensor, H: Tensor, threshold: float = 3.0
) -> Tensor:
    """Ground-truth partners of keypoints under a homography (glue-factory's ``gt_matches0``).

    Keypoint i of image 0 is matched to keypoint j of image 1 when j is i's nearest neighbour
    after warping (``H`` maps image-0 pixels to image 1), i is j's nearest neighbour after the
    inverse warp, and both distances are below ``threshold`` pixels.

    Args:
        kpts0: (B, M, 2) pixels (x, y). kpts1: (B, N, 2). H: (B, 3, 3) or (3, 3).
        threshold: the reprojection distance in pixels.

    Returns:
        (B, M) int64: the partner's index in image 1, or -1.
    """
    if H.dim() == 2:
        H = H.expand(kpts0.shape[0], 3, 3)
    H = H.to(torch.float64)

    def warp(points: Tensor, homography: Tensor) -> Tensor:
        p = torch.cat([points.double(), torch.ones_like(points[..., :1]).double()], -1)
        q = p @ homography.transpose(1, 2)
        return q[..., :2] / q[..., 2:].clamp_min(1e-12)

    B, M, _ = kpts0.shape
    if M == 0 or kpts1.shape[1] == 0:
        return torch.full((B, M), -1, dtype=torch.long, device=kpts0.device)
    d01 = torch.cdist(warp(kpts0, H), kpts1.double())  # (B, M, N) in image 1
    d10 = torch.cdist(kpts0.double(), warp(kpts1, torch.linalg.inv(H)))  # in image 0
    j = d01.argmin(2)
    i_back = d10.argmin(1).gather(1, j)
    close = (d01.gather(2, j[..., None])[..., 0] < threshold) & (
        d10.gather(2, j[..., None])[..., 0] < threshold
    )
    mutual = i_back == torch.arange(M, device=kpts0.device)[None]
    return torch.where(close & mutual, j, torch.full_like(j, -1))


@ADAPTERS.register("lightglue")
class LightGlueAdapter(Adapter):
    """Attach a denoising head to ``kornia.feature.LightGlue`` (see the module docstring).

    Args:
        gt_key: the key of ``data`` holding the ground truth (B, M) partner indices (negative =
            no partner); absent = no diffusion loss for that batch.
        shadow_suffix: eval_mode "shadow" adds the refined results to the output dict under the
            host's key names plus this suffix.
        loss_key: the key reporting the detached diffusion loss in a loss dict.

    The tap (the last ``MatchAssignment``) is found when wrapping, from ``conf.n_layers``.
    """

    name = "lightglue"
    input_taps = ("",)

    def __init__(
        self,
        gt_key: str = "gt_matches0",
        *,
        shadow_suffix: str = "_diffreg",
        loss_key: str = "loss_diffreg",
    ) -> None:
        for arg, value in (("gt_key", gt_key), ("shadow_suffix", shadow_suffix),
                           ("loss_key", loss_key)):  # fmt: skip
            if not isinstance(value, str) or not value:
                raise TypeError(f"{arg}: expected a non-empty str, got {value!r}")
        if loss_key == "loss":
            raise ValueError("loss_key: must differ from 'loss' (the host's total)")
        self.gt_key = gt_key
        self.shadow_suffix = shadow_suffix
        self.loss_key = loss_key
        self.taps = ("log_assignment.0",)  # the real layer is set by check_host
        self._data: Optional[Mapping] = None  # the host's input of the current forward
        self._shadow: Optional[dict] = None

    # ----- checks ------------------------------------------------------------------------------
    def check_host(self, host: nn.Module) -> None:
        """The host is LightGlue-like, with early stopping and point pruning off.

        Raises:
            HostCheckError: no ``conf`` with ``n_layers``, no ``log_assignment`` list of that
                length, or ``depth_confidence`` / ``width_confidence`` enabled.
        """
        conf = getattr(host, "conf", None)
        layers = getattr(conf, "n_layers", None)
        heads = getattr(host, "log_assignment", None)
        if not isinstance(layers, int) or not isinstance(heads, nn.ModuleList):
            raise HostCheckError(
                f"{self.name} adapter: {type(host).__name__} has no submodule 'log_assignment' "
                "(a ModuleList, one MatchAssignment per layer) or no conf.n_layers: it is not "
                "LightGlue-like (kornia.feature.LightGlue)"
            )
        if len(heads) != layers or layers < 1:
            raise HostCheckError(
                f"{self.name} adapter: log_assignment has {len(heads)} modules, conf.n_layers "
                f"is {layers}"
            )
        on = [
            f"{key}={getattr(conf, key)}"
            for key in ("depth_confidence", "width_confidence")
            if getattr(conf, key, -1) > 0
        ]
        if on:
            raise HostCheckError(
                f"{self.name} adapter: {', '.join(on)}: early stopping takes an earlier layer's "
                "assignment and point pruning drops keypoints, so the head would see another "
                "matrix than LightGlue returns; build the host with depth_confidence=-1 and "
                "width_confidence=-1"
            )
        self.taps = (f"log_assignment.{layers - 1}", "")
        self.expected_params = {self.taps[0]: ("desc0", "desc1")}
        super().check_host(host)

    def active(self, tap: str, training: bool) -> bool:
        return tap != "" or not training  # the host's output dict: only for shadow results

    # ----- conversions -------------------------------------------------------------------------
    def observe(self, tap: str, module: nn.Module, args: tuple, kwargs: dict) -> None:
        data = bind_arguments(module, args, kwargs).get("data")
        self._data = data if isinstance(data, Mapping) else None
        self._shadow = None

    def extract(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> Any:
        if isinstance(output, MutableMapping):  # tap "": the host's output dict
            if self._shadow is not None:
                self._add_shadow(module, output)
            return None
        if self._data is None:
            raise ValueError(
                f"{self.name} adapter: the host's input was not seen; call the wrapped host "
                "itself, forward(data) with data['image0'] / data['image1']"
            )
        desc0, desc1 = bind_arguments(module, args, kwargs).values()
        scores = output[0]
        B, M, N = desc0.shape[0], desc0.shape[1], desc1.shape[1]
        pos0, pos1 = (self._positions(side, length) for side, length in ((0, M), (1, N)))
        cond = host_condition(
            {"feats0": ("descriptors of image0", "the last layer's output"),
             "pos0": ("keypoints of image0", "check data['image0']['keypoints']"),
             "pos1": ("keypoints of image1", "check data['image1']['keypoints']")},
            desc0, desc1, pos0=pos0.to(desc0.dtype), pos1=pos1.to(desc0.dtype),
            prior=scores[:, :M, :N].detach().exp(),
        )  # fmt: skip
        target = self._target(B, M, N, desc0.device) if module.training else None
        return TapData(cond, target, None)

    def _positions(self, side: int, length: int) -> Tensor:
        from kornia.feature.lightglue import normalize_keypoints

        image = self._data.get(f"image{side}")
        if not isinstance(image, Mapping) or "keypoints" not in image:
            raise ValueError(f"{self.name} adapter: data['image{side}']['keypoints'] missing")
        kpts = image["keypoints"]
        size = image.get("image_size")
        if size is None:
            if "image" not in image:
                raise ValueError(
                    f"{self.name} adapter: data['image{side}'] needs 'image_size' (B, 2) as "
                    "(w, h) or 'image'"
                )
            size = image["image"].shape[-2:][::-1]
        if kpts.shape[1] != length:
            raise ValueError(
                f"{self.name} adapter: data['image{side}']['keypoints'] has {kpts.shape[1]} "
                f"points, the descriptors {length}"
            )
        return normalize_keypoints(kpts, size)

    def _target(self, B: int, M: int, N: int, device: torch.device) -> Optional[Tensor]:
        gt = self._data.get(self.gt_key)
        if gt is None:
            return None
        if not isinstance(gt, Tensor) or gt.shape != (B, M) or gt.is_floating_point():
            raise ValueError(
                f"data[{self.gt_key!r}]: expected (B, M) = ({B}, {M}) int partner indices "
                f"(negative = no partner), got {getattr(gt, 'shape', type(gt).__name__)}"
            )
        if bool((gt >= N).any()):
            raise ValueError(f"data[{self.gt_key!r}]: an index is >= N = {N}")
        return gt_assignment(gt.to(device), N)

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
        """Replace: ``(log refined assignment with dustbins, sim)``; shadow: keep the output."""
        refined = log_assignment_with_dustbin(sample.matrix.to(output[0].dtype))
        if mode == "replace":
            return (refined, output[1])
        self._shadow = {"log_assignment": refined}
        return None

    def _add_shadow(self, host: nn.Module, output: MutableMapping) -> None:
        from kornia.feature.lightglue import filter_matches

        scores = self._shadow["log_assignment"]
        m0, m1, s0, s1 = filter_matches(scores, host.conf.filter_threshold)
        found = {"log_assignment": scores, "matches0": m0, "matches1": m1,
                 "matching_scores0": s0, "matching_scores1": s1}  # fmt: skip
        for key, value in found.items():
            output[key + self.shadow_suffix] = value
        self._shadow = None
