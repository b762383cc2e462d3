"""The ``kornia_loftr`` adapter against the real ``kornia.feature.LoFTR`` (random weights)."""

from __future__ import annotations

import copy

import pytest
import torch
from diffreg_plugin.adapters import HostCheckError
from diffreg_plugin.adapters.kornia_loftr import (
    KorniaLoFTRAdapter,
    set_train_mode,
    supervise_coarse,
)
from torch import Tensor, nn

import diffreg_plugin as drp

kornia_feature = pytest.importorskip("kornia.feature")
LoFTR = kornia_feature.LoFTR
default_cfg = pytest.importorskip("kornia.feature.loftr.loftr").default_cfg

SIZE = 64  # an 8 x 8 coarse grid
L = (SIZE // 8) ** 2
MATCH_KEYS = ("b_ids", "mkpts0_c", "mkpts1_c", "mconf")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # the 2 shared cores: one intra-op thread is several times faster than two under load
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def base_matcher() -> nn.Module:
    config = copy.deepcopy(default_cfg)
    config["match_coarse"]["border_rm"] = 0  # small images: keep the edge cells
    torch.manual_seed(0)
    return LoFTR(pretrained=None, config=config)  # random weights, training mode, no download


@pytest.fixture()
def matcher(base_matcher) -> nn.Module:
    return copy.deepcopy(base_matcher)


def make_head(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return drp.create_denoiser("generic", feat_dim=256, d_model=16, n_layers=2, n_heads=2)


def images(batch: int = 1, seed: int = 0) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(batch, 1, SIZE // 4, SIZE // 4, generator=g)
    img = torch.nn.functional.interpolate(base, size=(SIZE, SIZE), mode="bilinear")
    return img, img.clone()  # the same view twice: the host finds matches even untrained


def posed_batch(batch: int = 1, masks: bool = False) -> dict:
    """image0/1 with depth, intrinsics and an identity pose: what spvs_coarse reads."""
    img0, img1 = images(batch)
    K = torch.tensor([[60.0, 0.0, SIZE / 2], [0.0, 60.0, SIZE / 2], [0.0, 0.0, 1.0]])
    depth = torch.full((batch, SIZE, SIZE), 2.0)
    data = {
        "image0": img0, "image1": img1, "depth0": depth, "depth1": depth.clone(),
        "K0": K.expand(batch, 3, 3), "K1": K.expand(batch, 3, 3),
        "T_0to1": torch.eye(4).expand(batch, 4, 4),
    }  # fmt: skip
    if masks:
        mask = torch.ones(batch, SIZE, SIZE, dtype=torch.bool)
        mask[-1, :, -8:] = False  # the last item's right coarse column is padding
        data.update(mask0=mask, mask1=mask.clone())
    return data


def probe(data_keys: dict) -> dict:
    """The part of kornia's private dict that get_coarse_match reads."""
    hw = torch.Size((SIZE // 8, SIZE // 8))
    return {"hw0_c": hw, "hw1_c": hw, "stride_c": 8, **data_keys}


def coarse_matches(matcher: nn.Module, matrix: Tensor, thr: float) -> dict:
    module = matcher.coarse_matching
    saved, module.thr = module.thr, thr
    try:
        return module.get_coarse_match(matrix, probe({}))
    finally:
        module.thr = saved


def run_eval(matcher: nn.Module, data: dict) -> dict:
    matcher.eval()
    with torch.no_grad():
        return matcher(data)


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


# ----- wrapping --------------------------------------------------------------------------------
def test_wrap_in_one_call(matcher):
    children = [name for name, _ in matcher.named_children()]
    assert children == [
        "backbone", "pos_encoding", "loftr_coarse", "coarse_matching", "fine_preprocess",
        "loftr_fine", "fine_matching",
    ]  # fmt: skip
    assert matcher.training  # pretrained=None starts in training mode
    head = make_head()
    assert drp.wrap(matcher, "kornia_loftr", head) is matcher
    state = drp.get_state(matcher)
    assert isinstance(state.adapter, KorniaLoFTRAdapter) and matcher.diffreg_head is head
    assert drp.ADAPTERS.get("kornia_loftr") is KorniaLoFTRAdapter
    assert set(state.adapter.taps) == {"loftr_coarse", "coarse_matching", ""}


def test_set_train_mode(matcher):
    set_train_mode(matcher)
    assert matcher.training and matcher.backbone.training and matcher.loftr_coarse.training
    assert not matcher.coarse_matching.training and not matcher.fine_matching.training
    set_train_mode(matcher, False)
    assert not any(m.training for m in matcher.modules())
    with pytest.raises(ValueError, match="coarse_matching"):
        set_train_mode(nn.Linear(2, 2))


# ----- training --------------------------------------------------------------------------------
def test_training_step_reaches_head_and_backbone(matcher):
    drp.wrap(matcher, "kornia_loftr", make_head(), loss_weight=0.5)
    set_train_mode(matcher)
    data = posed_batch(batch=2, masks=True)
    before = dict(data)
    out = matcher(data)
    assert data.keys() == before.keys() and all(data[k] is before[k] for k in data)
    pending = drp.get_state(matcher).pending_loss
    host_loss = out["confidence"].sum() * 0.0 + 1.0  # stands in for the user's own loss
    loss = drp.add_diffusion_loss(matcher, host_loss)  # the one-line recipe
    assert torch.isfinite(pending) and float(pending.detach()) > 0
    torch.testing.assert_close(loss, host_loss + 0.5 * pending)
    assert drp.pop_diffusion_loss(matcher) is None  # taken once
    loss.backward()
    missing = [n for n, p in matcher.diffreg_head.named_parameters() if p.grad is None]
    assert missing == []
    backbone = [p.grad for p in matcher.backbone.parameters() if p.grad is not None]
    assert backbone and any(bool(g.abs().sum() > 0) for g in backbone)
    coarse = [p.grad for p in matcher.loftr_coarse.parameters() if p.grad is not None]
    assert coarse and any(bool(g.abs().sum() > 0) for g in coarse)


def test_ground_truth_from_kornias_spvs_coarse():
    data = posed_batch()
    gt = supervise_coarse(data)
    assert gt.shape == (1, L, L) and "conf_matrix_gt" not in data  # computed on a copy
    expected = torch.eye(L)
    expected[0, 0] = 0  # spvs_coarse ignores the top-left cell
    assert torch.equal(gt[0], expected)  # identity pose, constant depth
    assert supervise_coarse({"image0": data["image0"]}) is None  # not enough data: no loss
    masked = supervise_coarse(posed_batch(masks=True))
    assert float(masked[0].sum()) < L - 1  # padded cells have no ground truth


def test_user_ground_truth_key_and_callable(matcher):
    calls = []

    def gt_fn(data, hw0_c, hw1_c):
        calls.append((tuple(hw0_c), tuple(hw1_c)))
        return data.get("my_gt")

    drp.wrap(matcher, "kornia_loftr", make_head(), gt_fn=gt_fn)
    set_train_mode(matcher)
    img0, img1 = images()
    matcher({"image0": img0, "image1": img1, "my_gt": torch.eye(L)[None]})
    assert calls == [((8, 8), (8, 8))]
    assert torch.isfinite(drp.pop_diffusion_loss(matcher))
    matcher({"image0": img0, "image1": img1})  # gt_fn returns None: no loss
    assert drp.pop_diffusion_loss(matcher) is None
    drp.get_state(matcher).adapter.gt_fn = None
    matcher({"image0": img0, "image1": img1, "conf_matrix_gt": torch.eye(L)[None]})
    assert torch.isfinite(drp.pop_diffusion_loss(matcher))
    with pytest.raises(ValueError, match=r"conf_matrix_gt'\]: expected"):
        matcher({"image0": img0, "image1": img1, "conf_matrix_gt": torch.eye(L)[None, :3]})


def test_training_loss_without_the_coarse_hook(base_matcher):
    """eval_mode="off" switches the coarse_matching hook off; the loss must not change."""
    losses = []
    for eval_mode in ("replace", "off"):
        m = copy.deepcopy(base_matcher)
        drp.wrap(m, "kornia_loftr", make_head(), eval_mode=eval_mode, seed=4)
        set_train_mode(m)
        m(posed_batch())
        losses.append(drp.pop_diffusion_loss(m).detach())
    torch.testing.assert_close(losses[0], losses[1])


# ----- evaluation ------------------------------------------------------------------------------
def test_eval_replace_refines_the_matches(base_matcher):
    plain = copy.deepcopy(base_matcher)
    matcher = copy.deepcopy(base_matcher)
    drp.wrap(matcher, "kornia_loftr", make_head(), num_steps=2, threshold=0.0)
    img0, img1 = images()
    ref = run_eval(plain, {"image0": img0, "image1": img1})
    out = run_eval(matcher, {"image0": img0, "image1": img1})
    sample = drp.get_state(matcher).last_sample.matrix
    expected = coarse_matches(matcher, sample, 0.0)
    assert matcher.coarse_matching.thr == 0.2  # restored after the write-back
    assert out["keypoints0"].shape[0] > 0
    assert torch.equal(out["keypoints0"], expected["mkpts0_c"])  # kornia keeps mkpts0 coarse
    assert torch.equal(out["batch_indexes"], expected["b_ids"])
    assert torch.equal(out["confidence"], expected["mconf"])
    # keypoints1 = the refined coarse match plus kornia's fine offset (at most 4 px)
    assert float((out["keypoints1"] - expected["mkpts1_c"]).abs().max()) <= 4.0
    assert out["keypoints0"].shape != ref["keypoints0"].shape or not torch.equal(
        out["keypoints0"], ref["keypoints0"]
    )


def test_eval_replace_default_threshold_is_kornias(matcher):
    drp.wrap(matcher, "kornia_loftr", make_head(), num_steps=1)
    img0, img1 = images()
    out = run_eval(matcher, {"image0": img0, "image1": img1})
    expected = coarse_matches(matcher, drp.get_state(matcher).last_sample.matrix, 0.2)
    assert torch.equal(out["keypoints0"], expected["mkpts0_c"])
    assert torch.equal(out["confidence"], expected["mconf"])


def test_eval_shadow_keeps_output_and_exposes_refined_matches(base_matcher):
    plain = copy.deepcopy(base_matcher)
    matcher = copy.deepcopy(base_matcher)
    drp.wrap(matcher, "kornia_loftr", make_head(), eval_mode="shadow", threshold=0.0)
    img0, img1 = images()
    ref = run_eval(plain, {"image0": img0, "image1": img1})
    out = run_eval(matcher, {"image0": img0, "image1": img1})
    assert_same(out, ref)
    adapter = drp.get_state(matcher).adapter
    sample = drp.get_state(matcher).last_sample.matrix
    expected = coarse_matches(matcher, sample, 0.0)
    assert torch.equal(adapter.last_shadow["conf_matrix"], sample)
    for key in MATCH_KEYS:
        assert torch.equal(adapter.last_shadow[key], expected[key]), key


def test_condition_positions_match_kornias_keypoints(matcher):
    matcher.eval()
    matcher.coarse_matching.thr = 0.0  # untrained weights: every mutual nearest pair
    img0, img1 = images()
    seen = {}

    def hook(module, args, kwargs, output):
        seen.update(module=module, args=args, kwargs=kwargs)

    handle = matcher.coarse_matching.register_forward_hook(hook, with_kwargs=True)
    with torch.no_grad():
        out = matcher({"image0": img0, "image1": img1})
    handle.remove()
    adapter = KorniaLoFTRAdapter()
    adapter.active("loftr_coarse", False)  # what the hook protocol does first in a forward
    tap = adapter.extract(seen["module"], seen["args"], seen["kwargs"], None)
    cond = tap.cond
    assert cond.extras["hw0_c"] == (8, 8) and cond.extras["stride"] == 8.0
    assert float(cond.prior.min()) >= 0.0 and float(cond.prior.max()) <= 1.0
    pixels = cond.pos0 * cond.extras["pixel_scale0"][:, None, None]
    data = seen["args"][2]
    assert data["i_ids"].numel() > 0
    torch.testing.assert_close(pixels[data["b_ids"], data["i_ids"]], out["keypoints0"])


# ----- the host is restored ----------------------------------------------------------------------
def test_unwrap_restores_outputs_bitwise(base_matcher):
    plain = copy.deepcopy(base_matcher)
    matcher = copy.deepcopy(base_matcher)
    keys = list(matcher.state_dict())
    drp.wrap(matcher, "kornia_loftr", make_head(), threshold=0.0)
    img0, img1 = images()
    run_eval(matcher, {"image0": img0, "image1": img1})
    drp.unwrap(matcher)
    assert list(matcher.state_dict()) == keys
    assert_same(run_eval(matcher, {"image0": img0, "image1": img1}),
                run_eval(plain, {"image0": img0, "image1": img1}))  # fmt: skip


def test_pre_wrap_checkpoint_loads_strictly(matcher):
    checkpoint = copy.deepcopy(matcher.state_dict())
    drp.wrap(matcher, "kornia_loftr", make_head())
    result = matcher.load_state_dict(checkpoint, strict=True)
    assert result.missing_keys == [] and result.unexpected_keys == []


def test_check_host_names_the_problem():
    class NotLoFTR(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.loftr_coarse = nn.Identity()

        def forward(self, data):
            return data

    with pytest.raises(HostCheckError, match=r"loftr_coarse"):
        drp.wrap(NotLoFTR(), "kornia_loftr", make_head())
    with pytest.raises(TypeError, match="gt_fn"):
        KorniaLoFTRAdapter(gt_fn="conf_matrix_gt")
