"""The public contract: the condition a host hands over, the abstract denoiser, its outputs.

Tensor conventions (used by every module of the library):

- Matching matrices are ``(B, M, N)``: rows are side 0 (the source: image 0, the source cloud,
  or the point cloud in 2D-3D), columns are side 1. Dustbin rows/columns exist only inside
  projections.
- Masks ``mask0 (B, M)`` and ``mask1 (B, N)`` are bool, True = valid. Every matrix the library
  returns is exactly 0 at invalid entries; a padded item gives the same result as the item alone.
- Timesteps ``t (B,)`` are int64, one per item, in ``[0, T)``.
- Positions ``pos0 (B, M, D0)`` and ``pos1 (B, N, D1)`` with D in {2, 3}.
- Names: feats0/feats1, mask0/mask1, x_t (noisy matrix), x0 (clean matrix), t, eps (noise).
"""

from __future__ import annotations

import abc
import contextvars
import dataclasses
import inspect
from typing import Any, ClassVar, Mapping, NamedTuple, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin._checks import (
    check_finite,
    check_mask,
    check_same_device,
    check_tensor,
    is_tracing,
)
from diffreg_plugin.config import Config
from diffreg_plugin.diffusion import (
    RENOISE,
    SPACINGS,
    X0_UPDATES,
    DDIMSampler,
    NoiseSchedule,
    inject_wrong_matches,
    q_sample,
    sample_noise,
)
from diffreg_plugin.geometry import mutual_max_mask
from diffreg_plugin.losses import matchability_loss
from diffreg_plugin.registry import DENOISERS, LOSSES, PROJECTIONS, SCORERS

COMBINE = ("best", "rows", "mean")
"""What ``sample(num_samples=K > 1)`` returns: the scorer's pick, each row from the chain the
scorer rates best for that row, or the mean of the chains."""

# True while sample() runs its own loop (its x_t needs no finiteness read per step).
_SAMPLING: contextvars.ContextVar[bool] = contextvars.ContextVar("diffreg_sampling", default=False)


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
    """

    feats0: Tensor
    feats1: Tensor
    mask0: Optional[Tensor] = None
    mask1: Optional[Tensor] = None
    pos0: Optional[Tensor] = None
    pos1: Optional[Tensor] = None
    prior: Optional[Tensor] = None
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)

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

    def repeat_items(self, k: int) -> MatchingCondition:
        """The condition with every item repeated ``k`` times in a row: item b becomes items
        ``b k .. b k + k - 1`` (batch B k). Tensor extras whose leading dimension is B are
        repeated the same way; other extras are shared as they are."""
        B = self.batch_size

        def rep(x: Any) -> Any:
            if isinstance(x, Tensor) and x.dim() >= 1 and x.shape[0] == B:
                return x.repeat_interleave(k, dim=0)
            return x

        return dataclasses.replace(
            self, **{f: rep(getattr(self, f)) for f in
                     ("feats0", "feats1", "mask0", "mask1", "pos0", "pos1", "prior")},
            extras={key: rep(value) for key, value in self.extras.items()},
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
    """

    matrix: Tensor
    timesteps: Tensor
    trajectory: Optional[list] = None
    agreement: Optional[Tensor] = None
    scores: Optional[Tensor] = None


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
    timestep_embedding: add a sinusoidal embedding of t to the tokens (the official code has none).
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
    self_condition: share of training items whose noisy input is built from the head's own
        hard estimate (a first pass without gradient at a noisier timestep) instead of the
        ground truth; the target stays the ground truth. 0 = off.
    wrong_match_share: share of training items whose clean input gets wrong matches
        (:func:`~diffreg_plugin.diffusion.inject_wrong_matches`) before it is noised, the
        target staying the ground truth: a sampling step's input is an estimate with outliers,
        while noised ground truth implies the right warp at every t. 0 = off.
    wrong_match_ratio: the largest share of wrong matches in such an input; each item's share
        is drawn uniformly from [0, wrong_match_ratio).
    scorer / scorer_options: the registered hypothesis scorer (``SCORERS``) that picks the
        best of ``num_samples`` chains in ``sample``.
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
    timestep_embedding: bool = False
    loss: str = "focal"
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    spacing: str = "trailing"
    warm_start_t: int = 300
    x0_update: str = "hard"
    x0_threshold: float = 0.1
    renoise: str = "fresh"
    self_condition: float = 0.0
    wrong_match_share: float = 0.0
    wrong_match_ratio: float = 0.9
    matchability_weight: float = 0.0
    scorer: str = "confidence"
    scorer_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        "d_model": (1, None), "n_layers": (0, None), "n_heads": (1, None),
        "input_scale": ("> 0", None), "sinkhorn_iters": (1, None), "rigid_eta": ("> 0", None),
        "num_timesteps": (1, None), "focal_gamma": (0, None), "warm_start_t": (0, None),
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
        _check_unit("self_condition", self.self_condition, closed=True)
        _check_unit("wrong_match_share", self.wrong_match_share, closed=True)
        _check_unit("wrong_match_ratio", self.wrong_match_ratio, closed=False)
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
        if not _SAMPLING.get():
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
        x_in = self._with_wrong_matches(self._self_conditioned(x0, t, cond, generator), cond,
                                        generator)  # fmt: skip
        x_t = q_sample(
            x_in, t, self.config.noise,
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

    def _self_conditioned(
        self, x0: Tensor, t: Tensor, cond: MatchingCondition, generator: Optional[torch.Generator]
    ) -> Tensor:
        """The clean matrix to noise for the supervised pass (see ``config.self_condition``).

        For a ``self_condition`` share of the items, the ground truth is replaced by the hard
        matches of the head's own estimate from a first pass, without gradient, at a timestep
        drawn uniformly from [t, T): the input a sampling step at t gets from the step before.
        """
        share = self.config.self_condition
        if share <= 0:
            return x0
        B, T = x0.shape[0], self.config.num_timesteps
        where = generator.device if generator is not None else x0.device
        pick = torch.rand(B, generator=generator, device=where).to(x0.device) < share
        u = torch.rand(B, generator=generator, device=where, dtype=torch.float64).to(x0.device)
        t_hi = (t + (u * (T - t)).long()).clamp(max=T - 1)
        if not bool(pick.any()):
            return x0
        with torch.no_grad():
            x_hi = q_sample(
                x0, t_hi, self.config.noise, schedule=self.schedule, generator=generator,
                rigid_eta=self.config.rigid_eta,
            ).x_t  # fmt: skip
            own = self(x_hi, t_hi, cond).matrix
            hard = mutual_max_mask(own, cond.mask0, cond.mask1, self.config.x0_threshold)
        return torch.where(pick[:, None, None], hard.to(x0.dtype), x0)

    def _with_wrong_matches(
        self, x0: Tensor, cond: MatchingCondition, generator: Optional[torch.Generator]
    ) -> Tensor:
        """``x0`` with wrong matches injected into a ``wrong_match_share`` of the items."""
        share = self.config.wrong_match_share
        if share <= 0:
            return x0
        where = generator.device if generator is not None else x0.device
        B = x0.shape[0]
        pick = torch.rand(B, generator=generator, device=where).to(x0.device) < share
        ratio = torch.rand(B, generator=generator, device=where, dtype=torch.float64)
        ratio = (ratio * self.config.wrong_match_ratio).to(x0.device)
        wrong = inject_wrong_matches(x0, cond.mask0, cond.mask1, ratio, generator=generator)
        return torch.where(pick[:, None, None], wrong, x0)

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
                -> (B,)``; default ``config.scorer`` with ``config.scorer_options``.
            combine: what K > 1 chains return: "best" (the chain the scorer picks), "rows"
                (each row from the chain the scorer rates best for that row: the scorer is
                called with ``rows=True`` and returns (B, M), e.g. ``flow_fitness``; ``scores``
                is then each chain's mean over the valid rows) or "mean" (the mean of the K
                chains' estimates, a Monte Carlo posterior mean; no scorer runs and
                ``scores`` is None).

        Returns:
            SampleOutput(matrix (B, M, N), timesteps (S,), trajectory or None, agreement and
            scores with K > 1). Runs without autograd. M = 0 or N = 0 gives an empty matrix.
        """
        self.check_condition(cond)
        B, M, N = cond.shape
        cfg = self.config
        x0_update = cfg.x0_update if x0_update is None else x0_update
        renoise = cfg.renoise if renoise is None else renoise
        _check_choice("x0_update", x0_update, X0_UPDATES)
        _check_choice("renoise", renoise, RENOISE)
        if renoise == "fresh" and eta != 0:
            raise ValueError(f"eta: must be 0 with renoise='fresh' (got {eta}); use renoise='ddim'")
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples: expected an int >= 1, got {num_samples!r}")
        _check_choice("combine", combine, COMBINE)
        score_fn = self._resolve_scorer(scorer, rows=combine == "rows")
        _require_generator(generator)
        if init is not None:
            check_tensor("init", init, (B, M, N), floating=True)
            check_finite("init", init)
            if start_t is None:
                start_t = cfg.warm_start_t
        sampler = DDIMSampler(self.schedule)
        timesteps = sampler.set_timesteps(
            num_steps, spacing=spacing or cfg.spacing, start_t=start_t
        )
        if M == 0 or N == 0:
            empty = cond.feats0.new_zeros(B, M, N)
            extra = (empty.clone(), empty.new_zeros(B, num_samples)) if num_samples > 1 else ()
            return SampleOutput(empty, timesteps, [] if return_trajectory else None, *extra)
        K = num_samples
        chains = self.repeat_condition(cond, K) if K > 1 else cond
        if init is not None and K > 1:
            init = init.repeat_interleave(K, dim=0)
        matrix, trajectory = self._chain(
            self.prepare(chains), sampler, init, eta, generator, return_trajectory,
            x0_update == "hard", renoise == "fresh",
        )  # fmt: skip
        if K == 1:
            return SampleOutput(matrix, timesteps, trajectory)
        hard = mutual_max_mask(matrix, chains.mask0, chains.mask1, cfg.x0_threshold)
        agreement = hard.to(matrix.dtype).reshape(B, K, M, N).mean(dim=1)
        if combine == "mean":
            if trajectory is not None:
                trajectory = [step.reshape(B, K, M, N).mean(dim=1) for step in trajectory]
            return SampleOutput(matrix.reshape(B, K, M, N).mean(dim=1), timesteps, trajectory,
                                agreement)  # fmt: skip
        if combine == "rows":
            row_scores = score_fn(matrix, chains).reshape(B, K, M).to(matrix.dtype)
            pick = row_scores.argmax(dim=1)[:, None, :, None].expand(B, 1, M, N)

            def assemble(x: Tensor) -> Tensor:  # row i of item b from chain pick[b, i]
                return x.reshape(B, K, M, N).gather(1, pick)[:, 0]

            valid = cond.mask0[:, None, :].to(matrix.dtype)
            scores = (row_scores * valid).sum(-1) / valid.sum(-1).clamp_min(1)
            if trajectory is not None:
                trajectory = [assemble(step) for step in trajectory]
            return SampleOutput(assemble(matrix), timesteps, trajectory, agreement, scores)
        scores = score_fn(matrix, chains).reshape(B, K).to(matrix.dtype)
        best = scores.argmax(dim=1) + torch.arange(B, device=matrix.device) * K
        if trajectory is not None:
            trajectory = [step[best] for step in trajectory]
        return SampleOutput(matrix[best], timesteps, trajectory, agreement, scores)

    def _chain(
        self,
        cond: MatchingCondition,
        sampler: DDIMSampler,
        init: Optional[Tensor],
        eta: float,
        generator: Optional[torch.Generator],
        return_trajectory: bool,
        hard: bool,
        fresh: bool,
    ) -> tuple[Tensor, Optional[list]]:
        """One reverse chain per item of ``cond`` (prepared) over ``sampler.timesteps``."""
        cfg = self.config
        B, M, N = cond.shape
        device, dtype = cond.device, cond.dtype
        timesteps = sampler.timesteps
        noise_kwargs = {"rigid_eta": cfg.rigid_eta}
        all_valid = bool(cond.mask0.all()) and bool(cond.mask1.all())

        def harden(x: Tensor) -> Tensor:
            return mutual_max_mask(x, cond.mask0, cond.mask1, cfg.x0_threshold).to(dtype)

        if init is None:
            x = sample_noise(
                (B, M, N), cfg.noise, generator=generator, device=device, dtype=dtype,
                **noise_kwargs,
            )  # fmt: skip
        else:
            t0 = timesteps[:1].to(device).expand(B)
            x0 = harden(init.to(dtype)) if hard else init.to(dtype)
            if not all_valid:
                x0 = x0.masked_fill(~cond.pair_mask, 0.0)
            # q_sample's x_t, built in the memory of its noise draw (bitwise the same)
            x = q_sample(
                x0, t0, cfg.noise, schedule=self.schedule, generator=generator, in_place=True,
                **noise_kwargs,
            ).x_t  # fmt: skip
        # Memory: x is ours (fresh noise or q_sample's output), so a DDIM step updates it in
        # place (bitwise equal to the out-of-place step), and the previous estimate is dropped
        # before the next forward allocates its own: outside the forward's temporaries at most
        # x and one estimate are alive (plus the trajectory when asked for).
        trajectory = [] if return_trajectory else None
        estimate = None
        last = len(timesteps) - 1
        clean_end = int(sampler.prev_timesteps[last]) < 0
        token = _SAMPLING.set(True)  # x is ours: one finiteness read at the end, not per step
        try:
            for index in range(len(timesteps)):
                t = timesteps[index : index + 1].to(device).expand(B)
                estimate = None
                estimate = self(x, t, cond).matrix
                if trajectory is not None:
                    trajectory.append(estimate)
                if index == last and clean_end:
                    break  # that step's sample is the estimate itself; no noise is drawn either
                x0 = harden(estimate) if hard else estimate
                if fresh:
                    t_prev = sampler.prev_timesteps[index : index + 1].to(device).expand(B)
                    x = None  # drop the old sample before q_sample allocates the new one
                    x = q_sample(
                        x0, t_prev.clamp(min=0), cfg.noise, schedule=self.schedule,
                        generator=generator, in_place=True, **noise_kwargs,
                    ).x_t  # fmt: skip
                else:
                    x = sampler.step(
                        x0, index, x, eta=eta, generator=generator, in_place=True,
                        noise_model=cfg.noise, **noise_kwargs,
                    ).prev_sample  # fmt: skip
        finally:
            _SAMPLING.reset(token)
        # A NaN from any step propagates into the last estimate: this read catches all of them.
        check_finite(f"sample: the estimate of the {cfg.projection!r} projection", estimate)
        return estimate, trajectory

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

    def _resolve_scorer(self, scorer: Optional[Any], rows: bool = False) -> Any:
        """``score(matrix, chains)`` of ``scorer`` (default: the configured one): (B,), or
        (B, M) with ``rows`` (the scorer is called with ``rows=True``)."""
        if scorer is None:
            fn, options = self._scorer, {**self.scorer_defaults(), **self.config.scorer_options}
        elif isinstance(scorer, str):
            fn, options = SCORERS.get(scorer), {}
        elif callable(scorer):
            fn, options = scorer, {}
        else:
            raise TypeError(
                f"scorer: expected a registered scorer name or a callable, got "
                f"{type(scorer).__name__}"
            )
        threshold = self.config.x0_threshold
        if rows:
            if not _accepts_keyword(fn, "rows"):
                name = scorer if isinstance(scorer, str) else getattr(fn, "__name__", "scorer")
                raise ValueError(
                    f"combine='rows': the scorer must give one score per row (a 'rows' "
                    f"keyword), such as 'flow_fitness'; {name!r} does not"
                )
            options = {**options, "rows": True}

        def score(matrix: Tensor, cond: MatchingCondition) -> Tensor:
            value = fn(matrix, cond, threshold=threshold, **options)
            shape = tuple(matrix.shape[:2]) if rows else (matrix.shape[0],)
            if not isinstance(value, Tensor) or tuple(value.shape) != shape:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                what = "one score per row of each chain" if rows else "one score per chain"
                raise ValueError(f"scorer: expected a {shape} tensor ({what}), got {got}")
            return value

        return score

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


def _accepts_keyword(fn: Any, name: str) -> bool:
    """Whether ``fn`` takes the keyword ``name`` (or any keyword)."""
    try:
        parameters = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # no signature to read (some builtins)
        return False
    return any(p.name == name or p.kind is p.VAR_KEYWORD for p in parameters)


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
