"""Tests of diffreg_plugin.geometry: extract_matches, weighted_procrustes, apply_transform."""

from __future__ import annotations

import math

import pytest
import torch

from diffreg_plugin.geometry import (
    Matches,
    ProcrustesResult,
    apply_transform,
    extract_matches,
    weighted_procrustes,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-4, torch.float64: 1e-10}


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rotations(B: int, D: int, dtype=torch.float64, seed: int = 0) -> torch.Tensor:
    Q, _ = torch.linalg.qr(torch.randn(B, D, D, generator=_gen(seed), dtype=torch.float64))
    Q[:, :, 0] *= torch.linalg.det(Q).sign()[:, None]  # make det = +1
    return Q.to(dtype)


def _problem(B=3, K=12, D=3, dtype=torch.float64, seed=0):
    R = _rotations(B, D, dtype, seed)
    t = torch.randn(B, D, generator=_gen(seed + 1), dtype=torch.float64).to(dtype) * 3
    src = torch.randn(B, K, D, generator=_gen(seed + 2), dtype=torch.float64).to(dtype)
    return src, apply_transform(src, R, t), R, t


def _objective(R, t, src, tgt, w):
    return (w * ((apply_transform(src, R, t) - tgt) ** 2).sum(-1)).sum(-1)


# ----- extract_matches ----------------------------------------------------------------------------
def _matrix():
    # item 0: (0,0)=.9 mutual; (1,2)=.5 mutual; (2,2)=.6 is row max of row 2 and column max of
    # column 2 -> mutual, so (1,2) is not (column 2 max is .6); (2,1)=.3 not row max.
    m = torch.zeros(2, 3, 4)
    m[0, 0, 0], m[0, 1, 2], m[0, 2, 2], m[0, 2, 1] = 0.9, 0.5, 0.6, 0.3
    m[0, 1, 3] = 0.1  # row 1's other entry, below threshold
    m[1, 0, 1], m[1, 2, 3] = 0.4, 0.8
    return m


def test_extract_matches_mutual_threshold_and_order():
    out = extract_matches(_matrix(), threshold=0.2)
    assert isinstance(out, Matches)
    for x in (out.b, out.i, out.j):
        assert x.dtype == torch.int64
    # item 0: (0,0) .9, (2,2) .6 ; item 1: (2,3) .8, (0,1) .4 ; sorted by (b, score desc)
    assert out.b.tolist() == [0, 0, 1, 1]
    assert out.i.tolist() == [0, 2, 2, 0]
    assert out.j.tolist() == [0, 2, 3, 1]
    torch.testing.assert_close(out.score, torch.tensor([0.9, 0.6, 0.8, 0.4]))


def test_extract_matches_not_mutual_and_threshold_strict():
    out = extract_matches(_matrix(), threshold=0.3, mutual=False)
    pairs = set(zip(out.b.tolist(), out.i.tolist(), out.j.tolist()))
    assert pairs == {(0, 0, 0), (0, 1, 2), (0, 2, 2), (1, 0, 1), (1, 2, 3)}  # .3 is not > .3
    assert extract_matches(_matrix(), threshold=0.95).b.numel() == 0


def test_extract_matches_topk_and_masks():
    out = extract_matches(_matrix(), threshold=0.0, mutual=False, topk=2)
    assert out.b.tolist() == [0, 0, 1, 1]
    torch.testing.assert_close(out.score, torch.tensor([0.9, 0.6, 0.8, 0.4]))
    mask0 = torch.tensor([[True, True, False], [True, True, True]])
    mask1 = torch.tensor([[False, True, True, True], [True, True, True, False]])
    out = extract_matches(_matrix(), mask0, mask1, threshold=0.2)
    # item 0: row 2 and column 0 masked -> (1,2) .5 becomes mutual; item 1: column 3 masked
    assert set(zip(out.b.tolist(), out.i.tolist(), out.j.tolist())) == {(0, 1, 2), (1, 0, 1)}


def test_extract_matches_mutual_ties_and_random_consistency():
    m = torch.tensor([[[0.5, 0.5], [0.0, 0.0]]])
    out = extract_matches(m, threshold=0.1)
    assert out.j.tolist() == [0, 1]  # tied maxima are all kept (as in ELoFTR)
    x = torch.rand(3, 6, 8, generator=_gen())
    out = extract_matches(x, threshold=0.0)
    for b, i, j in zip(out.b, out.i, out.j):
        assert x[b, i, j] == x[b, i].max() == x[b, :, j].max()
    assert (out.b[1:] >= out.b[:-1]).all()
    same = out.b[1:] == out.b[:-1]
    assert (out.score[1:][same] <= out.score[:-1][same]).all()


def test_extract_matches_empty_and_gradient():
    for shape in [(0, 3, 4), (2, 0, 4), (2, 3, 0)]:
        out = extract_matches(torch.rand(shape, dtype=torch.float64))
        assert out.b.shape == (0,) and out.b.dtype == torch.int64
        assert out.score.dtype == torch.float64
    m = _matrix().requires_grad_()
    out = extract_matches(m)
    out.score.sum().backward()
    assert m.grad[0, 0, 0] == 1 and m.grad[0, 2, 1] == 0


def test_extract_matches_bad_inputs():
    with pytest.raises(ValueError, match="matrix"):
        extract_matches(torch.rand(3, 4))
    with pytest.raises(ValueError, match="mask1"):
        extract_matches(torch.rand(2, 3, 4), None, torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="topk"):
        extract_matches(torch.rand(2, 3, 4), topk=0)
    with pytest.raises(TypeError, match="topk"):
        extract_matches(torch.rand(2, 3, 4), topk=1.5)


# ----- weighted_procrustes ------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("D", [2, 3])
def test_procrustes_recovers_transform(dtype, D):
    src, tgt, R, t = _problem(D=D, dtype=dtype)
    out = weighted_procrustes(src, tgt)
    assert isinstance(out, ProcrustesResult)
    assert out.R.dtype == dtype and out.t.dtype == dtype and out.degenerate.dtype == torch.bool
    torch.testing.assert_close(out.R, R, atol=TOL[dtype], rtol=0)
    torch.testing.assert_close(out.t, t, atol=TOL[dtype] * 10, rtol=0)
    assert not out.degenerate.any()


def test_procrustes_far_from_origin_float32():
    src, tgt, R, t = _problem(D=3, dtype=torch.float32)
    out = weighted_procrustes(src + 1000.0, tgt + 1000.0)
    torch.testing.assert_close(out.R, R, atol=1e-3, rtol=0)
    assert not out.degenerate.any()


@pytest.mark.parametrize("D", [2, 3])
def test_procrustes_weights_and_mask_ignore_outliers(D):
    src, tgt, R, t = _problem(K=10, D=D)
    tgt = tgt.clone()
    tgt[:, :3] += torch.randn(3, 3, D, generator=_gen(5), dtype=torch.float64) * 10  # outliers
    w = torch.rand(3, 10, generator=_gen(6), dtype=torch.float64) + 0.5
    w[:, :3] = 0
    out = weighted_procrustes(src, tgt, w)
    torch.testing.assert_close(out.R, R, atol=1e-10, rtol=0)
    torch.testing.assert_close(out.t, t, atol=1e-10, rtol=0)
    mask = torch.ones(3, 10, dtype=torch.bool)
    mask[:, :3] = False
    torch.testing.assert_close(weighted_procrustes(src, tgt, mask=mask).R, R, atol=1e-10, rtol=0)
    assert (weighted_procrustes(src, tgt).R - R).abs().max() > 1e-3  # the outliers matter


def test_procrustes_minimises_weighted_objective():
    src, tgt, _, _ = _problem(B=2, K=15)
    tgt = tgt + torch.randn(tgt.shape, generator=_gen(7), dtype=torch.float64) * 0.3
    w = torch.rand(2, 15, generator=_gen(8), dtype=torch.float64)
    out = weighted_procrustes(src, tgt, w)
    best = _objective(out.R, out.t, src, tgt, w)
    for seed in range(5):  # random nearby rotations and shifts never do better
        dR = torch.linalg.matrix_exp(
            (lambda a: a - a.transpose(1, 2))(
                torch.randn(2, 3, 3, generator=_gen(seed), dtype=torch.float64) * 0.01
            )
        )
        dt = torch.randn(2, 3, generator=_gen(seed + 9), dtype=torch.float64) * 0.01
        assert (_objective(dR @ out.R, out.t + dt, src, tgt, w) >= best).all()


@pytest.mark.parametrize("D", [2, 3])
def test_procrustes_reflection_gives_proper_rotation(D):
    src = torch.randn(2, 20, D, generator=_gen(), dtype=torch.float64)
    src = src * torch.arange(D, 0, -1, dtype=torch.float64)  # anisotropic: a unique optimum
    flip = torch.eye(D, dtype=torch.float64)
    flip[-1, -1] = -1
    tgt = src @ flip  # a mirror image: the best orthogonal fit is a reflection
    out = weighted_procrustes(src, tgt)
    torch.testing.assert_close(torch.linalg.det(out.R), torch.ones(2, dtype=torch.float64))
    eye = torch.eye(D, dtype=torch.float64).expand(2, D, D)
    torch.testing.assert_close(out.R @ out.R.transpose(1, 2), eye)
    if D == 2:  # brute force over the angle
        angles = torch.linspace(0, 2 * math.pi, 3601, dtype=torch.float64)
        c, s = torch.cos(angles), torch.sin(angles)
        Rs = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
        ours = _objective(out.R, out.t, src, tgt, 1)
        for b in range(2):
            n = len(angles)
            t_grid = tgt[b].mean(0) - Rs @ src[b].mean(0)  # the best shift for each angle
            grid = _objective(Rs, t_grid, src[b].expand(n, -1, -1), tgt[b], 1)
            assert ours[b] <= grid.min() + 1e-9
    else:  # nearby rotations (with their best shifts) never do better
        ours = _objective(out.R, out.t, src, tgt, 1)
        for seed in range(5):
            a = torch.randn(2, 3, 3, generator=_gen(seed), dtype=torch.float64) * 0.05
            Rp = torch.linalg.matrix_exp(a - a.transpose(1, 2)) @ out.R
            tp = tgt.mean(1) - (Rp @ src.mean(1)[:, :, None])[:, :, 0]
            assert (_objective(Rp, tp, src, tgt, 1) >= ours).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_procrustes_degenerate_items(dtype):
    src, tgt, R, t = _problem(B=6, K=5, D=3, dtype=dtype)
    w = torch.ones(6, 5, dtype=dtype)
    w[1] = 0  # no weight
    w[2] = torch.tensor([0, 0, 2.5, 0, 0], dtype=dtype)  # a single point
    src, tgt = src.clone(), tgt.clone()
    src[3], tgt[3] = src[3, :1].expand(5, 3), tgt[3, :1].expand(5, 3)  # all points identical
    line = torch.linspace(-1, 2, 5, dtype=dtype)[:, None] * torch.tensor([1.0, 2, -1], dtype=dtype)
    src[4], tgt[4] = line + 3, line @ R[4].T + t[4]  # collinear in 3D
    w[5, 0] = 1e-9  # item 5: normal, only a tiny weight on one point
    src.requires_grad_()
    tgt.requires_grad_()
    w.requires_grad_()
    out = weighted_procrustes(src, tgt, w)
    assert out.degenerate.tolist() == [False, True, True, True, True, False]
    eye = torch.eye(3, dtype=dtype)
    for b in (1, 2, 3, 4):
        assert torch.equal(out.R[b], eye)
    assert torch.equal(out.t[1], torch.zeros(3, dtype=dtype))
    torch.testing.assert_close(out.t[2], (tgt[2, 2] - src[2, 2]).detach())
    torch.testing.assert_close(out.t[3], (tgt[3, 0] - src[3, 0]).detach())
    torch.testing.assert_close(out.t[4], (tgt[4] - src[4]).mean(0).detach())
    torch.testing.assert_close(out.R[0], R[0], atol=TOL[dtype], rtol=0)
    (out.R.sum() + out.t.sum()).backward()
    for x in (src, tgt, w):
        assert torch.isfinite(x.grad).all()


def test_procrustes_2d_collinear_is_determined():
    src, _, R, t = _problem(B=1, K=6, D=2)
    line = torch.linspace(-1, 1, 6, dtype=torch.float64)[:, None] * torch.tensor([1.0, 0.5])
    out = weighted_procrustes(line[None], apply_transform(line[None], R, t))
    assert not out.degenerate.any()
    torch.testing.assert_close(out.R, R, atol=1e-10, rtol=0)


def test_procrustes_batched_items_independent():
    src, tgt, _, _ = _problem(B=4, K=9)
    tgt = tgt + torch.randn(tgt.shape, generator=_gen(3), dtype=torch.float64) * 0.1
    w = torch.rand(4, 9, generator=_gen(4), dtype=torch.float64)
    w[2] = 0
    out = weighted_procrustes(src, tgt, w)
    for b in range(4):
        alone = weighted_procrustes(src[b : b + 1], tgt[b : b + 1], w[b : b + 1])
        torch.testing.assert_close(out.R[b : b + 1], alone.R)
        torch.testing.assert_close(out.t[b : b + 1], alone.t)
        assert out.degenerate[b] == alone.degenerate[0]


@pytest.mark.parametrize("D", [2, 3])
def test_procrustes_gradcheck(D):
    src, tgt, _, _ = _problem(B=2, K=6, D=D)
    src = src * torch.arange(D, 0, -1, dtype=torch.float64)  # distinct singular values
    tgt = tgt + torch.randn(tgt.shape, generator=_gen(1), dtype=torch.float64) * 0.1
    w = torch.rand(2, 6, generator=_gen(2), dtype=torch.float64) + 0.5
    inputs = tuple(x.clone().requires_grad_() for x in (src, tgt, w))
    assert torch.autograd.gradcheck(lambda a, b, c: tuple(weighted_procrustes(a, b, c)[:2]), inputs)


def test_procrustes_autocast_bf16():
    src, tgt, R, t = _problem(D=3, dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = weighted_procrustes(src.bfloat16(), tgt.bfloat16(), torch.ones(3, 12).bfloat16())
    assert out.R.dtype == torch.float32 and out.t.dtype == torch.float32
    torch.testing.assert_close(out.R, R, atol=5e-2, rtol=0)  # bf16 inputs carry ~3 digits


def test_procrustes_empty_and_bad_inputs():
    out = weighted_procrustes(torch.zeros(2, 0, 3), torch.zeros(2, 0, 3))
    assert out.degenerate.all() and torch.equal(out.R, torch.eye(3).expand(2, 3, 3))
    assert weighted_procrustes(torch.zeros(0, 4, 2), torch.zeros(0, 4, 2)).R.shape == (0, 2, 2)
    src, tgt, _, _ = _problem(B=2, K=5)
    with pytest.raises(ValueError, match="weights"):
        weighted_procrustes(src, tgt, -torch.ones(2, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="weights"):
        weighted_procrustes(src, tgt, torch.full((2, 5), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="weights"):
        weighted_procrustes(src, tgt, torch.ones(2, 4, dtype=torch.float64))
    bad = src.clone()
    bad[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="src"):
        weighted_procrustes(bad, tgt)
    with pytest.raises(ValueError, match="tgt"):
        weighted_procrustes(src, tgt[:, :4])
    with pytest.raises(ValueError, match="src"):
        weighted_procrustes(torch.zeros(2, 5, 4), torch.zeros(2, 5, 4))
    with pytest.raises(ValueError, match="mask"):
        weighted_procrustes(src, tgt, mask=torch.ones(2, 5))


def test_apply_transform():
    src, tgt, R, t = _problem(B=2, K=4)
    manual = torch.einsum("bij,bkj->bki", R, src) + t[:, None]
    torch.testing.assert_close(apply_transform(src, R, t), manual)
    assert apply_transform(src.float(), R, t).dtype == torch.float64
    with pytest.raises(ValueError, match="t"):
        apply_transform(src, R, t[:, :2])
