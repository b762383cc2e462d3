"""The 2D image matching head ``image2d`` (Efficient-LoFTR-style hosts) and its grid warp.

The paper describes the 2D match-to-warp but its code was never released; this is our reading
of it. The condition holds the coarse features of two images laid on grids ``h0 x w0`` and
``h1 x w1`` (row-major: cell ``i`` at ``(x, y) = (i % w, i // w)``), given as
``cond.extras["hw0_c"] = (h0, w0)`` and ``cond.extras["hw1_c"] = (h1, w1)`` (ELoFTR's own
``data`` keys); masks (B, L) are the flattened padding masks (ELoFTR pads bottom/right).
``cond.pos0`` / ``pos1`` are not needed: the head works in grid cells.

Stages, for one denoise step from the noisy matrix ``E_t`` (B, M, N), M = h0 w0, N = h1 w1:

1. read: ``p_t``, each source cell a distribution over target cells. By default the exact
   posterior of the Gaussian forward process (:func:`noise_aware_read`): a row softmax of
   ``E_t / tau_t`` with ``tau_t = (1 - ab) / sqrt(ab)`` and a "no match" slot, which tells the
   network the noise level without a timestep input; or the paper's ``softmax(input_scale E_t)``.
2. forward flow (:func:`expected_flow`): the expected target position of each source cell, its
   displacement, the row's match mass and the spread of the distribution, (B, h0, w0, ...).
3. backward warp (:func:`backward_warp`): each target cell's expected source position from the
   column-normalised matrix, and ``F.grid_sample`` of the source feature map there: the source
   features warped into the target frame, plus the warped positions.
4. carry back (``C_theta``): source cells cross-attend (ELoFTR aggregated attention) to the
   warped map, whose tokens hold the warped features and where they came from, so each source
   cell learns where its features landed.
5. an interleaved self/cross transformer of aggregated attention layers, 2D RoPE in the self
   layers (``agg_size=1``: full attention, for small grids).
6. logits ``<W0 f0, W1 f1> / sqrt(d)`` times a learnable inverse temperature (init 1 / 0.5).
7. projection: dual softmax by default (see :class:`Image2DConfig`).

Stages 2-4 are the registered embedding ``grid_warp`` (:mod:`diffreg_plugin.embeddings2d`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional

import torch
from torch import Tensor, nn

from ..aggregated_attention import AggregatedTransformer
from ..api import DenoiserConfig, MatchingCondition, MatchingMatrixDenoiser, Tokens
from ..attention import TimestepEmbedding
from ..embeddings import build_embedding
from ..embeddings2d import grid_sizes, noise_aware_read, standardize
from ..registry import DENOISERS, PROJECTIONS

__all__ = ["Image2DConfig", "Image2DDenoiser"]

INPUT_READS = ("noise_aware", "projection")
_TOKENS = "_image2d_feature_tokens"  # the extras key of the tokens cached by prepare()


# ----- the head -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Image2DConfig(DenoiserConfig):
    """Options of the ``image2d`` head (the shared ones are documented on ``DenoiserConfig``).

    feat_dim: width C of the host's coarse features (ELoFTR: 256), both images.
    agg_size: aggregation size s of every aggregated attention layer (ELoFTR: 4); 1 = full
        attention (fine for small grids; memory grows with (h w)^2).
    warp_layers: ``C_theta`` cross layers carrying the warp back to the source cells.
    rope_base: 2D RoPE frequency base of the self layers (100: periods of about 6 to 200
        reduced cells for the default 16-channel heads; 10000 would waste most of them).
    flow_freqs, flow_scale: Fourier encoding of the flow displacements (``GridWarpEmbedding``).
    logit_temperature: initial temperature of the logits (learnable; the 2D feasibility run
        found 0.5 to work, 0.1 not).
    standardize: per-image, per-channel standardisation of the host features (the feasibility
        runs learned nothing without standardised inputs).
    input_read: how ``E_t`` is read before the embedding: "noise_aware" (default; the exact
        Gaussian posterior with a no-match slot, :func:`noise_aware_read`, the noise level needs
        no timestep input) or "projection" (the paper's: ``input_projection`` of
        ``input_scale * E_t``).
    input_projection / input_projection_options: the registered projection of the
        "projection" read; "softmax" (each source cell a distribution over target cells).

    The output projection defaults to "dual_softmax" at temperature 1 (the learnable logit
    temperature takes its role): it is ELoFTR's own coarse projection, so a refined matrix
    written back into ``conf_matrix`` meets the host's threshold and mutual-NN read-out as its
    own, and unlike a row softmax it lets occluded or out-of-view cells keep a low mass in
    every entry (a row softmax must spend 1 on every row, which the focal loss's negatives then
    fight). "softmax" is the paper's literal choice and stays available.

    Defaults otherwise: d_model 64, 4 layers (self, cross, self, cross), 4 heads (head width 16,
    divisible by 4 for the 2D RoPE), Gaussian noise, no timestep embedding.
    """

    d_model: int = 64
    n_layers: int = 4
    n_heads: int = 4
    noise: str = "gaussian"
    projection: str = "dual_softmax"
    embedding: str = "grid_warp"
    feat_dim: int = 256
    agg_size: int = 4
    warp_layers: int = 1
    rope_base: float = 100.0
    flow_freqs: int = 6
    flow_scale: float = 32.0
    logit_temperature: float = 0.5
    standardize: bool = True
    input_read: str = "noise_aware"
    input_projection: str = "softmax"
    input_projection_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.d_model // self.n_heads) % 4:
            raise ValueError(
                f"d_model / n_heads = {self.d_model // self.n_heads} must be divisible by 4: "
                "each head carries x and y rotary pairs"
            )
        if self.feat_dim < 1 or self.agg_size < 1 or self.warp_layers < 0:
            raise ValueError(
                f"feat_dim and agg_size must be >= 1 and warp_layers >= 0, got {self.feat_dim}, "
                f"{self.agg_size}, {self.warp_layers}"
            )
        if self.input_read not in INPUT_READS:
            raise ValueError(f"input_read: expected one of {INPUT_READS}, got {self.input_read!r}")
        for name in ("rope_base", "flow_scale", "logit_temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@DENOISERS.register("image2d")
class Image2DDenoiser(MatchingMatrixDenoiser):
    """Diff-Reg's 2D head for coarse image matchers (Efficient LoFTR and kin).

    Needs ``cond.extras["hw0_c"]`` / ``["hw1_c"]`` (the coarse grid sizes) and features of
    width ``feat_dim`` on both sides; see the module docstring for the stages.
    """

    config_class = Image2DConfig

    def __init__(self, config: Optional[Image2DConfig] = None, **overrides: Any) -> None:
        super().__init__(config, **overrides)
        cfg = self.config
        d = cfg.d_model
        self._input_projection = PROJECTIONS.get(cfg.input_projection)
        # One input projection for both images: the same backbone made both feature maps.
        self.input = nn.Sequential(nn.LayerNorm(cfg.feat_dim), nn.Linear(cfg.feat_dim, d))
        self.feature_dims = (cfg.feat_dim, cfg.feat_dim)
        head_wide = ("n_heads", "agg_size", "warp_layers", "flow_freqs", "flow_scale")
        self.warp = build_embedding(
            cfg.embedding, d, cfg.embedding_options, {k: getattr(cfg, k) for k in head_wide}
        )
        self.time = TimestepEmbedding(d) if cfg.timestep_embedding else None
        self.attention = AggregatedTransformer(
            d, cfg.n_heads, cfg.n_layers, agg_size=cfg.agg_size, rope_base=cfg.rope_base
        )
        self.out0 = nn.Linear(d, d, bias=False)
        self.out1 = nn.Linear(d, d, bias=False)
        # log of the inverse temperature: positive by construction.
        self.log_logit_scale = nn.Parameter(torch.tensor(-math.log(cfg.logit_temperature)))

    # ----- reading the noisy matrix -------------------------------------------------------------
    def project_noisy(
        self, x_t: Tensor, cond: MatchingCondition, t: Optional[Tensor] = None
    ) -> Tensor:
        """Read the noisy matrix (B, M, N) at timesteps ``t`` (B,) (see ``input_read``).

        Raises:
            ValueError: the "noise_aware" read without ``t``.
        """
        cfg = self.config
        if cfg.input_read == "noise_aware":
            if t is None:
                raise ValueError("image2d: the noise_aware read needs the timesteps t")
            return noise_aware_read(x_t, self.schedule.alpha_bar(t), cond.mask0, cond.mask1)
        kwargs = dict(cfg.input_projection_options)
        if cfg.input_projection in ("softmax", "dual_softmax"):
            kwargs.setdefault("temperature", 1.0)  # input_scale is the temperature
        elif cfg.input_projection == "sinkhorn":
            kwargs.setdefault("iters", cfg.sinkhorn_iters)
        return self._input_projection(x_t * cfg.input_scale, cond.mask0, cond.mask1, **kwargs)

    def _projection_kwargs(self) -> dict:
        kwargs = super()._projection_kwargs()
        if self.config.projection in ("softmax", "dual_softmax"):
            kwargs.setdefault("temperature", 1.0)  # the learnable logit scale is the temperature
        return kwargs

    def check_condition(self, cond: MatchingCondition) -> None:
        """Feature widths and the grid sizes in ``cond.extras``."""
        super().check_condition(cond)
        grid_sizes(cond)

    def example_condition(
        self, batch: int = 2, *, generator: Optional[torch.Generator] = None
    ) -> MatchingCondition:
        """Features on a 4 x 4 and a 4 x 5 coarse grid (``extras["hw0_c"]`` / ``["hw1_c"]``)."""
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        weight = next(self.parameters())
        (h0, w0), (h1, w1) = (4, 4), (4, 5)
        c0, c1 = self.feature_dims

        def feats(length: int, width: int) -> Tensor:
            return torch.randn(batch, length, width, generator=g, dtype=weight.dtype).to(weight)

        return MatchingCondition(
            feats(h0 * w0, c0), feats(h1 * w1, c1), extras={"hw0_c": (h0, w0), "hw1_c": (h1, w1)}
        )

    def prepare(self, cond: MatchingCondition) -> MatchingCondition:
        """``cond`` with the feature tokens (standardised, projected) cached for sampling."""
        if torch.is_grad_enabled():
            return cond  # cached tokens would carry no gradient
        return dataclasses.replace(
            cond, extras={**cond.extras, _TOKENS: self._feature_tokens(cond)}
        )

    def _feature_tokens(self, cond: MatchingCondition) -> Tokens:
        f0, f1 = cond.feats0, cond.feats1
        if self.config.standardize:
            f0, f1 = standardize(f0, cond.mask0), standardize(f1, cond.mask1)
        return Tokens(self.input(f0), self.input(f1))

    # ----- the three stages -------------------------------------------------------------------
    def embed(self, p_t: Tensor, t: Tensor, cond: MatchingCondition) -> Tokens:
        """Feature tokens plus the grid warp of ``p_t`` (B, M, N) (and of ``t`` (B,) if enabled)."""
        cached = cond.extras.get(_TOKENS)
        use_cache = cached is not None and not torch.is_grad_enabled()
        tokens = cached if use_cache else self._feature_tokens(cond)
        if self.time is not None:
            emb = self.time(t)[:, None].to(tokens.tok0.dtype)
            tokens = Tokens(tokens.tok0 + emb, tokens.tok1 + emb)
        return self.warp(p_t, cond, tokens)

    def transformer(self, tokens: Tokens, cond: MatchingCondition) -> Tokens:
        """Interleaved aggregated self (2D RoPE) / cross attention over both grids."""
        hw0, hw1 = grid_sizes(cond)
        tok0, tok1 = self.attention(tokens.tok0, tokens.tok1, hw0, hw1, cond.mask0, cond.mask1)
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)

    def logits(self, tokens: Tokens, cond: MatchingCondition) -> Tensor:
        """``<W0 f0, W1 f1> / sqrt(d)`` times the learnable inverse temperature, (B, M, N)."""
        scale = self.log_logit_scale.exp() / math.sqrt(self.config.d_model)
        # the scale on the (M, d) side, not on the (M, N) product: one pass fewer
        return (self.out0(tokens.tok0) * scale) @ self.out1(tokens.tok1).transpose(1, 2)
