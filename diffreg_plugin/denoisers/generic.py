"""A small host-agnostic denoiser: features + soft warp -> interleaved attention -> logits."""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

from torch import Tensor, nn

from ..api import DenoiserConfig, MatchingCondition, MatchingMatrixDenoiser, Tokens
from ..attention import InterleavedTransformer, TimestepEmbedding
from ..embeddings import build_embedding
from ..registry import DENOISERS


@dataclasses.dataclass(frozen=True)
class GenericConfig(DenoiserConfig):
    """Options of the ``generic`` denoiser.

    feat_dim: width C0 of ``cond.feats0`` (and of ``cond.feats1`` unless feat_dim1 is set).
    feat_dim1: width C1 of ``cond.feats1`` when the two sides differ.
    """

    feat_dim: int = 64
    feat_dim1: Optional[int] = None


@DENOISERS.register("generic")
class GenericDenoiser(MatchingMatrixDenoiser):
    """The reference head of the API, usable with any host that gives features.

    embed: LayerNorm + Linear of each side's features, plus the registered match-to-warp
    embedding of the projected noisy matrix (``soft_warp`` by default), plus an optional timestep
    embedding. transformer: ``n_layers`` alternating self/cross layers. logits:
    ``<W0 f0, W1 f1> / sqrt(d)``. project: the configured projection (Sinkhorn by default).
    """

    config_class = GenericConfig

    def __init__(self, config: Optional[GenericConfig] = None, **overrides) -> None:
        super().__init__(config, **overrides)
        cfg = self.config
        d = cfg.d_model
        dim1 = cfg.feat_dim1 if cfg.feat_dim1 is not None else cfg.feat_dim
        self.input0 = nn.Sequential(nn.LayerNorm(cfg.feat_dim), nn.Linear(cfg.feat_dim, d))
        self.input1 = nn.Sequential(nn.LayerNorm(dim1), nn.Linear(dim1, d))
        self.feature_dims = (cfg.feat_dim, dim1)
        self.warp = build_embedding(cfg.embedding, d, cfg.embedding_options, {})
        self.time = TimestepEmbedding(d) if cfg.timestep_embedding else None
        self.attention = InterleavedTransformer(d, cfg.n_heads, cfg.n_layers)
        self.out0 = nn.Linear(d, d)
        self.out1 = nn.Linear(d, d)

    def embed(self, p_t: Tensor, t: Tensor, cond: MatchingCondition) -> Tokens:
        tokens = Tokens(self.input0(cond.feats0), self.input1(cond.feats1))
        if self.time is not None:
            emb = self.time(t)[:, None]
            tokens = Tokens(tokens.tok0 + emb, tokens.tok1 + emb)
        return self.warp(p_t, cond, tokens)

    def transformer(self, tokens: Tokens, cond: MatchingCondition) -> Tokens:
        tok0, tok1 = self.attention(
            tokens.tok0, tokens.tok1, cond.mask0, cond.mask1, tokens.pe0, tokens.pe1
        )
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)

    def logits(self, tokens: Tokens, cond: MatchingCondition) -> Tensor:
        scale = 1.0 / math.sqrt(self.config.d_model)
        return (self.out0(tokens.tok0) @ self.out1(tokens.tok1).transpose(1, 2)) * scale
