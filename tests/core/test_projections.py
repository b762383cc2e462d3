"""Tests of diffreg_plugin.projections: sinkhorn, softmax, dual_softmax."""

from __future__ import annotations

import warnings

import ot
import pytest
import torch

from diffreg_plugin.projections import dual_softmax, sinkhorn, softmax
from diffreg_plugin.registry import PROJECTIONS

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-5, torch.float64: 1e-10}


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _logits(B, M, N, dtype=torch.float64, scale=2.0, seed=0):
    return torch.randn(B, M, N, generator=_gen(seed), dtype=dtype) * scale


def _masks():
    """Masks for a (2, 5, 7) batch: item 0 ragged, item 1 full."""
    mask0 = torch.tensor([[True, False, True, True, False], [True] * 5])
    mask1 = torch.tensor([[True, True, False, True, True, False, True], [True] * 7])
    return mask0, mask1


def _pot_plan(cost, a, b, iters):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # POT warns that it "did not converge" with stopThr=0
        return ot.bregman.sinkhorn_log(a, b, cost, reg=1.0, numItermax=iters, stopThr=0)


# ----- sinkhorn -----------------------------------------------------------------------------------
def test_registered():
    assert PROJECTIONS.get("sinkhorn") is sinkhorn
    assert PROJECTIONS.get("softmax") is softmax
    assert PROJECTIONS.get("dual_softmax") is dual_softmax


@pytest.mark.parametrize("dtype", DTYPES)
def test_sinkhorn_marginals_converge(dtype):
    logits = _logits(2, 5, 7, dtype, scale=1.0)
    mask0, mask1 = _masks()
    P = sinkhorn(logits, mask0, mask1, iters=300)
    assert P.dtype == dtype
    m, n = mask0.sum(1).to(dtype), mask1.sum(1).to(dtype)
    k = torch.minimum(m, n)
    rows = torch.where(mask0, (k / m)[:, None], torch.zeros(()).to(dtype))
    cols = torch.where(mask1, (k / n)[:, None], torch.zeros(()).to(dtype))
    torch.testing.assert_close(P.sum(2), rows, atol=TOL[dtype], rtol=0)
    torch.testing.assert_close(P.sum(1), cols, atol=TOL[dtype] * 10, rtol=0)
    assert (P[~(mask0[:, :, None] & mask1[:, None, :])] == 0).all()


def test_sinkhorn_square_doubly_stochastic():
    P = sinkhorn(_logits(3, 6, 6, scale=1.0), iters=200)
    ones = torch.ones(3, 6, dtype=torch.float64)
    torch.testing.assert_close(P.sum(1), ones, atol=1e-10, rtol=0)
    torch.testing.assert_close(P.sum(2), ones, atol=1e-10, rtol=0)


@pytest.mark.parametrize("iters", [1, 3, 20])
def test_sinkhorn_matches_pot(iters):
    # POT's sinkhorn_log starts from zero potentials and updates the column potential first, the
    # row potential second, exactly like ours: the same iteration count gives the same plan.
    logits = _logits(2, 5, 7)
    mask0, mask1 = _masks()
    P = sinkhorn(logits, mask0, mask1, iters=iters)
    for b in range(2):
        rows, cols = mask0[b].nonzero()[:, 0], mask1[b].nonzero()[:, 0]
        m, n = len(rows), len(cols)
        a = torch.full((m,), 1.0 / m, dtype=torch.float64)
        bb = torch.full((n,), 1.0 / n, dtype=torch.float64)
        ref = min(m, n) * _pot_plan(-logits[b][rows][:, cols], a, bb, iters)
        torch.testing.assert_close(P[b][rows][:, cols], ref, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("iters", [2, 20])
def test_sinkhorn_dustbin_matches_pot_on_augmented_problem(iters):
    logits = _logits(2, 5, 7)
    mask0, mask1 = _masks()
    score = 0.3
    P = sinkhorn(logits, mask0, mask1, iters=iters, dustbin=score)
    for b in range(2):
        rows, cols = mask0[b].nonzero()[:, 0], mask1[b].nonzero()[:, 0]
        m, n = len(rows), len(cols)
        Z = torch.full((m + 1, n + 1), score, dtype=torch.float64)
        Z[:m, :n] = logits[b][rows][:, cols]
        a = torch.cat([torch.ones(m), torch.tensor([float(n)])]).double() / (m + n)
        bb = torch.cat([torch.ones(n), torch.tensor([float(m)])]).double() / (m + n)
        ref = (m + n) * _pot_plan(-Z, a, bb, iters)
        torch.testing.assert_close(P[b][rows][:, cols], ref[:m, :n], atol=1e-12, rtol=1e-10)
        # each valid real row sums to 1 over the real columns plus its dustbin entry
        torch.testing.assert_close(
            P[b][rows].sum(1) + ref[:m, n], torch.ones(m, dtype=torch.float64), atol=1e-12, rtol=0
        )
    assert (P[~(mask0[:, :, None] & mask1[:, None, :])] == 0).all()
    assert (P.sum(2) <= 1 + 1e-12).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_sinkhorn_column_shift_exact_row_shift_at_convergence(dtype):
    logits = _logits(2, 5, 7, dtype)
    mask0, mask1 = _masks()
    col = torch.zeros(2, 1, 7, dtype=dtype)
    col[:, :, 3] = 4.0
    row = torch.zeros(2, 5, 1, dtype=dtype)
    row[:, 2] = -3.0
    # Column potentials are updated first, so a column shift is absorbed at every iteration.
    P = sinkhorn(logits, mask0, mask1, iters=20)
    torch.testing.assert_close(sinkhorn(logits + col, mask0, mask1, iters=20), P)
    # A row shift changes the first half-step; the limit (the OT plan) is invariant.
    P = sinkhorn(logits, mask0, mask1, iters=400)
    torch.testing.assert_close(
        sinkhorn(logits + row, mask0, mask1, iters=400), P, atol=TOL[dtype] * 10, rtol=0
    )


@pytest.mark.parametrize("dustbin", [None, 0.7])
def test_sinkhorn_permutation_equivariance(dustbin):
    logits = _logits(2, 5, 7)
    mask0, mask1 = _masks()
    pr, pc = torch.randperm(5, generator=_gen(1)), torch.randperm(7, generator=_gen(2))
    P = sinkhorn(logits, mask0, mask1, iters=10, dustbin=dustbin)
    Q = sinkhorn(logits[:, pr][:, :, pc], mask0[:, pr], mask1[:, pc], iters=10, dustbin=dustbin)
    torch.testing.assert_close(Q, P[:, pr][:, :, pc], atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dustbin", [None, 1.0])
def test_sinkhorn_padded_equals_cropped(dtype, dustbin):
    item = _logits(1, 4, 6, dtype)
    padded = _logits(1, 7, 9, dtype, scale=50.0, seed=3)  # garbage around the item
    padded[:, :4, :6] = item
    mask0 = torch.tensor([[True] * 4 + [False] * 3])
    mask1 = torch.tensor([[True] * 6 + [False] * 3])
    P = sinkhorn(padded, mask0, mask1, iters=15, dustbin=dustbin)
    torch.testing.assert_close(P[:, :4, :6], sinkhorn(item, iters=15, dustbin=dustbin))
    assert (P[:, 4:] == 0).all() and (P[:, :, 6:] == 0).all()


def test_sinkhorn_gradcheck_logits():
    logits = _logits(2, 3, 4, scale=1.0).requires_grad_()
    mask0 = torch.tensor([[True, True, False], [True, True, True]])
    mask1 = torch.tensor([[True, False, True, True], [True, True, True, True]])
    assert torch.autograd.gradcheck(lambda x: sinkhorn(x, mask0, mask1, iters=5), (logits,))
    assert torch.autograd.gradcheck(lambda x: sinkhorn(x, iters=5, dustbin=0.2), (logits,))


def test_sinkhorn_gradcheck_dustbin():
    logits = _logits(2, 3, 4, scale=1.0).requires_grad_()
    dustbin = torch.tensor(0.4, dtype=torch.float64, requires_grad=True)
    mask0 = torch.tensor([[True, True, False], [True, True, True]])
    assert torch.autograd.gradcheck(
        lambda x, d: sinkhorn(x, mask0, None, iters=5, dustbin=d), (logits, dustbin)
    )


def test_sinkhorn_dustbin_parameter_receives_gradient():
    dustbin = torch.nn.Parameter(torch.tensor(1.0))
    sinkhorn(_logits(2, 4, 5, torch.float32), iters=5, dustbin=dustbin)[:, 0, 0].sum().backward()
    assert dustbin.grad is not None and torch.isfinite(dustbin.grad) and dustbin.grad != 0


@pytest.mark.parametrize("dustbin", [None, 0.5])
def test_sinkhorn_masked_rows_columns_items(dustbin):
    logits = _logits(3, 4, 5).requires_grad_()
    mask0 = torch.tensor([[True, False, True, True], [False] * 4, [True] * 4])
    mask1 = torch.tensor([[True, True, False, True, True], [True] * 5, [False] * 5])
    P = sinkhorn(logits, mask0, mask1, iters=10, dustbin=dustbin)
    assert torch.isfinite(P).all()
    assert (P[0, 1] == 0).all() and (P[0, :, 2] == 0).all()
    assert (P[1] == 0).all() and (P[2] == 0).all()  # all rows / all columns masked
    assert (P[0][mask0[0]][:, mask1[0]] > 0).all()
    (P * torch.randn(P.shape, generator=_gen(), dtype=P.dtype)).sum().backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[1] == 0).all() and (logits.grad[2] == 0).all()


@pytest.mark.parametrize("shape", [(0, 3, 4), (2, 0, 4), (2, 3, 0), (0, 0, 0)])
@pytest.mark.parametrize("dustbin", [None, 0.5])
def test_sinkhorn_empty_shapes(shape, dustbin):
    logits = torch.randn(shape, dtype=torch.float64, requires_grad=True)
    P = sinkhorn(logits, iters=3, dustbin=dustbin)
    assert P.shape == shape and P.dtype == torch.float64
    P.sum().backward()
    assert logits.grad.shape == shape


def test_sinkhorn_autocast_bf16_large_logits():
    logits = (torch.randn(2, 6, 8, generator=_gen()) * 1e4).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        P = sinkhorn(logits, iters=20)
        Pd = sinkhorn(logits, iters=20, dustbin=torch.tensor(1.0))
    assert P.dtype == torch.float32 and Pd.dtype == torch.float32
    assert torch.isfinite(P).all() and torch.isfinite(Pd).all()
    # log-space rounding is ~eps * |logits| = 1e-3 here
    torch.testing.assert_close(P.sum(2), torch.full((2, 6), 1.0), atol=5e-3, rtol=0)
    assert sinkhorn(logits.half(), iters=2).dtype == torch.float32


def test_sinkhorn_does_not_modify_inputs():
    logits = _logits(2, 5, 7)
    mask0, mask1 = _masks()
    copies = [logits.clone(), mask0.clone(), mask1.clone()]
    sinkhorn(logits, mask0, mask1, iters=3, dustbin=0.5)
    for before, after in zip(copies, (logits, mask0, mask1)):
        assert torch.equal(before, after)


def test_sinkhorn_bad_inputs():
    x = torch.randn(2, 3, 4)
    with pytest.raises(ValueError, match="logits"):
        sinkhorn(torch.randn(3, 4))
    with pytest.raises(ValueError, match="logits"):
        sinkhorn(torch.ones(2, 3, 4, dtype=torch.int64))
    with pytest.raises(TypeError, match="logits"):
        sinkhorn([[1.0]])
    bad = x.clone()
    bad[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="logits"):
        sinkhorn(bad)
    bad[0, 1, 2] = float("inf")
    with pytest.raises(ValueError, match="logits"):
        sinkhorn(bad)
    with pytest.raises(ValueError, match="mask0"):
        sinkhorn(x, torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask1"):
        sinkhorn(x, None, torch.ones(2, 4))  # float mask
    with pytest.raises(ValueError, match="iters"):
        sinkhorn(x, iters=0)
    with pytest.raises(TypeError, match="iters"):
        sinkhorn(x, iters=2.5)
    with pytest.raises(ValueError, match="dustbin"):
        sinkhorn(x, dustbin=torch.ones(2))
    with pytest.raises(ValueError, match="dustbin"):
        sinkhorn(x, dustbin=float("nan"))
    with pytest.raises(TypeError, match="dustbin"):
        sinkhorn(x, dustbin=True)


# ----- softmax / dual_softmax ---------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
def test_softmax_rows_and_masks(dtype):
    logits = _logits(2, 5, 7, dtype)
    mask0, mask1 = _masks()
    P = softmax(logits, mask0, mask1, temperature=0.5)
    assert P.dtype == dtype
    torch.testing.assert_close(P.sum(2), mask0.to(dtype))
    assert (P[~(mask0[:, :, None] & mask1[:, None, :])] == 0).all()
    cols = mask1[0].nonzero()[:, 0]
    ref = torch.softmax(logits[0, 0, cols] / 0.5, dim=0)
    torch.testing.assert_close(P[0, 0, cols], ref)
    torch.testing.assert_close(softmax(logits), torch.softmax(logits, dim=2))


def test_softmax_empty_rows_and_gradient():
    logits = _logits(2, 3, 4).requires_grad_()
    mask1 = torch.tensor([[False] * 4, [True, False, True, True]])
    P = softmax(logits, None, mask1)
    assert (P[0] == 0).all() and torch.isfinite(P).all()
    P.sum().backward()
    assert torch.isfinite(logits.grad).all()
    assert torch.autograd.gradcheck(lambda x: softmax(x, None, mask1), (logits,))


@pytest.mark.parametrize("dtype", DTYPES)
def test_dual_softmax_eloftr_formula_and_masks(dtype):
    logits = _logits(2, 5, 7, dtype)
    T = 0.1
    ref = torch.softmax(logits / T, 1) * torch.softmax(logits / T, 2)
    torch.testing.assert_close(dual_softmax(logits), ref)
    mask0, mask1 = _masks()
    P = dual_softmax(logits, mask0, mask1, temperature=0.3)
    assert (P[~(mask0[:, :, None] & mask1[:, None, :])] == 0).all()
    rows, cols = mask0[0].nonzero()[:, 0], mask1[0].nonzero()[:, 0]
    crop = logits[0][rows][:, cols] / 0.3
    torch.testing.assert_close(P[0][rows][:, cols], torch.softmax(crop, 0) * torch.softmax(crop, 1))


def test_dual_softmax_masked_items_and_gradcheck():
    logits = _logits(2, 3, 4).requires_grad_()
    mask0 = torch.tensor([[False] * 3, [True, True, False]])
    P = dual_softmax(logits, mask0, None, temperature=0.5)
    assert (P[0] == 0).all() and torch.isfinite(P).all()
    assert torch.autograd.gradcheck(lambda x: dual_softmax(x, mask0, None, 0.5), (logits,))


@pytest.mark.parametrize("fn", [softmax, dual_softmax])
def test_softmaxes_autocast_empty_and_bad_inputs(fn):
    logits = (torch.randn(2, 4, 5, generator=_gen()) * 1e4).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        P = fn(logits)
    assert P.dtype == torch.float32 and torch.isfinite(P).all()
    assert fn(torch.zeros(2, 0, 3)).shape == (2, 0, 3)
    with pytest.raises(ValueError, match="temperature"):
        fn(logits, temperature=0.0)
    with pytest.raises(ValueError, match="logits"):
        fn(torch.randn(4, 5))
    with pytest.raises(ValueError, match="mask0"):
        fn(logits, torch.ones(2, 5, dtype=torch.bool))
