"""The denoiser contract: its config, the abstract ``MatchingMatrixDenoiser``, ``create_denoiser``.

A head is four stages, embed -> transformer -> logits -> project (the first three are the
subclass's); ``forward`` is one denoise step predicting E0, ``training_loss`` the diffusion loss
of one step, ``sample`` the reverse chain (:mod:`diffreg_plugin.sampling`). The tensor
conventions are those of :mod:`diffreg_plugin.api`.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar, Mapping, NamedTuple, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin._checks import check_finite, check_tensor, is_tracing
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.config import Config
from diffreg_plugin.diffusion import (
    RENOISE,
    SPACINGS,
    X0_UPDATES,
    NoiseSchedule,
    q_sample,
    sample_noise,
)
from diffreg_plugin.losses import matchability_loss
from diffreg_plugin.registry import DENOISERS, LOSSES, PROJECTIONS, SCORERS
from diffreg_plugin.sampling import (
    COMBINE,
    ReverseChain,
    SampleOutput,
    combine_chains,
    in_own_chain,
    own_chain,
    resolve_scorer,
)

__all__ = [
    "DenoiseOutput",
    "DenoiserConfig",
    "LossOutput",
    "MatchingMatrixDenoiser",
    "Tokens",
    "create_denoiser",
]


class Tokens(NamedTuple):
    """Token sequences flowing embed -> transformer -> logits.

    tok0 (B, M, d), tok1 (B, N, d); pe0/pe1 are optional positional codes that the attention
    layers consume (e.g. rotary codes (B, L, d, 2)), None when the denoiser uses none.
    """

    tok0: Tensor
    tok1: Tensor
    pe0: Optional[Tensor] = None
    pe1: Optional[Tensor] = None


class DenoiseOutput(NamedTuple):
    """One denoise step: ``matrix`` = projected estimate of E0 (B, M, N), ``logits`` (B, M, N)."""

    matrix: Tensor
    logits: Tensor


class LossOutput(NamedTuple):
    """``loss`` scalar; ``x0_pred`` (B, M, N) the projected prediction; ``t`` (B,) the timesteps."""

    loss: Tensor
    x0_pred: Tensor
    t: Tensor


@dataclasses.dataclass(frozen=True)
class DenoiserConfig(Config):
    """Options every denoiser shares. Subclass it (frozen) to add head-specific options.

    d_model, n_layers (attention layers, alternating self and cross), n_heads: transformer size.
    projection / projection_options: the registered feasible-set projection of the logits.
    input_scale: the noisy matrix is multiplied by this before its projection (a temperature).
    sinkhorn_iters: iterations of the ``sinkhorn`` projection. dustbin: learnable dustbin score.
    embedding / embedding_options: the registered match-to-warp embedding.
    noise: "gaussian" or "rigid" (f(eps) = (|eps| mod 1) sign(eps) rigid_eta).
    schedule, num_timesteps: the noise schedule ("cosine" or "linear").
    loss: "focal" or "nll"; focal_alpha, focal_gamma: the focal loss's constants.
    spacing: default timestep spacing of ``sample`` ("trailing", "quadratic", "linspace",
        "diffreg"; see ``DDIMSampler.set_timesteps``).
    warm_start_t: default start timestep when ``sample`` gets an ``init`` matrix.
    x0_update: what a sampling step re-noises: "soft" (the projected estimate itself, as
        DDIM) or "hard" (its hard matches, 0/1 mutual maxima above ``x0_threshold``: the form
        of every training input, so later steps see what training showed them). A warm
        start's ``init`` is hardened the same way.
    x0_threshold: the hard-match threshold of "hard" updates and of the multi-sample agreement.
    renoise: how the next sample is formed from the (soft or hard) estimate: "ddim" (DDIM /
        DDPM with the implied noise) or "fresh" (``q_sample`` of the estimate at the next
        timestep with fresh noise of the configured model, as in training).
    matchability_weight: weight of :func:`~diffreg_plugin.losses.matchability_loss` (each
        row's / column's mass against "has a match") added to the loss; 0 = off.
    scorer / scorer_options: the registered hypothesis scorer (``SCORERS``) that picks the
        best of ``num_samples`` chains in ``sample``.

    Retired options (:attr:`RETIRED`): ``timestep_embedding``, ``self_condition``,
    ``wrong_match_share`` and ``wrong_match_ratio`` were switched-off training experiments
    that measured no better; a saved config that holds one at its off value still loads.
    """

    d_model: int = 64
    n_layers: int = 4
    n_heads: int = 4
    projection: str = "sinkhorn"
    projection_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    input_scale: float = 10.0
    sinkhorn_iters: int = 20
    dustbin: bool = False
    dustbin_init: float = 1.0
    embedding: str = "soft_warp"
    embedding_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    noise: str = "gaussian"
    rigid_eta: float = 1.5
    schedule: str = "cosine"
    num_timesteps: int = 1000
    loss: str = "focal"
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    spacing: str = "trailing"
    warm_start_t: int = 300
    x0_update: str = "hard"
    x0_threshold: float = 0.1
    renoise: str = "fresh"
    matchability_weight: float = 0.0
    scorer: str = "confidence"
    scorer_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        "d_model": (1, None), "n_layers": (0, None), "n_heads": (1, None),
        "input_scale": ("> 0", None), "sinkhorn_iters": (1, None), "rigid_eta": ("> 0", None),
        "num_timesteps": (1, None), "focal_gamma": (0, None), "warm_start_t": (0, None),
    }  # fmt: skip
    RETIRED: ClassVar[Mapping[str, tuple]] = {
        "timestep_embedding": (False,), "self_condition": (0.0,),
        "wrong_match_share": (0.0,), "wrong_match_ratio": (0.9,),
    }  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model={self.d_model} must be divisible by n_heads={self.n_heads}")
        if not 0 <= self.warm_start_t < self.num_timesteps:
            raise ValueError(f"warm_start_t must lie in [0, {self.num_timesteps})")
        _check_choice("x0_update", self.x0_update, X0_UPDATES)
        _check_choice("renoise", self.renoise, RENOISE)
        _check_choice("spacing", self.spacing, SPACINGS)
        _check_unit("x0_threshold", self.x0_threshold, closed=False)
        w = self.matchability_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w < float("inf"):
            raise ValueError(f"matchability_weight: expected a finite number >= 0, got {w!r}")


class MatchingMatrixDenoiser(nn.Module, abc.ABC):
    """A denoising head over matching matrices: embed -> transformer -> logits -> project.

    Subclasses implement the first three stages; ``project``, ``forward``, ``training_loss`` and
    ``sample`` are shared. The noisy matrix ``x_t`` is projected to the feasible set (with
    ``input_scale``) before ``embed`` sees it, as in Diff-Reg.
    """

    config_class: ClassVar[type[DenoiserConfig]] = DenoiserConfig

    def __init__(self, config: Optional[DenoiserConfig] = None, **overrides: Any) -> None:
        super().__init__()
        config = config if config is not None else self.config_class()
        if not isinstance(config, self.config_class):
            raise TypeError(
                f"config: expected {self.config_class.__name__}, got {type(config).__name__}"
            )
        self.config = config.replace(**overrides) if overrides else config
        cfg = self.config
        self.schedule = NoiseSchedule(cfg.schedule, cfg.num_timesteps)
        self._projection = PROJECTIONS.get(cfg.projection)
        self._loss_fn = LOSSES.get(cfg.loss)
        sample_noise((1,), cfg.noise)  # fail at construction on an unknown noise model
        self._scorer = SCORERS.get(cfg.scorer)
        self.dustbin = nn.Parameter(torch.tensor(float(cfg.dustbin_init))) if cfg.dustbin else None

    # ----- the four stages ---------------------------------------------------------------------
    @abc.abstractmethod
    def embed(self, p_t: Tensor, t: Tensor, cond: MatchingCondition) -> Tokens:
        """Match-to-warp embedding of the projected noisy matrix ``p_t`` (B, M, N) at ``t`` (B,)."""

    @abc.abstractmethod
    def transformer(self, tokens: Tokens, cond: MatchingCondition) -> Tokens:
        """Self/cross attention over both sides' tokens."""

    @abc.abstractmethod
    def logits(self, tokens: Tokens, cond: MatchingCondition) -> Tensor:
        """Matching logits (B, M, N) from the transformed tokens."""

    def project(self, logits: Tensor, cond: MatchingCondition) -> Tensor:
        """Project logits (B, M, N) to the feasible set with the configured projection."""
        return self._projection(logits, cond.mask0, cond.mask1, **self._projection_kwargs())

    def project_noisy(
        self, x_t: Tensor, cond: MatchingCondition, t: Optional[Tensor] = None
    ) -> Tensor:
        """Project the noisy matrix (B, M, N) scaled by ``input_scale``; no learnable dustbin.

        ``t`` (B,) is given so that a subclass can make the read noise-aware; unused here.
        """
        kwargs = self._projection_kwargs()
        if "dustbin" in kwargs and kwargs["dustbin"] is not None:
            kwargs["dustbin"] = kwargs["dustbin"].detach()
        return self._projection(x_t * self.config.input_scale, cond.mask0, cond.mask1, **kwargs)

    def _projection_kwargs(self) -> dict:
        kwargs = dict(self.config.projection_options)
        if self.config.projection == "sinkhorn":
            kwargs.setdefault("iters", self.config.sinkhorn_iters)
            kwargs.setdefault("dustbin", self.dustbin)
        return kwargs

    feature_dims: tuple[Optional[int], Optional[int]] = (None, None)
    """Expected widths (C0, C1) of ``cond.feats0/feats1``; None = any (set by subclasses)."""

    @property
    def needs_prior(self) -> bool:
        """Whether every condition must carry ``prior`` (a head that reads the host's matrix);
        False here."""
        return False

    def check_condition(self, cond: MatchingCondition) -> None:
        """Raise a ValueError when ``cond`` does not fit this head (extend in subclasses).

        Called by ``forward``, ``training_loss`` and ``sample`` before any work, so a wrong
        input fails clearly even when M or N is 0.
        """
        _require_condition(cond)
        if self.needs_prior and cond.prior is None:
            raise ValueError(
                f"{type(self).__name__} reads the host's matching matrix: the condition needs "
                "prior (B, M, N)"
            )
        for name, feats, width in zip(("feats0", "feats1"), (cond.feats0, cond.feats1),
                                      self.feature_dims):  # fmt: skip
            if width is not None and feats.shape[-1] != width:
                raise ValueError(
                    f"{name}: expected {width} channels (the head's feat_dim), got shape "
                    f"{tuple(feats.shape)}"
                )
        weight = next((p for p in self.parameters() if p.is_floating_point()), None)
        if weight is not None and cond.dtype != weight.dtype and not _autocast_on(cond.device):
            # torch would fail deep inside the first layer ("mixed dtype")
            raise ValueError(
                f"feats0/feats1: dtype {cond.dtype} differs from the head's parameters "
                f"({weight.dtype}); cast the features, convert the head with "
                f"head.to({cond.dtype}), or run under torch.autocast"
            )

    def prepare(self, cond: MatchingCondition) -> MatchingCondition:
        """Condition-only work shared by every step of one :meth:`sample` call.

        ``sample`` calls it once and passes the returned condition to each step, so a head can
        compute what does not change across steps (its feature encoding, ...) a single time.
        The default returns ``cond`` unchanged. An override must return a condition that every
        step treats exactly as ``cond`` (same results) and may cache only values computed
        without autograd: ``sample`` runs under ``torch.no_grad``.
        """
        return cond

    def check_step_inputs(self, x_t: Tensor, t: Tensor, cond: MatchingCondition) -> None:
        """The checks of one step's inputs (``forward`` and compiled steps run them).

        Inside :meth:`sample` the finiteness of ``x_t`` is not read again: the sampler built
        it from checked noise / ``init`` and projected (checked) estimates.
        """
        _require_condition(cond)
        B, M, N = cond.shape
        check_tensor("x_t", x_t, (B, M, N), floating=True)
        if not in_own_chain():
            check_finite("x_t", x_t)  # one read instead of an elementwise isfinite
        self._check_timesteps(t, B, x_t.device)
        self.check_condition(cond)

    # ----- one step, the loss, sampling --------------------------------------------------------
    def forward(self, x_t: Tensor, t: Tensor, cond: MatchingCondition) -> DenoiseOutput:
        """One denoise step: predict the clean matrix E0 from ``x_t`` (B, M, N) at ``t`` (B,).

        M = 0 or N = 0 gives empty outputs.
        """
        self.check_step_inputs(x_t, t, cond)
        B, M, N = cond.shape
        if M == 0 or N == 0:
            empty = x_t.new_zeros(B, M, N, dtype=torch.promote_types(x_t.dtype, torch.float32))
            return DenoiseOutput(empty, empty)
        tokens = self.embed(self.project_noisy(x_t, cond, t), t, cond)
        tokens = self.transformer(tokens, cond)
        logits = self.logits(tokens, cond)
        offset = self.logit_offset(x_t, t, cond)
        if offset is not None:
            logits = logits + offset
        return DenoiseOutput(self.project(logits, cond), logits)

    def logit_offset(self, x_t: Tensor, t: Tensor, cond: MatchingCondition) -> Optional[Tensor]:
        """A term (B, M, N) added to the logits before the projection, read directly from
        ``x_t`` (B, M, N) at ``t`` (B,) (e.g. its per-entry log-likelihood ratio); None here."""
        return None

    def training_loss(
        self,
        cond: MatchingCondition,
        target: Tensor,
        *,
        t: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
    ) -> LossOutput:
        """Diffusion loss: sample t and noise, noise the target, denoise once, compare to E0.

        Args:
            cond: the condition (features, masks, positions).
            target: ground-truth matching matrix E0, (B, M, N), 0/1 (bool or float).
            t: timesteps (B,) int64; sampled uniformly from [0, T) when None.
            generator: the random generator for t and the noise (keeps the global stream intact).

        Returns:
            LossOutput(loss, x0_pred, t). With M = 0 or N = 0 the loss is a zero that is still
            connected to every parameter (so distributed training sees a gradient for each).
        """
        self.check_condition(cond)
        _require_generator(generator)
        B, M, N = cond.shape
        check_tensor("target", target, (B, M, N))
        if not (target.dtype == torch.bool or target.is_floating_point()):
            raise ValueError(
                f"target: expected a bool or float 0/1 matrix, got dtype {target.dtype}"
            )
        x0 = target.to(cond.dtype).masked_fill(~cond.pair_mask, 0.0)
        if t is None:
            t = torch.randint(
                0, self.config.num_timesteps, (B,), generator=generator,
                device=generator.device if generator is not None else cond.device,
            ).to(cond.device)  # fmt: skip
        if M == 0 or N == 0:
            zero = sum(
                (p.sum() * 0.0 for p in self.parameters()), torch.zeros((), device=x0.device)
            )
            return LossOutput(zero, x0, t)
        x_t = q_sample(
            x0, t, self.config.noise,
            schedule=self.schedule, generator=generator, rigid_eta=self.config.rigid_eta,
        ).x_t  # fmt: skip
        out = self(x_t, t, cond)
        loss = self._loss_fn(out.matrix, x0, cond.mask0, cond.mask1, **self._loss_kwargs())
        if self.config.matchability_weight > 0:
            loss = loss + self.config.matchability_weight * matchability_loss(
                out.matrix, x0, cond.mask0, cond.mask1
            )
        if self.dustbin is not None and self.config.projection != "sinkhorn":
            loss = loss + 0.0 * self.dustbin  # keep every parameter in the graph
        return LossOutput(loss, out.matrix, t)

    def _loss_kwargs(self) -> dict:
        if self.config.loss == "focal":
            return {"alpha": self.config.focal_alpha, "gamma": self.config.focal_gamma}
        return {}

    @torch.no_grad()
    def sample(
        self,
        cond: MatchingCondition,
        num_steps: int = 4,
        *,
        eta: float = 0.0,
        init: Optional[Tensor] = None,
        start_t: Optional[int] = None,
        generator: Optional[torch.Generator] = None,
        return_trajectory: bool = False,
        spacing: Optional[str] = None,
        x0_update: Optional[str] = None,
        renoise: Optional[str] = None,
        num_samples: int = 1,
        scorer: Optional[Any] = None,
        combine: str = "best",
    ) -> SampleOutput:
        """Reverse diffusion from noise (or from ``init`` noised to ``start_t``) to a matrix.

        Each step predicts E0 from the current sample; the next sample is formed from that
        estimate (``x0_update``: the soft estimate or its hard matches; ``renoise``: a DDIM
        update or a fresh ``q_sample``). The result is the last step's estimate.

        Args:
            cond: the condition.
            num_steps: number of denoise steps S >= 1.
            eta: with ``renoise="ddim"``: 0 = deterministic DDIM, 1 = ancestral DDPM (z drawn
                from the configured noise model). Must be 0 with ``renoise="fresh"``, which
                draws all of the next sample's noise afresh.
            init: warm start matrix (B, M, N) in [0, 1], e.g. the host's own coarse matrix;
                ``cond.prior`` is not used implicitly. Hardened first with ``x0_update="hard"``.
            start_t: the timestep the warm start is noised to (default ``config.warm_start_t``);
                without ``init`` it sets where pure-noise sampling starts (default T - 1).
            generator: random generator for the initial noise and the re-noising.
            return_trajectory: keep the E0 estimate of every step.
            spacing: timestep spacing, default ``config.spacing``. With "diffreg" (the official
                code's timesteps) the result is still the last step's E0 estimate; the official
                code instead re-projects the sample at t = 0.
            x0_update: "soft" or "hard"; default ``config.x0_update``.
            renoise: "ddim" or "fresh"; default ``config.renoise``.
            num_samples: K >= 1 independent chains per item, run as one batch of B K items;
                the chain with the highest ``scorer`` value is returned, with the per-entry
                agreement of the K chains and their scores.
            scorer: a registered scorer name or a callable ``(matrix, cond, *, threshold)
                -> scores (B,)`` or ``(scores, extras)``, ``extras`` a dict of per-chain
                tensors (B K, ...) such as the pose the scorer judged (see
                :mod:`~diffreg_plugin.sampling`); default ``config.scorer`` with
                ``config.scorer_options``.
            combine: what K > 1 chains return: "best" (the chain the scorer picks, with its
                entries of the scorer's extras in ``extras``), "rows"
                (each row from the chain the scorer rates best for that row: the scorer is
                called with ``rows=True`` and returns (B, M), e.g. ``flow_fitness``; ``scores``
                is then each chain's mean over the valid rows) or "mean" (the mean of the K
                chains' estimates, a Monte Carlo posterior mean; no scorer runs and
                ``scores`` is None). Extras are not defined per item with "rows" or "mean":
                ``extras`` is then None.

        Returns:
            SampleOutput(matrix (B, M, N), timesteps (S,), trajectory or None, agreement and
            scores with K > 1, the chosen chains' extras with "best"). Runs without autograd.
            M = 0 or N = 0 gives an empty matrix.
        """
        self.check_condition(cond)
        B, M, N = cond.shape
        chain = ReverseChain(
            self, num_steps, spacing=spacing, start_t=start_t, warm_start=init is not None,
            x0_update=x0_update, renoise=renoise, eta=eta,
        )  # fmt: skip
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples: expected an int >= 1, got {num_samples!r}")
        _check_choice("combine", combine, COMBINE)
        score = resolve_scorer(self, scorer, rows=combine == "rows")
        _require_generator(generator)
        if init is not None:
            check_tensor("init", init, (B, M, N), floating=True)
            check_finite("init", init)
        timesteps = chain.timestep_tensor()
        if M == 0 or N == 0:
            empty = cond.feats0.new_zeros(B, M, N)
            extra = (empty.clone(), empty.new_zeros(B, num_samples)) if num_samples > 1 else ()
            return SampleOutput(empty, timesteps, [] if return_trajectory else None, *extra)
        K = num_samples
        chains = self.repeat_condition(cond, K) if K > 1 else cond
        if init is not None and K > 1:
            init = init.repeat_interleave(K, dim=0)
        prepared = self.prepare(chains)
        with own_chain():  # the samples are the chain's own: no finiteness read per step
            matrix, trajectory = chain.run(
                self, prepared, init=init, generator=generator, in_place=True,
                return_trajectory=return_trajectory,
            )  # fmt: skip
        # A NaN from any step propagates into the last estimate: this read catches all of them.
        check_finite(f"sample: the estimate of the {self.config.projection!r} projection", matrix)
        if K == 1:
            return SampleOutput(matrix, timesteps, trajectory)
        return combine_chains(
            matrix, trajectory, chains, K, combine, score, self.config.x0_threshold, timesteps
        )

    def example_condition(
        self, batch: int = 2, *, generator: Optional[torch.Generator] = None
    ) -> MatchingCondition:
        """A small random condition this head accepts, for smoke tests and contract tests.

        Features of the head's widths (16 where any width goes) on the device and dtype of its
        parameters, 6 rows and 5 columns, the last row of the last item padded. Heads that need
        positions or extras override it (their own small valid sizes).
        """
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        weight = next((p for p in self.parameters() if p.is_floating_point()), None)
        device = weight.device if weight is not None else torch.device("cpu")
        dtype = weight.dtype if weight is not None else torch.float32
        M, N = 6, 5
        c0, c1 = (16 if c is None else c for c in self.feature_dims)
        mask0 = torch.ones(batch, M, dtype=torch.bool)
        if batch > 1:
            mask0[-1, -1] = False
        return MatchingCondition(
            torch.randn(batch, M, c0, generator=g, dtype=dtype).to(device),
            torch.randn(batch, N, c1, generator=g, dtype=dtype).to(device),
            mask0.to(device),
        )

    def repeat_condition(self, cond: MatchingCondition, k: int) -> MatchingCondition:
        """``cond`` with each item repeated ``k`` times (the chains of ``num_samples=k``).

        The default is :meth:`MatchingCondition.repeat_items`; a head whose extras hold
        per-item values that are not batch-first overrides it.
        """
        return cond.repeat_items(k)

    def scorer_defaults(self) -> dict:
        """Options for the configured scorer that the head knows (e.g. a radius in its units);
        ``config.scorer_options`` overrides them. None here."""
        return {}

    def _check_timesteps(self, t: Tensor, batch: int, device: torch.device) -> None:
        check_tensor("t", t, (batch,), dtype=torch.int64)
        if t.device != device:
            raise ValueError(f"t: expected device {device}, got {t.device}")
        T = self.config.num_timesteps
        # a data-dependent check: skipped while torch.export/compile trace (is_tracing)
        if not is_tracing() and t.numel() and (int(t.min()) < 0 or int(t.max()) >= T):
            raise ValueError(
                f"t: timesteps must lie in [0, {T}), got [{int(t.min())}, {int(t.max())}]"
            )


def _check_choice(name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {choices}, got {value!r}")


def _require_condition(cond: Any) -> None:
    if not isinstance(cond, MatchingCondition):
        raise TypeError(
            f"cond: expected a MatchingCondition, got {type(cond).__name__} (build one with "
            "MatchingCondition(feats0, feats1, mask0=..., pos0=...))"
        )


def _require_generator(generator: Any) -> None:
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator: expected a torch.Generator, got {type(generator).__name__}")


def _check_unit(name: str, value: Any, closed: bool) -> None:
    """``value`` a real number in [0, 1] (closed) or [0, 1) (open)."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float))
    if not ok or not (0.0 <= value <= 1.0 if closed else 0.0 <= value < 1.0):
        interval = "[0, 1]" if closed else "[0, 1)"
        raise ValueError(f"{name}: expected a number in {interval}, got {value!r}")


def _autocast_on(device: torch.device) -> bool:
    try:
        return torch.is_autocast_enabled(device.type)
    except TypeError:  # torch < 2.4: no device argument
        if device.type == "cpu":
            return torch.is_autocast_cpu_enabled()
        return torch.is_autocast_enabled()


def create_denoiser(
    name: str, config: Optional[DenoiserConfig] = None, **overrides: Any
) -> MatchingMatrixDenoiser:
    """Build a registered denoiser by name, e.g. ``create_denoiser("generic", d_model=32)``.

    Unknown option names raise a ``ValueError`` that suggests the closest known one.
    """
    cls = DENOISERS.get(name)
    return cls(config, **overrides)
