"""Adapter for Lepard-style point cloud matchers (rabbityl/lepard and hosts with its interface).

Lepard's pipeline calls its coarse matcher as

``conf_matrix, coarse_match = model.coarse_matching(src_feats, tgt_feats, src_pe, tgt_pe,
src_mask, tgt_mask, data, pe_type=...)``

with features (B, N, C), rotary codes (B, N, C, 2), bool masks (True = valid) and the batch dict
``data``, which already holds the coarse superpoints ``data['s_pcd']`` / ``data['t_pcd']``
(B, N, 3) and, in training and validation, the ground truth ``data['coarse_matches']``: one
(2, K) index tensor per item (row 0 source index, row 1 target index). ``coarse_match`` is the
(K, 3) index ``[b, src, tgt]`` of the matches that ``Matching.get_match(conf_matrix, thr,
mutual=True) -> (index, mconf, mask)`` reads off the matrix. The pipeline then stores both as
``data['conf_matrix_pred']`` / ``data['coarse_match_pred']``, and its Procrustes layer, its loss
module (``MatchMotionLoss(data) -> {'loss': ..., ...}``, whose ``'loss'`` the trainer
back-propagates) and its tester read them from there.

The adapter hooks ``coarse_matching`` (the name is configurable):

- condition: ``feats0/feats1`` = the matcher's input features (not detached: the diffusion loss
  trains the host's backbone and transformer too), ``mask0/mask1`` = its masks,
  ``pos0/pos1`` = ``data['s_pcd']`` / ``data['t_pcd']``, ``prior`` = the host's ``conf_matrix``
  (detached); the rotary codes travel in ``cond.extras['src_pe'/'tgt_pe']`` for heads that want
  them, and the views (``data['src_pcd_list']`` / ``['tgt_pcd_list']``, when present) are
  ``cond.views`` for the ``rigid_fitness`` and ``flow_fitness`` scorers;
- ground truth: ``data['coarse_matches']`` as a dense 0/1 (B, M, N) matrix; no key, no loss;
- training: the diffusion loss is added to the loss module's ``'loss'`` and reported, detached,
  under ``'loss_diffreg'`` (wrap with ``loss_module=<the MatchMotionLoss instance>``: in
  Lepard's trainer the loss module is not a submodule of the model);
- evaluation "replace": the refined matrix replaces ``conf_matrix`` and the matches are
  re-derived with the host's own ``get_match``; the hook returns the new
  ``(conf_matrix, coarse_match)``, so the pipeline's later stages use them;
- evaluation "shadow": the host's output is untouched; the refined matrix and its matches go to
  ``data['conf_matrix_diffreg']`` / ``data['coarse_match_diffreg']`` (and the wrap state).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, MutableMapping, Sequence
from typing import Any, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin.adapter import (
    Adapter,
    HostCheckError,
    TapData,
    bind_arguments,
    resolve_submodule,
)
from diffreg_plugin.condition import MatchingCondition, Views
from diffreg_plugin.registry import ADAPTERS
from diffreg_plugin.sampling import SampleOutput

__all__ = ["LepardAdapter", "LEPARD_MATCHING_PARAMS", "coarse_matches_to_matrix"]

#: The parameters of Lepard's ``Matching.forward``, in order.
LEPARD_MATCHING_PARAMS = (
    "src_feats", "tgt_feats", "src_pe", "tgt_pe", "src_mask", "tgt_mask", "data",
)  # fmt: skip


def coarse_matches_to_matrix(
    matches: Sequence[Any], B: int, M: int, N: int, device: Optional[torch.device] = None
) -> Tensor:
    """Dense 0/1 ground truth from Lepard's per-item match lists.

    Args:
        matches: a sequence of B index tensors (or arrays), each (2, K_b) integer: row 0 the
            source superpoint index in [0, M), row 1 the target index in [0, N).
        B, M, N: batch size and the padded superpoint counts of the two sides.
        device: device of the result (default: that of the first tensor, else CPU).

    Returns:
        (B, M, N) bool, True at the listed pairs.

    Raises:
        ValueError / TypeError: wrong length, shape, dtype or an index out of range; the message
            names ``data['coarse_matches'][b]``.
    """
    name = "data['coarse_matches']"
    if isinstance(matches, (Tensor, str, bytes)) or not isinstance(matches, Sequence):
        raise TypeError(
            f"{name}: expected a list of B={B} (2, K) index tensors, got {type(matches).__name__}"
        )
    if len(matches) != B:
        raise ValueError(f"{name}: expected {B} entries (one per item), got {len(matches)}")
    if device is None:
        first = next((m for m in matches if isinstance(m, Tensor)), None)
        device = first.device if first is not None else torch.device("cpu")
    target = torch.zeros(B, M, N, dtype=torch.bool, device=device)
    for b, item in enumerate(matches):
        where = f"{name}[{b}]"
        try:
            idx = torch.as_tensor(item, device=device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(
                f"{where}: expected a (2, K) index tensor, got {type(item).__name__}"
            ) from exc
        if idx.dim() != 2 or idx.shape[0] != 2:
            raise ValueError(f"{where}: expected shape (2, K), got {tuple(idx.shape)}")
        if idx.dtype == torch.bool or idx.is_floating_point() or idx.is_complex():
            raise ValueError(f"{where}: expected an integer tensor, got dtype {idx.dtype}")
        if idx.shape[1] == 0:
            continue
        idx = idx.long()
        lo = int(idx.min())
        if lo < 0 or int(idx[0].max()) >= M or int(idx[1].max()) >= N:
            raise ValueError(
                f"{where}: indices out of range: source indices must lie in [0, {M}) and target "
                f"indices in [0, {N}), got source [{int(idx[0].min())}, {int(idx[0].max())}] and "
                f"target [{int(idx[1].min())}, {int(idx[1].max())}]"
            )
        target[b, idx[0], idx[1]] = True
    return target


@ADAPTERS.register("lepard")
class LepardAdapter(Adapter):
    """Attach a denoising head to Lepard's ``coarse_matching`` (see the module docstring).

    Args:
        tap: dotted name of the Matching submodule (Lepard: ``"coarse_matching"``).
        threshold: confidence threshold handed to ``get_match`` when matches are re-derived from
            the refined matrix; None = the matcher's own ``confidence_threshold`` (read at every
            call, so a changed host setting is followed). The head's Sinkhorn matrix is scaled
            differently from a dual-softmax matrix: tune it here if needed.
        mutual: passed to ``get_match`` as ``mutual=``; None = the method's default (Lepard:
            True), exactly as the host's own forward calls it.
        gt_key: the key of the ground-truth match lists in ``data``.
        shadow_key, shadow_match_key: where eval_mode "shadow" stores the refined matrix and
            its matches in ``data``.
        loss_key: the key that reports the (detached) diffusion loss in the loss dict.
    """

    name = "lepard"

    def __init__(
        self,
        tap: str = "coarse_matching",
        *,
        threshold: Optional[float] = None,
        mutual: Optional[bool] = None,
        gt_key: str = "coarse_matches",
        shadow_key: str = "conf_matrix_diffreg",
        shadow_match_key: str = "coarse_match_diffreg",
        loss_key: str = "loss_diffreg",
    ) -> None:
        if not isinstance(tap, str):
            raise TypeError(f"tap: expected a dotted submodule name, got {type(tap).__name__}")
        if threshold is not None and (
            isinstance(threshold, bool) or not isinstance(threshold, (int, float))
        ):
            raise TypeError(f"threshold: expected None or a float, got {type(threshold).__name__}")
        if mutual is not None and not isinstance(mutual, bool):
            raise TypeError(f"mutual: expected None or a bool, got {type(mutual).__name__}")
        for arg, value in (
            ("gt_key", gt_key), ("shadow_key", shadow_key),
            ("shadow_match_key", shadow_match_key), ("loss_key", loss_key),
        ):  # fmt: skip
            if not isinstance(value, str) or not value:
                raise TypeError(f"{arg}: expected a non-empty str, got {value!r}")
        if loss_key == "loss":
            raise ValueError("loss_key: must differ from 'loss' (the host's total)")
        self.taps = (tap,)
        self.expected_params = {tap: LEPARD_MATCHING_PARAMS}
        self.threshold = None if threshold is None else float(threshold)
        self.mutual = mutual
        self.gt_key = gt_key
        self.shadow_key = shadow_key
        self.shadow_match_key = shadow_match_key
        self.loss_key = loss_key

    # ----- checks ------------------------------------------------------------------------------
    def check_host(self, host: nn.Module) -> None:
        """The tap exists, takes Lepard's parameters in order and has ``get_match``.

        Raises:
            HostCheckError: with the tap's name and the signature that was found.
        """
        super().check_host(host)
        tap = self.taps[0]
        module = resolve_submodule(host, tap, what=f"{self.name} adapter tap")
        get_match = getattr(module, "get_match", None)
        where = f"{self.name} adapter tap {tap!r} ({type(module).__name__})"
        if not callable(get_match):
            raise HostCheckError(
                f"{where}: has no get_match(conf_matrix, thr, mutual=True) method; the adapter "
                "re-derives the matches of the refined matrix with it"
            )
        try:
            inspect.signature(get_match).bind(None, None)
        except TypeError as exc:
            raise HostCheckError(
                f"{where}: get_match{inspect.signature(get_match)} cannot be called as "
                "get_match(conf_matrix, thr)"
            ) from exc
        except ValueError:  # no signature to inspect (C extension): trust it
            pass
        if self.threshold is None and not isinstance(
            getattr(module, "confidence_threshold", None), (int, float)
        ):
            raise HostCheckError(
                f"{where}: has no numeric confidence_threshold; pass threshold= to the adapter"
            )

    # ----- the three conversions ---------------------------------------------------------------
    def extract(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> TapData:
        """Condition and ground truth from one ``coarse_matching`` call.

        Returns:
            TapData(cond, target, context={'data': data}); target is the (B, M, N) bool ground
            truth in training mode (None without ``data[gt_key]``) and None in evaluation.

        Raises:
            ValueError / TypeError: ``data`` lacks ``s_pcd`` / ``t_pcd`` or holds malformed
                ground truth; the output is not ``(conf_matrix, coarse_match)``.
        """
        a = bind_arguments(module, args, kwargs)
        data = a["data"]
        if not isinstance(data, Mapping):
            raise TypeError(
                f"{self.name} adapter: the matcher's data argument must be Lepard's batch dict, "
                f"got {type(data).__name__}"
            )
        feats0, feats1 = a["src_feats"], a["tgt_feats"]
        conf = _conf_of(output)
        pos = {}
        for key in ("s_pcd", "t_pcd"):
            if key not in data:
                raise ValueError(
                    f"{self.name} adapter: data[{key!r}] is missing; Lepard's pipeline stores the "
                    "coarse superpoints (B, N, 3) there before calling coarse_matching"
                )
            pos[key] = data[key]
        mask0 = _as_bool_mask(a["src_mask"])
        mask1 = _as_bool_mask(a["tgt_mask"])
        prior = conf.detach().to(feats0.dtype)
        if mask0 is not None and mask1 is not None:
            prior = prior.masked_fill(~(mask0[:, :, None] & mask1[:, None, :]), 0.0)
        # an item with no valid point gives NaN in a -inf-masked dual softmax
        prior = torch.nan_to_num(prior, nan=0.0, posinf=0.0, neginf=0.0)
        extras = {k: a[k] for k in ("src_pe", "tgt_pe") if isinstance(a[k], Tensor)}
        views = None
        if "src_pcd_list" in data and "tgt_pcd_list" in data:  # the views, for the fitness scorers
            views = Views(tuple(data["src_pcd_list"]), tuple(data["tgt_pcd_list"]))
        cond = MatchingCondition(
            feats0, feats1, mask0, mask1,
            pos0=pos["s_pcd"].to(feats0.dtype), pos1=pos["t_pcd"].to(feats0.dtype),
            prior=prior, extras=extras, views=views,
        )  # fmt: skip
        B, M, N = cond.shape
        gt = data.get(self.gt_key) if module.training else None  # evaluation needs no target
        target = None if gt is None else coarse_matches_to_matrix(gt, B, M, N, cond.device)
        return TapData(cond, target, {"data": data})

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
        """Replace: return ``(refined conf_matrix, get_match(refined)[0])``; shadow: store them.

        Returns:
            The new output tuple in "replace" mode (its type and any further elements kept);
            None in "shadow" mode, after writing ``data[shadow_key]`` and
            ``data[shadow_match_key]``.
        """
        conf = _conf_of(output)
        matrix = sample.matrix.to(conf.dtype)
        matches = self._get_match(module, matrix, output)
        if mode == "shadow":
            data = tap.context["data"] if isinstance(tap.context, Mapping) else None
            if isinstance(data, MutableMapping):
                data[self.shadow_key] = matrix
                data[self.shadow_match_key] = matches
            return None
        rest = tuple(output[2:])
        new = (matrix, matches) + rest
        return new if isinstance(output, tuple) else type(output)(new)

    def _get_match(self, module: nn.Module, matrix: Tensor, output: Any) -> Tensor:
        """The host's own read-out: ``module.get_match(matrix, thr[, mutual=])[0]``."""
        B, M, N = matrix.shape
        if M == 0 or N == 0:  # max over an empty dim fails; nothing can match anyway
            like = output[1] if isinstance(output[1], Tensor) else None
            dtype = like.dtype if like is not None else torch.int64
            return torch.zeros(0, 3, dtype=dtype, device=matrix.device)
        thr = self.threshold if self.threshold is not None else module.confidence_threshold
        kwargs = {} if self.mutual is None else {"mutual": self.mutual}
        found = module.get_match(matrix, thr, **kwargs)
        return found[0] if isinstance(found, (tuple, list)) else found

    def __repr__(self) -> str:
        return f"LepardAdapter(tap={self.taps[0]!r}, threshold={self.threshold!r})"


def _conf_of(output: Any) -> Tensor:
    """The conf_matrix of Lepard's ``(conf_matrix, coarse_match)`` output."""
    if (
        not isinstance(output, (tuple, list))
        or len(output) < 2
        or not isinstance(output[0], Tensor)
        or output[0].dim() != 3
    ):
        got = type(output).__name__
        if isinstance(output, (tuple, list)):
            got += f" of {len(output)} element(s)"
        raise TypeError(
            "lepard adapter: coarse_matching must return (conf_matrix (B, M, N), coarse_match "
            f"(K, 3)), got {got}"
        )
    return output[0]


def _as_bool_mask(mask: Optional[Tensor]) -> Optional[Tensor]:
    """Lepard's masks are bool; 0/1 integer or float masks are read as ``mask != 0``."""
    if mask is None or not isinstance(mask, Tensor) or mask.dtype == torch.bool:
        return mask
    return mask != 0
