"""Attention blocks: masks, rotary codes, the interleaved stack."""

from __future__ import annotations

import torch

from diffreg_plugin.attention import (
    AttentionLayer,
    InterleavedTransformer,
    apply_rotary,
    rotate_half,
)


def rotary_code(pos: torch.Tensor, dim: int) -> torch.Tensor:
    """1D rotary code (B, L, dim, 2) for positions (B, L): angle per interleaved pair."""
    freqs = 1.0 / (100.0 ** (torch.arange(dim // 2, dtype=pos.dtype) / (dim // 2)))
    angles = (pos[..., None] * freqs).repeat_interleave(2, dim=-1)
    return torch.stack([angles.cos(), angles.sin()], dim=-1)


def test_rotate_half_pairs():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert rotate_half(x).tolist() == [-2.0, 1.0, -4.0, 3.0]


def test_rotary_scores_depend_only_on_relative_position():
    torch.manual_seed(0)
    q, k = torch.randn(1, 2, 3, 8), torch.randn(1, 2, 3, 8)
    pos_q, pos_k = torch.tensor([[0.0, 1.0, 5.0]]), torch.tensor([[2.0, -1.0, 3.0]])
    scores = apply_rotary(q, rotary_code(pos_q, 16)) @ apply_rotary(k, rotary_code(pos_k, 16)).mT
    shifted = (apply_rotary(q, rotary_code(pos_q + 7.0, 16))
               @ apply_rotary(k, rotary_code(pos_k + 7.0, 16)).mT)  # fmt: skip
    torch.testing.assert_close(scores, shifted, atol=1e-5, rtol=1e-5)


def test_masked_keys_are_ignored_and_padding_is_harmless():
    torch.manual_seed(0)
    layer = AttentionLayer(16, 4).eval()
    x, source = torch.randn(1, 3, 16), torch.randn(1, 5, 16)
    alone = layer(x, source)
    padded_source = torch.cat([source, 100 * torch.randn(1, 2, 16)], dim=1)
    mask = torch.tensor([[True] * 5 + [False] * 2])
    torch.testing.assert_close(layer(x, padded_source, mask), alone, atol=1e-5, rtol=1e-5)


def test_item_without_valid_keys_stays_finite():
    layer = AttentionLayer(8, 2)
    out = layer(torch.randn(2, 3, 8), torch.randn(2, 4, 8), torch.zeros(2, 4, dtype=torch.bool))
    assert torch.isfinite(out).all()


def test_interleaved_stack_is_symmetric_in_its_sides():
    torch.manual_seed(0)
    stack = InterleavedTransformer(16, 2, 4).eval()
    assert stack.kinds == ("self", "cross", "self", "cross")
    a, b = torch.randn(2, 3, 16), torch.randn(2, 5, 16)
    out_a, out_b = stack(a, b)
    swapped_b, swapped_a = stack(b, a)
    torch.testing.assert_close(out_a, swapped_a)
    torch.testing.assert_close(out_b, swapped_b)
