"""2D-3D head: camera geometry (project, lift, weighted PnP), the 2D-3D embeddings, cross2d3d."""

from __future__ import annotations

import pytest
import torch
from learning import loss_before_and_after

import diffreg_plugin.heads.cross2d3d  # noqa: F401  (registers cross2d3d)
from diffreg_plugin.api import MatchingCondition, Tokens, create_denoiser
from diffreg_plugin.heads.cross2d3d import (
    Cross2D3DConfig,
    Cross2D3DDenoiser,
    LiftedProcrustesFourierEmbedding,
    PnPFourierEmbedding,
    image_size,
)
from diffreg_plugin.pnp import lift_pixels, project_points, weighted_pnp
from diffreg_plugin.registry import DENOISERS, EMBEDDINGS

F64 = torch.float64
EMBEDDING_NAMES = ["lifted_procrustes_fourier", "pnp_fourier"]
SMALL = dict(feat_dim=8, feat_dim1=6, d_model=32, n_layers=2, n_heads=2, n_freqs=4)


# ----- helpers ------------------------------------------------------------------------------------
def random_rotation(g: torch.Generator, dtype=F64) -> torch.Tensor:
    """A uniformly random rotation (unit quaternion)."""
    a, b, c, d = (q := torch.randn(4, generator=g, dtype=dtype)) / q.norm()
    return torch.stack([
        torch.stack([a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)]),
        torch.stack([2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)]),
        torch.stack([2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]),
    ])  # fmt: skip


def camera(B: int, f=525.0, w=640, h=480, dtype=F64) -> torch.Tensor:
    """A Kinect-like pinhole camera (the RGB-D Scenes / 7Scenes intrinsics), (B, 3, 3)."""
    K = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def scene(B=2, P=30, seed=0, dtype=F64, f=525.0, w=640, h=480, depth=(1.0, 5.0)):
    """Points in front of a camera and a random pose.

    Returns (X (B, P, 3) in the cloud's frame, pixels (B, P, 2), z (B, P), K, R, t), with
    ``X @ R.T + t`` the camera-frame points, seen at ``pixels`` and depth ``z``.
    """
    g = torch.Generator().manual_seed(seed)
    K = camera(B, f, w, h, dtype)
    uv = torch.rand(B, P, 2, generator=g, dtype=dtype) * torch.tensor([w, h], dtype=dtype)
    z = depth[0] + torch.rand(B, P, generator=g, dtype=dtype) * (depth[1] - depth[0])
    xy = (uv - K[:, None, :2, 2]) / f * z[..., None]
    Xc = torch.cat([xy, z[..., None]], -1)
    R = torch.stack([random_rotation(g, dtype) for _ in range(B)])
    t = torch.randn(B, 3, generator=g, dtype=dtype) + torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    X = (Xc - t[:, None]) @ R  # R^T (Xc - t)
    return X, uv, z, K, R, t


def cross_problem(B=2, M=10, extra=3, seed=0, dtype=F64, C0=8, C1=6, with_depth=True):
    """A 2D-3D problem whose matrix ``p`` is a permutation: superpoint i sits at superpixel
    ``perm[i]``; ``extra`` further superpixels have no partner and no valid depth."""
    X, uv, z, K, R, t = scene(B, M, seed, dtype, f=100.0, w=80, h=60)
    g = torch.Generator().manual_seed(seed + 1)
    N = M + extra
    perm = torch.stack([torch.randperm(N, generator=g)[:M] for _ in range(B)])
    pos1 = torch.rand(B, N, 2, generator=g, dtype=dtype) * torch.tensor([80.0, 60.0], dtype=dtype)
    depth1 = torch.full((B, N), float("nan"), dtype=dtype)
    depth1[:, : extra // 2] = 0.0  # NaN and 0 both mean "no depth"
    pos1 = pos1.scatter(1, perm[..., None].expand(B, M, 2), uv)
    depth1 = depth1.scatter(1, perm, z)
    p = torch.zeros(B, M, N, dtype=dtype).scatter_(2, perm[..., None], 1.0)
    extras = {"K": K, "image_size": (60, 80)}
    if with_depth:
        extras["depth1"] = depth1
    cond = MatchingCondition(
        torch.randn(B, M, C0, generator=g, dtype=dtype),
        torch.randn(B, N, C1, generator=g, dtype=dtype),
        pos0=X, pos1=pos1, extras=extras,
    )  # fmt: skip
    partners3d = X @ R.transpose(1, 2) + t[:, None]
    return cond, p, perm, R, t, partners3d, uv


def small_head(embedding="lifted_procrustes_fourier", seed=0, **overrides):
    torch.manual_seed(seed)
    options = dict(SMALL, embedding=embedding)
    options.update(overrides)
    return create_denoiser("cross2d3d", **options)


# ----- projection and lifting ---------------------------------------------------------------------
def test_lift_pixels_inverts_project_points():
    X, uv, z, K, R, t = scene(B=3, P=20)
    proj = project_points(X, R, t, K)
    torch.testing.assert_close(proj.pixels, uv, atol=1e-9, rtol=0)
    torch.testing.assert_close(proj.depth, z, atol=1e-12, rtol=0)
    lifted = lift_pixels(proj.pixels, proj.depth, K)
    assert lifted.valid.all()
    torch.testing.assert_close(
        lifted.points, X @ R.transpose(1, 2) + t[:, None], atol=1e-12, rtol=0
    )
    # A skewed camera too.
    K2 = K.clone()
    K2[:, 0, 1] = 3.0
    again = project_points(lift_pixels(uv, z, K2).points, torch.eye(3, dtype=F64).expand(3, 3, 3),
                           torch.zeros(3, 3, dtype=F64), K2)  # fmt: skip
    torch.testing.assert_close(again.pixels, uv, atol=1e-9, rtol=0)
    assert project_points(X.float(), R.float(), t.float(), K.half()).pixels.dtype == torch.float32


def test_invalid_depths_are_masked_with_finite_gradients():
    K = camera(1)
    uv = torch.rand(1, 6, 2, dtype=F64) * 100
    depth = torch.tensor([[2.0, 0.0, -1.0, float("nan"), float("inf"), 1.5]], dtype=F64)
    uv.requires_grad_()
    depth.requires_grad_()
    lifted = lift_pixels(uv, depth, K)
    assert lifted.valid.tolist() == [[True, False, False, False, False, True]]
    assert torch.isfinite(lifted.points).all()
    assert torch.equal(lifted.points[0, 1:5], torch.zeros(4, 3, dtype=F64))
    lifted.points.sum().backward()
    assert torch.isfinite(uv.grad).all() and torch.isfinite(depth.grad).all()
    assert depth.grad[0, 1:5].abs().sum() == 0
    # Points at depth 0 or behind the camera project to finite values.
    pts = torch.tensor([[[0.1, 0.2, 0.0], [0.1, 0.2, -1.0]]], dtype=F64)
    proj = project_points(pts, torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64), K)
    assert torch.isfinite(proj.pixels).all() and proj.depth.tolist() == [[0.0, -1.0]]
    with pytest.raises(ValueError, match="depth"):
        lift_pixels(uv, depth[:, :3], K)


# ----- weighted PnP -------------------------------------------------------------------------------
@pytest.mark.parametrize("steps", [0, 3])
def test_weighted_pnp_recovers_a_known_pose(steps):
    X, uv, _, K, R, t = scene(B=3, P=40, seed=1)
    res = weighted_pnp(X, uv, None, K, refine_steps=steps)
    assert not res.degenerate.any()
    torch.testing.assert_close(res.R, R, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.t, t, atol=1e-9, rtol=0)
    torch.testing.assert_close(torch.linalg.det(res.R), torch.ones(3, dtype=F64))
    # float32 inputs are solved in float32, to float32 precision.
    r32 = weighted_pnp(X.float(), uv.float(), None, K.float(), refine_steps=steps)
    assert r32.R.dtype == torch.float32 and not r32.degenerate.any()
    torch.testing.assert_close(r32.R, R.float(), atol=1e-4, rtol=0)
    torch.testing.assert_close(r32.t, t.float(), atol=1e-3, rtol=0)


def test_weighted_pnp_puts_points_in_front_and_refines_noisy_pixels():
    for seed in range(6):  # the DLT's null vector comes with either sign
        X, uv, _, K, R, t = scene(B=2, P=12, seed=seed, depth=(0.5, 8.0))
        res = weighted_pnp(X, uv, torch.rand(2, 12, dtype=F64) + 0.1, K)
        assert (project_points(X, res.R, res.t, K).depth > 0).all()
    X, uv, _, K, R, t = scene(B=4, P=60, seed=7)
    noisy = uv + torch.randn(uv.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    plain, refined = (weighted_pnp(X, noisy, None, K, refine_steps=s) for s in (0, 3))

    def reprojection(res):
        return (project_points(X, res.R, res.t, K).pixels - noisy).norm(dim=-1).mean()

    assert reprojection(refined) <= reprojection(plain)
    assert (refined.R - R).abs().max() < 5e-3


def test_weighted_pnp_ignores_zero_weight_outliers_and_weight_scale():
    X, uv, _, K, _, _ = scene(B=2, P=15, seed=2)
    g = torch.Generator().manual_seed(3)
    noisy = uv + 2.0 * torch.randn(uv.shape, generator=g, dtype=F64)
    w = torch.rand(2, 15, generator=g, dtype=F64) + 0.2
    ref = weighted_pnp(X, noisy, w, K)
    # Ten gross outliers with weight 0, or masked out, change nothing.
    Xo = torch.cat([X, torch.randn(2, 10, 3, generator=g, dtype=F64) * 5], 1)
    uvo = torch.cat([noisy, torch.rand(2, 10, 2, generator=g, dtype=F64) * 640], 1)
    wo = torch.cat([w, torch.zeros(2, 10, dtype=F64)], 1)
    for res in (
        weighted_pnp(Xo, uvo, wo, K),
        weighted_pnp(Xo, uvo, torch.cat([w, torch.ones(2, 10, dtype=F64)], 1), K,
                     mask=wo > 0),
        weighted_pnp(X, noisy, 7.0 * w, K),
    ):  # fmt: skip
        torch.testing.assert_close(res.R, ref.R, atol=1e-9, rtol=0)
        torch.testing.assert_close(res.t, ref.t, atol=1e-9, rtol=0)
    # Non-finite pairs drop out like zero weights.
    Xn = Xo.clone()
    Xn[:, 15:] = float("nan")
    res = weighted_pnp(Xn, uvo, torch.cat([w, torch.ones(2, 10, dtype=F64)], 1), K)
    torch.testing.assert_close(res.R, ref.R, atol=1e-9, rtol=0)


def degenerate_sets():
    X, uv, _, K, _, _ = scene(B=1, P=10, seed=4)
    line = torch.linspace(0, 1, 10, dtype=F64)[None, :, None] * torch.tensor([1.0, 2.0, 0.5])
    line = line + torch.tensor([0.0, 0.0, 3.0], dtype=F64)
    plane = torch.cat([torch.rand(1, 10, 2, dtype=F64), torch.full((1, 10, 1), 3.0, dtype=F64)], -1)
    bad_K = K.clone()
    bad_K[0, 0, 0] = 0.0
    return {
        "three points": (X[:, :3], uv[:, :3], None, K),
        "five weighted": (X, uv, (torch.arange(10) < 5).to(F64)[None], K),
        "all weights zero": (X, uv, torch.zeros(1, 10, dtype=F64), K),
        "collinear": (line, uv, None, K),
        "coplanar": (plane, uv, None, K),
        "one pixel": (X, uv[:, :1].expand(1, 10, 2), None, K),
        "zero focal length": (X, uv, None, bad_K),
        "empty": (X[:, :0], uv[:, :0], None, K),
    }


@pytest.mark.parametrize("case", list(degenerate_sets()))
def test_weighted_pnp_flags_degenerate_sets(case):
    X, uv, w, K = (
        None if x is None else x.clone().requires_grad_() for x in degenerate_sets()[case]
    )
    res = weighted_pnp(X, uv, w, K)
    assert res.degenerate.all()
    assert torch.equal(res.R, torch.eye(3, dtype=F64)[None]) and torch.equal(
        res.t, torch.zeros(1, 3, dtype=F64)
    )
    (res.R.sum() + res.t.sum()).backward()
    for x in (X, uv, w, K):
        if x is not None:
            assert x.grad is None or torch.isfinite(x.grad).all()


def test_weighted_pnp_gradcheck():
    X, uv, _, K, _, _ = scene(B=1, P=8, seed=5)
    g = torch.Generator().manual_seed(6)
    uv = (uv + torch.randn(uv.shape, generator=g, dtype=F64)).requires_grad_()
    w = (torch.rand(1, 8, generator=g, dtype=F64) + 0.5).requires_grad_()
    X = X.clone().requires_grad_()
    for steps in (0, 2):

        def pose(X, uv, w, K, steps=steps):
            res = weighted_pnp(X, uv, w, K, refine_steps=steps)
            return res.R, res.t

        assert torch.autograd.gradcheck(pose, (X, uv, w, K.clone().requires_grad_()), atol=1e-6)


def test_weighted_pnp_argument_errors():
    X, uv, _, K, _, _ = scene(B=1, P=8)
    with pytest.raises(ValueError, match="pixels"):
        weighted_pnp(X, uv[:, :5], None, K)
    with pytest.raises(ValueError, match="K"):
        weighted_pnp(X, uv, None, K[0])
    with pytest.raises(ValueError, match="refine_steps"):
        weighted_pnp(X, uv, None, K, refine_steps=-1)


# ----- embeddings ---------------------------------------------------------------------------------
def partner_tokens(emb, p, cond, perm):
    """tok0 and the partner's tok1 with the flag / mass layers zeroed: only the codes remain."""
    with torch.no_grad():
        for layer in (emb.extra0, emb.extra1):
            layer.weight.zero_()
            layer.bias.zero_()
    B, M, N = p.shape
    out = emb(p, cond, Tokens(torch.zeros(B, M, 32, dtype=F64), torch.zeros(B, N, 32, dtype=F64)))
    return out.tok0, torch.gather(out.tok1, 1, perm[..., None].expand(B, M, 32))


def test_lifted_embedding_recovers_the_exact_warp_with_translation():
    cond, p, perm, R, t, partners, _ = cross_problem()
    emb = LiftedProcrustesFourierEmbedding(32, n_freqs=6).double()
    w = emb.warp(p, cond)
    assert not w.degenerate.any() and w.front0.all()
    torch.testing.assert_close(w.warped0, partners, atol=1e-9, rtol=0)  # camera frame, not centred
    torch.testing.assert_close(w.R, R, atol=1e-9, rtol=0)
    torch.testing.assert_close(w.t, t, atol=1e-9, rtol=0)
    assert t.norm(dim=-1).min() > 0.5
    assert w.valid1.sum(1).tolist() == [10, 10]  # the 3 extra columns have no depth
    assert torch.equal(w.lifted1[~w.valid1], torch.zeros(6, 3, dtype=F64))
    tok0, tok1 = partner_tokens(emb, p, cond, perm)
    torch.testing.assert_close(tok0, tok1, atol=1e-9, rtol=0)
    # Moving the whole cloud moves the estimated pose, not the warped points.
    moved = MatchingCondition(cond.feats0, cond.feats1, pos0=cond.pos0 + 3.0, pos1=cond.pos1,
                              extras=cond.extras)  # fmt: skip
    torch.testing.assert_close(emb.warp(p, moved).warped0, partners, atol=1e-9, rtol=0)


def test_pnp_embedding_projects_onto_the_partner_pixels():
    cond, p, perm, R, t, _, uv = cross_problem(with_depth=False)  # no depth needed
    emb = PnPFourierEmbedding(32, n_freqs=6).double()
    w = emb.warp(p, cond)
    assert not w.degenerate.any() and w.front0.all()
    torch.testing.assert_close(w.pixels0, uv, atol=1e-8, rtol=0)
    torch.testing.assert_close(w.R, R, atol=1e-9, rtol=0)
    torch.testing.assert_close(w.t, t, atol=1e-9, rtol=0)
    tok0, tok1 = partner_tokens(emb, p, cond, perm)
    torch.testing.assert_close(tok0, tok1, atol=1e-9, rtol=0)


def test_pnp_embedding_robust_reweighting_discounts_wrong_rows():
    cond, p, _, R, _, _, _ = cross_problem(B=2, M=30, seed=8, with_depth=False)
    p = p.clone()
    p[:, :4] = p[:, :4].roll(5, dims=-1)  # 4 of 30 rows point at wrong superpixels
    errors = []
    for iters in (0, 3):
        w = PnPFourierEmbedding(32, robust_iters=iters).double().warp(p, cond)
        assert not w.degenerate.any()
        errors.append((w.R - R).flatten(1).norm(dim=1).max())
    assert errors[1] < 0.3 * errors[0], errors
    with pytest.raises(ValueError, match="robust_iters"):
        PnPFourierEmbedding(32, robust_iters=-1)


@pytest.mark.parametrize("name", EMBEDDING_NAMES)
@pytest.mark.parametrize("kind", ["zero", "uniform"])
def test_degenerate_matrices_give_identity_and_flags_without_nan(name, kind):
    cond, p, _, _, _, _, _ = cross_problem(dtype=torch.float32)
    p = torch.zeros_like(p) if kind == "zero" else torch.full_like(p, 1.0 / p.shape[-1])
    emb = EMBEDDINGS.get(name)(32)
    w = emb.warp(p, cond)
    assert w.degenerate.all()
    torch.testing.assert_close(w.R, torch.eye(3, dtype=w.R.dtype).expand(2, 3, 3))
    B, M, N = p.shape
    out = emb(p, cond, Tokens(torch.zeros(B, M, 32), torch.zeros(B, N, 32)))
    assert all(torch.isfinite(x).all() for x in out[:2]) and out.tok0.dtype == torch.float32


def test_points_behind_the_camera_get_a_flag_not_nan():
    cond, p, _, _, _, _, _ = cross_problem()
    # Identity pose (a zero matrix is degenerate) on a cloud placed behind the camera.
    behind = MatchingCondition(cond.feats0, cond.feats1, pos0=cond.pos0 - torch.tensor(
        [0.0, 0.0, 50.0], dtype=F64), pos1=cond.pos1, extras=cond.extras)  # fmt: skip
    emb = PnPFourierEmbedding(32).double()
    w = emb.warp(torch.zeros_like(p), behind)
    assert not w.front0.any() and torch.isfinite(w.pixels0).all()
    out = emb(torch.zeros_like(p), behind, Tokens(torch.zeros(2, 10, 32, dtype=F64),
                                                 torch.zeros(2, 13, 32, dtype=F64)))  # fmt: skip
    assert torch.isfinite(out.tok0).all()


def test_embedding_condition_errors_name_the_field():
    cond, p, _, _, _, _, _ = cross_problem()
    emb = LiftedProcrustesFourierEmbedding(32)

    def with_(**changes):
        fields = dict(feats0=cond.feats0, feats1=cond.feats1, pos0=cond.pos0, pos1=cond.pos1,
                      extras=dict(cond.extras))  # fmt: skip
        extras = changes.pop("extras", {})
        fields.update(changes)
        fields["extras"].update(extras)
        for key in [k for k, v in fields["extras"].items() if v is None]:
            del fields["extras"][key]
        return MatchingCondition(**fields)

    K = cond.extras["K"]
    cases = {
        r"cond.extras\['K'\]": [with_(extras={"K": None}), with_(extras={"K": K[:, :2]})],
        r"cond.extras\['depth1'\]": [with_(extras={"depth1": None}),
                                     with_(extras={"depth1": cond.extras["depth1"][:, :4]})],
        r"cond.pos0": [with_(pos0=None), with_(pos0=cond.pos0[..., :2])],
        r"cond.pos1": [with_(pos1=None), with_(pos1=torch.zeros(2, 13, 3, dtype=F64))],
        r"cond.extras\['image_size'\]": [with_(extras={"image_size": (60,)}),
                                         with_(extras={"image_size": (-1, 80)})],
    }  # fmt: skip
    for pattern, conds in cases.items():
        for bad in conds:
            with pytest.raises(ValueError, match=pattern):
                emb.warp(p, bad)
    # A (3, 3) K is shared by the batch; image_size defaults to about 2 c + 1.
    shared = with_(extras={"K": cond.extras["K"][0], "image_size": None})
    emb.warp(p, shared)
    torch.testing.assert_close(image_size(shared, cond.extras["K"]),
                               torch.tensor([[80.0, 60.0]] * 2, dtype=F64))  # fmt: skip
    pnp = PnPFourierEmbedding(32)
    pnp.warp(p, with_(extras={"depth1": None}))  # no depth needed
    with pytest.raises(ValueError, match=r"cond.extras\['K'\]"):
        pnp.warp(p, with_(extras={"K": None}))


# ----- the head -----------------------------------------------------------------------------------
def test_config_defaults_registry_and_validation():
    cfg = Cross2D3DConfig()
    assert (cfg.d_model, cfg.n_layers, cfg.n_heads) == (96, 6, 4)
    assert (cfg.feat_dim, cfg.feat_dim1, cfg.n_freqs) == (256, 256, 10)
    assert (cfg.noise, cfg.projection, cfg.dustbin, cfg.embedding) == (
        "gaussian", "sinkhorn", True, "lifted_procrustes_fourier",
    )  # fmt: skip
    assert Cross2D3DConfig.from_json(cfg.replace(d_model=48).to_json()) == cfg.replace(d_model=48)
    assert DENOISERS.get("cross2d3d") is Cross2D3DDenoiser
    with pytest.raises(ValueError, match="feat_dim"):
        create_denoiser("cross2d3d", feat_dim=0)
    with pytest.raises(ValueError, match="position_scale"):
        Cross2D3DConfig(position_scale=0.0)
    head = small_head("pnp_fourier", pnp_refine_steps=1, position_scale=2.0)
    assert isinstance(head.warp, PnPFourierEmbedding) and head.warp.refine_steps == 1
    head = small_head(position_scale=2.0)
    assert isinstance(head.warp, LiftedProcrustesFourierEmbedding)
    assert head.warp.position_scale == 2.0 and head.feature_dims == (8, 6)


def float_problem(dtype=torch.float32, **kwargs):
    cond, p, *_ = cross_problem(dtype=dtype, **kwargs)
    return cond, p


@pytest.mark.parametrize("name", EMBEDDING_NAMES)
def test_forward_shapes_and_every_parameter_gets_a_gradient(name):
    cond, target = float_problem()
    head = small_head(name)
    out = head.training_loss(cond, target, generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    missing = [n for n, p in head.named_parameters()
               if p.grad is None or not p.grad.abs().sum() > 0]  # fmt: skip
    assert not missing, missing
    assert out.x0_pred.shape == (2, 10, 13) and torch.isfinite(out.x0_pred).all()


@pytest.mark.parametrize("name", EMBEDDING_NAMES)
def test_padded_item_equals_item_alone(name):
    head = small_head(name).eval()
    cond, _ = float_problem(B=1, M=8, extra=2, seed=3)
    g = torch.Generator().manual_seed(5)
    x_t = torch.randn(1, 8, 10, generator=g)
    t = torch.tensor([250])
    alone = head(x_t, t, cond).matrix

    def pad(x, n, scale=5.0):
        return torch.cat([x, torch.rand(1, n, *x.shape[2:], generator=g) * scale], 1)

    extras = dict(cond.extras, depth1=pad(cond.extras["depth1"], 3, 4.0))
    padded = MatchingCondition(
        pad(cond.feats0, 2), pad(cond.feats1, 3),
        pos0=pad(cond.pos0, 2), pos1=pad(cond.pos1, 3, 80.0),
        mask0=torch.arange(10)[None] < 8, mask1=torch.arange(13)[None] < 10, extras=extras,
    )  # fmt: skip
    x_pad = torch.randn(1, 10, 13, generator=g) * 3
    x_pad[:, :8, :10] = x_t
    both = head(x_pad, t, padded).matrix
    torch.testing.assert_close(both[:, :8, :10], alone, atol=1e-5, rtol=0)
    assert both[:, 8:].abs().max() == 0 and both[:, :, 10:].abs().max() == 0


def test_float64_sampling_warm_start_and_empty():
    head = small_head().double()
    cond, target = float_problem(dtype=F64)
    out = head(torch.randn(2, 10, 13, dtype=F64), torch.tensor([3, 900]), cond)
    assert out.matrix.dtype == F64 and torch.isfinite(out.matrix).all()
    g = torch.Generator().manual_seed(0)
    sample = head.sample(cond, num_steps=2, init=target, start_t=300, generator=g,
                         return_trajectory=True)  # fmt: skip
    assert sample.matrix.shape == (2, 10, 13) and len(sample.trajectory) == 2
    assert sample.timesteps[0] == 300 and torch.isfinite(sample.matrix).all()
    head = small_head("pnp_fourier")
    cond, target = float_problem()
    assert head.sample(cond, num_steps=2, init=target).matrix.shape == (2, 10, 13)
    # M = 0: empty matrices; the zero loss is still connected to every parameter.
    empty = MatchingCondition(
        torch.randn(2, 0, 8), torch.randn(2, 4, 6), pos0=torch.rand(2, 0, 3),
        pos1=torch.rand(2, 4, 2) * 80, extras={"K": camera(2, 100.0, 80, 60, torch.float32)},
    )  # fmt: skip
    assert head(torch.zeros(2, 0, 4), torch.tensor([1, 2]), empty).matrix.shape == (2, 0, 4)
    assert head.sample(empty, num_steps=2).matrix.shape == (2, 0, 4)
    loss = head.training_loss(empty, torch.zeros(2, 0, 4)).loss
    loss.backward()
    assert loss.item() == 0.0 and all(p.grad is not None for p in head.parameters())


@pytest.mark.parametrize("name", EMBEDDING_NAMES)
def test_head_missing_extras_and_bad_features_raise(name):
    head = small_head(name)
    cond, _ = float_problem()
    x_t, t = torch.zeros(2, 10, 13), torch.tensor([5, 6])
    no_K = MatchingCondition(cond.feats0, cond.feats1, pos0=cond.pos0, pos1=cond.pos1,
                             extras={"depth1": cond.extras["depth1"]})  # fmt: skip
    with pytest.raises(ValueError, match=r"cond.extras\['K'\]"):
        head(x_t, t, no_K)
    with pytest.raises(ValueError, match=r"cond.pos1"):
        head.sample(MatchingCondition(cond.feats0, cond.feats1, pos0=cond.pos0, extras=cond.extras))
    if name == "lifted_procrustes_fourier":
        no_depth = MatchingCondition(cond.feats0, cond.feats1, pos0=cond.pos0, pos1=cond.pos1,
                                     extras={"K": cond.extras["K"]})  # fmt: skip
        with pytest.raises(ValueError, match=r"cond.extras\['depth1'\]"):
            head.training_loss(no_depth, torch.zeros(2, 10, 13))
    narrow = MatchingCondition(torch.randn(2, 10, 6), cond.feats1, pos0=cond.pos0,
                               pos1=cond.pos1, extras=cond.extras)  # fmt: skip
    with pytest.raises(ValueError, match="feats0.*feat_dim"):
        head(x_t, t, narrow)


# ----- learning smoke test ------------------------------------------------------------------------
def learning_batch(g, B=8, M=16, C=16):
    """Random small 2D-3D problems: 16 superpoints in front of a 80 x 60 camera, all visible,
    one superpixel each (shuffled), sensor depth, features = shared codes + noise."""
    K = camera(B, 100.0, 80, 60, torch.float32)
    uv = torch.rand(B, M, 2, generator=g) * torch.tensor([80.0, 60.0])
    z = 1.0 + 2.0 * torch.rand(B, M, generator=g)
    Xc = torch.cat([(uv - K[:, None, :2, 2]) / 100.0 * z[..., None], z[..., None]], -1)
    R = torch.stack([random_rotation(g, torch.float32) for _ in range(B)])
    t = torch.randn(B, 3, generator=g)
    pos0 = (Xc - t[:, None]) @ R
    perm = torch.stack(
        [torch.randperm(M, generator=g) for _ in range(B)]
    )  # pixel j <- point perm[j]
    codes = torch.randn(B, M, C, generator=g)
    feats0 = codes + 0.8 * torch.randn(B, M, C, generator=g)
    gather = perm[..., None]
    feats1 = torch.gather(codes, 1, gather.expand(B, M, C)) + 0.8 * torch.randn(
        B, M, C, generator=g
    )
    pos1 = torch.gather(uv, 1, gather.expand(B, M, 2))
    depth1 = torch.gather(z, 1, perm)
    target = torch.zeros(B, M, M).scatter_(2, perm.argsort(1)[..., None], 1.0)
    cond = MatchingCondition(feats0, feats1, pos0=pos0, pos1=pos1,
                             extras={"K": K, "depth1": depth1, "image_size": (60, 80)})  # fmt: skip
    return cond, target


@pytest.mark.parametrize("name", EMBEDDING_NAMES)
def test_cross2d3d_learns_small_problems(name):
    head = small_head(name, feat_dim=16, feat_dim1=16, d_model=32, n_layers=2, n_heads=2)
    before, after = loss_before_and_after(head, learning_batch)
    assert after < 0.6 * before, (before, after)
