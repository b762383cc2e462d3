"""Mixed precision: bf16 autocast on CPU (fp16/bf16 on CUDA when there is a GPU).

Contract (docs/SCALING.md):

- the fragile ops (sinkhorn, softmax, dual_softmax, weighted_procrustes, focal_loss, nll_loss)
  disable autocast and compute in fp32: their outputs are fp32; for fp32 inputs autocast changes
  nothing (bitwise); for bf16 inputs the result is bitwise the fp32 op on the upcast input, so
  the only error is bf16's rounding of the inputs (relative 2^-9), no NaN/Inf for logits up to
  1e4;
- a head under autocast: ``matrix`` and the loss are fp32 (``logits`` come out of an autocast
  matmul in bf16); measured against fp32 on random heads (d_model 24-32, M, N ~ 20), the matrix
  differs by <= 2e-3, a 4-step sample by <= 2e-3 and the loss by <= 1e-3 relative; the tests
  allow 1e-2 / 1e-2 / 1e-2.
"""

from __future__ import annotations

import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin.api import MatchingCondition
from diffreg_plugin.geometry import weighted_procrustes
from diffreg_plugin.losses import focal_loss, nll_loss
from diffreg_plugin.projections import dual_softmax, sinkhorn, softmax

B, M, N = 3, 20, 17
PROJECTIONS = {
    "sinkhorn": (sinkhorn, {"iters": 20}),
    "sinkhorn_dustbin": (sinkhorn, {"iters": 20, "dustbin": 1.0}),
    "softmax": (softmax, {}),
    "dual_softmax": (dual_softmax, {}),
}
# max |P(bf16 logits) - P(fp32 logits)| allowed for logits of std <= 10 (measured: 0.009,
# 0.011, 0.022, 0.010): the error is the inputs' rounding, amplified by the logits' scale
ROUNDING_TOL = 0.05


def autocast(device: str = "cpu", dtype: torch.dtype = torch.bfloat16):
    return torch.autocast(device_type=device, dtype=dtype)


def masks(device: str = "cpu"):
    mask0 = torch.ones(B, M, dtype=torch.bool, device=device)
    mask1 = torch.ones(B, N, dtype=torch.bool, device=device)
    mask0[1, 15:] = False
    mask1[2, 10:] = False
    mask1[0] = False  # an item with no valid column
    return mask0, mask1


def logits(scale: float, device: str = "cpu") -> torch.Tensor:
    g = torch.Generator().manual_seed(int(scale))
    return (torch.randn(B, M, N, generator=g) * scale).to(device)


# ----- the fragile ops ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(PROJECTIONS))
@pytest.mark.parametrize("scale", [1.0, 10.0, 100.0, 1e4])
def test_projection_under_bf16_autocast(name, scale):
    fn, options = PROJECTIONS[name]
    mask0, mask1 = masks()
    x = logits(scale)
    ref = fn(x, mask0, mask1, **options)
    with autocast():
        same = fn(x, mask0, mask1, **options)  # fp32 input: autocast is off inside
        low = fn(x.bfloat16(), mask0, mask1, **options)  # what an autocast matmul returns
    assert same.dtype == low.dtype == torch.float32
    assert torch.equal(same, ref)
    assert torch.equal(low, fn(x.bfloat16().float(), mask0, mask1, **options))  # fp32 maths
    assert bool(torch.isfinite(low).all())
    invalid = ~(mask0[:, :, None] & mask1[:, None, :])
    assert bool((low[invalid] == 0).all())
    if scale <= 10:
        assert float((low - ref).abs().max()) <= ROUNDING_TOL


def test_projection_gradients_under_autocast():
    mask0, mask1 = masks()
    x = logits(3.0).bfloat16().requires_grad_()
    dustbin = torch.tensor(1.0, requires_grad=True)
    with autocast():
        out = sinkhorn(x, mask0, mask1, iters=10, dustbin=dustbin)
    (out * torch.linspace(0, 1, N)).sum().backward()
    assert x.grad.dtype == torch.bfloat16 and bool(torch.isfinite(x.grad).all())
    assert dustbin.grad is not None and bool(torch.isfinite(dustbin.grad))


@pytest.mark.parametrize("scale", [1.0, 100.0, 1e4])
def test_weighted_procrustes_under_bf16_autocast(scale):
    g = torch.Generator().manual_seed(0)
    src = torch.randn(B, 30, 3, generator=g) * scale
    Q = torch.linalg.qr(torch.randn(B, 3, 3, generator=g)).Q
    R_true = Q * torch.linalg.det(Q).sign()[:, None, None]
    tgt = src @ R_true.transpose(1, 2) + 0.5 * scale
    w = torch.rand(B, 30, generator=g)
    ref = weighted_procrustes(src, tgt, w)
    with autocast():
        same = weighted_procrustes(src, tgt, w)
        low = weighted_procrustes(src.bfloat16(), tgt.bfloat16(), w.bfloat16())
    assert same.R.dtype == low.R.dtype == low.t.dtype == torch.float32
    assert torch.equal(same.R, ref.R) and torch.equal(same.t, ref.t)
    assert bool(torch.isfinite(low.R).all() and torch.isfinite(low.t).all())
    assert not bool(low.degenerate.any())
    # bf16 points (relative rounding 2^-9): measured |dR| <= 6e-4, |dt| <= 1.3e-3 * scale
    assert float((low.R - R_true).abs().max()) <= 1e-2
    assert float((low.t - ref.t).abs().max()) <= 1e-2 * scale


@pytest.mark.parametrize("loss", [focal_loss, nll_loss])
def test_losses_under_bf16_autocast(loss):
    mask0, mask1 = masks()
    pred = sinkhorn(logits(5.0), mask0, mask1)
    target = torch.zeros(B, M, N, dtype=torch.bool)
    target[:, torch.arange(5), torch.arange(5)] = True
    ref = loss(pred, target, mask0, mask1)
    with autocast():
        same = loss(pred, target, mask0, mask1)
        low = loss(pred.bfloat16(), target, mask0, mask1)
        # saturated predictions: log(1 - p) and log(p) at the clamp, no NaN/Inf
        hard = loss(target.bfloat16(), target, mask0, mask1)
    assert same.dtype == low.dtype == hard.dtype == torch.float32
    assert torch.equal(same, ref)
    assert bool(torch.isfinite(hard))
    torch.testing.assert_close(low, ref, rtol=1e-2, atol=1e-5)  # measured: 5e-5 relative


# ----- a full head ------------------------------------------------------------------------------
HEADS = {
    "generic": dict(feat_dim=32, d_model=32, n_layers=2, n_heads=2),
    "rigid3d": dict(feat_dim=24, d_model=24, n_layers=2, n_heads=2),
}


def head_and_condition(name: str, device: str = "cpu", seed: int = 0):
    torch.manual_seed(seed)
    head = drp.create_denoiser(name, **HEADS[name]).to(device)
    g = torch.Generator().manual_seed(seed)
    C = HEADS[name]["feat_dim"]
    Bh, Mh, Nh = 2, 24, 20
    mask0 = torch.ones(Bh, Mh, dtype=torch.bool)
    mask0[1, 18:] = False
    cond = MatchingCondition(
        torch.randn(Bh, Mh, C, generator=g).to(device),
        torch.randn(Bh, Nh, C, generator=g).to(device),
        mask0.to(device),
        None,
        pos0=torch.randn(Bh, Mh, 3, generator=g).to(device),
        pos1=torch.randn(Bh, Nh, 3, generator=g).to(device),
    )
    target = torch.zeros(Bh, Mh, Nh, dtype=torch.bool)
    target[:, torch.arange(Nh), torch.arange(Nh)] = True
    x_t = torch.randn(Bh, Mh, Nh, generator=g).to(device)
    t = torch.randint(0, 1000, (Bh,), generator=g).to(device)
    return head, cond, target.to(device), x_t, t


def check_head_under_autocast(name, device="cpu", dtype=torch.bfloat16, tol=1e-2):
    head, cond, target, x_t, t = head_and_condition(name, device)
    head.eval()
    with torch.no_grad():
        ref = head(x_t, t, cond)
        with autocast(device, dtype):
            out = head(x_t, t, cond)
        ref_sample = head.sample(cond, 4, generator=torch.Generator(device).manual_seed(0))
        with autocast(device, dtype):
            sample = head.sample(cond, 4, generator=torch.Generator(device).manual_seed(0))
    assert out.matrix.dtype == sample.matrix.dtype == torch.float32  # the projection's output
    assert out.logits.dtype in (dtype, torch.float32)
    for got, want in ((out.matrix, ref.matrix), (sample.matrix, ref_sample.matrix)):
        assert bool(torch.isfinite(got).all())
        assert float((got - want).abs().max()) <= tol
    assert bool((out.matrix[~cond.pair_mask] == 0).all())

    head.train()
    ref_loss = head.training_loss(cond, target, generator=torch.Generator(device).manual_seed(1))
    ref_loss.loss.backward()
    ref_grads = [p.grad.clone() for p in head.parameters()]
    head.zero_grad(set_to_none=True)
    with autocast(device, dtype):
        loss = head.training_loss(cond, target, generator=torch.Generator(device).manual_seed(1))
    assert loss.loss.dtype == loss.x0_pred.dtype == torch.float32
    assert float((loss.loss - ref_loss.loss).detach().abs()) <= tol * float(ref_loss.loss.detach())
    loss.loss.backward()
    grads = [p.grad for p in head.parameters()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    flat = torch.cat([g.flatten() for g in grads])
    ref_flat = torch.cat([g.flatten() for g in ref_grads])
    assert float(torch.nn.functional.cosine_similarity(flat, ref_flat, dim=0)) > 0.99


@pytest.mark.parametrize("name", list(HEADS))
def test_head_forward_loss_and_sample_under_bf16_autocast(name):
    check_head_under_autocast(name)


# ----- CUDA (runs only where there is a GPU) ------------------------------------------------------
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("name", list(PROJECTIONS))
def test_projection_under_cuda_autocast(name, dtype):
    fn, options = PROJECTIONS[name]
    mask0, mask1 = masks("cuda")
    x = logits(10.0, "cuda")
    ref = fn(x, mask0, mask1, **options)
    with autocast("cuda", dtype):
        same = fn(x, mask0, mask1, **options)
        low = fn(x.to(dtype), mask0, mask1, **options)
    assert same.dtype == low.dtype == torch.float32
    torch.testing.assert_close(same, ref)
    assert bool(torch.isfinite(low).all())
    assert float((low - ref).abs().max()) <= ROUNDING_TOL
    with autocast("cuda", dtype):  # the largest logits fp16 holds without overflow
        big = fn((logits(1e4, "cuda")).to(dtype), mask0, mask1, **options)
    assert bool(torch.isfinite(big).all())


@cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("name", list(HEADS))
def test_head_under_cuda_autocast(name, dtype):
    check_head_under_autocast(name, "cuda", dtype)
