"""3D heads: rotary codes, the rigid / flow match-to-warp embeddings, rigid3d and deformable3d."""

from __future__ import annotations

import math

import pytest
import torch
from learning import loss_before_and_after

import diffreg_plugin.heads.points3d  # noqa: F401  (registers rigid3d / deformable3d)
from diffreg_plugin.api import MatchingCondition, Tokens, create_denoiser
from diffreg_plugin.attention import apply_rotary
from diffreg_plugin.heads.points3d import (
    Deformable3DConfig,
    Deformable3DDenoiser,
    FlowRotaryEmbedding,
    ProcrustesRotaryEmbedding,
    Rigid3DConfig,
    Rigid3DDenoiser,
)
from diffreg_plugin.positional import rope_2d, rotary_3d
from diffreg_plugin.registry import DENOISERS, EMBEDDINGS

SMALL = dict(feat_dim=8, d_model=24, n_layers=2, n_heads=2, voxel_size=0.1)


# ----- helpers ------------------------------------------------------------------------------------
def random_rotation(
    g: torch.Generator, max_deg: float = 180.0, dtype=torch.float64
) -> torch.Tensor:
    """A rotation about a random axis by an angle up to ``max_deg`` (Rodrigues)."""
    axis = torch.randn(3, generator=g, dtype=dtype)
    axis = axis / axis.norm()
    angle = (torch.rand((), generator=g, dtype=dtype) * 2 - 1) * math.radians(max_deg)
    K = torch.zeros(3, 3, dtype=dtype)
    K[0, 1], K[0, 2], K[1, 2] = -axis[2], axis[1], -axis[0]
    K = K - K.T
    return torch.eye(3, dtype=dtype) + torch.sin(angle) * K + (1 - torch.cos(angle)) * K @ K


def rigid_pair(B=2, M=12, seed=0, dtype=torch.float64):
    """pos1 random; pos0 moved so that R pos0 + t = pos1[perm]; p = the permutation matrix."""
    g = torch.Generator().manual_seed(seed)
    pos1 = torch.rand(B, M, 3, generator=g, dtype=dtype)
    perm = torch.stack([torch.randperm(M, generator=g) for _ in range(B)])
    R = torch.stack([random_rotation(g, dtype=dtype) for _ in range(B)])
    t = torch.randn(B, 3, generator=g, dtype=dtype)
    partners = torch.gather(pos1, 1, perm[..., None].expand(B, M, 3))
    pos0 = (partners - t[:, None]) @ R  # R^T applied to each row
    p = torch.zeros(B, M, M, dtype=dtype).scatter_(2, perm[..., None], 1.0)
    return pos0, pos1, p, R, t, partners


def cond_for(pos0, pos1, C=8, seed=0, **kwargs):
    g = torch.Generator().manual_seed(seed)
    B, M, N = pos0.shape[0], pos0.shape[1], pos1.shape[1]
    return MatchingCondition(
        torch.randn(B, M, C, generator=g, dtype=pos0.dtype),
        torch.randn(B, N, C, generator=g, dtype=pos0.dtype),
        pos0=pos0,
        pos1=pos1,
        **kwargs,
    )


def small_head(name="rigid3d", seed=0, **overrides):
    torch.manual_seed(seed)
    options = dict(SMALL)
    options.update(overrides)
    return create_denoiser(name, **options)


def make_problem(B=2, M=5, N=7, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    cond = MatchingCondition(
        torch.randn(B, M, 8, generator=g, dtype=dtype),
        torch.randn(B, N, 8, generator=g, dtype=dtype),
        pos0=torch.rand(B, M, 3, generator=g, dtype=dtype),
        pos1=torch.rand(B, N, 3, generator=g, dtype=dtype),
    )
    target = torch.zeros(B, M, N, dtype=dtype)
    k = min(M, N)
    target[:, torch.arange(k), torch.randperm(N, generator=g)[:k]] = 1.0
    return cond, target


# ----- rotary codes -------------------------------------------------------------------------------
def reference_rotary(xyz, d_model, voxel_size, origin):
    """Lepard's formula written out element by element (float64)."""
    B, L, _ = xyz.shape
    out = torch.zeros(B, L, d_model, 2, dtype=torch.float64)
    per_axis = d_model // 3
    for b in range(B):
        for i in range(L):
            for axis in range(3):
                v = (float(xyz[b, i, axis]) - origin[axis]) / voxel_size
                for k in range(d_model // 6):
                    theta = v * 10000.0 ** (-2.0 * k / per_axis)
                    for c in (axis * per_axis + 2 * k, axis * per_axis + 2 * k + 1):
                        out[b, i, c, 0] = math.cos(theta)
                        out[b, i, c, 1] = math.sin(theta)
    return out


def test_rotary_3d_matches_lepard_formula():
    g = torch.Generator().manual_seed(0)
    xyz = torch.randn(2, 4, 3, generator=g, dtype=torch.float64) * 2.0
    origin = (-3.6, -2.4, 1.14)  # Lepard's vol_bnds[0]
    code = rotary_3d(xyz, 24, voxel_size=0.08, origin=origin)
    assert code.shape == (2, 4, 24, 2) and code.dtype == torch.float64
    torch.testing.assert_close(code, reference_rotary(xyz, 24, 0.08, origin), atol=1e-12, rtol=0)
    # origin None = 0; a (B, 3) origin is read per item.
    torch.testing.assert_close(rotary_3d(xyz, 12, 0.5), reference_rotary(xyz, 12, 0.5, (0, 0, 0)))
    per_item = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(
        rotary_3d(xyz, 12, 0.5, per_item)[0], reference_rotary(xyz[:1], 12, 0.5, (1, 2, 3))[0]
    )


def test_rotary_precision_and_errors():
    xyz = torch.rand(1, 3, 3, dtype=torch.float16)
    assert rotary_3d(xyz, 12, 0.1).dtype == torch.float32
    assert rotary_3d(xyz.float(), 12, 0.1).dtype == torch.float32
    with pytest.raises(ValueError, match="divisible by 6"):
        rotary_3d(xyz.float(), 16, 0.1)
    with pytest.raises(ValueError, match="xyz"):
        rotary_3d(torch.rand(1, 3, 2), 12, 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        rotary_3d(xyz.float(), 12, 0.0)
    with pytest.raises(ValueError, match="divisible by 4"):
        rope_2d(torch.rand(1, 3, 2), 6)


def test_rope_2d_layout():
    xy = torch.tensor([[[3.0, -5.0]]], dtype=torch.float64)
    code = rope_2d(xy, 8, voxel_size=2.0)
    # 2 frequencies per axis: 1 and 10000^(-2/4) = 0.01; blocks [x | y], pairs repeated.
    angles = torch.tensor([1.5, 1.5, 0.015, 0.015, -2.5, -2.5, -0.025, -0.025], dtype=torch.float64)
    torch.testing.assert_close(code[0, 0, :, 0], torch.cos(angles))
    torch.testing.assert_close(code[0, 0, :, 1], torch.sin(angles))


def rotary_scores(q, k, pe_q, pe_k):
    return apply_rotary(q, pe_q) @ apply_rotary(k, pe_k).transpose(-1, -2)


def test_rotary_scores_are_translation_invariant():
    g = torch.Generator().manual_seed(1)
    B, H, L, S, d = 2, 2, 5, 6, 24
    q = torch.randn(B, H, L, d // H, generator=g, dtype=torch.float64)
    k = torch.randn(B, H, S, d // H, generator=g, dtype=torch.float64)
    x = torch.rand(B, L, 3, generator=g, dtype=torch.float64)
    y = torch.rand(B, S, 3, generator=g, dtype=torch.float64)
    c = torch.tensor([0.37, -1.9, 12.5], dtype=torch.float64)  # any shift, not only voxel multiples
    base = rotary_scores(q, k, rotary_3d(x, d, 0.08), rotary_3d(y, d, 0.08))
    moved = rotary_scores(q, k, rotary_3d(x + c, d, 0.08), rotary_3d(y + c, d, 0.08))
    torch.testing.assert_close(moved, base, atol=1e-9, rtol=0)
    # Moving one side only changes the scores (the code is not trivially constant).
    assert (
        rotary_scores(q, k, rotary_3d(x + c, d, 0.08), rotary_3d(y, d, 0.08)) - base
    ).abs().max() > 1e-2


# ----- match-to-warp embeddings -------------------------------------------------------------------
def test_procrustes_rotary_recovers_the_rigid_warp():
    pos0, pos1, p, R, t, partners = rigid_pair()
    cond = cond_for(pos0, pos1)
    emb = ProcrustesRotaryEmbedding(24, voxel_size=0.1).double()
    w = emb.warp(p, cond)
    torch.testing.assert_close(w.warped0, partners, atol=1e-9, rtol=0)
    torch.testing.assert_close(w.R, R, atol=1e-9, rtol=0)
    assert not w.degenerate.any()
    tok = torch.zeros(2, 12, 24, dtype=torch.float64)
    out = emb(p, cond, Tokens(tok, tok))
    # Partners get identical codes: the warp puts them at zero relative offset.
    pe1_partner = torch.gather(out.pe1, 1, p.argmax(2)[..., None, None].expand_as(out.pe1))
    torch.testing.assert_close(out.pe0, pe1_partner, atol=1e-7, rtol=0)
    assert out.tok0.shape == tok.shape and out.pe0.dtype == torch.float64


def test_procrustes_rotary_topk_padding_and_outliers():
    pos0, pos1, p, R, _, partners = rigid_pair(B=1, M=10, seed=3)
    # Two rows point at wrong partners with small mass; topk=8 keeps only the 8 exact rows.
    p = p.clone()
    p[0, 0] = 0.0
    p[0, 0, int(p[0, 1].argmax())] = 0.3
    p[0, 1] *= 0.5
    emb = ProcrustesRotaryEmbedding(24, topk=8)
    w = emb.warp(p, cond_for(pos0, pos1))
    torch.testing.assert_close(w.R, R, atol=1e-9, rtol=0)
    # Padding: the same item inside a larger batch tensor gives the same warp.
    pad0 = torch.cat([pos0, torch.rand(1, 3, 3, dtype=pos0.dtype) * 9], 1)
    pad1 = torch.cat([pos1, torch.rand(1, 2, 3, dtype=pos1.dtype) * 9], 1)
    p_pad = torch.nn.functional.pad(p, (0, 2, 0, 3), value=0.7)
    mask0 = torch.arange(13)[None] < 10
    mask1 = torch.arange(12)[None] < 10
    cond = cond_for(pad0, pad1, mask0=mask0, mask1=mask1)
    w_pad = emb.warp(p_pad, cond)
    torch.testing.assert_close(w_pad.warped0[:, :10], w.warped0, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="topk"):
        ProcrustesRotaryEmbedding(24, topk=0)
    with pytest.raises(ValueError, match="divisible by 6"):
        ProcrustesRotaryEmbedding(20)


def test_flow_rotary_moves_each_point_to_its_partner():
    g = torch.Generator().manual_seed(2)
    pos0 = torch.rand(2, 6, 3, generator=g, dtype=torch.float64)
    pos1 = torch.rand(2, 8, 3, generator=g, dtype=torch.float64)  # no rigid relation at all
    perm = torch.stack([torch.randperm(8, generator=g)[:6] for _ in range(2)])
    p = torch.zeros(2, 6, 8, dtype=torch.float64).scatter_(2, perm[..., None], 1.0)
    p[1, 2] = 0.0  # an unmatched row stays where it is
    w = FlowRotaryEmbedding(24).warp(p, cond_for(pos0, pos1))
    expected = torch.gather(pos1, 1, perm[..., None].expand(2, 6, 3))
    expected[1, 2] = pos0[1, 2]
    assert torch.equal(w.warped0, expected)
    # Half a row's mass: half way (the expectation when unmatched points stay).
    w_half = FlowRotaryEmbedding(24).warp(p * 0.5, cond_for(pos0, pos1))
    torch.testing.assert_close(w_half.warped0[0], (pos0[0] + expected[0]) / 2)


@pytest.mark.parametrize("cls", [ProcrustesRotaryEmbedding, FlowRotaryEmbedding])
@pytest.mark.parametrize("kind", ["zero", "uniform"])
def test_degenerate_matrices_give_identity_without_nan(cls, kind):
    pos0, pos1, _, _, _, _ = rigid_pair(dtype=torch.float32)
    p = torch.zeros(2, 12, 12) if kind == "zero" else torch.full((2, 12, 12), 1.0 / 12)
    cond = cond_for(pos0, pos1)
    emb = cls(24)
    w = emb.warp(p, cond)
    if cls is ProcrustesRotaryEmbedding:
        assert w.degenerate.all()
        torch.testing.assert_close(w.warped0, pos0)
        torch.testing.assert_close(w.R, torch.eye(3).expand(2, 3, 3))
        assert torch.equal(w.t, torch.zeros(2, 3))
    elif kind == "zero":
        assert torch.equal(w.warped0, pos0)
    tok = torch.zeros(2, 12, 24)
    out = emb(p, cond, Tokens(tok, tok))
    for x in out:
        assert torch.isfinite(x).all()


@pytest.mark.parametrize("name", ["procrustes_rotary", "flow_rotary"])
def test_embeddings_are_registered_and_need_positions(name):
    emb = EMBEDDINGS.get(name)(24)
    cond = MatchingCondition(torch.randn(1, 3, 4), torch.randn(1, 5, 4), pos1=torch.rand(1, 5, 3))
    tok = Tokens(torch.zeros(1, 3, 24), torch.zeros(1, 5, 24))
    with pytest.raises(ValueError, match="pos0"):
        emb(torch.zeros(1, 3, 5), cond, tok)
    cond = MatchingCondition(torch.randn(1, 3, 4), torch.randn(1, 5, 4))
    with pytest.raises(ValueError, match="pos0 and pos1"):
        emb(torch.zeros(1, 3, 5), cond, tok)
    cond = MatchingCondition(
        torch.randn(1, 3, 4),
        torch.randn(1, 5, 4),
        pos0=torch.rand(1, 3, 2),
        pos1=torch.rand(1, 5, 2),
    )
    with pytest.raises(ValueError, match="pos0"):
        emb(torch.zeros(1, 3, 5), cond, tok)


# ----- heads --------------------------------------------------------------------------------------
def test_configs_defaults_and_validation():
    cfg = Rigid3DConfig()
    assert (cfg.d_model, cfg.n_layers, cfg.n_heads, cfg.feat_dim) == (96, 6, 4, 96)
    assert (cfg.noise, cfg.embedding, cfg.projection, cfg.dustbin) == (
        "rigid", "procrustes_rotary", "sinkhorn", True,
    )  # fmt: skip
    assert cfg.voxel_size == 0.08
    dcfg = Deformable3DConfig()
    assert (dcfg.noise, dcfg.embedding, dcfg.voxel_size) == ("gaussian", "flow_rotary", 0.04)
    assert Rigid3DConfig.from_json(cfg.replace(d_model=48).to_json()) == cfg.replace(d_model=48)
    with pytest.raises(ValueError, match="divisible by 6"):
        Rigid3DConfig(d_model=64)
    with pytest.raises(ValueError, match="even"):
        Rigid3DConfig(d_model=36, n_heads=4)  # head width 9 would split a rotary pair
    with pytest.raises(ValueError, match="feat_dim"):
        create_denoiser("rigid3d", feat_dimm=3)
    assert DENOISERS.get("rigid3d") is Rigid3DDenoiser
    assert DENOISERS.get("deformable3d") is Deformable3DDenoiser
    assert isinstance(create_denoiser("deformable3d", **SMALL).warp, FlowRotaryEmbedding)


@pytest.mark.parametrize("name", ["rigid3d", "deformable3d"])
def test_forward_shapes_and_gradients(name):
    head = small_head(name, rotary_logits=True)
    cond, target = make_problem()
    out = head.training_loss(cond, target, generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    missing = [
        n for n, p in head.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0
    ]
    assert not missing, missing
    assert out.x0_pred.shape == (2, 5, 7) and torch.isfinite(out.x0_pred).all()
    # Default options too (plain logits).
    head = small_head(name)
    head.training_loss(cond, target, generator=torch.Generator().manual_seed(1)).loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())


@pytest.mark.parametrize("name", ["rigid3d", "deformable3d"])
def test_padded_item_equals_item_alone(name):
    head = small_head(name).eval()
    cond, _ = make_problem(B=1, M=5, N=6, seed=4)
    g = torch.Generator().manual_seed(5)
    x_t = torch.randn(1, 5, 6, generator=g)
    t = torch.tensor([250])
    alone = head(x_t, t, cond).matrix

    def pad(x, n):
        return torch.cat([x, torch.randn(1, n, x.shape[-1], generator=g) * 5], 1)

    padded = MatchingCondition(
        pad(cond.feats0, 3), pad(cond.feats1, 2), pos0=pad(cond.pos0, 3), pos1=pad(cond.pos1, 2),
        mask0=torch.arange(8)[None] < 5, mask1=torch.arange(8)[None] < 6,
    )  # fmt: skip
    x_pad = torch.randn(1, 8, 8, generator=g) * 3
    x_pad[:, :5, :6] = x_t
    both = head(x_pad, t, padded).matrix
    # Batched with another item as well.
    torch.testing.assert_close(both[:, :5, :6], alone, atol=1e-5, rtol=0)
    assert both[:, 5:].abs().max() == 0 and both[:, :, 6:].abs().max() == 0


def test_float64_sampling_warm_start_and_empty():
    head = small_head().double()
    cond, target = make_problem(dtype=torch.float64)
    out = head(torch.randn(2, 5, 7, dtype=torch.float64), torch.tensor([3, 900]), cond)
    assert out.matrix.dtype == torch.float64 and torch.isfinite(out.matrix).all()
    g = torch.Generator().manual_seed(0)
    sample = head.sample(cond, num_steps=2, init=target, start_t=300, generator=g,
                         return_trajectory=True)  # fmt: skip
    assert sample.matrix.shape == (2, 5, 7) and len(sample.trajectory) == 2
    assert sample.timesteps[0] == 300
    head = small_head("deformable3d")
    cond, target = make_problem()
    assert head.sample(cond, num_steps=2, init=target).matrix.shape == (2, 5, 7)
    # M = 0: empty matrices, a zero loss still connected to every parameter.
    empty = MatchingCondition(torch.randn(2, 0, 8), torch.randn(2, 4, 8), pos0=torch.rand(2, 0, 3),
                              pos1=torch.rand(2, 4, 3))  # fmt: skip
    assert head(torch.zeros(2, 0, 4), torch.tensor([1, 2]), empty).matrix.shape == (2, 0, 4)
    assert head.sample(empty, num_steps=2).matrix.shape == (2, 0, 4)
    loss = head.training_loss(empty, torch.zeros(2, 0, 4)).loss
    loss.backward()
    assert loss.item() == 0.0 and all(p.grad is not None for p in head.parameters())


@pytest.mark.parametrize("name", ["rigid3d", "deformable3d"])
def test_head_missing_positions_and_bad_features(name):
    head = small_head(name)
    cond = MatchingCondition(torch.randn(1, 3, 8), torch.randn(1, 4, 8), pos0=torch.rand(1, 3, 3))
    with pytest.raises(ValueError, match="pos1"):
        head(torch.zeros(1, 3, 4), torch.tensor([5]), cond)
    cond = MatchingCondition(torch.randn(1, 3, 6), torch.randn(1, 4, 6), pos0=torch.rand(1, 3, 3),
                             pos1=torch.rand(1, 4, 3))  # fmt: skip
    with pytest.raises(ValueError, match="feats0.*feat_dim"):
        head(torch.zeros(1, 3, 4), torch.tensor([5]), cond)


# ----- learning smoke test ------------------------------------------------------------------------
def rigid_batch(g, B=8, M=24, C=16):
    """Random rigid problems: 24 points in a unit cube, rotation <= 45 deg, shared noisy codes."""
    pos0 = torch.rand(B, M, 3, generator=g)
    R = torch.stack([random_rotation(g, 45.0, torch.float32) for _ in range(B)])
    moved = pos0 @ R.transpose(1, 2) + 0.2 * torch.randn(B, 1, 3, generator=g)
    perm = torch.stack([torch.randperm(M, generator=g) for _ in range(B)])
    inv = perm.argsort(1)  # target point j is source point perm[j]; source i sits at inv[i]
    pos1 = torch.gather(moved, 1, perm[..., None].expand(B, M, 3))
    codes = torch.randn(B, M, C, generator=g)
    feats0 = codes + 0.8 * torch.randn(B, M, C, generator=g)
    feats1 = torch.gather(codes, 1, perm[..., None].expand(B, M, C))
    feats1 = feats1 + 0.8 * torch.randn(B, M, C, generator=g)
    target = torch.zeros(B, M, M).scatter_(2, inv[..., None], 1.0)
    return MatchingCondition(feats0, feats1, pos0=pos0, pos1=pos1), target


def test_rigid3d_learns_small_rigid_problems():
    head = small_head(feat_dim=16, d_model=48, n_layers=2, n_heads=2, voxel_size=0.1)
    before, after = loss_before_and_after(head, rigid_batch)
    assert after < 0.6 * before, (before, after)
