"""Tests of diffreg_plugin.diffusion: schedules, noise models, q_sample and the DDIM sampler."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from diffreg_plugin.diffusion import (
    NOISE_MODELS,
    DDIMSampler,
    NoiseSchedule,
    QSample,
    StepOutput,
    q_sample,
    rigid_noise,
    sample_noise,
)

T = 1000


def official_cosine(T: int, s: float = 0.008, max_beta: float = 0.999):
    """The official code's cosine schedule, recomputed independently in numpy float64."""
    x = np.linspace(0, T, T + 1, dtype=np.float64)
    f = np.cos(((x / T) + s) / (1 + s) * np.pi * 0.5) ** 2
    f = f / f[0]
    betas = np.clip(1 - f[1:] / f[:-1], 0, max_beta)
    return betas, np.cumprod(1 - betas)


def ab_np(table: np.ndarray, t: int) -> float:
    return 1.0 if t < 0 else float(table[t])


@pytest.fixture(scope="module")
def cosine() -> NoiseSchedule:
    return NoiseSchedule("cosine", T)


# ----- schedules ---------------------------------------------------------------------------------
@pytest.mark.parametrize("num_timesteps", [1000, 50])
def test_cosine_schedule_matches_official_closed_form(num_timesteps):
    sched = NoiseSchedule("cosine", num_timesteps)
    betas, ab = official_cosine(num_timesteps)
    np.testing.assert_allclose(sched.betas.numpy(), betas, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(sched.alphas_cumprod.numpy(), ab, rtol=1e-12, atol=1e-300)
    assert sched.num_timesteps == num_timesteps
    assert sched.betas.shape == sched.alphas_cumprod.shape == (num_timesteps,)
    assert float(sched.betas.max()) == pytest.approx(0.999)  # the last beta is clipped
    assert float(sched.alphas_cumprod[-1]) > 0


@pytest.mark.parametrize("num_timesteps", [1000, 250, 10])
def test_linear_schedule_is_ddpm_scaled(num_timesteps):
    sched = NoiseSchedule("linear", num_timesteps)
    scale = 1000 / num_timesteps
    betas = np.minimum(np.linspace(1e-4 * scale, 0.02 * scale, num_timesteps), 0.999)
    np.testing.assert_allclose(sched.betas.numpy(), betas, rtol=1e-12)
    np.testing.assert_allclose(sched.alphas_cumprod.numpy(), np.cumprod(1 - betas), rtol=1e-12)
    if num_timesteps == 1000:  # DDPM's own values
        assert float(sched.betas[0]) == pytest.approx(1e-4) and float(sched.betas[-1]) == 0.02


def test_schedule_buffers_float64_non_persistent():
    sched = NoiseSchedule("cosine", T)
    ref_b, ref_ab = sched.betas.clone(), sched.alphas_cumprod.clone()
    assert sched.betas.dtype == sched.alphas_cumprod.dtype == torch.float64
    assert sched.state_dict() == {}
    host = nn.Module()
    host.lin = nn.Linear(2, 2)
    host.sched = sched
    assert set(host.state_dict()) == {"lin.weight", "lin.bias"}
    for convert in (
        lambda m: m.half(),
        lambda m: m.to(torch.float16),
        lambda m: m.to(torch.bfloat16),
        lambda m: m.float(),
        lambda m: m.to("cpu", torch.float16),
        lambda m: m.to_empty(device="cpu"),  # keeps the dtype, loses the values
        lambda m: m.float(),
    ):
        convert(host)
        assert sched.betas.dtype == sched.alphas_cumprod.dtype == torch.float64
        assert torch.equal(sched.betas, ref_b) and torch.equal(sched.alphas_cumprod, ref_ab)
    assert host.lin.weight.dtype == torch.float32
    host.load_state_dict({k: v.clone() for k, v in host.state_dict().items()}, strict=True)


def test_schedule_follows_device():
    sched = NoiseSchedule("cosine", 20).to("meta")
    assert sched.betas.device.type == "meta" and sched.betas.dtype == torch.float64


def test_schedule_bad_arguments():
    with pytest.raises(ValueError, match="cosine.*linear"):
        NoiseSchedule("sigmoid")
    with pytest.raises(ValueError, match="num_timesteps"):
        NoiseSchedule("cosine", 0)


def test_alpha_bar(cosine):
    t = torch.tensor([-1, 0, 10, T - 1])
    ab = cosine.alpha_bar(t)
    assert ab.dtype == torch.float64 and ab.shape == (4,)
    assert ab[0].item() == 1.0
    assert torch.equal(ab[1:], cosine.alphas_cumprod[t[1:]])
    with pytest.raises(ValueError, match="t"):
        cosine.alpha_bar(torch.tensor([T]))
    with pytest.raises(ValueError, match="t"):
        cosine.alpha_bar(torch.tensor([-2]))
    with pytest.raises(ValueError, match="t"):
        cosine.alpha_bar(torch.tensor([1], dtype=torch.int32))


# ----- noise models ------------------------------------------------------------------------------
def test_gaussian_noise_statistics():
    g = torch.Generator().manual_seed(0)
    x = sample_noise((200_000,), "gaussian", generator=g)
    assert x.dtype == torch.float32 and x.shape == (200_000,)
    assert abs(x.mean().item()) < 0.01 and abs(x.std().item() - 1) < 0.01


@pytest.mark.parametrize("eta", [1.5, 1.0])
def test_rigid_noise_statistics(eta):
    g = torch.Generator().manual_seed(1)
    x = sample_noise((200_000,), "rigid", generator=g, rigid_eta=eta, dtype=torch.float64)
    assert not torch.isnan(x).any()
    assert x.abs().max().item() < eta
    # E[frac(|Z|)^2] for standard normal Z, by numerical integration (independent of sampling).
    z = np.linspace(0, 12, 1_200_001)
    dens = 2 * np.exp(-(z**2) / 2) / np.sqrt(2 * np.pi)
    trapezoid = getattr(np, "trapezoid", None) or np.trapz  # renamed in numpy 2.0
    second = trapezoid(dens * np.mod(z, 1.0) ** 2, z)
    assert abs(x.mean().item()) < 0.01 * eta
    assert (x**2).mean().item() == pytest.approx(eta**2 * second, rel=0.01)
    assert (x > 0).float().mean().item() == pytest.approx(0.5, abs=0.01)


def test_rigid_noise_at_zero_and_integers():
    eps = torch.tensor([0.0, -0.0, 1.0, -2.0, 0.5, -0.25, 3.75])
    out = rigid_noise(eps, 1.5)
    assert not torch.isnan(out).any()
    assert out.tolist() == [0.0, 0.0, 0.0, 0.0, 0.75, -0.375, 1.125]


def test_generator_reproducible_and_global_rng_untouched():
    x0 = torch.rand(4, 5, 6)
    state = torch.get_rng_state()
    a = sample_noise((4, 5, 6), "rigid", generator=torch.Generator().manual_seed(7))
    b = sample_noise((4, 5, 6), "rigid", generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)
    t = torch.tensor([0, 10, 500, 999])
    q1 = q_sample(x0, t, "gaussian", generator=torch.Generator().manual_seed(3))
    q2 = q_sample(x0, t, "gaussian", generator=torch.Generator().manual_seed(3))
    assert torch.equal(q1.x_t, q2.x_t) and torch.equal(q1.noise, q2.noise)
    assert torch.equal(torch.get_rng_state(), state)


def test_sample_noise_devices_and_dtypes():
    g = torch.Generator().manual_seed(0)  # a CPU generator, a tensor elsewhere
    x = sample_noise((3, 4), "gaussian", generator=g, device="meta")
    assert x.device.type == "meta" and x.shape == (3, 4)
    h = sample_noise((3, 4), generator=torch.Generator().manual_seed(5), dtype=torch.float16)
    f = sample_noise((3, 4), generator=torch.Generator().manual_seed(5), dtype=torch.float32)
    assert h.dtype == torch.float16 and torch.equal(h, f.half())


def test_unknown_noise_model():
    with pytest.raises(ValueError, match="gaussian.*rigid"):
        sample_noise((1,), "uniform")
    with pytest.raises(ValueError, match="noise_model"):
        q_sample(torch.zeros(1, 2, 2), torch.zeros(1, dtype=torch.long), "sigmoid")
    assert NOISE_MODELS == ("gaussian", "rigid")
    sample_noise((1,), "rigid")  # what api.py calls at construction


# ----- q_sample ----------------------------------------------------------------------------------
def test_q_sample_per_item_timesteps(cosine):
    _, ab = official_cosine(T)
    x0 = torch.rand(3, 4, 5, dtype=torch.float64)
    x0_copy = x0.clone()
    noise = torch.randn(3, 4, 5, dtype=torch.float64)
    t = torch.tensor([0, 400, 999])
    out = q_sample(x0, t, schedule=cosine, noise=noise)
    assert isinstance(out, QSample) and out.noise is noise
    for b in range(3):
        a = ab[t[b]]
        expect = math.sqrt(a) * x0[b] + math.sqrt(1 - a) * noise[b]
        torch.testing.assert_close(out.x_t[b], expect, rtol=1e-12, atol=1e-12)
    assert torch.equal(x0, x0_copy)  # not modified in place
    # The default schedule is the cosine T = 1000 one.
    assert torch.equal(q_sample(x0, t, noise=noise).x_t, out.x_t)


def test_q_sample_dtype_and_generated_noise():
    x0 = torch.rand(2, 3, 3, dtype=torch.bfloat16)
    t = torch.tensor([5, 900])
    out = q_sample(x0, t, "rigid", generator=torch.Generator().manual_seed(0), rigid_eta=1.5)
    assert out.x_t.dtype == out.noise.dtype == torch.bfloat16
    assert out.noise.abs().max().item() <= 1.5


def test_q_sample_validation(cosine):
    x0 = torch.rand(2, 3, 3)
    with pytest.raises(ValueError, match="t"):
        q_sample(x0, torch.tensor([1, 2, 3]), schedule=cosine)
    with pytest.raises(ValueError, match="t"):
        q_sample(x0, torch.tensor([1, 2], dtype=torch.int32), schedule=cosine)
    with pytest.raises(ValueError, match="t"):
        q_sample(x0, torch.tensor([1, T]), schedule=cosine)
    with pytest.raises(ValueError, match="t"):
        q_sample(x0, torch.tensor([-1, 2]), schedule=cosine)
    with pytest.raises(ValueError, match="t.*device"):
        q_sample(x0, torch.tensor([1, 2], device="meta"), schedule=cosine)
    with pytest.raises(ValueError, match="noise"):
        q_sample(x0, torch.tensor([1, 2]), schedule=cosine, noise=torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match="x0"):
        q_sample(torch.ones(2, 3, dtype=torch.long), torch.tensor([1, 2]))


# ----- set_timesteps -----------------------------------------------------------------------------
EXPECTED = {
    # (spacing, S, start_t): (timesteps, prev_timesteps)
    ("trailing", 4, None): ([999, 749, 499, 249], [749, 499, 249, -1]),
    ("quadratic", 4, None): ([999, 561, 249, 61], [561, 249, 61, -1]),
    ("quadratic", 1, None): ([999], [-1]),
    ("quadratic", 3, 300): ([300, 133, 32], [133, 32, -1]),
    ("linspace", 4, None): ([999, 666, 333, 0], [666, 333, 0, -1]),
    ("diffreg", 4, None): ([999, 749, 499, 249], [749, 499, 249, 0]),
    ("trailing", 1, None): ([999], [-1]),
    ("linspace", 1, None): ([999], [-1]),
    ("diffreg", 1, None): ([999], [0]),
    ("trailing", 4, 300): ([300, 225, 149, 74], [225, 149, 74, -1]),
    ("linspace", 4, 300): ([300, 200, 100, 0], [200, 100, 0, -1]),
    ("diffreg", 4, 300): ([300, 225, 150, 75], [225, 150, 75, 0]),
    ("trailing", 1, 300): ([300], [-1]),
    ("linspace", 1, 300): ([300], [-1]),
    ("diffreg", 1, 300): ([300], [0]),
}


@pytest.mark.parametrize("key", list(EXPECTED), ids=lambda k: f"{k[0]}-S{k[1]}-start{k[2]}")
def test_set_timesteps_values(cosine, key):
    spacing, S, start = key
    steps, prev = EXPECTED[key]
    sampler = DDIMSampler(cosine)
    out = sampler.set_timesteps(S, spacing=spacing, start_t=start)
    assert out.dtype == torch.int64 and out.tolist() == steps
    assert sampler.timesteps.tolist() == steps
    assert sampler.prev_timesteps.dtype == torch.int64 and sampler.prev_timesteps.tolist() == prev


@pytest.mark.parametrize("spacing", ["trailing", "linspace"])
@pytest.mark.parametrize("start", [0, 1, 7, 300, 999])
def test_set_timesteps_distinct_descending(cosine, spacing, start):
    sampler = DDIMSampler(cosine)
    for S in sorted(s for s in {1, 2, 3, start // 2 + 1, start, start + 1} if 1 <= s <= start + 1):
        steps = sampler.set_timesteps(S, spacing=spacing, start_t=start).tolist()
        prev = sampler.prev_timesteps.tolist()
        assert steps[0] == start and len(set(steps)) == S and steps == sorted(steps, reverse=True)
        assert prev == steps[1:] + [-1] and min(steps) >= 0


@pytest.mark.parametrize("start", [3, 300, 999])
def test_quadratic_spacing_is_the_squared_trailing_fraction(cosine, start):
    # t_k + 1 = (start + 1) (1 - k / S)^2, rounded: more of the steps at low t than trailing
    sampler = DDIMSampler(cosine)
    for S in range(1, 3 if start == 3 else 12):
        steps = sampler.set_timesteps(S, spacing="quadratic", start_t=start).tolist()
        want = [(start + 1) * (1 - k / S) ** 2 - 1 for k in range(S)]
        assert all(abs(a - b) <= 0.5 + 1e-9 for a, b in zip(steps, want))
        assert len(set(steps)) == S and steps == sorted(steps, reverse=True) and steps[-1] >= 0
        assert sampler.prev_timesteps.tolist() == steps[1:] + [-1]
        if S > 1:
            trailing = sampler.set_timesteps(S, spacing="trailing", start_t=start).tolist()
            assert all(q <= t for q, t in zip(steps, trailing))


def test_quadratic_spacing_refuses_repeated_timesteps(cosine):
    sampler = DDIMSampler(cosine)
    with pytest.raises(ValueError, match="num_steps: 80 quadratic steps.*spacing='trailing'"):
        sampler.set_timesteps(80, spacing="quadratic")
    with pytest.raises(ValueError, match="num_steps"):
        sampler.set_timesteps(4, spacing="quadratic", start_t=3)


def test_diffreg_spacing_matches_official_loop():
    # The official times: int(linspace(0, T - 1, S + 1)) reversed, in torch's float32.
    sampler = DDIMSampler(NoiseSchedule("cosine", T))
    for S in (3, 7, 10, 20, 50):
        times = list(reversed(torch.linspace(0, T - 1, steps=S + 1).int().tolist()))
        sampler.set_timesteps(S, spacing="diffreg")
        assert sampler.timesteps.tolist() == times[:-1]
        assert sampler.prev_timesteps.tolist() == times[1:]


def test_set_timesteps_errors(cosine):
    sampler = DDIMSampler(cosine)
    with pytest.raises(RuntimeError, match="set_timesteps"):
        sampler.step(torch.zeros(1, 2, 2), 0, torch.zeros(1, 2, 2))
    with pytest.raises(RuntimeError, match="set_timesteps"):
        sampler.coefficients(0)
    with pytest.raises(ValueError, match="num_steps"):
        sampler.set_timesteps(0)
    with pytest.raises(ValueError, match="start_t"):
        sampler.set_timesteps(2, start_t=T)
    with pytest.raises(ValueError, match="start_t"):
        sampler.set_timesteps(2, start_t=-1)
    for spacing in ("trailing", "linspace"):
        with pytest.raises(ValueError, match="num_steps"):
            sampler.set_timesteps(302, spacing=spacing, start_t=300)
        sampler.set_timesteps(301, spacing=spacing, start_t=300)  # the limit itself is fine
    with pytest.raises(ValueError, match="spacing"):
        sampler.set_timesteps(4, spacing="leading")
    with pytest.raises(TypeError, match="num_steps"):
        sampler.set_timesteps(2.0)


def test_step_validation(cosine):
    sampler = DDIMSampler(cosine)
    sampler.set_timesteps(3)
    x = torch.zeros(2, 3, 4)
    with pytest.raises(ValueError, match="index"):
        sampler.step(x, 3, x)
    with pytest.raises(ValueError, match="index"):
        sampler.step(x, -1, x)
    with pytest.raises(ValueError, match="x0_pred"):
        sampler.step(torch.zeros(2, 4, 3), 0, x)
    with pytest.raises(ValueError, match="variance_noise"):
        sampler.step(x, 0, x, eta=1.0, variance_noise=torch.zeros(3))
    with pytest.raises(ValueError, match="eta"):
        sampler.step(x, 0, x, eta=-0.5)


# ----- the sampler's maths -----------------------------------------------------------------------
@pytest.mark.parametrize("spacing", ["trailing", "quadratic", "linspace"])
@pytest.mark.parametrize("eta", [0.0, 1.0])
@pytest.mark.parametrize("start_t", [None, 300])
def test_oracle_ends_exactly_at_x0(cosine, spacing, eta, start_t):
    g = torch.Generator().manual_seed(11)
    x0 = (torch.rand(2, 6, 7, generator=g) > 0.8).float()
    sampler = DDIMSampler(cosine)
    timesteps = sampler.set_timesteps(5, spacing=spacing, start_t=start_t)
    if start_t is None:
        x = sample_noise(x0.shape, generator=g)
        a = cosine.alphas_cumprod[timesteps[0]].item()  # tiny but not 0: x is not pure eps
        eps = (x - math.sqrt(a) * x0) / math.sqrt(1 - a)
    else:  # warm start: the clean matrix noised to start_t
        q = q_sample(x0, timesteps[:1].expand(2), schedule=cosine, generator=g)
        x, eps = q.x_t, q.noise
    for i in range(len(timesteps)):
        out = sampler.step(x0, i, x, eta=eta, generator=g)
        assert isinstance(out, StepOutput) and out.x0_pred is x0
        x = out.prev_sample
        prev = int(sampler.prev_timesteps[i])
        if eta == 0.0 and prev >= 0:  # deterministic DDIM keeps the initial eps
            a = cosine.alphas_cumprod[prev].item()
            expect = math.sqrt(a) * x0 + math.sqrt(1 - a) * eps
            torch.testing.assert_close(x, expect, rtol=1e-4, atol=1e-5)
    assert torch.equal(x, x0)


def test_oracle_bitwise_in_half_precision(cosine):
    x0 = torch.rand(1, 4, 4).half()
    sampler = DDIMSampler(cosine)
    sampler.set_timesteps(2)
    x = sample_noise(x0.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float16)
    for i in range(2):
        x = sampler.step(x0, i, x).prev_sample
        assert x.dtype == torch.float16
    assert torch.equal(x, x0)


@pytest.mark.parametrize("spacing", ["trailing", "linspace", "diffreg"])
@pytest.mark.parametrize("eta", [0.0, 1.0, 0.5])
def test_coefficients_closed_form(cosine, spacing, eta):
    _, ab = official_cosine(T)
    sampler = DDIMSampler(cosine)
    sampler.set_timesteps(10, spacing=spacing, start_t=700)
    for i, (t, p) in enumerate(zip(sampler.timesteps.tolist(), sampler.prev_timesteps.tolist())):
        a, a2 = ab_np(ab, t), ab_np(ab, p)
        # prev = sqrt(a2) x0 + sqrt(1 - a2 - s^2) (x_t - sqrt(a) x0) / sqrt(1 - a) + s z
        s = eta * np.sqrt((1 - a2) / (1 - a) * (1 - a / a2))
        d = np.sqrt(1 - a2 - s**2)
        want = (np.sqrt(a2) - d * np.sqrt(a) / np.sqrt(1 - a), d / np.sqrt(1 - a), s)
        got = sampler.coefficients(i, eta)
        assert all(isinstance(v, float) for v in got)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-13)


def test_ddpm_sigma_is_posterior_std(cosine):
    sampler = DDIMSampler(cosine)
    sampler.set_timesteps(T)  # consecutive steps: prev = t - 1
    assert sampler.prev_timesteps.tolist() == list(range(T - 2, -2, -1))
    betas, ab = official_cosine(T)
    for i, t in enumerate(sampler.timesteps.tolist()):
        ab_prev = ab_np(ab, t - 1)
        beta_tilde = betas[t] * (1 - ab_prev) / (1 - ab[t])
        sigma = sampler.coefficients(i, eta=1.0)[2]
        assert sigma == pytest.approx(math.sqrt(beta_tilde), rel=1e-9, abs=1e-15)


def test_official_diffreg_update(cosine):
    """spacing='diffreg', eta=1, zero variance noise = the official update, written out."""
    _, ab = official_cosine(T)
    g = torch.Generator().manual_seed(5)
    sampler = DDIMSampler(cosine)
    sampler.set_timesteps(4, spacing="diffreg")
    eta = 1.0
    x = torch.randn(1, 5, 6, generator=g, dtype=torch.float64)
    zeros = torch.zeros_like(x)
    for i, (time, time_next) in enumerate(
        zip(sampler.timesteps.tolist(), sampler.prev_timesteps.tolist())
    ):
        x_start = torch.rand(1, 5, 6, generator=g, dtype=torch.float64)  # any model output
        alpha, alpha_next = ab[time], ab[time_next]
        pred_noise = (math.sqrt(1 / alpha) * x - x_start) / math.sqrt(1 / alpha - 1)
        sigma = eta * math.sqrt((1 - alpha / alpha_next) * (1 - alpha_next) / (1 - alpha))
        c = math.sqrt(1 - alpha_next - sigma**2)
        official = x_start * math.sqrt(alpha_next) + c * pred_noise
        ours = sampler.step(x_start, i, x, eta=eta, variance_noise=zeros).prev_sample
        torch.testing.assert_close(ours, official, rtol=1e-10, atol=1e-12)
        x = official


def test_step_noise_generator_and_global_rng(cosine):
    sampler = DDIMSampler(cosine)
    sampler.set_timesteps(4)
    x = torch.randn(2, 3, 3)
    x0 = torch.rand(2, 3, 3)
    state = torch.get_rng_state()
    a = sampler.step(x0, 1, x, eta=1.0, generator=torch.Generator().manual_seed(9)).prev_sample
    b = sampler.step(x0, 1, x, eta=1.0, generator=torch.Generator().manual_seed(9)).prev_sample
    assert torch.equal(a, b)
    z = torch.randn(2, 3, 3, generator=torch.Generator().manual_seed(9))
    c = sampler.step(x0, 1, x, eta=1.0, variance_noise=z).prev_sample
    assert torch.equal(a, c)  # the drawn z is a standard normal from the generator
    g = torch.Generator().manual_seed(9)
    g_state = g.get_state()
    sampler.step(x0, 1, x, eta=0.0, generator=g)  # eta = 0 draws nothing
    assert torch.equal(g.get_state(), g_state)
    assert torch.equal(torch.get_rng_state(), state)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_devices():
    sched = NoiseSchedule("cosine", T).to("cuda").half()
    assert sched.betas.dtype == torch.float64 and sched.betas.is_cuda
    g = torch.Generator().manual_seed(0)  # CPU generator, CUDA tensors
    x0 = torch.rand(2, 4, 4, device="cuda")
    t = torch.tensor([3, 700], device="cuda")
    q = q_sample(x0, t, "rigid", schedule=sched, generator=g)
    assert q.x_t.is_cuda
    cpu = q_sample(
        x0.cpu(),
        t.cpu(),
        "rigid",
        schedule=NoiseSchedule(),
        generator=torch.Generator().manual_seed(0),
    )
    torch.testing.assert_close(q.x_t.cpu(), cpu.x_t)
    sampler = DDIMSampler(sched)
    sampler.set_timesteps(3)
    x = q.x_t
    for i in range(3):
        x = sampler.step(x0, i, x, eta=1.0, generator=g).prev_sample
        assert x.is_cuda
    assert torch.equal(x, x0)
