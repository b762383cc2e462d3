"""Reverse sampling: the one reverse chain, the combination of K chains, the scorers' protocol.

:class:`ReverseChain` holds a chain's timesteps and update, fixed at construction, and runs
it: :meth:`MatchingMatrixDenoiser.sample <diffreg_plugin.denoiser.MatchingMatrixDenoiser.sample>`
runs it with noise drawn from a generator, :class:`~diffreg_plugin.export.UnrolledSampler`
with its noise as inputs (an exported graph draws no random numbers); both take the same
steps with the same arithmetic, so they agree bitwise when given the same draws.

With ``num_samples=K > 1`` the chains of one call are items of a repeated condition
(:meth:`~diffreg_plugin.condition.MatchingCondition.repeat_items`: item b's chains are items
``b K .. b K + K - 1``) and :func:`combine_chains` reduces them to one result per item. A
scorer (:func:`resolve_scorer`; the registered ones are in :mod:`~diffreg_plugin.hypotheses`)
is called as ``scorer(matrix, chains, *, threshold, **options)`` with ``matrix (B K, M, N)``
and returns either the scores, ``(B K,)`` (``(B K, M)`` with ``rows=True``), higher is better,
or ``(scores, extras)``: ``extras`` a dict of per-chain tensors whose first dimension is the
B K chains (e.g. the rigid pose it judged); ``sample`` hands back the chosen chain's entries.

The tensor conventions are those of :mod:`diffreg_plugin.api`.
"""

from __future__ import annotations

import contextlib
import contextvars
import inspect
import math
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from diffreg_plugin._checks import is_tracing
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.diffusion import RENOISE, X0_UPDATES, DDIMSampler, sample_noise
from diffreg_plugin.geometry import mutual_max_mask
from diffreg_plugin.registry import SCORERS

if TYPE_CHECKING:
    from diffreg_plugin.denoiser import MatchingMatrixDenoiser

__all__ = [
    "COMBINE",
    "ReverseChain",
    "SampleOutput",
    "ScoreFn",
    "combine_chains",
    "resolve_scorer",
    "split_scores",
]

COMBINE = ("best", "rows", "mean")
"""What ``sample(num_samples=K > 1)`` returns: the scorer's pick, each row from the chain the
scorer rates best for that row, or the mean of the chains."""

#: ``score(matrix (B K, M, N), chains) -> (scores, extras or None)`` of :func:`resolve_scorer`.
ScoreFn = Callable[[Tensor, MatchingCondition], "tuple[Tensor, Optional[dict]]"]

# True while sample() runs its own chain (its x_t needs no finiteness read per step).
_OWN_CHAIN: contextvars.ContextVar[bool] = contextvars.ContextVar("diffreg_sampling", default=False)

# The dtypes whose coefficients are pre-rounded (see ReverseChain._rounded).
_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


class SampleOutput(NamedTuple):
    """Reverse sampling result.

    matrix: the final projected matching matrix, (B, M, N).
    timesteps: the visited timesteps, (S,) int64, descending.
    trajectory: the E0 estimate after every step, a list of S tensors (B, M, N), or None.
    agreement: with ``num_samples=K > 1``: per entry, the share of the K chains whose hard
        matches (mutual maxima above the head's ``x0_threshold``) contain it, (B, M, N) in
        [0, 1]: a match-level confidence for ``extract_matches(..., confidence=)``; else None.
    scores: with ``num_samples=K > 1``: each chain's hypothesis score, (B, K) (with
        ``combine="rows"`` its mean row score); else None.
    extras: with ``num_samples=K > 1`` and ``combine="best"``: what the scorer returned with
        its scores, for the chosen chain of each item, ``{key: (B, ...)}`` (``rigid_fitness``:
        the pose it judged, ``R`` (B, 3, 3) and ``t`` (B, 3), and its inlier matches
        ``inliers`` (B, M, N) bool), so no caller solves the chain again; None when the scorer
        returns none, with one chain, with ``combine="mean"`` (no scorer runs) and with
        ``combine="rows"`` (an item's rows come from several chains: no chain's extras describe
        the result).
    """

    matrix: Tensor
    timesteps: Tensor
    trajectory: Optional[list] = None
    agreement: Optional[Tensor] = None
    scores: Optional[Tensor] = None
    extras: Optional[dict] = None


@contextlib.contextmanager
def own_chain() -> Iterator[None]:
    """Marks the steps run inside as those of ``sample``'s own chain (see :func:`in_own_chain`)."""
    token = _OWN_CHAIN.set(True)
    try:
        yield
    finally:
        _OWN_CHAIN.reset(token)


def in_own_chain() -> bool:
    """Whether the current step belongs to ``sample``'s own chain, whose samples it built
    from checked noise / ``init`` and projected estimates (no finiteness read per step)."""
    return _OWN_CHAIN.get()


def _choice(name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {choices}, got {value!r}")


class ReverseChain:
    """The timesteps and the update of one reverse chain of ``head``, fixed at construction.

    Step k predicts E0 from the sample ``x`` at ``timesteps[k]`` (``head(x, t, cond)``) and
    forms the sample at ``prev_timesteps[k]`` from that estimate (:meth:`update`):
    ``x0_update`` "hard" re-noises its hard matches (0/1 mutual maxima above the head's
    ``x0_threshold``), "soft" the estimate itself; ``renoise`` "fresh" noises it anew as
    ``q_sample`` does, "ddim" takes the DDIM / DDPM step (``eta``). At the clean end (prev =
    -1) the sample is the estimate. The result is the last step's estimate.

    Args:
        head: the denoiser (its schedule, noise model and ``x0_threshold``).
        num_steps: S >= 1.
        spacing: timestep spacing (``DDIMSampler.set_timesteps``); default the head's config.
        start_t: the first timestep; default ``config.warm_start_t`` with ``warm_start``, else
            T - 1.
        warm_start: the chain starts from a given matrix noised to ``start_t``.
        x0_update: "soft" or "hard"; default the head's config.
        renoise: "ddim" or "fresh"; default the head's config.
        eta: with "ddim": 0 = deterministic DDIM, 1 = ancestral DDPM; must be 0 with "fresh".

    Attributes:
        timesteps, prev_timesteps: the S visited timesteps and where each step goes, ints.
        hard, fresh: the update. renoise_steps: how many noise draws the updates make with
            "fresh" (S, or S - 1 when the last step ends at the clean end); 0 with "ddim".
    """

    def __init__(
        self,
        head: MatchingMatrixDenoiser,
        num_steps: int,
        *,
        spacing: Optional[str] = None,
        start_t: Optional[int] = None,
        warm_start: bool = False,
        x0_update: Optional[str] = None,
        renoise: Optional[str] = None,
        eta: float = 0.0,
    ) -> None:
        cfg = head.config
        x0_update = cfg.x0_update if x0_update is None else x0_update
        renoise = cfg.renoise if renoise is None else renoise
        _choice("x0_update", x0_update, X0_UPDATES)
        _choice("renoise", renoise, RENOISE)
        if renoise == "fresh" and eta != 0:
            raise ValueError(f"eta: must be 0 with renoise='fresh' (got {eta}); use renoise='ddim'")
        if not isinstance(eta, (int, float)) or not (math.isfinite(eta) and eta >= 0):
            raise ValueError(f"eta: expected a finite value >= 0, got {eta!r}")
        if warm_start and start_t is None:
            start_t = cfg.warm_start_t
        sampler = DDIMSampler(head.schedule)
        steps = sampler.set_timesteps(num_steps, spacing=spacing or cfg.spacing, start_t=start_t)
        self.timesteps: tuple[int, ...] = tuple(int(s) for s in steps)
        self.prev_timesteps: tuple[int, ...] = tuple(int(p) for p in sampler.prev_timesteps)
        self.hard = x0_update == "hard"
        self.fresh = renoise == "fresh"
        self.eta = float(eta)
        self.threshold = cfg.x0_threshold
        self.noise_model = cfg.noise
        self.rigid_eta = cfg.rigid_eta
        self._sampler = sampler  # the "ddim" update is its step
        table = head.schedule.alphas_cumprod.detach().to("cpu", torch.float64)

        def q_coefficients(step: int) -> tuple[float, float]:  # q_sample's (x0, noise), float64
            alpha = float(table[step])
            return math.sqrt(alpha), math.sqrt(1.0 - alpha)

        # per step: the "fresh" update's q_sample coefficients (c_x0, c_noise) at the previous
        # timestep; None at the clean end, where the sample is the estimate
        self._renoise: tuple[Optional[tuple[float, float]], ...] = tuple(
            None if prev < 0 else q_coefficients(prev) for prev in self.prev_timesteps
        )
        self.renoise_steps = sum(c is not None for c in self._renoise) if self.fresh else 0
        self._start = q_coefficients(self.timesteps[0])  # the warm start's (c_x0, c_noise)
        # q_sample multiplies by its coefficients cast to the matrix's dtype: the same values,
        # rounded once here per dtype (a Python float is not rounded to fp16 / bf16 by torch)
        values = {c for pair in (self._start, *filter(None, self._renoise)) for c in pair}
        self._rounded = {
            dtype: {c: float(torch.tensor(c, dtype=torch.float64).to(dtype)) for c in values}
            for dtype in _DTYPES
        }

    def timestep_tensor(self) -> Tensor:
        """The visited timesteps, (S,) int64, descending."""
        return torch.tensor(self.timesteps, dtype=torch.int64)

    def draw(
        self,
        shape: Sequence[int],
        *,
        generator: Optional[torch.Generator] = None,
        device: Optional[torch.device] = None,
        dtype: Optional[torch.dtype] = None,
    ) -> Tensor:
        """One noise draw of the head's noise model, ``shape`` (e.g. (B, M, N))."""
        return sample_noise(
            tuple(shape), self.noise_model, generator=generator, device=device, dtype=dtype,
            rigid_eta=self.rigid_eta,
        )  # fmt: skip

    def _cast(self, c: float, dtype: torch.dtype) -> float:
        rounded = self._rounded.get(dtype)
        return rounded[c] if rounded is not None else c

    def _noised(self, x0: Tensor, noise: Tensor, c: tuple[float, ...], own: bool) -> Tensor:
        """``c_noise noise + c_x0 x0`` in ``x0``'s dtype, as ``q_sample`` forms it (in the
        memory of ``noise`` when it is ``own``)."""
        c_x0, c_noise = (self._cast(v, x0.dtype) for v in c)
        if own:
            return noise.mul_(c_noise).add_(c_x0 * x0)
        return noise.to(x0.dtype) * c_noise + c_x0 * x0

    def _harden(self, x: Tensor, cond: MatchingCondition) -> Tensor:
        return mutual_max_mask(x, cond.mask0, cond.mask1, self.threshold).to(cond.dtype)

    def start(
        self,
        cond: MatchingCondition,
        *,
        init: Optional[Tensor] = None,
        noise: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
    ) -> Tensor:
        """The first sample, (B, M, N) in ``cond``'s dtype: the noise itself or, with ``init``
        (B, M, N), ``init`` (hardened with "hard" updates, 0 at invalid entries) noised to the
        first timestep.

        Args:
            cond: the condition. init: the warm start's matrix, or None.
            noise: the noise (B, M, N); drawn from ``generator`` when None.
            generator: the random generator of a draw.
        """
        if init is None:
            if noise is None:
                return self.draw(cond.shape, generator=generator, device=cond.device,
                                 dtype=cond.dtype)  # fmt: skip
            return noise.to(cond.dtype)
        x0 = init.to(cond.dtype)
        if self.hard:
            x0 = self._harden(x0, cond)
        if is_tracing() or not (bool(cond.mask0.all()) and bool(cond.mask1.all())):
            x0 = x0.masked_fill(~cond.pair_mask, 0.0)
        own = noise is None
        if own:
            noise = self.draw(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        return self._noised(x0, noise, self._start, own)

    def update(
        self,
        index: int,
        estimate: Tensor,
        x_t: Optional[Tensor],
        cond: MatchingCondition,
        *,
        noise: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
        in_place: bool = False,
    ) -> Tensor:
        """The sample at ``prev_timesteps[index]`` from step ``index``'s estimate.

        Args:
            index: the step, in [0, S).
            estimate: the step's E0 estimate, (B, M, N).
            x_t: the step's sample (B, M, N); read by "ddim" only (None will do for "fresh").
            cond: the condition (its masks harden the estimate).
            noise: "fresh": the noise of the new sample; "ddim" with eta > 0: the variance
                noise z. Drawn from ``generator`` when None (and needed).
            generator: the random generator of a draw.
            in_place: ``x_t`` and the draws are the caller's own: the new sample reuses
                their memory (bitwise the same values).

        Returns:
            The next sample (B, M, N); the estimate itself at the clean end.
        """
        coefficients = self._renoise[index]
        if coefficients is None:
            return estimate
        x0 = self._harden(estimate, cond) if self.hard else estimate
        if self.fresh:
            own = noise is None
            if own:
                noise = self.draw(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
            return self._noised(x0, noise, coefficients, own and in_place)
        if x_t is None:
            raise ValueError("x_t: the 'ddim' update reads the step's sample; got None")
        return self._sampler.step(
            x0, index, x_t, eta=self.eta, generator=generator, variance_noise=noise,
            in_place=in_place, noise_model=self.noise_model, rigid_eta=self.rigid_eta,
        ).prev_sample  # fmt: skip

    def run(
        self,
        head: MatchingMatrixDenoiser,
        cond: MatchingCondition,
        *,
        init: Optional[Tensor] = None,
        noise: Optional[Tensor] = None,
        step_noise: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
        in_place: bool = False,
        return_trajectory: bool = False,
    ) -> tuple[Tensor, Optional[list]]:
        """Every step from the first sample to the last estimate.

        Args:
            head: the denoiser whose steps are run (``head(x, t, cond).matrix``).
            cond: the (prepared) condition.
            init: the warm start's matrix (B, M, N), or None.
            noise: the first sample's noise (B, M, N), or None (drawn).
            step_noise: "fresh": the updates' noise, (R, B, M, N) with R = ``renoise_steps``,
                or None (drawn, in order, after the first sample's noise).
            generator: the random generator of the draws.
            in_place: the samples are the chain's own (only with ``noise`` and ``step_noise``
                None; given noise is never written to): each update reuses the memory of the
                previous sample, which is dropped before the next draw, so outside a step at
                most one sample and one estimate are alive (plus the trajectory).
            return_trajectory: also return every step's estimate.

        Returns:
            (the last estimate (B, M, N), the list of the S estimates or None).
        """
        B = cond.batch_size
        in_place = in_place and noise is None and step_noise is None
        x: Optional[Tensor] = self.start(cond, init=init, noise=noise, generator=generator)
        trajectory: Optional[list] = [] if return_trajectory else None
        estimate: Optional[Tensor] = None
        drawn = 0
        for index, step in enumerate(self.timesteps):
            t = torch.full((B,), step, dtype=torch.int64, device=cond.device)
            estimate = None  # drop the previous estimate before the forward allocates its own
            estimate = head(x, t, cond).matrix
            if trajectory is not None:
                trajectory.append(estimate)
            if self._renoise[index] is None:
                break  # the clean end: the sample is the estimate; no noise is drawn either
            z = None
            if self.fresh:
                x = None  # "fresh" reads no x_t: drop the old sample before the new one exists
                if step_noise is not None:
                    z, drawn = step_noise[drawn], drawn + 1
            x = self.update(index, estimate, x, cond, noise=z, generator=generator,
                            in_place=in_place)  # fmt: skip
        return estimate, trajectory  # type: ignore[return-value]  (S >= 1 steps ran)


# ----- scorers and the combination of K chains ------------------------------------------------
def split_scores(value: Any) -> tuple[Any, Optional[Mapping[str, Any]]]:
    """A scorer's result as ``(scores, extras or None)``: it returns scores or
    ``(scores, extras)``."""
    if isinstance(value, tuple) and len(value) == 2 and isinstance(value[1], (Mapping, type(None))):
        return value[0], value[1]
    return value, None


def _accepts_keyword(fn: Any, name: str) -> bool:
    """Whether ``fn`` takes the keyword ``name`` (or any keyword)."""
    try:
        parameters = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # no signature to read (some builtins)
        return False
    return any(p.name == name or p.kind is p.VAR_KEYWORD for p in parameters)


def resolve_scorer(
    head: MatchingMatrixDenoiser, scorer: Optional[Any] = None, *, rows: bool = False
) -> ScoreFn:
    """``score(matrix, chains) -> (scores, extras or None)`` of ``scorer`` for ``head``.

    Args:
        head: the denoiser: its ``x0_threshold``, its configured scorer and options (with its
            ``scorer_defaults``) when ``scorer`` is None.
        scorer: None (the configured one), a registered name, or a callable
            ``(matrix, cond, *, threshold) -> scores or (scores, extras)``.
        rows: the scorer is called with ``rows=True`` and gives one score per row.

    Returns:
        A function of ``(matrix (B K, M, N), chains)`` whose scores are checked to be (B K,)
        ((B K, M) with ``rows``) and each extra a tensor of B K entries along its first
        dimension; a ValueError naming ``scorer`` otherwise.
    """
    if scorer is None:
        fn, options = head._scorer, {**head.scorer_defaults(), **head.config.scorer_options}
    elif isinstance(scorer, str):
        fn, options = SCORERS.get(scorer), {}
    elif callable(scorer):
        fn, options = scorer, {}
    else:
        raise TypeError(
            f"scorer: expected a registered scorer name or a callable, got {type(scorer).__name__}"
        )
    threshold = head.config.x0_threshold
    if rows:
        if not _accepts_keyword(fn, "rows"):
            name = scorer if isinstance(scorer, str) else getattr(fn, "__name__", "scorer")
            raise ValueError(
                f"combine='rows': the scorer must give one score per row (a 'rows' "
                f"keyword), such as 'flow_fitness'; {name!r} does not"
            )
        options = {**options, "rows": True}

    def score(matrix: Tensor, cond: MatchingCondition) -> tuple[Tensor, Optional[dict]]:
        value, extras = split_scores(fn(matrix, cond, threshold=threshold, **options))
        shape = tuple(matrix.shape[:2]) if rows else (matrix.shape[0],)
        if not isinstance(value, Tensor) or tuple(value.shape) != shape:
            got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            what = "one score per row of each chain" if rows else "one score per chain"
            raise ValueError(f"scorer: expected a {shape} tensor ({what}), got {got}")
        for key, extra in (extras or {}).items():
            if not isinstance(extra, Tensor) or extra.dim() == 0 or extra.shape[0] != shape[0]:
                got = tuple(extra.shape) if isinstance(extra, Tensor) else type(extra).__name__
                raise ValueError(
                    f"scorer: extras[{key!r}]: expected a tensor with one entry per chain "
                    f"({shape[0]}, ...), got {got}"
                )
        return value, dict(extras) if extras else None

    return score


def combine_chains(
    matrix: Tensor,
    trajectory: Optional[list],
    chains: MatchingCondition,
    num_samples: int,
    combine: str,
    score: ScoreFn,
    threshold: float,
    timesteps: Tensor,
) -> SampleOutput:
    """One result per item from K = ``num_samples`` chains per item.

    Args:
        matrix: the chains' last estimates, (B K, M, N), item b's chains at b K .. b K + K - 1.
        trajectory: the chains' estimates per step (each (B K, M, N)), or None.
        chains: the repeated condition (B K items).
        num_samples: K > 1.
        combine: "best" (the chain ``score`` rates highest, with its extras), "rows" (each
            row from the chain rated best for that row; ``score`` gives (B K, M)) or "mean"
            (the mean of the chains; ``score`` is not called).
        score: from :func:`resolve_scorer`.
        threshold: the hard-match threshold of the agreement.
        timesteps: the visited timesteps (S,).

    Returns:
        SampleOutput with ``agreement`` (B, M, N) and, but for "mean", ``scores`` (B, K);
        ``extras`` with "best" when the scorer gives them.
    """
    K = num_samples
    BK, M, N = matrix.shape
    B = BK // K
    hard = mutual_max_mask(matrix, chains.mask0, chains.mask1, threshold)
    agreement = hard.to(matrix.dtype).reshape(B, K, M, N).mean(dim=1)
    if combine == "mean":
        if trajectory is not None:
            trajectory = [step.reshape(B, K, M, N).mean(dim=1) for step in trajectory]
        return SampleOutput(matrix.reshape(B, K, M, N).mean(dim=1), timesteps, trajectory,
                            agreement)  # fmt: skip
    if combine == "rows":
        row_scores = score(matrix, chains)[0].reshape(B, K, M).to(matrix.dtype)
        pick = row_scores.argmax(dim=1)[:, None, :, None].expand(B, 1, M, N)

        def assemble(x: Tensor) -> Tensor:  # row i of item b from chain pick[b, i]
            return x.reshape(B, K, M, N).gather(1, pick)[:, 0]

        valid = chains.mask0.reshape(B, K, M)[:, :1].to(matrix.dtype)
        scores = (row_scores * valid).sum(-1) / valid.sum(-1).clamp_min(1)
        if trajectory is not None:
            trajectory = [assemble(step) for step in trajectory]
        return SampleOutput(assemble(matrix), timesteps, trajectory, agreement, scores)
    value, extras = score(matrix, chains)
    scores = value.reshape(B, K).to(matrix.dtype)
    best = scores.argmax(dim=1) + torch.arange(B, device=matrix.device) * K
    if trajectory is not None:
        trajectory = [step[best] for step in trajectory]
    if extras is not None:
        extras = {key: extra[best.to(extra.device)] for key, extra in extras.items()}
    return SampleOutput(matrix[best], timesteps, trajectory, agreement, scores, extras)
