"""wrap()/unwrap(): hooks, modes, loss injection, private RNG, checkpoints, error messages."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch
from diffreg_plugin.adapters import Adapter, GenericAdapter, HostCheckError, TapData
from torch import nn
from toy_hosts import (  # tests/support is on sys.path (pyproject: pythonpath)
    FEAT_DIM,
    DictHost,
    HostLoss,
    InPlaceAdapter,
    InPlaceHost,
    InPlaceLoss,
    NoMatcherHost,
    TinyDenoiser,
    WrongSignatureHost,
    condition_of,
    extract_dict_host,
    generic_options,
    in_place_batch,
    make_batch,
    mutual_matches,
)

import diffreg_plugin as drp
from diffreg_plugin.api import create_denoiser
from diffreg_plugin.registry import ADAPTERS
from diffreg_plugin.wrap import (
    add_diffusion_loss,
    get_state,
    is_wrapped,
    pop_diffusion_loss,
    unwrap,
    wrap,
)

SEED = 7
STEPS = 2


def make_head(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return create_denoiser("generic", d_model=16, n_layers=2, n_heads=2, feat_dim=FEAT_DIM)


def make_host(seed: int = 0) -> DictHost:
    torch.manual_seed(seed)
    return DictHost()


def wrapped_pair(**wrap_kwargs):
    """(plain host, an identical host wrapped with the generic adapter)."""
    plain = make_host()
    wrapped = copy.deepcopy(plain)
    kwargs = dict(loss_module="criterion", num_steps=STEPS, seed=SEED)
    kwargs.update(wrap_kwargs)
    wrap(wrapped, "generic", make_head(), **kwargs, **generic_options())
    return plain, wrapped


def run(host: nn.Module, data: dict, seed: int = 123):
    """Forward + the host's loss + a global draw after everything, with a fixed global seed."""
    torch.manual_seed(seed)
    out = host(data)
    loss = host.criterion(out, data) if "gt_matrix" in data else None
    return out, loss, torch.rand(4)


def assert_same_output(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


# ----- registration ------------------------------------------------------------------------------
def test_wrap_in_one_call_registers_head_as_submodule():
    host = make_host()
    keys_before = list(host.state_dict())
    head = make_head()
    assert wrap(host, "generic", head, **generic_options()) is host
    assert host.diffreg_head is head and is_wrapped(host)
    param_ids = {id(p) for p in host.parameters()}
    assert all(id(p) in param_ids for p in head.parameters())
    keys = list(host.state_dict())
    assert keys[: len(keys_before)] == keys_before
    assert set(keys) - set(keys_before) == {"diffreg_head." + k for k in head.state_dict()}
    state = get_state(host)
    assert state.adapter.taps == ("matcher",) and isinstance(state.adapter, GenericAdapter)
    assert (state.train_mode, state.eval_mode) == ("shadow", "replace")
    assert ADAPTERS.get("generic") is GenericAdapter
    assert "GenericAdapter" in repr(state)


def test_head_moves_to_host_device_and_follows_host_to():
    host = make_host().to("meta")
    head = make_head()
    wrap(host, "generic", head, **generic_options())
    assert all(p.device.type == "meta" for p in head.parameters())
    host = make_host()
    head = make_head()
    wrap(host, "generic", head, **generic_options())
    host.to(torch.float64)  # .to() on the host reaches the head
    assert next(head.parameters()).dtype == torch.float64


# ----- training: shadow mode ---------------------------------------------------------------------
def test_train_shadow_adds_weighted_loss_and_keeps_host_bitwise():
    plain, wrapped = wrapped_pair(loss_weight=0.5)
    data = make_batch()
    plain.train()
    wrapped.train()
    out_ref, loss_ref, rand_ref = run(plain, data)
    out, loss, rand = run(wrapped, data)
    assert_same_output(out, out_ref)  # dropout and torch.rand after the tap unchanged
    assert torch.equal(rand, rand_ref)  # the global stream is where it would be
    assert torch.equal(loss["loss_match"], loss_ref["loss_match"])
    diff = loss["loss_diffreg"]
    assert diff.requires_grad is False and diff > 0
    torch.testing.assert_close(loss["loss"], loss_ref["loss"] + 0.5 * diff)
    state = get_state(wrapped)
    assert state.pending_loss is None and torch.equal(state.last_loss, diff)
    # the loss is the head's training_loss with a generator seeded with `seed`
    expected = wrapped.diffreg_head.training_loss(
        condition_of(wrapped, data),
        data["gt_matrix"],
        generator=torch.Generator().manual_seed(SEED),
    )
    torch.testing.assert_close(diff, expected.loss.detach())
    loss["loss"].backward()
    grads = [p.grad for p in wrapped.diffreg_head.parameters()]
    assert all(g is not None for g in grads) and any(bool(g.abs().sum() > 0) for g in grads)
    assert wrapped.encoder.weight.grad is not None


def test_diffusion_loss_flows_into_host_features():
    _, host = wrapped_pair(loss_module=None)
    host.train()
    host(make_batch())
    loss = pop_diffusion_loss(host)
    assert loss is not None and pop_diffusion_loss(host) is None
    (grad,) = torch.autograd.grad(loss, [host.encoder.weight])
    assert bool(grad.abs().sum() > 0)  # the adapter did not detach the features


def test_pending_loss_is_cleared_after_injection_and_per_forward():
    _, host = wrapped_pair()
    _, twin = wrapped_pair()
    data = make_batch()
    host.train()
    twin.train()
    out = host(data)
    first = host.criterion(out, data)
    second = host.criterion(out, data)  # nothing pending any more: added once only
    assert "loss_diffreg" in first and "loss_diffreg" not in second
    torch.testing.assert_close(second["loss"], first["loss"] - first["loss_diffreg"])
    # a forward without a loss call does not leak into the next one
    host(data)
    host(data)
    twin(data)
    pop_diffusion_loss(twin)
    twin(data)
    pop_diffusion_loss(twin)
    twin(data)
    assert torch.equal(pop_diffusion_loss(host).detach(), pop_diffusion_loss(twin).detach())


def test_missing_ground_truth_adds_nothing():
    plain, host = wrapped_pair()
    host.train()
    plain.train()
    no_gt = make_batch(gt=False)
    out = host(no_gt)
    assert get_state(host).pending_loss is None
    # the loss module then finds nothing pending and adds nothing
    data = make_batch()
    loss = host.criterion(out, data)
    assert "loss_diffreg" not in loss
    assert torch.equal(loss["loss"], plain.criterion(plain(no_gt), data)["loss"])


def test_train_mode_off_computes_no_loss():
    plain, host = wrapped_pair(train_mode="off")
    host.train()
    plain.train()
    data = make_batch()
    out, loss, _ = run(host, data)
    out_ref, loss_ref, _ = run(plain, data)
    assert_same_output(out, out_ref)
    assert loss.keys() == loss_ref.keys() and get_state(host).last_loss is None


# ----- evaluation --------------------------------------------------------------------------------
def test_eval_replace_writes_the_heads_sample_back():
    _, host = wrapped_pair()
    host.eval()
    data = make_batch()
    out = host(data)
    with torch.no_grad():
        cond = condition_of(host, data)
        expected = host.diffreg_head.sample(
            cond, STEPS, generator=torch.Generator().manual_seed(SEED)
        ).matrix
    assert torch.equal(out["conf_matrix"], expected)
    assert torch.equal(out["matches"], host.matcher.get_matches(expected))
    assert torch.equal(out["score"], host.gain * expected.sum((1, 2)))  # later stage used it
    assert torch.equal(get_state(host).last_sample.matrix, expected)
    assert torch.equal(host(data)["conf_matrix"], expected)  # deterministic per call
    assert not out["conf_matrix"].requires_grad


def test_eval_shadow_keeps_output_and_stores_sample():
    plain, host = wrapped_pair(eval_mode="shadow")
    plain.eval()
    host.eval()
    data = make_batch()
    out, _, rand = run(host, data)
    out_ref, _, rand_ref = run(plain, data)
    assert_same_output(out, out_ref)
    assert torch.equal(rand, rand_ref)
    sample = get_state(host).last_sample
    assert sample is not None and sample.matrix.shape == out["conf_matrix"].shape
    assert not torch.equal(sample.matrix, out["conf_matrix"])


def test_eval_off_and_mode_follows_the_tapped_module():
    plain, host = wrapped_pair(eval_mode="off")
    plain.eval()
    host.eval()
    data = make_batch()
    assert_same_output(run(host, data)[0], run(plain, data)[0])
    assert get_state(host).last_sample is None
    # replace mode, host in training but the tapped matcher in eval: the eval path runs
    _, host = wrapped_pair()
    host.train()
    host.matcher.eval()
    host(data)
    assert get_state(host).last_sample is not None and get_state(host).pending_loss is None


def test_warm_start_from_prior_and_default_generic_write_back():
    host = make_host()
    options = generic_options(write_back=None)  # default: replace the dict's matrix_key
    wrap(host, "generic", make_head(), num_steps=1, sample_kwargs={"init": "prior"}, **options)
    host.eval()
    data = make_batch()
    out = host(data)
    with torch.no_grad():
        cond = condition_of(host, data)
        expected = host.diffreg_head.sample(
            cond, 1, init=cond.prior, generator=torch.Generator().manual_seed(0)
        ).matrix
    assert torch.equal(out["conf_matrix"], expected)


# ----- the ELoFTR-like in-place host -------------------------------------------------------------
def test_in_place_host_train_and_eval():
    torch.manual_seed(0)
    host, loss_fn = InPlaceHost(), InPlaceLoss()
    plain = copy.deepcopy(host).eval()
    wrap(host, InPlaceAdapter(), make_head(), loss_module=loss_fn, num_steps=STEPS, seed=SEED)
    host.train()
    data = in_place_batch()
    assert host(data) is None
    assert loss_fn(data) is None
    diff = data["loss_scalars"]["loss_diffreg"]
    torch.testing.assert_close(data["loss"], data["loss_scalars"]["loss_c"] + diff)
    assert torch.equal(data["reported_diffreg"], diff)
    data["loss"].backward()
    assert host.diffreg_head.out0.weight.grad is not None
    # eval replace: data edited in place, matches re-derived by the host's get_coarse_match
    host.eval()
    data = in_place_batch()
    host(data)
    sample = get_state(host).last_sample.matrix
    assert torch.equal(data["conf_matrix"], sample)
    assert torch.equal(data["matches"], mutual_matches(sample, host.coarse_matching.threshold))
    # eval shadow: the host's values stay, the refined matrix sits next to them
    get_state(host).eval_mode = "shadow"
    data, ref = in_place_batch(), in_place_batch()
    host(data)
    plain(ref)
    for key in ("conf_matrix", "matches", "score"):
        assert torch.equal(data[key], ref[key]), key
    assert torch.equal(data["conf_matrix_diffreg"], get_state(host).last_sample.matrix)


# ----- unwrap, double wrap, checkpoints ----------------------------------------------------------
def _hook_count(module: nn.Module) -> int:
    return sum(
        len(m._forward_hooks) + len(m._forward_pre_hooks) + len(m._load_state_dict_post_hooks)
        + len(m._load_state_dict_pre_hooks)
        for m in module.modules()
    )  # fmt: skip


def test_double_wrap_raises_and_unwrap_restores_bitwise():
    host = make_host()
    data = make_batch()
    hooks_before = _hook_count(host)
    sd_before = host.state_dict()
    host.train()
    out_before = run(host, data)
    head = make_head()
    wrap(host, "generic", head, loss_module="criterion", **generic_options())
    with pytest.raises(RuntimeError, match="already wrapped; call unwrap first"):
        wrap(host, "generic", make_head(), **generic_options())
    run(host, data)
    host.eval()
    host(data)
    assert unwrap(host) is head
    assert not is_wrapped(host) and not hasattr(host, "diffreg_head")
    assert _hook_count(host) == hooks_before
    sd_after = host.state_dict()
    assert list(sd_after) == list(sd_before)
    assert all(torch.equal(sd_after[k], sd_before[k]) for k in sd_before)
    host.train()
    out_after = run(host, data)
    assert_same_output(out_after[0], out_before[0])
    assert torch.equal(out_after[1]["loss"], out_before[1]["loss"])
    assert torch.equal(out_after[2], out_before[2])
    with pytest.raises(RuntimeError, match="not wrapped"):
        unwrap(host)
    wrap(host, "generic", head, **generic_options())  # wrapping again works
    assert is_wrapped(host)


def test_pre_wrap_checkpoint_loads_strictly():
    host = make_host()
    checkpoint = host.state_dict()
    wrap(host, "generic", make_head(), **generic_options())
    result = host.load_state_dict(checkpoint, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    # inside an outer model too (key prefixes)
    outer = nn.ModuleDict({"model": make_host()})
    outer_checkpoint = outer.state_dict()
    wrap(outer["model"], "generic", make_head(), **generic_options())
    outer.load_state_dict(outer_checkpoint, strict=True)


def test_partial_head_keys_fail_strictly():
    host = make_host()
    wrap(host, "generic", make_head(), **generic_options())
    checkpoint = host.state_dict()
    head_keys = [k for k in checkpoint if k.startswith("diffreg_head.")]
    del checkpoint[head_keys[0]]
    with pytest.raises(RuntimeError, match="diffreg_head"):
        host.load_state_dict(checkpoint, strict=True)


def test_wrapped_checkpoint_round_trips_into_another_wrapped_host():
    source = make_host(1)
    wrap(source, "generic", make_head(1), **generic_options())
    target = make_host(2)
    wrap(target, "generic", make_head(2), **generic_options())
    target.load_state_dict(source.state_dict(), strict=True)
    for key, value in source.state_dict().items():
        assert torch.equal(target.state_dict()[key], value)


def test_deepcopy_of_wrapped_host_is_independent():
    host = make_host()
    wrap(host, "generic", make_head(), loss_module=None, **generic_options())
    twin = copy.deepcopy(host)  # e.g. an EMA model
    assert is_wrapped(pickle.loads(pickle.dumps(host)))  # torch.save(host) works too
    assert is_wrapped(twin) and twin.diffreg_head is not host.diffreg_head
    assert get_state(twin).head is twin.diffreg_head
    twin.train()
    twin(make_batch())
    assert get_state(host).pending_loss is None and get_state(twin).pending_loss is not None
    unwrap(twin)
    assert is_wrapped(host)
    host.train()
    host(make_batch())
    assert pop_diffusion_loss(host) is not None


# ----- errors ------------------------------------------------------------------------------------
def test_check_host_names_missing_submodule_and_mutates_nothing():
    host = NoMatcherHost()
    keys = list(host.state_dict())
    with pytest.raises(HostCheckError, match=r"no submodule 'matcher'.*Did you mean 'matchr'"):
        wrap(host, "generic", make_head(), **generic_options())
    assert not is_wrapped(host) and not hasattr(host, "diffreg_head")
    assert list(host.state_dict()) == keys and _hook_count(host) == 0
    with pytest.raises(ValueError, match="loss_module.*no submodule 'loss'"):
        wrap(make_host(), "generic", make_head(), loss_module="loss", **generic_options())


def test_check_host_names_wrong_forward_signature():
    host = WrongSignatureHost()
    with pytest.raises(HostCheckError, match=r"WrongSignatureMatcher\.forward\(a.*'feats0'"):
        wrap(host, "generic", make_head(), **generic_options())
    assert _hook_count(host) == 0
    with pytest.raises(HostCheckError, match="order"):
        opts = generic_options(expected_params=("feats1", "feats0"))
        wrap(make_host(), "generic", make_head(), **opts)


def test_wrapper_containers_are_refused():
    with pytest.raises(TypeError, match="before DistributedDataParallel"):
        wrap(nn.DataParallel(make_host()), "generic", make_head(), **generic_options())
    compiled = torch.compile(make_host())
    with pytest.raises(TypeError, match="before torch.compile"):
        wrap(compiled, "generic", make_head(), **generic_options())
    host = make_host()
    wrap(host, "generic", make_head(), **generic_options())
    assert is_wrapped(nn.DataParallel(host))  # helpers look through the containers
    with pytest.raises(TypeError, match="unwrap the inner module"):
        unwrap(nn.DataParallel(host))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"train_mode": "replace"}, "train_mode: expected one of 'shadow', 'off'"),
        ({"eval_mode": "on"}, "eval_mode: expected one of 'replace', 'shadow', 'off'"),
        ({"num_steps": 0}, "num_steps"),
        ({"sample_kwargs": {"num_steps": 3}}, "pass num_steps to wrap"),
        ({"sample_kwargs": {"etaa": 1.0}}, "unknown option.*'etaa'"),
        ({"sample_kwargs": {"init": "host"}}, "init must be a tensor or 'prior'"),
    ],
)
def test_invalid_options(kwargs, match):
    host = make_host()
    with pytest.raises(ValueError, match=match):
        wrap(host, "generic", make_head(), **kwargs, **generic_options())
    assert not is_wrapped(host)


def test_adapter_resolution_errors():
    host = make_host()
    with pytest.raises(ValueError, match="unknown adapter 'generik'.*'generic'"):
        wrap(host, "generik", make_head(), **generic_options())
    adapter = GenericAdapter(**generic_options())
    with pytest.raises(TypeError, match="only accepted with an adapter name"):
        wrap(host, adapter, make_head(), tap="matcher")
    with pytest.raises(TypeError, match="head"):
        wrap(host, adapter, object())
    wrap(host, adapter, make_head())
    assert get_state(host).adapter is adapter


# ----- plain-function losses ---------------------------------------------------------------------
def test_pop_and_add_diffusion_loss():
    _, host = wrapped_pair(loss_module=None, loss_weight=0.25)
    host.train()
    data = make_batch()
    base = torch.tensor(1.0)
    assert add_diffusion_loss(host, base) is base  # nothing pending yet
    out = host(data)
    pending = get_state(host).pending_loss
    total = add_diffusion_loss(host, base)
    torch.testing.assert_close(total, base + 0.25 * pending)
    assert add_diffusion_loss(host, base) is base
    host(data)
    as_dict = add_diffusion_loss(host, HostLoss()(out, data))
    assert "loss_diffreg" in as_dict
    with pytest.raises(RuntimeError, match="not wrapped"):
        pop_diffusion_loss(make_host())


# ----- a user-defined denoiser, adapter hooks ----------------------------------------------------
def test_user_defined_denoiser_with_dropout_keeps_host_rng():
    plain = make_host()
    host = copy.deepcopy(plain)
    torch.manual_seed(0)
    head = TinyDenoiser(dropout=0.5, d_model=16, n_heads=2, projection="dual_softmax")
    wrap(host, "generic", head, loss_module="criterion", **generic_options())
    host.train()
    plain.train()
    data = make_batch()
    out, loss, rand = run(host, data)
    out_ref, _, rand_ref = run(plain, data)
    assert_same_output(out, out_ref)
    assert torch.equal(rand, rand_ref)
    loss["loss"].backward()
    assert head.in0.weight.grad is not None
    host.eval()
    assert host(data)["conf_matrix"].shape == out["conf_matrix"].shape


class _TrainOnly(GenericAdapter):
    def active(self, tap: str, training: bool) -> bool:
        return training


def test_adapter_active_and_extract_none_skip_calls():
    host = make_host()
    wrap(host, _TrainOnly(**generic_options()), make_head())
    host.eval()
    host(make_batch())
    assert get_state(host).last_sample is None
    host = make_host()
    wrap(host, "generic", make_head(), tap="matcher", extract=lambda *a: None)
    host.train()
    host(make_batch())
    assert get_state(host).pending_loss is None


def test_default_inject_loss_types():
    class Minimal(Adapter):
        name = "minimal"
        taps = ("matcher",)

        def extract(self, module, args, kwargs, output):
            return TapData(*extract_dict_host(module, args, kwargs, output))

    adapter = Minimal()
    loss = torch.tensor(2.0)
    assert torch.equal(adapter.inject_loss(torch.tensor(1.0), loss, 0.5, (), {}), torch.tensor(2.0))
    original = {"loss": torch.tensor(1.0)}
    new = adapter.inject_loss(original, loss, 1.0, (), {})
    assert new is not original and "loss_diffreg" not in original
    assert torch.equal(new["loss"], torch.tensor(3.0))
    with pytest.raises(TypeError, match="minimal adapter.*tuple"):
        adapter.inject_loss((loss,), loss, 1.0, (), {})
    with pytest.raises(NotImplementedError, match="minimal adapter"):
        adapter.write_back(None, None, None, (), {}, None, "replace")


def test_deepcopy_survives_a_collected_external_loss_module():
    import copy
    import gc

    host = DictHost()
    wrap(host, "generic", make_head(), loss_module=HostLoss(), **generic_options())
    gc.collect()  # the caller kept no reference to the loss module
    clone = copy.deepcopy(host)
    assert is_wrapped(clone)


# ----- clipping a wrapped host --------------------------------------------------------------------
def _backward(host: nn.Module, scale_head: float = 1.0) -> None:
    host.train()
    data = make_batch()
    _, loss, _ = run(host, data)
    host.zero_grad(set_to_none=True)
    loss["loss"].backward()
    if is_wrapped(host) and scale_head != 1.0:
        for p in host.diffreg_head.parameters():
            p.grad.mul_(scale_head)  # a head whose gradient is much larger than the host's


def test_clip_grad_norm_clips_the_head_apart_from_the_host():
    _, host = wrapped_pair()
    own = [p for n, p in host.named_parameters() if not n.startswith("diffreg_head.")]
    _backward(host, scale_head=1e3)
    grads = [p.grad.clone() for p in own]
    reference = torch.cat([g.flatten() for g in grads]).norm()  # the host's group alone
    own_norm, head_norm = drp.clip_grad_norm_(host, 0.01)
    torch.testing.assert_close(own_norm, reference)
    for p, g in zip(own, grads):  # the head's norm did not shrink the host's step
        torch.testing.assert_close(p.grad, g * (0.01 / (reference + 1e-6)))
    head_grads = [p.grad for p in host.diffreg_head.parameters()]
    assert head_norm > 1.0 and torch.linalg.vector_norm(
        torch.cat([g.flatten() for g in head_grads])
    ) == pytest.approx(0.01, rel=1e-4)
    # one clip over both, as torch does: the host's step shrinks by the head's norm
    _backward(host, scale_head=1e3)
    torch.nn.utils.clip_grad_norm_(list(host.parameters()), 0.01)
    shrunk = torch.cat([p.grad.flatten() for p in own]).norm()
    assert shrunk < 0.01 * 1e-2


def test_clip_grad_norm_on_an_unwrapped_host_is_torchs():
    host, twin = make_host(), make_host()
    for h in (host, twin):
        _backward(h)
    own_norm, head_norm = drp.clip_grad_norm_(host, 0.05)
    reference = torch.nn.utils.clip_grad_norm_(list(twin.parameters()), 0.05)
    assert head_norm is None and torch.equal(own_norm, reference)
    for a, b in zip(host.parameters(), twin.parameters()):
        assert torch.equal(a.grad, b.grad)
    extra = nn.Parameter(torch.ones(3))
    extra.grad = torch.full((3,), 100.0)  # e.g. a loss module's parameter in the optimizer
    drp.clip_grad_norm_(host, 0.05, [*host.parameters(), extra])
    assert extra.grad.norm() <= 0.05 + 1e-6
    for bad, error in ((0, ValueError), (float("nan"), ValueError), (True, TypeError)):
        with pytest.raises(error, match="max_norm"):
            drp.clip_grad_norm_(host, bad)
