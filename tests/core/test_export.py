"""torch.export (dynamic B, M, N) of a denoise step and an unrolled sampler; ONNX; compile.

The default run exports the generic head's step and a 2-step sampler once each (a few seconds);
the rigid3d head, ONNX and ``torch.compile`` are opt-in (``-m slow``).
"""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin import export as X
from diffreg_plugin.api import MatchingCondition
from diffreg_plugin.attention import _key_mask
from diffreg_plugin.compile import compile_denoiser, decompile_denoiser, is_compiled

SHAPES = [(2, 6, 5), (1, 3, 9), (3, 2, 2), (1, 1, 1), (2, 1, 4)]  # B, M, N; exported at (2, 6, 5)


def make_head(name: str = "generic", seed: int = 0, **overrides):
    torch.manual_seed(seed)
    options = dict(d_model=12, n_layers=2, n_heads=2, sinkhorn_iters=3)
    options["feat_dim"] = 8 if name == "generic" else 12
    options.update(overrides)
    return drp.create_denoiser(name, **options).eval()


def inputs(head, B, M, N, seed=0, **kwargs):
    return X.example_inputs(head, B, M, N, generator=torch.Generator().manual_seed(seed), **kwargs)


def condition(i: dict) -> MatchingCondition:
    feats, masks = (i["feats0"], i["feats1"]), (i["mask0"], i["mask1"])
    return MatchingCondition(
        *feats, *masks, pos0=i.get("pos0"), pos1=i.get("pos1"), prior=i.get("prior")
    )


def reference_sample(head, i: dict, num_steps: int, seed: int, **options):
    """head.sample with the generator whose first draw is ``i['noise']``."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        return head.sample(condition(i), num_steps, generator=g, init=i.get("init"), **options)


def with_noise(sampler, i: dict, seed: int) -> dict:
    B, M, N = i["noise"].shape
    noise = sampler.noise_inputs((B, M, N), generator=torch.Generator().manual_seed(seed))
    return dict(i, **noise)


# ----- eager: the tensor-only modules are the head ----------------------------------------------
@pytest.mark.parametrize("name", ["generic", "rigid3d"])
def test_denoise_step_equals_the_heads_forward(name):
    head = make_head(name)
    step = X.DenoiseStep(head, return_logits=True)
    assert list(step.state_dict()) == ["head." + k for k in head.state_dict()]
    for B, M, N in SHAPES:
        i = inputs(head, B, M, N)
        with torch.no_grad():
            matrix, logits = step(**i)
            out = head(i["x_t"], i["t"], condition(i))
        assert torch.equal(matrix, out.matrix) and torch.equal(logits, out.logits)


@pytest.mark.parametrize("name", ["generic", "rigid3d"])
@pytest.mark.parametrize("warm", [False, True])
@pytest.mark.parametrize("spacing", ["trailing", "quadratic", "diffreg"])
@pytest.mark.parametrize("chain", [("hard", "fresh"), ("soft", "ddim"), ("hard", "ddim")])
def test_unrolled_sampler_equals_head_sample(name, warm, spacing, chain):
    x0_update, renoise = chain
    head = make_head(name, x0_update=x0_update, renoise=renoise)
    sampler = X.UnrolledSampler(head, 3, warm_start=warm, spacing=spacing)
    expected = reference_sample(
        head, inputs(head, 2, 6, 5, sampler=True, warm_start=warm), 3, 7, spacing=spacing
    )
    assert sampler.timesteps == tuple(expected.timesteps.tolist())
    assert sampler.renoise_steps == (3 - (spacing != "diffreg") if renoise == "fresh" else 0)
    for B, M, N in [(2, 6, 5), (1, 4, 7)]:
        i = with_noise(sampler, inputs(head, B, M, N, sampler=True, warm_start=warm), seed=7)
        with torch.no_grad():
            out = sampler(**i)
        ref = reference_sample(head, i, 3, seed=7, spacing=spacing).matrix
        assert torch.equal(out, ref)


def test_unrolled_sampler_arguments():
    head = make_head()
    assert X.UnrolledSampler(head, 2, warm_start=True).timesteps[0] <= head.config.warm_start_t
    i = inputs(head, 2, 4, 4, sampler=True)
    with pytest.raises(ValueError, match="init"):
        X.UnrolledSampler(head, 2, warm_start=True)(**i)
    with pytest.raises(ValueError, match="init"):
        X.UnrolledSampler(head, 2)(**i, init=torch.rand(2, 4, 4))
    with pytest.raises(ValueError, match="step_noise"):  # fresh re-noising needs its noise
        X.UnrolledSampler(head, 2)(**i)
    i = inputs(head, 2, 4, 4, sampler=True, renoise_steps=1)
    assert i["step_noise"].shape == (1, 2, 4, 4)
    with pytest.raises(TypeError, match="MatchingMatrixDenoiser"):
        X.DenoiseStep(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="unknown argument"):
        X.dynamic_shapes({"x": torch.zeros(1)})
    spec = X.dynamic_shapes(i)
    assert set(spec) == set(i) and spec["noise"][0] is spec["mask0"][0]  # one B for all
    assert spec["noise"][1] is spec["feats0"][1] and spec["noise"][2] is spec["mask1"][1]
    assert X.dynamic_shapes({"pos0": None})["pos0"] is None


def test_eager_value_checks_still_run():
    """The tracing guards leave eager validation (and the attention fast path) as before."""
    head = make_head()
    i = inputs(head, 2, 4, 3)
    bad = i["feats0"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="feats0: contains NaN"):
        X.DenoiseStep(head)(**dict(i, feats0=bad))
    with pytest.raises(ValueError, match="timesteps must lie"):
        X.DenoiseStep(head)(**dict(i, t=torch.tensor([0, 5000])))
    assert _key_mask(torch.ones(2, 3, dtype=torch.bool)) is None  # the fast path
    assert _key_mask(torch.tensor([[True, False]])).shape == (1, 1, 1, 2)


def test_a_head_that_reads_the_prior_takes_it_as_an_input():
    head = make_head(prior_skip=True)
    i = inputs(head, 2, 6, 5)
    assert i["prior"].shape == (2, 6, 5)
    with torch.no_grad():
        assert torch.equal(X.DenoiseStep(head)(**i), head(i["x_t"], i["t"], condition(i)).matrix)
    sampler = X.UnrolledSampler(head, 2, warm_start=True)
    i = with_noise(sampler, inputs(head, 2, 6, 5, sampler=True, warm_start=True), seed=3)
    with torch.no_grad():
        assert torch.equal(sampler(**i), reference_sample(head, i, 2, seed=3).matrix)
    step_inputs = inputs(head, 2, 6, 5)
    del step_inputs["prior"]
    with pytest.raises(ValueError, match="needs prior"):
        X.DenoiseStep(head)(**step_inputs)


# ----- torch.export ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported_step():
    head = make_head()
    return head, X.export_denoise_step(head, inputs(head, 2, 6, 5))


def test_exported_step_matches_eager_for_other_sizes(exported_step):
    head, program = exported_step
    module = program.module()
    for B, M, N in SHAPES:
        i = inputs(head, B, M, N, seed=B * 100 + M * 10 + N)
        with torch.no_grad():
            out = module(**i)
            ref = head(i["x_t"], i["t"], condition(i)).matrix
        assert out.shape == (B, M, N)
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    # the program carries the head's weights under their state_dict names
    assert {k for k, _ in program.named_parameters()} == {
        "head." + k for k, _ in head.named_parameters()
    }


def test_exported_unrolled_sampler_matches_head_sample():
    head = make_head(sinkhorn_iters=2)
    sampler = X.UnrolledSampler(head, 2)
    program = X.export_sampler(head, 2, inputs(head, 2, 6, 5, sampler=True, renoise_steps=1))
    for B, M, N in [(2, 6, 5), (1, 3, 8), (3, 2, 2)]:
        i = with_noise(sampler, inputs(head, B, M, N, sampler=True), seed=B + M + N)
        with torch.no_grad():
            out = program.module()(**i)
        ref = reference_sample(head, i, 2, seed=B + M + N).matrix
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_export_rigid3d_step_and_warm_sampler():
    head = make_head("rigid3d")
    program = X.export_denoise_step(head, inputs(head, 2, 6, 5))
    for B, M, N in SHAPES:
        i = inputs(head, B, M, N, seed=1)
        with torch.no_grad():
            out = program.module()(**i)
            ref = head(i["x_t"], i["t"], condition(i)).matrix
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    sampler = X.UnrolledSampler(head, 2, warm_start=True)
    program = X.export_sampler(
        head,
        2,
        inputs(head, 2, 6, 5, sampler=True, warm_start=True, renoise_steps=1),
        warm_start=True,
    )
    for B, M, N in [(2, 6, 5), (1, 4, 7)]:
        i = with_noise(sampler, inputs(head, B, M, N, sampler=True, warm_start=True), seed=3)
        with torch.no_grad():
            out = program.module()(**i)
        torch.testing.assert_close(
            out, reference_sample(head, i, 2, seed=3).matrix, rtol=1e-5, atol=1e-6
        )


# ----- ONNX (the "onnx" extra) --------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("what", ["step", "sampler"])
def test_onnx_matches_eager(tmp_path, what):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    head = make_head(sinkhorn_iters=2)
    sampler = what == "sampler"
    module = X.UnrolledSampler(head, 2) if sampler else X.DenoiseStep(head)
    path = tmp_path / f"{what}.onnx"
    R = module.renoise_steps if sampler else 0
    X.export_onnx(module, inputs(head, 2, 6, 5, sampler=sampler, renoise_steps=R), path)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [x.name for x in session.get_inputs()][:1] == ["noise" if sampler else "x_t"]
    for B, M, N in [(2, 6, 5), (1, 3, 9), (3, 7, 2)]:
        i = inputs(head, B, M, N, seed=M, sampler=sampler, renoise_steps=R)
        (out,) = session.run(None, {k: v.numpy() for k, v in i.items()})
        with torch.no_grad():
            ref = module(**i)
        torch.testing.assert_close(torch.from_numpy(out), ref, rtol=1e-4, atol=1e-5)


# ----- compile_denoiser ---------------------------------------------------------------------------
def test_compile_denoiser_in_place_without_compiling_yet():
    head = make_head()
    keys = list(head.state_dict())
    assert compile_denoiser(head, buckets=(8, 16), backend="eager") is head
    assert is_compiled(head) and list(head.state_dict()) == keys
    assert [head.forward.bucket(n) for n in (1, 8, 9, 16, 17)] == [8, 8, 16, 16, None]
    # sizes above the largest bucket and empty sides run the eager step: nothing compiles
    for B, M, N in [(2, 20, 3), (2, 0, 3)]:
        i = inputs(head, B, M, N)
        with torch.no_grad():
            out = head(i["x_t"], i["t"], condition(i))
            ref = type(head).forward(head, i["x_t"], i["t"], condition(i))
        assert torch.equal(out.matrix, ref.matrix)
    assert head.forward.calls_compiled == 0 and head.forward._compiled is None
    # eager validation first: the same errors as the plain head
    i = inputs(head, 2, 4, 3)
    with pytest.raises(ValueError, match="timesteps must lie"):
        head(i["x_t"], torch.tensor([0, 5000]), condition(i))
    # copies and pickles keep the compiled step, bound to the copy
    for twin in (copy.deepcopy(head), pickle.loads(pickle.dumps(head))):
        assert is_compiled(twin) and twin.forward.head is twin
    assert decompile_denoiser(head) is head and not is_compiled(head)
    assert list(head.state_dict()) == keys
    for bad in [(), (8, 8), (0, 8), (8.0,)]:
        with pytest.raises(ValueError, match="buckets"):
            compile_denoiser(head, buckets=bad)
    with pytest.raises(TypeError):
        compile_denoiser(torch.nn.Linear(2, 2))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["generic", "rigid3d"])
def test_compiled_step_matches_eager(name):
    """Padded to a bucket and compiled (inductor): matches the eager head; sample and loss too."""
    head = make_head(name)
    ref = copy.deepcopy(head)
    compile_denoiser(head, buckets=(8, 16))
    for B, M, N in [(2, 6, 5), (2, 7, 3), (2, 5, 8)]:  # one bucket: one compiled graph
        i = inputs(head, B, M, N, seed=M)
        with torch.no_grad():
            out = head(i["x_t"], i["t"], condition(i))
            expected = ref(i["x_t"], i["t"], condition(i))
        assert out.matrix.shape == (B, M, N)
        torch.testing.assert_close(out.matrix, expected.matrix, rtol=1e-5, atol=1e-5)
    assert head.forward.calls_compiled == 3
    i = inputs(head, 2, 6, 5)
    cond = condition(i)
    with torch.no_grad():
        got = head.sample(cond, 2, generator=torch.Generator().manual_seed(0)).matrix
        want = ref.sample(cond, 2, generator=torch.Generator().manual_seed(0)).matrix
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    head.train()
    ref.train()
    target = torch.zeros(2, 6, 5, dtype=torch.bool)
    target[:, torch.arange(5), torch.arange(5)] = True
    losses = [
        h.training_loss(cond, target, generator=torch.Generator().manual_seed(1)).loss
        for h in (head, ref)
    ]
    torch.testing.assert_close(losses[0], losses[1], rtol=1e-5, atol=1e-6)
    losses[0].backward()
    losses[1].backward()
    for (n, p), q in zip(head.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-4, atol=1e-6, msg=n)
