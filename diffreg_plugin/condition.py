"""The condition a host hands to a denoiser: features, masks, positions, its prior, its views.

The tensor conventions are those of :mod:`diffreg_plugin.api`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from diffreg_plugin._checks import check_finite, check_mask, check_same_device, check_tensor

__all__ = ["MatchingCondition", "Views"]


class Views(NamedTuple):
    """The full views of each pair: ``source[b]`` (P_b, 3) and ``target[b]`` (Q_b, 3) for item b.

    A named type, not a bare pair: with two items a bare ``(item 0's views, item 1's views)``
    would pass as ``(sources, targets)`` and silently swap clouds between items.
    """

    source: Sequence[Tensor]
    target: Sequence[Tensor]


@dataclasses.dataclass(frozen=True)
class MatchingCondition:
    """What the host knows about one batch of pairs; the denoiser is conditioned on it.

    Attributes:
        feats0: side-0 features, (B, M, C0).
        feats1: side-1 features, (B, N, C1).
        mask0: side-0 validity, (B, M) bool; None = all valid (filled in on construction).
        mask1: side-1 validity, (B, N) bool; None = all valid.
        pos0: side-0 positions, (B, M, D0), optional.
        pos1: side-1 positions, (B, N, D1), optional.
        prior: the host's own matching matrix, (B, M, N), optional (warm starts, priors).
        extras: anything else a specific denoiser needs (grid sizes, depth, ...).
        views: the full views of each pair, optional: a :class:`Views` ``(source, target)``
            of two sequences of B floating (P_b, 3) / (Q_b, 3) clouds in the frame and unit of
            ``pos0`` / ``pos1`` (any device; read on the CPU). The scorers that judge a chain
            on the views read them (``rigid_fitness``, ``flow_fitness``); the heads do not.
            The Lepard adapter fills them from Lepard's ``src_pcd_list`` / ``tgt_pcd_list``.
    """

    feats0: Tensor
    feats1: Tensor
    mask0: Optional[Tensor] = None
    mask1: Optional[Tensor] = None
    pos0: Optional[Tensor] = None
    pos1: Optional[Tensor] = None
    prior: Optional[Tensor] = None
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    views: Optional[Views] = None

    def __post_init__(self) -> None:
        sizes: dict = {}
        for name in ("feats0", "feats1", "mask0", "mask1", "pos0", "pos1", "prior"):
            value = getattr(self, name)
            if isinstance(value, Tensor) and value.is_meta:
                raise ValueError(
                    f"{name}: is on the meta device (shapes without data); move the condition's "
                    "tensors to a real device first"
                )
        check_tensor("feats0", self.feats0, ("B", "M", None), sizes=sizes, floating=True)
        check_tensor("feats1", self.feats1, ("B", "N", None), sizes=sizes, floating=True)
        check_same_device(
            feats0=self.feats0, feats1=self.feats1, mask0=self.mask0, mask1=self.mask1,
            pos0=self.pos0, pos1=self.pos1, prior=self.prior,
        )  # fmt: skip
        for name in ("feats0", "feats1"):
            check_tensor(name, getattr(self, name), ("B", None, None), sizes=sizes, finite=True)
        B, M, N = sizes["B"], sizes["M"], sizes["N"]
        device = self.feats0.device
        object.__setattr__(self, "mask0", check_mask("mask0", self.mask0, B, M, device))
        object.__setattr__(self, "mask1", check_mask("mask1", self.mask1, B, N, device))
        if self.pos0 is not None:
            check_tensor("pos0", self.pos0, (B, M, None), floating=True, finite=True)
        if self.pos1 is not None:
            check_tensor("pos1", self.pos1, (B, N, None), floating=True, finite=True)
        for name in ("pos0", "pos1"):
            pos = getattr(self, name)
            if pos is not None and pos.shape[-1] not in (2, 3):
                raise ValueError(f"{name}: expected (B, L, 2) or (B, L, 3), got {tuple(pos.shape)}")
        if self.prior is not None:
            check_tensor("prior", self.prior, (B, M, N), floating=True)
            check_finite("prior", self.prior)  # (B, M, N): one read, not an elementwise test
        if not isinstance(self.extras, Mapping):
            raise TypeError(f"extras: expected a mapping, got {type(self.extras).__name__}")
        if "clouds" in self.extras:
            raise ValueError(
                "extras['clouds']: the views of a pair are a field of the condition; pass "
                "views=Views(source=[...], target=[...]), one (P_b, 3) cloud per item on each side"
            )
        if self.views is not None:
            object.__setattr__(self, "views", _check_views(self.views, B))

    def repeat_items(self, k: int) -> MatchingCondition:
        """The condition with every item repeated ``k`` times in a row: item b becomes items
        ``b k .. b k + k - 1`` (batch B k). Tensor extras whose leading dimension is B are
        repeated the same way; other extras are shared as they are. The views of item b are
        shared by its k copies (the same tensors)."""
        B = self.batch_size

        def rep(x: Any) -> Any:
            if isinstance(x, Tensor) and x.dim() >= 1 and x.shape[0] == B:
                return x.repeat_interleave(k, dim=0)
            return x

        views = None
        if self.views is not None:
            views = Views(*(tuple(v for v in side for _ in range(k)) for side in self.views))
        return dataclasses.replace(
            self, **{f: rep(getattr(self, f)) for f in
                     ("feats0", "feats1", "mask0", "mask1", "pos0", "pos1", "prior")},
            extras={key: rep(value) for key, value in self.extras.items()}, views=views,
        )  # fmt: skip

    @property
    def batch_size(self) -> int:
        return self.feats0.shape[0]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(B, M, N) of the matching matrices for this condition."""
        return (self.feats0.shape[0], self.feats0.shape[1], self.feats1.shape[1])

    @property
    def pair_mask(self) -> Tensor:
        """(B, M, N) bool, True where both the row and the column are valid."""
        return self.mask0[:, :, None] & self.mask1[:, None, :]

    @property
    def device(self) -> torch.device:
        return self.feats0.device

    @property
    def dtype(self) -> torch.dtype:
        return self.feats0.dtype


def _check_views(views: Any, batch: int) -> Views:
    """``views`` as a :class:`Views` of B floating (P, 3) clouds per side; errors name it."""
    expected = f"expected Views(source=..., target=...), each B = {batch} floating (P_b, 3) clouds"
    if not isinstance(views, Views):
        raise ValueError(f"views: {expected}, got a {type(views).__name__}")
    out = []
    for side, clouds in zip(Views._fields, views):
        if isinstance(clouds, Tensor) or not isinstance(clouds, Sequence):
            raise ValueError(f"views.{side}: {expected}, got a {type(clouds).__name__}")
        if len(clouds) != batch:
            raise ValueError(f"views.{side}: {expected}, got {len(clouds)} cloud(s)")
        for b, cloud in enumerate(clouds):
            check_tensor(f"views.{side}[{b}]", cloud, (None, 3), floating=True)
        out.append(tuple(clouds))
    return Views(*out)
