"""``torch.compile`` for a denoiser's step, with M and N padded to static size buckets.

``compile_denoiser(head, buckets=(64, 128, 256, 512, 1024))`` changes ``head`` in place (as
``nn.Module.compile`` does, so ``state_dict`` keys, the optimizer, :func:`~diffreg_plugin.wrap`
and checkpoints are unaffected) and returns it: every later ``head(x_t, t, cond)``, and so
``head.sample`` and ``head.training_loss``,

1. validates the inputs eagerly, exactly as the plain head does (same errors);
2. pads M and N up to the smallest bucket that holds each (rows and columns with ``mask=False``,
   zero features, positions and noisy entries), so the compiled graph sees a few static shapes
   instead of one per input size (LightGlue's ``static_lengths``);
3. runs the compiled step and crops the result back to (B, M, N).

Padding is exact for heads whose result does not depend on the padded entries (the library's
masks guarantee that "a padded item gives the same result as the item alone", up to float
rounding of the reductions): ``generic``, ``rigid3d``, ``deformable3d``. Heads whose inputs are
laid out on a grid (``image2d``: M = h0 * w0) must use ``buckets=None`` (compile without
padding). Sizes above the largest bucket run the eager step. ``decompile_denoiser(head)``
restores the plain step.

The compiled graph is traced with the value checks skipped (see ``_checks.is_tracing``); they
already ran eagerly in step 1. Each distinct (B, bucket M, bucket N) compiles once with
``dynamic=False`` (the default here): keep the number of buckets times batch sizes within
``torch._dynamo.config.cache_size_limit`` (8 by default), or pass ``dynamic=None``.
"""

from __future__ import annotations

import bisect
from typing import Any, Callable, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import DenoiseOutput, MatchingMatrixDenoiser

__all__ = ["DEFAULT_BUCKETS", "compile_denoiser", "decompile_denoiser", "is_compiled"]

DEFAULT_BUCKETS = (64, 128, 256, 512, 1024)


class _BucketedStep:
    """The replacement of ``head.forward``: eager checks, padding, the compiled step, crop.

    Not an ``nn.Module`` (so ``state_dict`` is unchanged); picklable and deep-copyable: the
    compiled function is rebuilt lazily after a copy.
    """

    def __init__(
        self,
        head: MatchingMatrixDenoiser,
        buckets: Optional[tuple[int, ...]],
        compile_options: dict,
    ) -> None:
        self.head = head
        self.buckets = buckets
        self.compile_options = compile_options
        self._compiled: Optional[Callable] = None
        self.calls_compiled = 0  # how many calls took the compiled path (for tests, profiling)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_compiled"] = None
        return state

    def _eager(self, x_t: Tensor, t: Tensor, cond: MatchingCondition) -> DenoiseOutput:
        return type(self.head).forward(self.head, x_t, t, cond)

    def _core(self, x_t, t, feats0, feats1, mask0, mask1, pos0, pos1, prior, extras):
        cond = MatchingCondition(
            feats0, feats1, mask0, mask1, pos0=pos0, pos1=pos1, prior=prior, extras=extras
        )
        out = self._eager(x_t, t, cond)
        return out.matrix, out.logits

    def bucket(self, length: int) -> Optional[int]:
        """The padded size of a side of ``length``; None when above the largest bucket."""
        if self.buckets is None:
            return length
        index = bisect.bisect_left(self.buckets, length)
        return self.buckets[index] if index < len(self.buckets) else None

    def __call__(self, x_t: Tensor, t: Tensor, cond: MatchingCondition) -> DenoiseOutput:
        head = self.head
        B, M, N = cond.shape
        head.check_step_inputs(x_t, t, cond)  # eagerly: the same errors as without compile
        Mb, Nb = self.bucket(M), self.bucket(N)
        if M == 0 or N == 0 or Mb is None or Nb is None:
            return self._eager(x_t, t, cond)
        if self._compiled is None:
            self._compiled = torch.compile(self._core, **self.compile_options)
        pm, pn = Mb - M, Nb - N
        x = F.pad(x_t, (0, pn, 0, pm))
        feats0 = F.pad(cond.feats0, (0, 0, 0, pm))
        feats1 = F.pad(cond.feats1, (0, 0, 0, pn))
        mask0 = F.pad(cond.mask0, (0, pm), value=False)
        mask1 = F.pad(cond.mask1, (0, pn), value=False)
        pos0 = None if cond.pos0 is None else F.pad(cond.pos0, (0, 0, 0, pm))
        pos1 = None if cond.pos1 is None else F.pad(cond.pos1, (0, 0, 0, pn))
        prior = None if cond.prior is None else F.pad(cond.prior, (0, pn, 0, pm))
        matrix, logits = self._compiled(
            x, t, feats0, feats1, mask0, mask1, pos0, pos1, prior, dict(cond.extras)
        )
        self.calls_compiled += 1
        return DenoiseOutput(matrix[:, :M, :N], logits[:, :M, :N])


def compile_denoiser(
    head: MatchingMatrixDenoiser,
    buckets: Optional[Sequence[int]] = DEFAULT_BUCKETS,
    **compile_options: Any,
) -> MatchingMatrixDenoiser:
    """Compile ``head``'s denoise step in place, padding M and N to ``buckets``; returns ``head``.

    Args:
        head: the denoiser (a ``MatchingMatrixDenoiser``).
        buckets: increasing static sizes for M and N, or None (no padding: one compiled graph
            per input size, or dynamic shapes with ``dynamic=None``/``True``).
        **compile_options: keyword arguments of ``torch.compile`` (``backend``, ``mode``,
            ``dynamic``, ``fullgraph``, ...); ``dynamic`` defaults to False.

    Returns:
        ``head``, whose ``forward`` now runs the bucketed compiled step (``state_dict`` keys,
        parameters and hooks unchanged).

    Raises:
        TypeError: ``head`` is not a MatchingMatrixDenoiser.
        ValueError: ``buckets`` is not a non-empty increasing sequence of ints >= 1.
    """
    if not isinstance(head, MatchingMatrixDenoiser):
        raise TypeError(f"head: expected a MatchingMatrixDenoiser, got {type(head).__name__}")
    if buckets is not None:
        buckets = tuple(buckets)
        if (
            not buckets
            or any(isinstance(b, bool) or not isinstance(b, int) or b < 1 for b in buckets)
            or any(a >= b for a, b in zip(buckets, buckets[1:]))
        ):
            raise ValueError(
                f"buckets: expected a non-empty increasing sequence of ints >= 1, got {buckets!r}"
            )
    compile_options.setdefault("dynamic", False)
    decompile_denoiser(head)
    head.forward = _BucketedStep(head, buckets, compile_options)  # an instance attribute
    return head


def decompile_denoiser(head: MatchingMatrixDenoiser) -> MatchingMatrixDenoiser:
    """Restore the plain (eager) step of a head compiled with :func:`compile_denoiser`."""
    if is_compiled(head):
        del head.__dict__["forward"]
    return head


def is_compiled(head: Any) -> bool:
    """Whether ``head`` runs a step installed by :func:`compile_denoiser`."""
    return isinstance(getattr(head, "__dict__", {}).get("forward"), _BucketedStep)
