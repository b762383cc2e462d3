"""A small host-agnostic denoiser: features + warp embedding -> interleaved attention -> logits."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Mapping, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin.attention import InterleavedTransformer
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import DenoiserConfig, MatchingMatrixDenoiser, Tokens
from diffreg_plugin.embeddings import build_embedding, fourier_features
from diffreg_plugin.registry import DENOISERS, EMBEDDINGS


# ----- warp embeddings -------------------------------------------------------------------------
def soft_partners(p: Tensor, values1: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Expected partner values of each row under ``p`` and the row's match mass.

    Args:
        p: (B, M, N) non-negative matrix.
        values1: (B, N, C) values of the columns.

    Returns:
        (B, M, C) mass-normalised average of ``values1`` per row, and the row mass (B, M, 1).
    """
    mass = p.sum(dim=-1, keepdim=True)
    return (p @ values1) / (mass + eps), mass


@EMBEDDINGS.register("soft_warp")
class SoftWarpEmbedding(nn.Module):
    """Generic match-to-warp: each token learns where the matrix sends it.

    For every row token, the soft partner under ``p_t`` (the row-normalised average of the other
    side's tokens and, when the condition has positions, of their positions) and the row's match
    mass; symmetrically for the columns with ``p_t`` transposed. The result is added to the tokens.

    Args:
        d_model: token width.
        n_freqs: Fourier frequencies for warped positions (positions are expected in unit scale).
        use_positions: also encode warped positions; the condition must then carry ``pos0`` and
            ``pos1`` (off by default so that every parameter is used in every step).
    """

    def __init__(self, d_model: int, n_freqs: int = 6, use_positions: bool = False) -> None:
        super().__init__()
        self.n_freqs = n_freqs
        self.use_positions = use_positions
        self.partner = nn.Linear(d_model, d_model)
        self.mass = nn.Linear(1, d_model)
        self.position = nn.Linear(3 * 2 * n_freqs, d_model) if use_positions else None

    def _side(
        self, p: Tensor, other_tokens: Tensor, other_pos: Optional[Tensor], tokens: Tensor
    ) -> Tensor:
        partner, mass = soft_partners(p, other_tokens)
        out = tokens + self.partner(partner) + self.mass(mass)
        if self.position is not None and other_pos is not None:
            pos = nn.functional.pad(other_pos, (0, 3 - other_pos.shape[-1])).to(p.dtype)
            warped, _ = soft_partners(p, pos)
            out = out + self.position(fourier_features(warped, self.n_freqs))
        return out

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        if self.position is not None and (cond.pos0 is None or cond.pos1 is None):
            raise ValueError("soft_warp with use_positions=True needs cond.pos0 and cond.pos1")
        p_t = p_t.to(tokens.tok0.dtype)
        tok0 = self._side(p_t, tokens.tok1, cond.pos1, tokens.tok0)
        tok1 = self._side(p_t.transpose(1, 2), tokens.tok0, cond.pos0, tokens.tok1)
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)


@EMBEDDINGS.register("none")
class NoEmbedding(nn.Module):
    """Ignores the noisy matrix (an ablation: the head becomes a plain matcher)."""

    def __init__(self, d_model: int) -> None:
        super().__init__()

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        return tokens


# ----- the head --------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class GenericConfig(DenoiserConfig):
    """Options of the ``generic`` denoiser.

    feat_dim: width C0 of ``cond.feats0`` (and of ``cond.feats1`` unless feat_dim1 is set).
    feat_dim1: width C1 of ``cond.feats1`` when the two sides differ.
    prior_skip: add ``w_t * log(cond.prior)`` to the logits, so the head starts from the host's
        own assignment and learns corrections to it (a residual on the host); ``w_t`` is a
        learnable weight for each of ``prior_skip_bins`` equal bins of the timestep (init 1),
        and the head's own logits start at 0 (``out1`` zero-initialised), so an untrained head
        returns the projection of ``log(prior)``. Every condition must then carry ``prior``.
    prior_skip_bins: number of timestep bins of ``w_t``.
    prior_floor: the prior is clamped to this before its log (an exact 0 stays finite).
    """

    feat_dim: int = 64
    feat_dim1: Optional[int] = None
    prior_skip: bool = False
    prior_skip_bins: int = 10
    prior_floor: float = 1e-6

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        **DenoiserConfig.BOUNDS,
        "feat_dim": (1, None),
        "feat_dim1": (1, None),
        "prior_skip_bins": (1, None),
        "prior_floor": ("> 0", 1.0),
    }


@DENOISERS.register("generic")
class GenericDenoiser(MatchingMatrixDenoiser):
    """The reference head of the API, usable with any host that gives features.

    embed: LayerNorm + Linear of each side's features, plus the registered match-to-warp
    embedding of the projected noisy matrix (``soft_warp`` by default; it may add positional
    codes that every attention layer applies to q and k).
    transformer: ``n_layers`` alternating self/cross layers. logits: ``<W0 f0, W1 f1> / sqrt(d)``
    with bias-free projections (a bias only adds row/column constants, which the projections
    cancel), plus ``w_t * log(prior)`` with ``prior_skip``. project: the configured projection
    (Sinkhorn by default).
    """

    config_class = GenericConfig

    def __init__(self, config: Optional[GenericConfig] = None, **overrides: Any) -> None:
        super().__init__(config, **overrides)
        cfg = self.config
        d = cfg.d_model
        dim1 = cfg.feat_dim1 if cfg.feat_dim1 is not None else cfg.feat_dim
        self.feature_dims = (cfg.feat_dim, dim1)
        self.input0 = nn.Sequential(nn.LayerNorm(cfg.feat_dim), nn.Linear(cfg.feat_dim, d))
        self.input1 = nn.Sequential(nn.LayerNorm(dim1), nn.Linear(dim1, d))
        self.warp = build_embedding(
            cfg.embedding, d, cfg.embedding_options, self.embedding_defaults()
        )
        self.attention = InterleavedTransformer(d, cfg.n_heads, cfg.n_layers)
        self.out0 = nn.Linear(d, d, bias=False)
        self.out1 = nn.Linear(d, d, bias=False)
        # only with prior_skip, so checkpoints without it load unchanged
        self.prior_weight = (
            nn.Parameter(torch.ones(cfg.prior_skip_bins)) if cfg.prior_skip else None
        )
        if cfg.prior_skip:
            # a residual: the head's own logits start at 0, so an untrained head is the host
            # (out0 still learns, through out1's gradient)
            nn.init.zeros_(self.out1.weight)

    @property
    def needs_prior(self) -> bool:
        """True with ``prior_skip``."""
        return self.prior_weight is not None

    def example_condition(
        self, batch: int = 2, *, generator: Optional[torch.Generator] = None
    ) -> MatchingCondition:
        """The API's example, with a random row-stochastic ``prior`` when the head reads one."""
        cond = super().example_condition(batch, generator=generator)
        if not self.needs_prior:
            return cond
        g = generator if generator is not None else torch.Generator().manual_seed(1)
        B, M, N = cond.shape
        logits = torch.randn(B, M, N, generator=g, dtype=cond.dtype).to(cond.device)
        return dataclasses.replace(cond, prior=logits.softmax(-1))

    def embedding_defaults(self) -> dict:
        """Head-wide options handed to the embedding when it accepts them (none here)."""
        return {}

    def check_condition(self, cond: MatchingCondition) -> None:
        """Feature widths, then the embedding's own ``check_condition`` when it has one."""
        super().check_condition(cond)
        check = getattr(self.warp, "check_condition", None)
        if callable(check):
            check(cond)

    def embed(self, p_t: Tensor, t: Tensor, cond: MatchingCondition) -> Tokens:
        """Feature tokens plus the warp embedding of ``p_t`` (B, M, N); ``t`` (B,) is unused."""
        tokens = Tokens(self.input0(cond.feats0), self.input1(cond.feats1))
        return self.warp(p_t, cond, tokens)

    def transformer(self, tokens: Tokens, cond: MatchingCondition) -> Tokens:
        """Interleaved self/cross attention; positional codes (if any) on every layer's q and k."""
        tok0, tok1 = self.attention(
            tokens.tok0, tokens.tok1, cond.mask0, cond.mask1, tokens.pe0, tokens.pe1
        )
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)

    def logits(self, tokens: Tokens, cond: MatchingCondition) -> Tensor:
        """``<W0 f0, W1 f1> / sqrt(d)``, (B, M, N)."""
        f0, f1 = self.out0(tokens.tok0), self.out1(tokens.tok1)
        return (f0 @ f1.transpose(1, 2)) / math.sqrt(self.config.d_model)

    def logit_offset(self, x_t: Tensor, t: Tensor, cond: MatchingCondition) -> Optional[Tensor]:
        """With ``prior_skip``: ``w_t * log(max(prior, prior_floor))`` (B, M, N) at ``t`` (B,)."""
        if self.prior_weight is None:
            return None
        bins = self.prior_weight.shape[0]
        index = (t * bins).div(self.config.num_timesteps, rounding_mode="floor").clamp(0, bins - 1)
        log_prior = cond.prior.clamp_min(self.config.prior_floor).log().to(x_t.dtype)
        return log_prior * self.prior_weight[index].to(log_prior.dtype)[:, None, None]
