"""Example diffreg_plugin plug-in: a projection and an embedding found through entry points.

- :func:`slot_softmax` (``diffreg_plugin.projections``: ``examples_slot_softmax``): a row
  softmax with one extra "no match" slot per row, so a row may keep part of its mass unmatched.
- :class:`PartnerMeanEmbedding` (``diffreg_plugin.embeddings``: ``examples_partner_mean``):
  adds to each token a projection of its expected partner's token under the noisy matrix.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from diffreg_plugin.api import MatchingCondition, Tokens

__all__ = ["PartnerMeanEmbedding", "slot_softmax"]
__version__ = "0.1"


def slot_softmax(
    logits: Tensor, mask0: Tensor, mask1: Tensor, *, slot_score: float = 0.0, **options: object
) -> Tensor:
    """Row softmax over the valid columns plus a "no match" slot of score ``slot_score``.

    Args:
        logits: matching logits, (B, M, N).
        mask0: row validity, (B, M) bool, True = valid.
        mask1: column validity, (B, N) bool, True = valid.
        slot_score: the logit of the slot; higher leaves more mass unmatched.
        **options: must be empty (an unknown option is an error, not silently ignored).

    Returns:
        (B, M, N): each valid row sums to at most 1 (the rest went to the slot); every entry in
        an invalid row or column is exactly 0; no NaN, also for rows without a valid column.
    """
    if options:
        raise TypeError(f"slot_softmax: unexpected options {sorted(options)}")
    valid = mask0[:, :, None] & mask1[:, None, :]
    scores = logits.masked_fill(~valid, float("-inf"))
    slot = scores.new_full((*scores.shape[:2], 1), float(slot_score))
    probs = torch.softmax(torch.cat([scores, slot], dim=-1), dim=-1)[..., :-1]
    return probs.masked_fill(~valid, 0.0)


class PartnerMeanEmbedding(nn.Module):
    """Each token plus a projection of its expected partner's token under ``p_t``.

    Args:
        d_model: token width (given by the head).
        scale: factor of the partner term.
    """

    def __init__(self, d_model: int, scale: float = 1.0) -> None:
        super().__init__()
        self.scale = float(scale)
        self.partner0 = nn.Linear(d_model, d_model)
        self.partner1 = nn.Linear(d_model, d_model)

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        """``p_t`` (B, M, N): the projected noisy matrix; returns the enriched tokens."""
        p = p_t.to(tokens.tok0.dtype)
        rows = p / (p.sum(dim=2, keepdim=True) + 1e-6)  # each row a distribution over columns
        cols = p / (p.sum(dim=1, keepdim=True) + 1e-6)  # each column one over rows
        tok0 = tokens.tok0 + self.scale * self.partner0(rows @ tokens.tok1)
        tok1 = tokens.tok1 + self.scale * self.partner1(cols.transpose(1, 2) @ tokens.tok0)
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)
