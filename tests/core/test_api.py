"""The denoiser API: condition validation, configs, one step, the loss, sampling, bad input."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from diffreg_plugin.api import MatchingCondition, create_denoiser
from diffreg_plugin.heads import GenericConfig


def small_head(**overrides):
    torch.manual_seed(0)
    options = dict(feat_dim=8, d_model=16, n_layers=2, n_heads=2)
    options.update(overrides)
    return create_denoiser("generic", **options)


def make_cond(B=2, M=5, N=7, C=8, dtype=torch.float32, seed=0, **kwargs):
    g = torch.Generator().manual_seed(seed)
    return MatchingCondition(
        torch.randn(B, M, C, generator=g, dtype=dtype),
        torch.randn(B, N, C, generator=g, dtype=dtype),
        **kwargs,
    )


# ----- MatchingCondition --------------------------------------------------------------------------
def test_condition_fills_masks_and_reports_shape():
    cond = make_cond()
    assert cond.shape == (2, 5, 7)
    assert cond.mask0.dtype == torch.bool and cond.mask0.all() and cond.mask1.shape == (2, 7)
    assert cond.pair_mask.shape == (2, 5, 7)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mask0": torch.ones(2, 4, dtype=torch.bool)}, "mask0"),
        ({"mask1": torch.ones(2, 7)}, "mask1"),
        ({"pos0": torch.zeros(2, 5, 4)}, "pos0"),
        ({"pos1": torch.zeros(2, 6, 3)}, "pos1"),
        ({"prior": torch.zeros(2, 5, 6)}, "prior"),
        ({"prior": torch.full((2, 5, 7), float("nan"))}, "prior"),
    ],
)
def test_condition_rejects_bad_inputs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_cond(**kwargs)


def test_condition_rejects_bad_features():
    good = torch.zeros(2, 5, 8)
    with pytest.raises(ValueError, match="feats1"):
        MatchingCondition(good, torch.zeros(3, 5, 8))  # batch sizes differ
    with pytest.raises(ValueError, match="feats0"):
        MatchingCondition(torch.zeros(5, 8), good)
    with pytest.raises(ValueError, match="feats0"):
        MatchingCondition(torch.zeros(2, 5, 8, dtype=torch.long), good)
    bad = good.clone()
    bad[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="feats1.*NaN or Inf"):
        MatchingCondition(good, bad)
    with pytest.raises(TypeError, match="feats0"):
        MatchingCondition([[0.0]], good)


# ----- configs ------------------------------------------------------------------------------------
def test_config_unknown_key_suggests_the_closest():
    with pytest.raises(ValueError, match="did you mean 'n_layers'"):
        GenericConfig().replace(n_layer=3)
    with pytest.raises(ValueError, match="did you mean 'd_model'"):
        create_denoiser("generic", d_modle=8)


def test_config_json_round_trip_and_frozen():
    cfg = GenericConfig(d_model=32, projection_options={"iters": 5}, feat_dim1=12)
    again = GenericConfig.from_json(cfg.to_json())
    assert again == cfg
    assert json.loads(cfg.to_json())["feat_dim1"] == 12
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.d_model = 8


def test_config_rejects_inconsistent_values():
    with pytest.raises(ValueError, match="divisible"):
        GenericConfig(d_model=10, n_heads=4)
    with pytest.raises(ValueError, match="warm_start_t"):
        GenericConfig(warm_start_t=1000)


def test_unknown_registered_names_fail_at_construction():
    with pytest.raises(ValueError, match="unknown projection 'sinkorn'.*sinkhorn"):
        small_head(projection="sinkorn")
    with pytest.raises(ValueError, match="unknown embedding"):
        small_head(embedding="nope")
    with pytest.raises(ValueError, match="noise"):
        small_head(noise="uniform")
    with pytest.raises(ValueError, match="unknown denoiser"):
        create_denoiser("genric")


# ----- one step -----------------------------------------------------------------------------------
def test_forward_shapes_masks_and_marginals():
    head = small_head()
    mask1 = torch.ones(2, 7, dtype=torch.bool)
    mask1[1, 5:] = False
    cond = make_cond(mask1=mask1)
    x_t = torch.randn(2, 5, 7)
    out = head(x_t, torch.tensor([10, 900]), cond)
    assert out.matrix.shape == out.logits.shape == (2, 5, 7)
    assert torch.isfinite(out.matrix).all()
    assert (out.matrix[1, :, 5:] == 0).all()
    # Sinkhorn: the shorter side (rows, 5 of them) sums to one.
    torch.testing.assert_close(out.matrix.sum(-1), torch.ones(2, 5), atol=1e-3, rtol=0)


def test_padded_item_equals_item_alone():
    head = small_head().eval()
    cond = make_cond(B=1, M=4, N=6)
    x_t = torch.randn(1, 4, 6)
    t = torch.tensor([500])
    alone = head(x_t, t, cond).matrix
    pad = MatchingCondition(
        torch.cat([cond.feats0, torch.randn(1, 3, 8) * 50], 1),
        torch.cat([cond.feats1, torch.randn(1, 2, 8) * 50], 1),
        mask0=torch.tensor([[True] * 4 + [False] * 3]),
        mask1=torch.tensor([[True] * 6 + [False] * 2]),
    )
    x_pad = torch.nn.functional.pad(x_t, (0, 2, 0, 3), value=3.0)
    padded = head(x_pad, t, pad).matrix
    torch.testing.assert_close(padded[:, :4, :6], alone, atol=1e-5, rtol=1e-4)
    assert (padded[:, 4:] == 0).all() and (padded[:, :, 6:] == 0).all()


def test_every_parameter_gets_a_gradient():
    head = small_head(dustbin=True)
    cond = make_cond()
    target = torch.zeros(2, 5, 7)
    target[:, torch.arange(5), torch.arange(5)] = 1
    head.training_loss(cond, target, generator=torch.Generator().manual_seed(1)).loss.backward()
    missing = [n for n, p in head.named_parameters() if p.grad is None]
    assert not missing, missing
    assert all(torch.isfinite(p.grad).all() for p in head.parameters())


def test_float64_forward_and_gradients_flow_into_features():
    head = small_head().double()
    feats0 = torch.randn(1, 3, 8, dtype=torch.float64, requires_grad=True)
    cond = MatchingCondition(feats0, torch.randn(1, 4, 8, dtype=torch.float64))
    out = head(torch.randn(1, 3, 4, dtype=torch.float64), torch.tensor([3]), cond)
    assert out.matrix.dtype == torch.float64
    out.matrix.sum().backward()
    assert feats0.grad is not None and torch.isfinite(feats0.grad).all()


# ----- loss and sampling --------------------------------------------------------------------------
def test_training_loss_uses_only_the_given_generator():
    head = small_head()
    cond = make_cond()
    target = torch.zeros(2, 5, 7)
    target[:, 0, 0] = 1
    state = torch.random.get_rng_state()
    a = head.training_loss(cond, target, generator=torch.Generator().manual_seed(3))
    assert torch.equal(torch.random.get_rng_state(), state)
    b = head.training_loss(cond, target, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.t, b.t) and torch.equal(a.loss, b.loss)
    assert a.t.dtype == torch.int64 and a.loss.dim() == 0


def test_sample_shapes_trajectory_and_determinism():
    head = small_head().eval()
    cond = make_cond()
    out = head.sample(cond, num_steps=3, generator=torch.Generator().manual_seed(0),
                      return_trajectory=True)  # fmt: skip
    again = head.sample(cond, num_steps=3, generator=torch.Generator().manual_seed(0))
    assert out.matrix.shape == (2, 5, 7) and torch.equal(out.matrix, again.matrix)
    assert len(out.trajectory) == 3 and torch.equal(out.trajectory[-1], out.matrix)
    assert out.timesteps.tolist() == sorted(out.timesteps.tolist(), reverse=True)
    assert again.trajectory is None
    assert not out.matrix.requires_grad


def test_sample_reads_x_once_and_still_never_returns_nan(monkeypatch):
    from diffreg_plugin import denoiser

    head = small_head().eval()
    cond = make_cond()
    reads = []
    real = denoiser.check_finite
    monkeypatch.setattr(
        denoiser, "check_finite", lambda name, x: (reads.append(name), real(name, x))
    )
    head.sample(cond, num_steps=3)
    assert not any(name == "x_t" for name in reads) and reads[-1].startswith("sample:")
    with pytest.raises(ValueError, match="x_t: contains NaN"):  # a direct step still checks
        head(torch.full((2, 5, 7), float("nan")), torch.tensor([1, 2]), cond)
    # a projection that breaks at the last step (earlier NaN would reach the next step's
    # logits check): the final read names it
    calls = []

    def project(logits, c):
        calls.append(1)
        out = head.__class__.project(head, logits, c)
        return out * float("nan") if len(calls) == 3 else out

    monkeypatch.setattr(head, "project", project)
    with pytest.raises(ValueError, match=r"sample: the estimate of the 'sinkhorn' projection"):
        head.sample(cond, num_steps=3)


def test_sample_warm_start_begins_at_start_t():
    head = small_head().eval()
    cond = make_cond()
    prior = torch.rand(2, 5, 7)
    out = head.sample(cond, num_steps=2, init=prior, start_t=199)
    assert out.timesteps[0].item() == 199 and len(out.timesteps) == 2
    default = head.sample(cond, num_steps=2, init=prior)
    assert default.timesteps[0].item() == head.config.warm_start_t


@pytest.mark.parametrize("M, N", [(0, 4), (3, 0), (0, 0)])
def test_empty_sides_give_empty_results(M, N):
    head = small_head()
    cond = make_cond(M=M, N=N)
    assert head.sample(cond, num_steps=2).matrix.shape == (2, M, N)
    loss = head.training_loss(cond, torch.zeros(2, M, N)).loss
    assert loss.item() == 0.0
    loss.backward()
    assert all(p.grad is not None for p in head.parameters())


def test_all_masked_item_gives_zeros_not_nan():
    head = small_head().eval()
    mask0 = torch.ones(2, 5, dtype=torch.bool)
    mask0[1] = False
    cond = make_cond(mask0=mask0)
    out = head.sample(cond, num_steps=2)
    assert torch.isfinite(out.matrix).all() and (out.matrix[1] == 0).all()


def test_bad_step_inputs_name_the_argument():
    head = small_head()
    cond = make_cond()
    x_t = torch.randn(2, 5, 7)
    with pytest.raises(ValueError, match="x_t"):
        head(torch.randn(2, 5, 6), torch.tensor([1, 2]), cond)
    with pytest.raises(ValueError, match="x_t.*NaN"):
        head(torch.full((2, 5, 7), float("nan")), torch.tensor([1, 2]), cond)
    with pytest.raises(ValueError, match="t: expected dtype torch.int64"):
        head(x_t, torch.tensor([1.0, 2.0]), cond)
    with pytest.raises(ValueError, match=r"t: expected shape \(2\)"):
        head(x_t, torch.tensor([1]), cond)
    with pytest.raises(ValueError, match=r"t: timesteps must lie in \[0, 1000\)"):
        head(x_t, torch.tensor([0, 1000]), cond)
    with pytest.raises(ValueError, match="target"):
        head.training_loss(cond, torch.zeros(2, 5, 6))
    with pytest.raises(ValueError, match="target"):
        head.training_loss(cond, torch.zeros(2, 5, 7, dtype=torch.long))
    with pytest.raises(ValueError, match="init"):
        head.sample(cond, init=torch.zeros(2, 4, 7))
    with pytest.raises(ValueError, match="feats0: expected 8 channels"):
        head(x_t, torch.tensor([1, 2]), make_cond(C=9))


def test_caller_tensors_are_not_modified():
    head = small_head()
    cond = make_cond()
    x_t = torch.randn(2, 5, 7)
    target = torch.zeros(2, 5, 7)
    target[:, 1, 1] = 1
    copies = [x.clone() for x in (cond.feats0, cond.feats1, x_t, target)]
    head(x_t, torch.tensor([1, 2]), cond)
    head.training_loss(cond, target)
    head.sample(cond, num_steps=2, init=target)
    for before, after in zip(copies, (cond.feats0, cond.feats1, x_t, target)):
        assert torch.equal(before, after)
