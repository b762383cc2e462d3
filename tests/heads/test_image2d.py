"""The 2D image head ``image2d``: flow, backward warp, aggregated attention, the head, learning."""

from __future__ import annotations

import json
import math

import pytest
import torch

import diffreg_plugin.heads.image2d  # noqa: F401  (registers image2d / grid_warp)
from diffreg_plugin.aggregated_attention import (
    AggregatedAttentionLayer,
    AggregatedTransformer,
    grid_rope,
)
from diffreg_plugin.api import MatchingCondition, create_denoiser
from diffreg_plugin.attention import apply_rotary
from diffreg_plugin.diffusion import q_sample
from diffreg_plugin.heads.image2d import (
    Image2DConfig,
    Image2DDenoiser,
    backward_warp,
    diagonal_mean,
    expected_flow,
    grid_positions,
    noise_aware_logits,
    noise_aware_read,
)
from diffreg_plugin.registry import DENOISERS, EMBEDDINGS

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
SMALL = dict(feat_dim=16, d_model=32, n_heads=2, n_layers=2)


# ----- helpers ------------------------------------------------------------------------------------
def shift_matrix(hw0, hw1, shift, B=1, dtype=torch.float32):
    """p[i, j] = 1 where target cell j = source cell i + shift (both inside their grids)."""
    (h0, w0), (h1, w1) = hw0, hw1
    pos0 = grid_positions(hw0).long()
    tx, ty = pos0[:, 0] + shift[0], pos0[:, 1] + shift[1]
    inside = (tx >= 0) & (tx < w1) & (ty >= 0) & (ty < h1)
    p = torch.zeros(h0 * w0, h1 * w1, dtype=dtype)
    rows = torch.nonzero(inside)[:, 0]
    p[rows, ty[rows] * w1 + tx[rows]] = 1.0
    return p.expand(B, -1, -1).clone(), inside


def grid_cond(B, hw0, hw1, C=16, seed=0, dtype=torch.float32, device="cpu", **kwargs):
    g = torch.Generator().manual_seed(seed)
    M, N = hw0[0] * hw0[1], hw1[0] * hw1[1]
    return MatchingCondition(
        torch.randn(B, M, C, generator=g, dtype=dtype).to(device),
        torch.randn(B, N, C, generator=g, dtype=dtype).to(device),
        extras={"hw0_c": hw0, "hw1_c": hw1},
        **kwargs,
    )


def embed_in_canvas(tokens, hw, canvas_hw, offset=(0, 0), seed=1):
    """Place a flattened hw grid into a larger canvas filled with garbage; return (tokens, mask)."""
    B, _, d = tokens.shape
    (h, w), (H, W) = hw, canvas_hw
    g = torch.Generator().manual_seed(seed)
    canvas = 100.0 * torch.randn(B, H, W, d, generator=g, dtype=tokens.dtype)
    mask = torch.zeros(B, H, W, dtype=torch.bool)
    oy, ox = offset
    canvas[:, oy : oy + h, ox : ox + w] = tokens.reshape(B, h, w, d)
    mask[:, oy : oy + h, ox : ox + w] = True
    return canvas.reshape(B, H * W, d), mask.reshape(B, H * W)


def crop_canvas(tokens, hw, canvas_hw, offset=(0, 0)):
    B, _, d = tokens.shape
    (h, w), (H, W) = hw, canvas_hw
    oy, ox = offset
    return tokens.reshape(B, H, W, d)[:, oy : oy + h, ox : ox + w].reshape(B, h * w, d)


# ----- flow and warp ------------------------------------------------------------------------------
@pytest.mark.parametrize("shift", [(2, 1), (-1, 3), (0, 0)])
def test_flow_of_a_shift_is_the_shift(shift):
    hw0, hw1 = (6, 7), (7, 8)
    p, inside = shift_matrix(hw0, hw1, shift, B=2)
    flow = expected_flow(p, hw0, hw1)
    assert flow.position.shape == (2, 6, 7, 2) and flow.confidence.shape == (2, 6, 7)
    disp = flow.displacement.reshape(2, -1, 2)
    expected = torch.tensor(shift, dtype=torch.float32).expand(int(inside.sum()), 2)
    for b in range(2):
        torch.testing.assert_close(disp[b, inside], expected, atol=1e-5, rtol=0)
        torch.testing.assert_close(
            flow.confidence.reshape(2, -1)[b, inside], torch.ones(len(expected))
        )
    assert flow.spread.reshape(2, -1)[:, inside].abs().max() < 1e-2
    # Rows without a match fall back to zero flow and zero confidence.
    if shift != (0, 0):
        assert (~inside).any()
        assert disp[:, ~inside].abs().max() < 1e-5
        assert flow.confidence.reshape(2, -1)[:, ~inside].abs().max() == 0


def test_flow_of_a_split_row_is_the_mean_with_its_spread():
    hw = (3, 4)
    p = torch.zeros(1, 12, 12)
    p[0, 0, 1] = p[0, 0, 3] = 0.5  # cell (0, 0) -> halfway between x = 1 and x = 3
    flow = expected_flow(p, hw, hw)
    torch.testing.assert_close(flow.position[0, 0, 0], torch.tensor([2.0, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(flow.spread[0, 0, 0], torch.tensor(1.0), atol=1e-3, rtol=0)


@pytest.mark.parametrize("shift", [(2, 1), (-1, -2)])
def test_backward_warp_of_a_shift_reproduces_the_shifted_map(shift):
    hw0, hw1 = (6, 7), (7, 8)
    B, C = 2, 5
    p, inside = shift_matrix(hw0, hw1, shift, B=B)
    feats0 = torch.randn(B, 6 * 7, C, generator=torch.Generator().manual_seed(0))
    warp = backward_warp(p, feats0, hw0, hw1)
    assert warp.features.shape == (B, 7, 8, C) and warp.position.shape == (B, 7, 8, 2)
    pos1 = grid_positions(hw1).long()
    sx, sy = pos1[:, 0] - shift[0], pos1[:, 1] - shift[1]
    hit = (sx >= 0) & (sx < 7) & (sy >= 0) & (sy < 6)  # target cells some source lands on
    expected = feats0[:, (sy * 7 + sx)[hit]]
    # float32 rounding of grid_sample's coordinate (un)normalisation: ~1e-5 relative.
    out = warp.features.reshape(B, -1, C)[:, hit]
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    src = torch.stack((sx, sy), -1)[hit].float()
    torch.testing.assert_close(warp.position.reshape(B, -1, 2)[0, hit], src, atol=1e-5, rtol=0)
    disp = warp.displacement.reshape(B, -1, 2)[:, hit]
    torch.testing.assert_close(disp, torch.tensor(shift, dtype=torch.float32).expand_as(disp))
    torch.testing.assert_close(warp.mass.reshape(B, -1)[:, hit], torch.ones(B, int(hit.sum())))


def test_backward_warp_interpolates_and_ignores_padding():
    hw = (4, 5)
    C = 3
    feats0 = torch.randn(1, 20, C, generator=torch.Generator().manual_seed(1))
    mask0 = torch.ones(1, 20, dtype=torch.bool)
    mask0[0, 19] = False  # last cell invalid, its features huge
    feats0[0, 19] = 1e6
    p = torch.zeros(1, 20, 20)
    p[0, 5, 7] = p[0, 6, 7] = 0.5  # target cell 7 receives half of cells 5 and 6: x = 0.5, y = 1
    p[0, 18, 13] = 1.0  # target 13 from source 18, right next to the invalid cell
    warp = backward_warp(p, feats0, hw, hw, mask0)
    out = warp.features.reshape(1, 20, C)
    torch.testing.assert_close(out[0, 7], 0.5 * (feats0[0, 5] + feats0[0, 6]), atol=1e-5, rtol=0)
    torch.testing.assert_close(out[0, 13], feats0[0, 18], atol=1e-5, rtol=0)
    assert out.abs().max() < 1e3


def test_noise_aware_read_is_the_posterior():
    g = torch.Generator().manual_seed(0)
    x0 = torch.zeros(1, 4, 6)
    x0[0, 0, 2] = 1.0
    ab = torch.tensor([0.9], dtype=torch.float64)
    x_t = ab.sqrt().float() * x0 + (1 - ab).sqrt().float() * torch.randn(1, 4, 6, generator=g)
    p = noise_aware_read(x_t, ab)
    # Brute force: likelihood of "match at j" vs "no match", prior 1/2 spread over 6 columns.
    a, var = math.sqrt(0.9), 0.1
    like = torch.exp((a * x_t.double() - 0.9 / 2) / var)
    ref = (like / 6) / (like.sum(-1, keepdim=True) / 6 + 1)
    torch.testing.assert_close(p.double(), ref, rtol=1e-4, atol=1e-6)
    assert bool((p.sum(-1) < 1).all())
    # Masked columns get 0 and do not count in the slot.
    mask1 = torch.tensor([[True] * 5 + [False]])
    pm = noise_aware_read(x_t, ab, mask1=mask1)
    assert pm[..., 5].abs().max() == 0
    like5 = like[..., :5]
    torch.testing.assert_close(
        pm[..., :5].double(),
        (like5 / 5) / (like5.sum(-1, keepdim=True) / 5 + 1),
        rtol=1e-4,
        atol=1e-6,
    )


# ----- aggregated attention -----------------------------------------------------------------------
@pytest.mark.parametrize("agg", [4, 1])
def test_aggregated_layer_shapes_for_grids_not_divisible_by_s(agg):
    torch.manual_seed(0)
    layer = AggregatedAttentionLayer(32, 2, agg_size=agg, rope=True)
    x, src = torch.randn(2, 7 * 5, 32), torch.randn(2, 6 * 9, 32)
    assert layer(x, x, (7, 5), (7, 5)).shape == (2, 35, 32)
    assert layer(x, src, (7, 5), (6, 9)).shape == (2, 35, 32)
    with pytest.raises(ValueError, match="grid size"):
        layer(x, src, (7, 6), (6, 9))


@pytest.mark.parametrize("agg", [4, 1])
@pytest.mark.parametrize("rope", [True, False])
def test_aggregated_layer_padded_equals_alone(agg, rope):
    torch.manual_seed(0)
    layer = AggregatedAttentionLayer(32, 2, agg_size=agg, rope=rope).eval()
    hw, canvas = (6, 7), (9, 13)
    x = torch.randn(2, 42, 32)
    src_hw, src_canvas = (5, 10), (8, 12)
    src = torch.randn(2, 50, 32)
    xp, xm = embed_in_canvas(x, hw, canvas)
    sp, sm = embed_in_canvas(src, src_hw, src_canvas, seed=2)
    with torch.no_grad():
        alone_self, padded_self = layer(x, x, hw, hw), layer(xp, xp, canvas, canvas, xm, xm)
        alone_cross = layer(x, src, hw, src_hw)
        padded_cross = layer(xp, sp, canvas, src_canvas, xm, sm)
    torch.testing.assert_close(crop_canvas(padded_self, hw, canvas), alone_self, atol=1e-5, rtol=0)
    torch.testing.assert_close(
        crop_canvas(padded_cross, hw, canvas), alone_cross, atol=1e-5, rtol=0
    )


def test_rope_self_attention_is_translation_invariant():
    """The image moved by whole blocks inside a masked canvas: same output (RoPE is relative)."""
    torch.manual_seed(0)
    layer = AggregatedAttentionLayer(32, 2, agg_size=4, rope=True).eval()
    hw, canvas, offset = (6, 7), (16, 20), (8, 12)
    x = torch.randn(1, 42, 32)
    xp, xm = embed_in_canvas(x, hw, canvas, offset)
    with torch.no_grad():
        alone = layer(x, x, hw, hw)
        moved = crop_canvas(layer(xp, xp, canvas, canvas, xm, xm), hw, canvas, offset)
        layer.rope = False
        no_rope = layer(x, x, hw, hw)
    torch.testing.assert_close(moved, alone, atol=1e-5, rtol=0)
    assert (no_rope - alone).abs().max() > 1e-3  # the code is really applied


def test_grid_rope_scores_depend_on_offsets_only():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(1, 2, 12, 16, generator=g), torch.randn(1, 2, 12, 16, generator=g)
    codes = [grid_rope(3, 4, 16, 2, offset=o) for o in ((0.0, 0.0), (5.0, -3.0))]
    scores = [apply_rotary(q, c) @ apply_rotary(k, c).transpose(-1, -2) for c in codes]
    torch.testing.assert_close(scores[0], scores[1], atol=1e-4, rtol=1e-5)
    assert codes[0].shape == (1, 12, 32, 2)


def test_gradcheck_float64():
    torch.manual_seed(0)
    layer = AggregatedAttentionLayer(8, 2, agg_size=2, rope=True).double()
    x = torch.randn(1, 5 * 3, 8, dtype=torch.float64, requires_grad=True)
    mask = torch.ones(1, 15, dtype=torch.bool)
    mask[0, -3:] = False
    assert torch.autograd.gradcheck(lambda v: layer(v, v, (5, 3), (5, 3), mask, mask), (x,))
    p, _ = shift_matrix((3, 4), (3, 4), (1, 0), dtype=torch.float64)
    p = 0.7 * p + 0.3 / 12
    f = torch.randn(1, 12, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: backward_warp(p, v, (3, 4), (3, 4)).features, (f,))


def test_aggregated_transformer_is_swap_equivariant():
    torch.manual_seed(0)
    net = AggregatedTransformer(32, 2, 2, agg_size=2).eval()
    a, b = torch.randn(1, 20, 32), torch.randn(1, 18, 32)
    with torch.no_grad():
        a1, b1 = net(a, b, (4, 5), (3, 6))
        b2, a2 = net(b, a, (3, 6), (4, 5))
    torch.testing.assert_close(a1, a2)
    torch.testing.assert_close(b1, b2)


# ----- the head -----------------------------------------------------------------------------------
def test_registered_and_config():
    assert "image2d" in DENOISERS and "grid_warp" in EMBEDDINGS
    head = create_denoiser("image2d", **SMALL)
    assert isinstance(head, Image2DDenoiser)
    cfg = Image2DConfig(**SMALL)
    assert Image2DConfig.from_json(cfg.to_json()) == cfg
    assert json.loads(cfg.to_json())["projection"] == "dual_softmax"
    with pytest.raises(ValueError, match="did you mean 'agg_size'"):
        create_denoiser("image2d", agg_sizes=2)
    with pytest.raises(ValueError, match="divisible by 4"):
        Image2DConfig(d_model=24, n_heads=4)
    with pytest.raises(ValueError, match="input_read"):
        Image2DConfig(input_read="raw")
    torch.testing.assert_close(head.log_logit_scale.exp(), torch.tensor(2.0))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("hw0, hw1", [((8, 8), (8, 8)), ((6, 10), (8, 8)), ((8, 8), (6, 10))])
def test_forward_shapes(device, hw0, hw1):
    torch.manual_seed(0)
    head = create_denoiser("image2d", **SMALL).to(device).eval()
    mask0 = torch.ones(2, hw0[0] * hw0[1], dtype=torch.bool, device=device)
    mask0[1, -hw0[1] :] = False  # item 1: last row padded
    cond = grid_cond(2, hw0, hw1, device=device, mask0=mask0)
    M, N = cond.shape[1:]
    x_t = torch.randn(2, M, N, device=device)
    out = head(x_t, torch.tensor([5, 800], device=device), cond)
    assert out.matrix.shape == (2, M, N) and out.logits.shape == (2, M, N)
    assert bool(torch.isfinite(out.matrix).all())
    assert out.matrix[1, -hw0[1] :].abs().max() == 0
    assert 0 <= float(out.matrix.detach().min()) and float(out.matrix.detach().max()) <= 1


def test_rows_sum_to_one_with_softmax_projection():
    head = create_denoiser("image2d", projection="softmax", **SMALL).eval()
    mask1 = torch.ones(2, 60, dtype=torch.bool)
    mask1[0, 50:] = False
    cond = grid_cond(2, (8, 8), (6, 10), mask1=mask1)
    out = head(torch.randn(2, 64, 60), torch.tensor([100, 999]), cond)
    torch.testing.assert_close(out.matrix.sum(-1), torch.ones(2, 64))
    assert out.matrix[0, :, 50:].abs().max() == 0


@pytest.mark.parametrize(
    "overrides",
    [{}, {"agg_size": 1, "warp_layers": 2},
     {"input_read": "projection", "projection": "softmax"}],
)  # fmt: skip
def test_every_parameter_gets_a_gradient(overrides):
    torch.manual_seed(0)
    head = create_denoiser("image2d", **{**SMALL, **overrides})
    mask0 = torch.ones(2, 48, dtype=torch.bool)
    mask0[1, 40:] = False
    cond = grid_cond(2, (6, 8), (5, 10), mask0=mask0)
    target, _ = shift_matrix((6, 8), (5, 10), (1, 0), B=2)
    loss = head.training_loss(cond, target, generator=torch.Generator().manual_seed(0)).loss
    loss.backward()
    missing = [n for n, p in head.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing, missing


def test_float64_forward():
    head = create_denoiser("image2d", **SMALL).double().eval()
    cond = grid_cond(1, (5, 6), (6, 5), dtype=torch.float64)
    out = head(torch.randn(1, 30, 30, dtype=torch.float64), torch.tensor([300]), cond)
    assert out.matrix.dtype == torch.float64 and out.logits.dtype == torch.float64
    assert bool(torch.isfinite(out.matrix).all())


def test_padded_item_equals_item_alone():
    torch.manual_seed(0)
    head = create_denoiser("image2d", **SMALL).eval()
    hw0, hw1, canvas = (5, 6), (6, 7), (8, 8)
    alone = grid_cond(1, hw0, hw1, seed=3)
    f0, m0 = embed_in_canvas(alone.feats0, hw0, canvas)
    f1, m1 = embed_in_canvas(alone.feats1, hw1, canvas, seed=4)
    padded = MatchingCondition(f0, f1, m0, m1, extras={"hw0_c": canvas, "hw1_c": canvas})
    x_alone = torch.randn(1, 30, 42, generator=torch.Generator().manual_seed(5))
    x_pad = torch.randn(1, 64, 64)
    r0 = torch.nonzero(m0[0])[:, 0]
    r1 = torch.nonzero(m1[0])[:, 0]
    x_pad[0, r0[:, None], r1[None, :]] = x_alone[0]
    t = torch.tensor([400])
    with torch.no_grad():
        a = head(x_alone, t, alone).matrix
        p = head(x_pad, t, padded).matrix
    torch.testing.assert_close(p[0, r0[:, None], r1[None, :]], a[0], atol=1e-5, rtol=1e-4)
    assert p[0][~m0[0]].abs().max() == 0 and p[0][:, ~m1[0]].abs().max() == 0


def test_sample_from_noise_and_warm_start():
    head = create_denoiser("image2d", **SMALL).eval()
    cond = grid_cond(2, (6, 6), (6, 6))
    g = torch.Generator().manual_seed(0)
    out = head.sample(cond, num_steps=3, generator=g, return_trajectory=True)
    assert out.matrix.shape == (2, 36, 36) and len(out.trajectory) == 3
    prior, _ = shift_matrix((6, 6), (6, 6), (1, 1), B=2)
    warm = head.sample(cond, num_steps=2, init=0.6 * prior, start_t=300, generator=g)
    assert warm.matrix.shape == (2, 36, 36) and int(warm.timesteps[0]) == 300
    assert bool(torch.isfinite(warm.matrix).all())


def test_sampling_with_cached_feature_tokens_equals_without(monkeypatch):
    head = create_denoiser("image2d", **SMALL).eval()
    cond = grid_cond(2, (5, 6), (6, 4))
    cached = head.sample(cond, num_steps=3, generator=torch.Generator().manual_seed(1)).matrix
    prepared = head.prepare(cond)  # outside no_grad: nothing is cached (no gradient to carry)
    assert prepared is cond
    with torch.no_grad():
        assert len(head.prepare(cond).extras) == len(cond.extras) + 1
    monkeypatch.setattr(head, "prepare", lambda c: c)
    plain = head.sample(cond, num_steps=3, generator=torch.Generator().manual_seed(1)).matrix
    assert torch.equal(cached, plain)


def test_missing_or_wrong_grid_extras_raise():
    head = create_denoiser("image2d", **SMALL)
    cond = MatchingCondition(torch.randn(1, 12, 16), torch.randn(1, 12, 16))
    with pytest.raises(ValueError, match=r"extras\['hw0_c'\]"):
        head(torch.randn(1, 12, 12), torch.tensor([3]), cond)
    bad = MatchingCondition(
        torch.randn(1, 12, 16), torch.randn(1, 12, 16), extras={"hw0_c": (3, 4), "hw1_c": (3, 5)}
    )
    with pytest.raises(ValueError, match=r"extras\['hw1_c'\].*15 cells"):
        head(torch.randn(1, 12, 12), torch.tensor([3]), bad)
    with pytest.raises(ValueError, match=r"extras\['hw1_c'\]"):
        head.training_loss(bad, torch.zeros(1, 12, 12))
    with pytest.raises(ValueError, match="feat_dim"):
        head(torch.randn(1, 12, 12), torch.tensor([3]), grid_cond(1, (3, 4), (3, 4), C=8))


def test_empty_side_returns_empty():
    head = create_denoiser("image2d", **SMALL)
    cond = MatchingCondition(
        torch.randn(2, 0, 16), torch.randn(2, 12, 16), extras={"hw0_c": (0, 4), "hw1_c": (3, 4)}
    )
    assert head.sample(cond, num_steps=2).matrix.shape == (2, 0, 12)
    out = head(torch.zeros(2, 0, 12), torch.tensor([1, 2]), cond)
    assert out.matrix.shape == (2, 0, 12)
    loss = head.training_loss(cond, torch.zeros(2, 0, 12)).loss
    loss.backward()
    assert float(loss.detach()) == 0.0


# ----- learning -----------------------------------------------------------------------------------
def shifted_pairs(g, B=4, hw=(8, 8), C=16, max_shift=2, noise=0.1, informative=True):
    """Random feature maps; image 1 = image 0 shifted by a random integer shift, plus noise.

    ``informative=False``: image 1's features are drawn independently (the target still says
    "shifted"), so only the noisy matrix carries the matches.
    """
    h, w = hw
    f0 = torch.randn(B, h, w, C, generator=g)
    f1 = torch.randn(B, h, w, C, generator=g)  # cells nothing lands on keep random features
    target = torch.zeros(B, h * w, h * w)
    for b in range(B):
        dx, dy = (int(v) for v in torch.randint(-max_shift, max_shift + 1, (2,), generator=g))
        ys, xs = slice(max(0, -dy), min(h, h - dy)), slice(max(0, -dx), min(w, w - dx))
        yt, xt = slice(max(0, dy), min(h, h + dy)), slice(max(0, dx), min(w, w + dx))
        if informative:
            f1[b, yt, xt] = f0[b, ys, xs]
        target[b], _ = shift_matrix(hw, hw, (dx, dy))
    f1 = f1 + noise * torch.randn(f1.shape, generator=g)
    cond = MatchingCondition(
        f0.reshape(B, h * w, C), f1.reshape(B, h * w, C), extras={"hw0_c": hw, "hw1_c": hw}
    )
    return cond, target


def train(head, g, steps=60, informative=True, t_high=None):
    """Adam on fresh shifted pairs each step; returns the losses."""
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        cond, target = shifted_pairs(g, informative=informative)
        t = None if t_high is None else torch.randint(0, t_high, (target.shape[0],), generator=g)
        loss = head.training_loss(cond, target, t=t, generator=g).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def accuracy(head, g, t, informative=True):
    """Fraction of matchable source cells whose row argmax is the true partner, at timestep t."""
    cond, target = shifted_pairs(g, informative=informative)
    tt = torch.full((target.shape[0],), t)
    with torch.no_grad():
        x_t = q_sample(target, tt, "gaussian", schedule=head.schedule, generator=g).x_t
        matrix = head.eval()(x_t, tt, cond).matrix
    rows = target.sum(-1) > 0
    return float((matrix.argmax(-1) == target.argmax(-1))[rows].float().mean())


def test_learns_shifted_feature_maps():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    head = create_denoiser("image2d", **SMALL)
    losses = train(head, g)
    first, last = sum(losses[:5]) / 5, sum(losses[-10:]) / 10
    assert last < 0.2 * first, (first, last)
    # Almost pure noise in E_t: the features carry the matches (chance is 1 / 64).
    assert accuracy(head, g, t=950) > 0.8


def test_reads_the_noisy_matrix_through_the_warp():
    """Image 1's features are unrelated to image 0's: only E_t tells the shift.

    The target logits can then only come from the backward warp (target tokens hold the warped
    source tokens) and the flow embedding; a head that ignored E_t stays at chance.
    """
    torch.manual_seed(1)
    g = torch.Generator().manual_seed(1)
    head = create_denoiser("image2d", **SMALL)
    train(head, g, informative=False, t_high=300)
    assert accuracy(head, g, t=100, informative=False) > 0.8
    assert accuracy(head, g, t=950, informative=False) < 0.2  # nothing to read at T


# ----- the likelihood skip (read_skip) ---------------------------------------------------------
def test_noise_aware_logits_is_the_read_before_its_softmax():
    g = torch.Generator().manual_seed(0)
    x_t = torch.randn(2, 6, 5, generator=g)
    ab = torch.tensor([0.3, 0.9], dtype=torch.float64)
    llr = noise_aware_logits(x_t, ab)
    # the read is a softmax of the same logits plus a slot at log n
    slot = torch.full((2, 6, 1), math.log(5.0))
    expected = torch.softmax(torch.cat([llr, slot], dim=-1), dim=-1)[..., :5]
    torch.testing.assert_close(noise_aware_read(x_t, ab), expected)
    assert float(noise_aware_logits(x_t, torch.ones(2, dtype=torch.float64)).abs().max()) <= 50.0


def test_read_skip_config_and_parameters():
    assert create_denoiser("image2d", **SMALL).read_weight is None  # shipped weights load as is
    head = create_denoiser("image2d", read_skip=True, read_skip_bins=4, **SMALL)
    torch.testing.assert_close(head.read_weight.detach(), torch.ones(4))
    with pytest.raises(ValueError, match="read_skip needs"):
        Image2DConfig(read_skip=True, input_read="projection")
    with pytest.raises(ValueError, match="read_skip_bins"):
        Image2DConfig(read_skip=True, read_skip_bins=0)


def test_read_skip_copies_a_clean_input_at_t0():
    """An untrained head with the skip returns a noise-free 0/1 input at t = 0 (the head
    without it cannot: its input reaches the logits only through the expected flows)."""
    torch.manual_seed(0)
    head = create_denoiser("image2d", read_skip=True, **SMALL).eval()
    cond = grid_cond(2, (4, 4), (4, 5))
    x0 = torch.zeros(2, 16, 20)
    perm = torch.randperm(20)[:12]
    x0[:, torch.arange(12), perm] = 1.0  # 12 matched rows, 4 unmatched
    t = torch.zeros(2, dtype=torch.long)
    x_t = q_sample(x0, t, schedule=head.schedule, generator=torch.Generator().manual_seed(1)).x_t
    out = head(x_t, t, cond).matrix
    assert bool(((out > 0.5) == x0.bool()).all())


def test_diagonal_mean_pools_a_translation():
    """Entries of a translation's matrix average to 1 over their same-displacement neighbours;
    off-flow entries stay 0; radius 0 is the identity; invalid entries are left out."""
    h, w = 4, 5
    s = torch.zeros(1, h * w, h * w)
    for y in range(h):
        for x in range(w - 1):
            s[0, y * w + x, y * w + x + 1] = 1.0
    pooled = diagonal_mean(s, (h, w), (h, w), 1)
    assert float(pooled[0, 6, 7]) == 1.0 and float(pooled[0, 6, 8]) == 0.0
    assert torch.equal(diagonal_mean(s, (h, w), (h, w), 0), s)
    valid = torch.ones(1, h * w, h * w, dtype=torch.bool)
    valid[0, 0] = False  # row 0 invalid: its (garbage) value never enters a mean
    garbage = s.clone()
    garbage[0, 0] = 1e6
    torch.testing.assert_close(
        diagonal_mean(garbage, (h, w), (h, w), 1, valid)[0, 1:],
        diagonal_mean(s, (h, w), (h, w), 1, valid)[0, 1:],
    )
    with pytest.raises(ValueError, match="radius"):
        diagonal_mean(s, (h, w), (h, w), -1)


def test_read_skip_radius_adds_the_pooled_weights():
    head = create_denoiser("image2d", read_skip=True, read_skip_radius=1, **SMALL)
    assert head.vote_weight is not None and head.vote_weight.shape == (10,)
    assert create_denoiser("image2d", read_skip=True, **SMALL).vote_weight is None
    with pytest.raises(ValueError, match="read_skip_radius"):
        Image2DConfig(read_skip=True, read_skip_radius=-1)
    cond = grid_cond(2, (4, 4), (4, 5))
    t = torch.tensor([0, 500])
    out = head(torch.randn(2, 16, 20), t, cond)
    out.matrix.sum().backward()
    assert head.vote_weight.grad is not None and bool(torch.isfinite(head.vote_weight.grad).all())
