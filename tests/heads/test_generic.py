"""The generic head's residual on the host's assignment (``prior_skip``)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin.checkpoint import load_head, save_head


def make_head(**overrides):
    torch.manual_seed(0)
    options = dict(feat_dim=8, d_model=16, n_layers=2, n_heads=2, dustbin=True, prior_skip=True)
    return drp.create_denoiser("generic", **(options | overrides))


def test_offset_is_the_binned_weight_times_the_log_prior():
    head = make_head(prior_skip_bins=4).eval()
    cond = head.example_condition(2)
    x_t, t = torch.randn(2, 6, 5), torch.tensor([0, 999])
    with torch.no_grad():
        head.prior_weight.copy_(torch.tensor([0.5, 1.0, 2.0, 3.0]))
        with_prior = head(x_t, t, cond).logits
        head.prior_weight.zero_()
        without = head(x_t, t, cond).logits
    log_prior = cond.prior.clamp_min(head.config.prior_floor).log()
    expected = log_prior * torch.tensor([0.5, 3.0])[:, None, None]  # t=0: bin 0; t=999: bin 3
    torch.testing.assert_close(with_prior - without, expected)


def test_a_zero_prior_stays_finite_and_floored():
    head = make_head().eval()
    cond = head.example_condition(1)
    cond = dataclasses.replace(cond, prior=torch.zeros_like(cond.prior))
    with torch.no_grad():
        out = head(torch.randn(1, 6, 5), torch.tensor([10]), cond)
    assert out.matrix.isfinite().all()
    floor = torch.tensor(head.config.prior_floor).log()  # the head's own logits are still 0
    torch.testing.assert_close(out.logits, floor.expand(1, 6, 5))


def test_condition_without_prior_is_refused_by_name():
    head = make_head()
    cond = dataclasses.replace(head.example_condition(1), prior=None)
    with pytest.raises(ValueError, match=r"needs prior \(B, M, N\)"):
        head(torch.randn(1, 6, 5), torch.tensor([3]), cond)
    with pytest.raises(ValueError, match="needs prior"):
        head.sample(cond, 1)
    assert not make_head(prior_skip=False).needs_prior  # the default head reads no prior


def test_prior_weight_trains_and_round_trips(tmp_path):
    head = make_head()
    cond = head.example_condition(2)
    target = torch.zeros(2, 6, 5)
    target[:, 0, 0] = target[:, 1, 2] = 1.0
    loss = head.training_loss(cond, target, generator=torch.Generator().manual_seed(0)).loss
    loss.backward()
    assert head.prior_weight.grad is not None and head.prior_weight.grad.abs().sum() > 0
    save_head(head, tmp_path / "h.pt")
    again = load_head(tmp_path / "h.pt")
    assert again.needs_prior and torch.equal(again.prior_weight, head.prior_weight)


def test_an_untrained_head_is_the_projection_of_the_log_prior():
    head = make_head().eval()
    assert not head.out1.weight.any()  # the residual starts at 0
    cond = head.example_condition(1)
    prior = torch.full((1, 6, 5), 1e-4)
    partners = torch.tensor([3, 0, 4, 1, 2])
    prior[0, torch.arange(5), partners] = 0.99  # row 5 unmatched
    cond = dataclasses.replace(cond, prior=prior, mask0=torch.ones(1, 6, dtype=torch.bool))
    x_t, t = torch.randn(1, 6, 5), torch.tensor([500])
    with torch.no_grad():
        out = head(x_t, t, cond)
    torch.testing.assert_close(out.logits, prior.clamp_min(head.config.prior_floor).log())
    sample = head.sample(cond, 2, generator=torch.Generator().manual_seed(0))
    assert sample.matrix[0, :5].argmax(-1).tolist() == partners.tolist()
    assert sample.matrix[0, 5].sum() < 0.5  # the unmatched row goes to the dustbin


def test_chains_carry_the_prior():
    head = make_head().eval()
    cond = head.example_condition(2)
    out = head.sample(cond, 2, num_samples=3, generator=torch.Generator().manual_seed(0))
    assert out.matrix.shape == (2, 6, 5) and out.matrix.isfinite().all()
