"""The matr2d3d adapter against a stand-in that copies 2D3D-MATR's interfaces."""

from __future__ import annotations

import copy

import diffreg_plugin.adapters.matr2d3d  # noqa: F401  (registers "matr2d3d")
import pytest
import torch
from diffreg_plugin.adapters import HostCheckError
from diffreg_plugin.adapters.matr2d3d import Matr2D3DAdapter
from diffreg_plugin.adapters.matr2d3d_geometry import (
    mutual_topk_mask,
    node_correspondence_matrix,
    patch_pixel_indices,
    point_node_masks,
    select_correspondences,
    superpixel_layout,
)
from matr2d3d_standin import build_standin, make_standin_batch
from torch import Tensor, nn

from diffreg_plugin import create_denoiser
from diffreg_plugin.wrap import get_state, is_wrapped, pop_diffusion_loss, unwrap, wrap

try:  # the cross2d3d head is written in parallel; fall back to the generic head without it
    import diffreg_plugin.heads.cross2d3d  # noqa: F401

    HEAD = "cross2d3d"
except ImportError:  # pragma: no cover
    HEAD = "generic"

FEAT = 32  # the stand-in's coarse feature width
STEPS = 2
SEED = 3


def make_head(seed: int = 0, feat: int = FEAT) -> nn.Module:
    torch.manual_seed(seed)
    if HEAD == "cross2d3d":
        return create_denoiser(HEAD, feat_dim=feat, feat_dim1=feat, d_model=32, n_layers=2)
    return create_denoiser(HEAD, feat_dim=feat, d_model=32, n_layers=2)  # pragma: no cover


def wrapped_pair(seed: int = 0, **wrap_options):
    """(plain host, its loss, wrapped copy with the same weights, its loss)."""
    plain, plain_loss = build_standin(seed)
    model, loss = copy.deepcopy(plain), copy.deepcopy(plain_loss)
    options = dict(loss_module=loss, num_steps=STEPS, seed=SEED)
    options.update(wrap_options)
    wrap(model, "matr2d3d", make_head(), **options)
    return plain, plain_loss, model, loss


def assert_same(a, b) -> None:
    """Bitwise equality of nested outputs."""
    if isinstance(a, Tensor):
        assert isinstance(b, Tensor) and a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert set(a) == set(b), set(a) ^ set(b)
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert a == b


def record(obj, method: str) -> list:
    """Replace ``obj.method`` by a wrapper that records its first argument (the condition)."""
    calls: list = []
    original = getattr(obj, method)

    def wrapper(cond, *args, **kwargs):
        calls.append(cond)
        return original(cond, *args, **kwargs)

    setattr(obj, method, wrapper)
    return calls


def capture_coarse_call(model: nn.Module) -> list:
    """A hook after the adapter's: sees the matcher's arguments and its (refined) output."""
    calls: list = []

    def hook(module, args, kwargs, output):
        calls.append((args, kwargs, output))

    model.coarse_matching.register_forward_hook(hook, with_kwargs=True)
    return calls


# ----- training --------------------------------------------------------------------------------
def test_training_condition_and_ground_truth():
    _, _, model, loss = wrapped_pair()
    conds = record(model.diffreg_head, "training_loss")
    data = make_standin_batch()
    data["depth"] = data["depth"].clone()
    data["depth"][:, :12, :16] = 0.0  # no depth: 2 x 2 finest superpixels, 1 at level 1
    model.train()
    out = model(data)
    assert len(conds) == 1
    cond = conds[0]
    Nc, L = out["pcd_feats_c"].shape[0], out["img_feats_c"].shape[0]
    assert cond.shape == (1, Nc, L) and L == 64 + 16 + 4  # grids 8x8, 4x4, 2x2
    # features are the host's own tensors (with the batch dimension), not detached
    assert cond.feats0.requires_grad and torch.equal(cond.feats0[0], out["pcd_feats_c"])
    assert torch.equal(cond.feats1[0], out["img_feats_c"])
    assert torch.equal(cond.pos0[0], data["points"][-1])
    layout = superpixel_layout((48, 64), (8, 8), 3, 2)
    assert torch.equal(cond.pos1[0], layout.centres)
    assert cond.pos1[0, 0].tolist() == [3.0, 2.0]  # 8 x 6 px block: columns 0-6, rows 0-4 by 2
    assert torch.equal(cond.extras["K"][0], data["intrinsics"])
    assert cond.extras["image_size"] == (48, 64)
    assert cond.extras["grids1"] == ((8, 8), (4, 4), (2, 2))
    assert cond.extras["levels1"].shape == (1, L)
    # depth of superpixel 2: mean of its valid sampled pixels, in metres; 0 without any
    depth = cond.extras["depth1"]
    assert depth.shape == (1, L) and float(depth[0, 0]) == 0.0
    z = data["depth"][0].reshape(-1)[patch_pixel_indices((48, 64), (8, 8), 2)[2]] / 1000.0
    torch.testing.assert_close(depth[0, 2], z[z > 0].mean())
    # ground truth: the listed pairs with min overlap > 0.3, rows = superpoints
    keep = out["gt_node_corr_min_overlaps"] > 0.3
    expected = torch.zeros(Nc, L, dtype=torch.bool)
    expected[out["gt_pcd_node_corr_indices"][keep], out["gt_img_node_corr_indices"][keep]] = True
    target = get_state(model).adapter._extract_training(model, (data,), {}, out).target
    assert target.shape == (1, Nc, L) and torch.equal(target[0], expected) and expected.any()
    # the masks in training are the host's evaluation masks
    model.eval()
    calls = capture_coarse_call(model)
    with torch.no_grad():
        model(data)
    args = calls[0][0]
    assert torch.equal(cond.mask1[0], args[2]) and torch.equal(cond.mask0[0], args[3])
    assert torch.nonzero(~cond.mask1[0]).squeeze(1).tolist() == [0, 1, 8, 9, 64]  # + level 1


def test_training_adds_weighted_loss_and_trains_both_encoders_and_the_head():
    plain, plain_loss, model, loss = wrapped_pair(loss_weight=0.5)
    data = make_standin_batch()
    plain.train()
    model.train()
    ref = plain_loss(data, plain(data))
    info = loss(data, model(data))
    assert set(info) == set(ref) | {"loss_diffreg"}
    assert float(info["loss_diffreg"]) > 0 and not info["loss_diffreg"].requires_grad
    torch.testing.assert_close(info["loss"], ref["loss"] + 0.5 * info["loss_diffreg"])
    for key in ("c_loss", "f_loss"):
        assert torch.equal(info[key], ref[key])
    info["loss"].backward()
    assert all(p.grad is not None for p in model.diffreg_head.parameters())
    # the diffusion loss reaches both encoders and the fusion transformer
    model.zero_grad()
    pending_model = copy.deepcopy(plain)
    wrap(pending_model, "matr2d3d", make_head(), seed=SEED)
    pending_model.train()
    pending_model(data)
    diffusion = pop_diffusion_loss(pending_model)
    diffusion.backward()
    for name in ("img_backbone", "pcd_backbone", "transformer", "img_pyramid"):
        grads = [p.grad for p in getattr(pending_model, name).parameters()]
        assert any(g is not None and bool(g.abs().sum() > 0) for g in grads), name


def test_shadow_training_leaves_outputs_and_the_rng_stream_bitwise_identical():
    plain, _, model, _ = wrapped_pair()
    data = make_standin_batch()
    plain.train()
    model.train()
    torch.manual_seed(7)
    ref = plain(data)
    ref_rand = torch.rand(4)
    torch.manual_seed(7)
    out = model(data)
    rand = torch.rand(4)
    assert_same(out, ref)
    assert torch.equal(rand, ref_rand)
    assert get_state(model).pending_loss is not None


def test_no_ground_truth_no_loss():
    plain, plain_loss, _, _ = wrapped_pair()
    model = copy.deepcopy(plain)

    def strip_gt(module, args, output):  # registered first: the adapter sees no gt_* keys
        return {k: v for k, v in output.items() if not k.startswith("gt_")}

    model.register_forward_hook(strip_gt)
    wrap(model, "matr2d3d", make_head(), seed=SEED)
    model.train()
    out = model(make_standin_batch())
    assert "gt_img_node_corr_indices" not in out
    assert pop_diffusion_loss(model) is None
    # with the ground truth again, the loss is back
    _, _, other, other_loss = wrapped_pair()
    other.train()
    data = make_standin_batch()
    assert "loss_diffreg" in other_loss(data, other(data))


# ----- evaluation ------------------------------------------------------------------------------
def test_eval_replace_returns_refined_correspondences_that_the_fine_stage_uses():
    plain, _, model, _ = wrapped_pair()
    model.fine_threshold = plain.fine_threshold = -1.0  # fine matches even with random weights
    calls = capture_coarse_call(model)
    samples = record(model.diffreg_head, "sample")
    data = make_standin_batch()
    model.eval()
    plain.eval()
    with torch.no_grad():
        out = model(data)
        ref = plain(data)
    args, _, (img_idx, pcd_idx, scores) = calls[0]
    img_feats, pcd_feats, img_masks, pcd_masks = args
    cond = samples[0]
    # the condition at evaluation: the matcher's features and masks, the host's prior
    assert torch.equal(cond.feats0[0], pcd_feats) and torch.equal(cond.feats1[0], img_feats)
    assert torch.equal(cond.mask0[0], pcd_masks) and torch.equal(cond.mask1[0], img_masks)
    prior = torch.zeros_like(cond.prior[0])
    prior[ref["pcd_node_corr_indices"], ref["img_node_corr_indices"]] = 1.0
    assert torch.equal(cond.prior[0], prior)
    # the host's format: 1-D int64 indices (image first), distances as scores
    matrix = get_state(model).last_sample.matrix
    assert matrix.shape == (1, pcd_feats.shape[0], img_feats.shape[0])
    rows, cols, _ = select_correspondences(
        matrix[0], model.coarse_matching.k, True, model.coarse_matching.num_correspondences, 0.2,
        pcd_masks, img_masks,
    )  # fmt: skip
    assert img_idx.dtype == torch.int64 and img_idx.dim() == 1
    assert torch.equal(img_idx, cols) and torch.equal(pcd_idx, rows)
    dots = (img_feats[cols] * pcd_feats[rows]).sum(-1)
    torch.testing.assert_close(scores, torch.sqrt((2 - 2 * dots).clamp_min(0) + 1e-8))
    assert torch.equal(out["img_node_corr_indices"], img_idx)
    assert torch.equal(out["pcd_node_corr_indices"], pcd_idx)
    assert not torch.equal(out["img_node_corr_indices"], ref["img_node_corr_indices"])
    # the fine stage consumed them: a plain host fed the same coarse pairs gives the same output
    fed = copy.deepcopy(plain)
    fed.coarse_matching.forward = lambda *a, **k: (img_idx, pcd_idx, scores)
    with torch.no_grad():
        expected = fed(data)
    assert out["img_corr_indices"].numel() > 0
    assert_same(out, expected)


def test_eval_scores_probability_and_threshold_options():
    _, _, model, _ = wrapped_pair(scores="probability", threshold=None)
    calls = capture_coarse_call(model)
    model.eval()
    with torch.no_grad():
        model(make_standin_batch())
    args, _, (img_idx, pcd_idx, scores) = calls[0]
    matrix = get_state(model).last_sample.matrix[0]
    chosen = mutual_topk_mask(matrix, model.coarse_matching.k, True, args[3], args[2])
    assert int(chosen.sum()) == img_idx.numel()  # no threshold: every mutual top-k pair
    torch.testing.assert_close(scores, matrix[pcd_idx, img_idx])


def test_eval_shadow_keeps_the_host_output_and_adds_the_refined_one():
    plain, _, model, _ = wrapped_pair(eval_mode="shadow")
    _, _, replaced, _ = wrapped_pair()
    data = make_standin_batch()
    for m in (plain, model, replaced):
        m.eval()
    with torch.no_grad():
        out, ref, rep = model(data), plain(data), replaced(data)
    extra = {k: out.pop(k) for k in list(out) if k.endswith("_diffreg")}
    assert set(extra) == {
        "img_node_corr_indices_diffreg", "pcd_node_corr_indices_diffreg",
        "node_corr_scores_diffreg",
    }  # fmt: skip
    assert_same(out, ref)
    assert torch.equal(extra["img_node_corr_indices_diffreg"], rep["img_node_corr_indices"])
    assert torch.equal(extra["pcd_node_corr_indices_diffreg"], rep["pcd_node_corr_indices"])
    assert get_state(model).adapter._data is None  # nothing kept after the forward


def test_warm_start_from_the_host_prior():
    _, _, model, _ = wrapped_pair(sample_kwargs={"init": "prior", "start_t": 300})
    model.eval()
    with torch.no_grad():
        out = model(make_standin_batch())
    assert out["img_node_corr_indices"].numel() > 0


def test_matcher_called_outside_the_host_forward_fails_clearly():
    _, _, model, _ = wrapped_pair()
    model.eval()
    feats = torch.nn.functional.normalize(torch.randn(84, FEAT), dim=1)
    with pytest.raises(RuntimeError, match="without a data dict"):
        model.coarse_matching(feats, feats[:24])


# ----- batch dimension, unwrap, checkpoints ----------------------------------------------------
def test_batch_dimension_is_added_and_removed():
    plain, _, model, _ = wrapped_pair()
    plain.train()
    data = make_standin_batch()
    out = plain(data)
    adapter = get_state(model).adapter
    tap = adapter._extract_training(model, (data,), {}, out)
    assert tap.cond.batch_size == 1 and tap.target.shape[0] == 1
    # a host that keeps a leading batch of 1 gives the same condition
    batched = dict(out, pcd_feats_c=out["pcd_feats_c"][None], img_feats_c=out["img_feats_c"][None])
    tap1 = adapter._extract_training(model, (data,), {}, batched)
    assert torch.equal(tap1.cond.feats0, tap.cond.feats0) and torch.equal(tap1.target, tap.target)
    two = dict(out, pcd_feats_c=out["pcd_feats_c"][None].expand(2, -1, -1))
    with pytest.raises(ValueError, match=r"output_dict\['pcd_feats_c'\].*batch of 1"):
        adapter._extract_training(model, (data,), {}, two)
    missing = {k: v for k, v in out.items() if k != "img_feats_c"}
    with pytest.raises(ValueError, match=r"output_dict\['img_feats_c'\] is missing"):
        adapter._extract_training(model, (data,), {}, missing)
    # evaluation returns unbatched indices (checked in the replace test) from a batched sample
    model.eval()
    with torch.no_grad():
        out = model(data)
    assert (
        out["img_node_corr_indices"].dim() == 1 and get_state(model).last_sample.matrix.dim() == 3
    )


def test_unwrap_restores_outputs_and_state_dict_bitwise():
    plain, _, model, _ = wrapped_pair()
    keys = list(plain.state_dict())
    data = make_standin_batch()
    model.train()
    model(data)
    model.eval()
    with torch.no_grad():
        model(data)
    head = unwrap(model)
    assert isinstance(head, nn.Module) and not is_wrapped(model)
    assert list(model.state_dict()) == keys
    for mode in ("train", "eval"):
        getattr(plain, mode)()
        getattr(model, mode)()
        with torch.no_grad():
            assert_same(model(data), plain(data))


def test_pre_wrap_checkpoint_loads_strictly():
    plain, _ = build_standin(seed=0)
    checkpoint = {"model": plain.state_dict()}  # vision3d's snapshot layout
    model, loss = build_standin(seed=1)
    wrap(model, "matr2d3d", make_head(), loss_module=loss, eval_mode="shadow", num_steps=STEPS)
    result = model.load_state_dict(checkpoint["model"], strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    plain.eval()
    model.eval()
    data = make_standin_batch()
    with torch.no_grad():
        out, ref = model(data), plain(data)
    for key in [k for k in out if k.endswith("_diffreg")]:
        out.pop(key)
    assert_same(out, ref)
    other, other_loss = build_standin(seed=2)
    wrap(other, "matr2d3d", make_head(seed=4), loss_module=other_loss)
    other.load_state_dict(model.state_dict(), strict=True)
    assert torch.equal(next(other.diffreg_head.parameters()), next(model.diffreg_head.parameters()))


def test_deepcopy_of_a_wrapped_host_works_on_its_own():
    _, _, model, _ = wrapped_pair()
    data = make_standin_batch()
    model.eval()
    with torch.no_grad():
        out = model(data)
    twin = copy.deepcopy(model)  # an EMA copy
    with torch.no_grad():
        assert_same(twin(data), out)
    assert get_state(twin).adapter._coarse is twin.coarse_matching


# ----- host checks and options -----------------------------------------------------------------
class _WrongSignature(nn.Module):
    k, num_correspondences = 3, 8

    def forward(self, img_feats, pcd_feats):
        return None


class _NoTopK(nn.Module):
    num_correspondences = 8

    def forward(self, src_feats, tgt_feats, src_masks=None, tgt_masks=None):
        return None


class _NoData(nn.Module):
    def forward(self, feats, points):
        return [feats]


@pytest.mark.parametrize(
    "change, match",
    [
        ("rename", "no submodule 'coarse_matching'"),
        ("signature", "does not accept parameter"),
        ("topk", "no int attribute k"),
        ("context", "does not accept parameter.*data_dict"),
        ("grid", "img_h_c"),
    ],
)
def test_check_host_fails_clearly_and_mutates_nothing(change, match):
    model, _ = build_standin()
    if change == "rename":
        model.matcher = model.coarse_matching
        del model.coarse_matching
    elif change == "signature":
        model.coarse_matching = _WrongSignature()
    elif change == "topk":
        model.coarse_matching = _NoTopK()
    elif change == "context":
        model.pcd_backbone = _NoData()
    else:
        del model.img_h_c
    keys = list(model.state_dict())
    with pytest.raises(HostCheckError, match=match):
        wrap(model, "matr2d3d", make_head())
    assert not is_wrapped(model) and "diffreg_head" not in model._modules
    assert list(model.state_dict()) == keys
    if change == "grid":  # an explicit grid is enough
        wrap(model, "matr2d3d", make_head(), grid=(8, 8), num_levels=3)


def test_adapter_option_errors():
    with pytest.raises(TypeError, match="tap"):
        Matr2D3DAdapter(tap="")
    with pytest.raises(ValueError, match="context_tap"):
        Matr2D3DAdapter(tap="x", context_tap="x")
    with pytest.raises(TypeError, match="threshold"):
        Matr2D3DAdapter(threshold="0.2")
    with pytest.raises(ValueError, match="scores"):
        Matr2D3DAdapter(scores="similarity")
    with pytest.raises(ValueError, match="grid"):
        Matr2D3DAdapter(grid=(8,))
    with pytest.raises(ValueError, match="depth_scale"):
        Matr2D3DAdapter(depth_scale=0)
    with pytest.raises(ValueError, match="loss_key"):
        Matr2D3DAdapter(loss_key="loss")
    with pytest.raises(TypeError, match="depth_key"):
        Matr2D3DAdapter(depth_key=3)
    with pytest.raises(RuntimeError, match="check_host"):
        Matr2D3DAdapter().extract(nn.Linear(1, 1), (), {}, None)


def test_without_depth_key_no_depth_extra():
    model, _ = build_standin()
    torch.manual_seed(0)
    head = create_denoiser("generic", feat_dim=FEAT, d_model=32, n_layers=2)
    wrap(model, "matr2d3d", head, depth_key=None)
    conds = record(model.diffreg_head, "training_loss")
    model.train()
    model(make_standin_batch())
    assert "depth1" not in conds[0].extras and "K" in conds[0].extras


# ----- helpers ---------------------------------------------------------------------------------
def test_patch_indices_and_layout_follow_patchify():
    idx = patch_pixel_indices((4, 6), (2, 3), stride=1)
    assert (
        idx.shape == (6, 4)
        and idx[0].tolist() == [0, 1, 6, 7]
        and idx[5].tolist() == [16, 17, 22, 23]
    )
    strided = patch_pixel_indices((8, 8), (2, 2), stride=2)
    assert strided[1].tolist() == [4, 6, 20, 22]
    layout = superpixel_layout((8, 8), (2, 2), 2, stride=2)
    assert (
        layout.num_superpixels == 5
        and layout.offsets == (0, 4)
        and layout.levels.tolist() == [0] * 4 + [1]
    )
    assert layout.centres[1].tolist() == [5.0, 1.0] and layout.centres[4].tolist() == [3.0, 3.0]
    with pytest.raises(ValueError, match="divisible"):
        patch_pixel_indices((7, 8), (2, 2))
    with pytest.raises(ValueError, match="halved"):
        superpixel_layout((8, 8), (2, 2), 3)


def test_mutual_topk_and_selection_against_brute_force():
    g = torch.Generator().manual_seed(0)
    s = torch.rand(7, 9, generator=g)
    rows = torch.tensor([True] * 6 + [False])
    cols = torch.tensor([True, False] + [True] * 7)
    chosen = mutual_topk_mask(s, 2, True, rows, cols)
    brute = torch.zeros_like(chosen)
    valid = s.masked_fill(~(rows[:, None] & cols[None]), -1)
    for i in range(7):
        for j in range(9):
            if rows[i] and cols[j]:
                in_row = j in valid[i].topk(2).indices.tolist()
                in_col = i in valid[:, j].topk(2).indices.tolist()
                brute[i, j] = in_row and in_col
    assert torch.equal(chosen, brute)
    either = mutual_topk_mask(s, 2, False, rows, cols)
    assert (
        bool((either >= chosen).all())
        and not bool(either[6].any())
        and not bool(either[:, 1].any())
    )
    r, c, v = select_correspondences(s, 2, True, 3, 2.0, rows, cols)  # nothing passes: fallback
    assert v.numel() == 3 and torch.equal(v, s[r, c]) and bool((v[:-1] >= v[1:]).all())
    r, c, v = select_correspondences(s, 2, True, 1, 0.0, rows, cols)  # all pass: host order
    assert torch.equal(c, c.sort().values) and int(chosen.sum()) == v.numel()
    with pytest.raises(ValueError, match="num_correspondences"):
        select_correspondences(s, 2, True, None, 0.5)
    assert mutual_topk_mask(s, 2, True, torch.zeros(7, dtype=torch.bool)).sum() == 0


def test_node_correspondences_to_matrix_and_node_masks():
    gt = node_correspondence_matrix(
        torch.tensor([0, 2, 1]), torch.tensor([4, 0, 3]), 3, 5, torch.tensor([0.5, 0.1, 0.31]), 0.3
    )
    assert gt.nonzero().tolist() == [[0, 4], [1, 3]]
    assert node_correspondence_matrix(torch.tensor([0]), torch.tensor([1]), 1, 2).sum() == 1
    with pytest.raises(ValueError, match=r"gt_img_node_corr_indices.*\[0, 5\)"):
        node_correspondence_matrix(torch.tensor([0]), torch.tensor([5]), 3, 5)
    with pytest.raises(ValueError, match="lengths differ"):
        node_correspondence_matrix(torch.tensor([0, 1]), torch.tensor([0]), 3, 5)
    with pytest.raises(ValueError, match="integer"):
        node_correspondence_matrix(torch.tensor([0.0]), torch.tensor([0]), 3, 5)
    nodes = torch.tensor([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0]])
    points = torch.cat([torch.zeros(7, 3), torch.full((3, 3), 10.0), torch.tensor([[19.0, 0, 0]])])
    assert point_node_masks(points, nodes, 5).tolist() == [True, False, False]
    assert point_node_masks(points, nodes, 0).tolist() == [True, True, True]
