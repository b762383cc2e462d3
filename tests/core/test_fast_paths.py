"""Fast paths (speed, memory, scale) against their reference paths, and a smoke run
of ``diffreg bench-scale --quick``.

- ``sinkhorn(impl="exp")`` (stabilised exp domain) equals ``impl="log"`` to tight tolerance on
  random, masked, dustbin and large-logit inputs, with gradients; forced mid-run fallbacks and
  kernel absorptions give the same iterates.
- ``dual_softmax`` / ``softmax`` (fused) equal the masked reference formula.
- ``DDIMSampler.step(in_place=True)`` equals the out-of-place step bitwise; ``sample`` (in-place
  steps, no clone at the clean end) equals a reference loop written with the out-of-place step.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

import diffreg_plugin as drp
import diffreg_plugin.projections as P
from diffreg_plugin import cli
from diffreg_plugin.api import MatchingCondition, create_denoiser
from diffreg_plugin.bench.runners import scale
from diffreg_plugin.diffusion import DDIMSampler, NoiseSchedule, q_sample, sample_noise
from diffreg_plugin.projections import dual_softmax, sinkhorn, softmax


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _logits(B, M, N, dtype=torch.float64, scale=2.0, seed=0):
    return torch.randn(B, M, N, generator=_gen(seed), dtype=dtype) * scale


def _masks(B=3, M=37, N=29, seed=1):
    """Ragged masks: item 0 ragged, item 1 full, item 2 with one valid row."""
    g = _gen(seed)
    mask0 = torch.rand(B, M, generator=g) > 0.3
    mask1 = torch.rand(B, N, generator=g) > 0.3
    mask0[1], mask1[1] = True, True
    if B > 2:
        mask0[2] = False
        mask0[2, 5] = True
    return mask0, mask1


def _both(logits, *args, **kwargs):
    return (
        sinkhorn(logits, *args, impl="exp", **kwargs),
        sinkhorn(logits, *args, impl="log", **kwargs),
    )


# ----- exp-domain Sinkhorn ----------------------------------------------------------------------
@pytest.mark.parametrize("iters", [1, 2, 5, 20, 60])
@pytest.mark.parametrize("shape", [(2, 40, 40), (1, 13, 71), (3, 90, 17)])
def test_exp_equals_log_random(iters, shape):
    exp, log = _both(_logits(*shape), iters=iters)
    torch.testing.assert_close(exp, log, atol=1e-13, rtol=1e-10)


def test_exp_equals_log_float32():
    x = _logits(2, 300, 200, torch.float32, scale=3.0)
    exp, log = _both(x, iters=20)
    assert exp.dtype == torch.float32
    # the exp path is the more accurate one: compare both to the float64 plan
    ref = sinkhorn(x.double(), iters=20, impl="log")
    err_exp, err_log = (exp.double() - ref).abs().max(), (log.double() - ref).abs().max()
    assert err_exp <= 1e-6 and err_exp <= 2 * err_log
    torch.testing.assert_close(exp, log, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("dustbin", [None, 0.4, -2.0])
def test_exp_equals_log_masked(dustbin):
    mask0, mask1 = _masks()
    x = _logits(3, 37, 29, scale=3.0)
    exp, log = _both(x, mask0, mask1, iters=15, dustbin=dustbin)
    torch.testing.assert_close(exp, log, atol=1e-13, rtol=1e-10)
    invalid = ~(mask0[:, :, None] & mask1[:, None, :])
    assert (exp[invalid] == 0).all() and torch.isfinite(exp).all()


def test_exp_all_masked_items_rows_columns_are_zero():
    x = _logits(3, 20, 30)
    mask0 = torch.ones(3, 20, dtype=torch.bool)
    mask1 = torch.ones(3, 30, dtype=torch.bool)
    mask0[1] = False  # no rows
    mask1[2] = False  # no columns
    mask0[0, :3] = False
    for dustbin in (None, 0.5):
        exp, log = _both(x, mask0, mask1, iters=8, dustbin=dustbin)
        torch.testing.assert_close(exp, log, atol=1e-13, rtol=1e-10)
        assert (exp[1] == 0).all() and (exp[2] == 0).all() and (exp[0, :3] == 0).all()


def test_exp_padded_equals_cropped():
    item = _logits(1, 30, 40)
    padded = _logits(1, 45, 52, scale=50.0, seed=3)
    padded[:, :30, :40] = item
    mask0 = torch.tensor([[True] * 30 + [False] * 15])
    mask1 = torch.tensor([[True] * 40 + [False] * 12])
    P_pad = sinkhorn(padded, mask0, mask1, iters=12, impl="exp")
    torch.testing.assert_close(P_pad[:, :30, :40], sinkhorn(item, iters=12, impl="exp"))
    assert (P_pad[:, 30:] == 0).all() and (P_pad[:, :, 40:] == 0).all()


@pytest.mark.parametrize("scale", [10.0, 30.0, 100.0, 1e3, 1e4])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exp_large_logits_fall_back_or_agree(scale, dtype):
    # Wide logit ranges underflow the kernel; the checks hand over to the log domain, so the
    # result is the log path's (bitwise when the fallback happens at the first check).
    x = _logits(2, 60, 50, dtype, scale=scale)
    exp, log = _both(x, iters=20)
    assert torch.isfinite(exp).all()
    if dtype == torch.float64:
        torch.testing.assert_close(exp, log, atol=1e-12, rtol=1e-8)
    else:
        torch.testing.assert_close(exp, log, atol=2e-5, rtol=0)


def test_exp_autocast_bf16_large_logits():
    logits = (torch.randn(2, 60, 80, generator=_gen()) * 1e4).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        exp, log = _both(logits, iters=20)
    assert exp.dtype == torch.float32 and torch.isfinite(exp).all()
    torch.testing.assert_close(exp, log, atol=1e-6, rtol=0)


@pytest.mark.parametrize("fail_at", [4, 8, 12])
def test_exp_mid_run_fallback_continues_from_last_good_iterate(monkeypatch, fail_at):
    x = _logits(2, 40, 30, scale=3.0)
    mask0, mask1 = _masks(2, 40, 30)
    log = sinkhorn(x, mask0, mask1, iters=14, dustbin=0.3, impl="log")
    monkeypatch.setattr(P, "_passed", lambda ok, it: bool(ok) and it < fail_at)
    exp = sinkhorn(x, mask0, mask1, iters=14, dustbin=0.3, impl="exp")
    torch.testing.assert_close(exp, log, atol=1e-13, rtol=1e-10)


@pytest.mark.parametrize("check_every", [1, 3])
def test_exp_absorption_keeps_the_iterates(monkeypatch, check_every):
    monkeypatch.setattr(P, "_CHECK_EVERY", check_every)
    monkeypatch.setattr(P, "_ABSORB_FRACTION", 0.0)  # absorb at every check
    x = _logits(2, 40, 30, scale=5.0)
    mask0, mask1 = _masks(2, 40, 30)
    for dustbin in (None, 1.0):
        exp, log = _both(x, mask0, mask1, iters=13, dustbin=dustbin)
        torch.testing.assert_close(exp, log, atol=1e-13, rtol=1e-10)
    with torch.no_grad():  # the in-place kernel
        exp, log = _both(x.float(), iters=13)
    torch.testing.assert_close(exp, log, atol=2e-6, rtol=0)


def test_exp_gradients_equal_log_and_gradcheck():
    mask0, mask1 = _masks(2, 6, 5)
    x = _logits(2, 6, 5, scale=1.0).requires_grad_()
    d = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    w = torch.randn(2, 6, 5, generator=_gen(5), dtype=torch.float64)
    grads = {}
    for impl in ("exp", "log"):
        out = sinkhorn(x, mask0, mask1, iters=7, dustbin=d, impl=impl)
        grads[impl] = torch.autograd.grad((out * w).sum(), (x, d))
    for a, b in zip(grads["exp"], grads["log"]):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-9)
    assert torch.autograd.gradcheck(
        lambda x, d: sinkhorn(x, mask0, mask1, iters=5, dustbin=d, impl="exp"), (x, d)
    )


def test_exp_does_not_modify_inputs_with_or_without_grad():
    for dustbin in (None, 0.5):
        x = _logits(1, 30, 30)
        before = x.clone()
        with torch.no_grad():
            sinkhorn(x, iters=5, dustbin=dustbin, impl="exp")
        sinkhorn(x.requires_grad_(), iters=5, dustbin=dustbin, impl="exp")
        assert torch.equal(x.detach(), before)


def test_auto_threshold_and_impl_validation(monkeypatch):
    calls = []
    real = P._exp_iterations
    monkeypatch.setattr(P, "_exp_iterations", lambda *a, **k: calls.append(1) or real(*a, **k))
    sinkhorn(_logits(1, 8, 8))  # small: log domain
    assert not calls
    side = math.isqrt(P._EXP_MIN_ENTRIES)
    sinkhorn(_logits(1, side, side))  # at the threshold: exp domain
    assert calls
    with pytest.raises(ValueError, match="impl"):
        sinkhorn(_logits(1, 3, 3), impl="fast")


def test_finite_check_catches_nan_inf_and_huge_finite_passes():
    x = _logits(1, 50, 50, torch.float32)
    x[0, 3, 4] = float("nan")
    with pytest.raises(ValueError, match="logits: contains NaN"):
        sinkhorn(x)
    x[0, 3, 4] = float("-inf")
    with pytest.raises(ValueError, match="logits: contains NaN"):
        dual_softmax(x)
    huge = torch.full((1, 4, 4), 3e38)  # finite, but its sum overflows: the exact test decides
    assert torch.isfinite(softmax(huge)).all()


# ----- fused softmaxes --------------------------------------------------------------------------
def _reference_dual(x, valid):
    return P._masked_softmax(x, valid, 1) * P._masked_softmax(x, valid, 2)


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("grad", [False, True])
def test_fused_softmaxes_equal_the_reference(masked, grad):
    x = _logits(3, 37, 29, scale=4.0)
    mask0, mask1 = _masks() if masked else (None, None)
    valid = (
        torch.ones(3, 37, 29, dtype=torch.bool)
        if not masked
        else mask0[:, :, None] & mask1[:, None, :]
    )
    x = x.requires_grad_(grad)
    with torch.set_grad_enabled(grad):
        got = dual_softmax(x, mask0, mask1, temperature=0.7)
        row = softmax(x, mask0, mask1, temperature=0.7)
    ref = _reference_dual(x.detach() / 0.7, valid)
    torch.testing.assert_close(got.detach(), ref, atol=1e-14, rtol=1e-12)
    ref_row = P._masked_softmax(x.detach() / 0.7, valid, 2)
    torch.testing.assert_close(row.detach(), ref_row, atol=1e-14, rtol=1e-12)
    assert (got[~valid] == 0).all() and (row[~valid] == 0).all()
    if grad:
        w = torch.randn(x.shape, generator=_gen(2), dtype=x.dtype)
        g_fast = torch.autograd.grad((got * w).sum(), x)[0]
        xr = x.detach().clone().requires_grad_()
        g_ref = torch.autograd.grad((_reference_dual(xr / 0.7, valid) * w).sum(), xr)[0]
        torch.testing.assert_close(g_fast, g_ref, atol=1e-12, rtol=1e-9)


def test_fused_dual_softmax_float32_and_no_input_change():
    x = _logits(1, 300, 200, torch.float32, scale=5.0)
    before = x.clone()
    with torch.no_grad():
        got = dual_softmax(x, temperature=1.0)
    assert torch.equal(x, before)
    ref = _reference_dual(x.double(), torch.ones(1, 300, 200, dtype=torch.bool))
    torch.testing.assert_close(got.double(), ref, atol=1e-6, rtol=1e-5)


# ----- sampler and sample -----------------------------------------------------------------------
@pytest.mark.parametrize("spacing", ["trailing", "diffreg"])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_in_place_step_equals_out_of_place_bitwise(spacing, eta):
    sampler = DDIMSampler(NoiseSchedule("cosine", 1000))
    sampler.set_timesteps(4, spacing=spacing)
    x = torch.randn(2, 9, 11, generator=_gen(1))
    x0 = torch.rand(2, 9, 11, generator=_gen(2))
    for index in range(4):
        ref = sampler.step(x0, index, x, eta=eta, generator=_gen(3)).prev_sample
        work = x.clone()
        got = sampler.step(x0, index, work, eta=eta, generator=_gen(3), in_place=True)
        assert torch.equal(got.prev_sample, ref) and got.prev_sample is work
        assert got.x0_pred is x0
        z = torch.randn(2, 9, 11, generator=_gen(4))
        ref = sampler.step(x0, index, x, eta=eta, variance_noise=z).prev_sample
        got = sampler.step(x0, index, x.clone(), eta=eta, variance_noise=z, in_place=True)
        assert torch.equal(got.prev_sample, ref)
        x = ref


def _reference_sample(
    head, cond, num_steps, init=None, start_t=None, generator=None, eta=0.0, spacing=None
):
    """``sample`` as it was: out-of-place steps, every step taken (the plain loop),
    with the head's ``x0_update`` and ``renoise`` written out."""
    cfg = head.config

    def update(estimate):
        if cfg.x0_update == "soft":
            return estimate
        return drp.mutual_max_mask(estimate, cond.mask0, cond.mask1, cfg.x0_threshold).float()

    B, M, N = cond.shape
    if init is not None and start_t is None:
        start_t = head.config.warm_start_t
    sampler = DDIMSampler(head.schedule)
    timesteps = sampler.set_timesteps(
        num_steps, spacing=spacing or head.config.spacing, start_t=start_t
    )
    if init is None:
        x = sample_noise(
            (B, M, N),
            head.config.noise,
            generator=generator,
            dtype=cond.dtype,
            rigid_eta=head.config.rigid_eta,
        )
    else:
        x = q_sample(
            update(init).masked_fill(~cond.pair_mask, 0.0),
            timesteps[:1].expand(B),
            head.config.noise,
            schedule=head.schedule,
            generator=generator,
            rigid_eta=head.config.rigid_eta,
        ).x_t
    with torch.no_grad():
        for index in range(len(timesteps)):
            t = timesteps[index : index + 1].expand(B)
            estimate = head(x, t, cond).matrix
            prev = int(sampler.prev_timesteps[index])
            if cfg.renoise == "ddim":
                x = sampler.step(
                    update(estimate), index, x, eta=eta, generator=generator,
                    noise_model=cfg.noise, rigid_eta=cfg.rigid_eta,
                ).prev_sample  # fmt: skip
            elif prev >= 0:
                x = q_sample(
                    update(estimate), torch.full((B,), prev), cfg.noise, schedule=head.schedule,
                    generator=generator, rigid_eta=cfg.rigid_eta,
                ).x_t  # fmt: skip
    return estimate


@pytest.mark.parametrize("noise_model", ["gaussian", "rigid"])
def test_q_sample_in_place_equals_out_of_place_bitwise(noise_model):
    schedule = NoiseSchedule("cosine", 1000)
    x0 = torch.rand(2, 9, 11, generator=_gen(1))
    t = torch.tensor([10, 700])
    ref = q_sample(x0, t, noise_model, schedule=schedule, generator=_gen(2))
    before = x0.clone()
    got = q_sample(x0, t, noise_model, schedule=schedule, generator=_gen(2), in_place=True)
    assert torch.equal(got.x_t, ref.x_t) and torch.equal(x0, before)
    with pytest.raises(ValueError, match="in_place"):
        q_sample(x0, t, noise=ref.noise, in_place=True)


@pytest.mark.parametrize("kind", ["generic", "image2d"])
@pytest.mark.parametrize("warm", [False, True])
@pytest.mark.parametrize("spacing, eta", [("trailing", 0.0), ("diffreg", 1.0)])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("chain", [("soft", "ddim"), ("hard", "ddim"), ("hard", "fresh")])
def test_sample_equals_the_reference_loop_bitwise(kind, warm, spacing, eta, masked, chain):
    x0_update, renoise = chain
    if renoise == "fresh":
        eta = 0.0  # fresh re-noising draws all of the next sample's noise itself
    with torch.random.fork_rng():
        torch.manual_seed(0)
        head = create_denoiser(
            kind, feat_dim=8, d_model=16, n_layers=2, x0_update=x0_update, renoise=renoise
        ).eval()
    h, w = 4, 5
    mask0 = torch.ones(2, h * w, dtype=torch.bool)
    mask0[1, -5:] = not masked
    cond = MatchingCondition(
        torch.randn(2, h * w, 8, generator=_gen(1)),
        torch.randn(2, h * w, 8, generator=_gen(2)),
        mask0=mask0,
        extras={"hw0_c": (h, w), "hw1_c": (h, w)},
    )
    init = torch.rand(2, h * w, h * w, generator=_gen(3)) if warm else None
    g1, g2 = _gen(7), _gen(7)
    out = head.sample(
        cond, num_steps=3, init=init, generator=g1, eta=eta, spacing=spacing, return_trajectory=True
    )
    ref = _reference_sample(head, cond, 3, init=init, generator=g2, eta=eta, spacing=spacing)
    assert torch.equal(out.matrix, ref)
    assert torch.equal(out.trajectory[-1], out.matrix)
    # the generator stream is left where the reference loop leaves it
    assert torch.equal(torch.randn(3, generator=g1), torch.randn(3, generator=g2))


def test_sample_trajectory_estimates_are_not_overwritten():
    with torch.random.fork_rng():
        torch.manual_seed(0)
        head = create_denoiser("generic", feat_dim=8, d_model=16, n_layers=2).eval()
    cond = MatchingCondition(
        torch.randn(1, 6, 8, generator=_gen(1)), torch.randn(1, 7, 8, generator=_gen(2))
    )
    out = head.sample(cond, num_steps=4, generator=_gen(3), return_trajectory=True)
    copies = [e.clone() for e in out.trajectory]
    assert len({id(e) for e in out.trajectory}) == 4
    again = head.sample(cond, num_steps=4, generator=_gen(3), return_trajectory=True)
    for a, b, c in zip(out.trajectory, copies, again.trajectory):
        assert torch.equal(a, b) and torch.equal(a, c)


# ----- the benchmark script ---------------------------------------------------------------------
def test_bench_scale_quick_smoke(tmp_path, capsys):
    out = tmp_path / "scale.json"
    argv = ["bench-scale", "--quick", "--repeats", "1", "--out", str(out),
            "--parts", "overhead", "stages", "sinkhorn", "accuracy"]  # fmt: skip
    args = cli.build_parser().parse_args(argv)
    assert args.quick and args.repeats == 1
    assert cli.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["cells"] == [64, 64]
    rows = result["overhead"]["rows"]
    assert {(r["head"], r["start"], r["steps"]) for r in rows} == {
        (h, s, k) for h in ("image2d", "generic") for s in ("noise", "warm") for k in scale.STEPS
    }
    assert all(r["ratio"] > 0 for r in rows)
    assert set(result["stages"]) == {"image2d", "generic"}
    assert all(scale.floor_ms(stages, 4) > 0 for stages in result["stages"].values())
    assert [r["size"] for r in result["sinkhorn"]] == [64, 128]
    assert all(v < 1e-5 for v in result["accuracy"].values())
    printed = capsys.readouterr().out
    assert "| image2d | noise | 4 |" in printed and "sinkhorn, 20 iterations" in printed
    assert "floor of 4 steps" in printed


def test_floor_counts_the_noise_once_and_the_token_work_per_step():
    stages = {"initial noise (once per sample)": 10.0, "transformer": 3.0, "logits": 2.0}
    assert scale.floor_ms(stages, 1) == 15.0 and scale.floor_ms(stages, 4) == 30.0


def test_bench_scale_memory_worker_counts_matrices():
    # a fresh process (the method needs its own malloc settings and peak counter)
    settings = {
        "generic": {"d_model": 16, "n_layers": 1},
        "memory_sizes": [[32, 32]],
        "memory_steps": [1],
    }
    rows = scale.bench_memory("generic", 16, settings, threads=1)
    assert [(r["cells"], r["steps"], r["trajectory"]) for r in rows] == [
        (1024, 1, False),
        (1024, 1, True),
    ]
    # at least the working matrix, and far below the unoptimised loop's count
    assert all(0.5 < r["matrices"] < 8 for r in rows)


def test_bench_scale_stand_in_host():
    settings = scale._settings(quick=True)
    host, description = scale.build_host(settings, "standin")
    assert "stand-in" in description
    cond = scale.capture_condition(host, scale.make_images(settings))
    assert cond.shape == (1, 64, 64) and cond.prior is not None


# ----- the fast matrix passes of the image2d head against their plain formulas ---------------
def _reference_read(x, ab, mask0, mask1):
    """The posterior of noise_aware_read with logsumexp, out of place."""
    B, M, N = x.shape
    var = 1.0 - ab
    logits = (ab.sqrt() / var)[:, None, None] * x - (ab / (2 * var))[:, None, None]
    valid1 = torch.ones(B, N, dtype=torch.bool) if mask1 is None else mask1
    logits = logits.masked_fill(~valid1[:, None, :], float("-inf"))
    slot = torch.log(valid1.sum(1).to(x.dtype))[:, None, None].expand(B, M, 1)
    p = torch.exp(logits - torch.logsumexp(torch.cat([logits, slot], 2), 2, keepdim=True))
    return p if mask0 is None else p.masked_fill(~mask0[:, :, None], 0.0)


def _reference_moments(p, hw0, hw1, eps=1e-6):
    """Forward and backward mean positions and masses with one reduction per quantity."""
    from diffreg_plugin.heads import image2d as E

    pos0, pos1 = E.grid_positions(hw0, dtype=p.dtype), E.grid_positions(hw1, dtype=p.dtype)
    mass0, mass1 = p.sum(2), p.sum(1)
    fwd = (torch.einsum("bmn,nk->bmk", p, pos1) + eps * pos0) / (mass0 + eps)[..., None]
    back = (torch.einsum("bmn,mk->bnk", p, pos0) + eps * pos1) / (mass1 + eps)[..., None]
    return fwd, mass0, back, mass1


@pytest.mark.parametrize("masked", [False, True])
def test_image2d_matrix_passes_equal_the_plain_formulas(masked):
    from diffreg_plugin.heads import image2d as E

    h0, w0, h1, w1 = 4, 5, 3, 6
    M, N = h0 * w0, h1 * w1
    x = torch.randn(2, M, N, generator=_gen(1), dtype=torch.float64) * 2
    ab = torch.tensor([0.3, 0.9], dtype=torch.float64)
    mask0 = mask1 = None
    if masked:
        mask0 = torch.ones(2, M, dtype=torch.bool)
        mask1 = torch.ones(2, N, dtype=torch.bool)
        mask0[1, -5:], mask1[1, -6:] = False, False
    p = E.noise_aware_read(x, ab, mask0, mask1)
    torch.testing.assert_close(p, _reference_read(x, ab, mask0, mask1), atol=1e-14, rtol=1e-12)
    fwd, mass0, back, mass1 = _reference_moments(p, (h0, w0), (h1, w1))
    flow = E.expected_flow(p, (h0, w0), (h1, w1))
    torch.testing.assert_close(flow.position.reshape(2, M, 2), fwd, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(flow.confidence.reshape(2, M), mass0, atol=1e-12, rtol=1e-12)
    feats = torch.randn(2, M, 7, generator=_gen(2), dtype=torch.float64)
    warp = E.backward_warp(p, feats, (h0, w0), (h1, w1), mask0)
    torch.testing.assert_close(warp.position.reshape(2, N, 2), back, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(warp.mass.reshape(2, N), mass1, atol=1e-12, rtol=1e-12)


def test_noise_aware_read_keeps_its_input_and_its_gradient():
    from diffreg_plugin.heads import image2d as E

    x = torch.randn(1, 6, 5, generator=_gen(3), dtype=torch.float64, requires_grad=True)
    ab = torch.tensor([0.7], dtype=torch.float64)
    before = x.detach().clone()
    weights = torch.randn(1, 6, 5, generator=_gen(4), dtype=torch.float64)
    (grad,) = torch.autograd.grad((E.noise_aware_read(x, ab) * weights).sum(), x)
    (ref,) = torch.autograd.grad((_reference_read(x, ab, None, None) * weights).sum(), x)
    assert torch.equal(x.detach(), before)
    torch.testing.assert_close(grad, ref, atol=1e-12, rtol=1e-10)
