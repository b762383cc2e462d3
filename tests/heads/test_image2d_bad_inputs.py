"""Reliability of the 2D path: awkward images, masks and conditions give clear errors or
documented results (no crash deep inside torch, no silent NaN).

Covered: the reference ELoFTR-style host (``forward`` on a data dict and ``match_pair``), the
``eloftr`` adapter (its tap on the stand-in of tests/support/eloftr_standin.py), the
``kornia_loftr``
adapter on the real ``kornia.feature.LoFTR(pretrained=None)`` (tiny images) and the ``image2d``
head on a ``MatchingCondition``.
"""

from __future__ import annotations

import copy

import eloftr_standin as S  # tests/support is on sys.path (pyproject: pythonpath)
import pytest
import torch
from diffreg_plugin.adapters.eloftr import ELoFTRAdapter
from torch import Tensor

import diffreg_plugin as drp
from diffreg_plugin.api import MatchingCondition
from diffreg_plugin.hosts.eloftr import ELoFTRHost, match_pair, pad_to_multiple

TINY = dict(backbone="tiny", d_model=32, n_heads=2, n_layers=2, fine_dim=16, fine_heads=2,
            fine_layers=1, fine_window=5, train_pad_num_gt_min=8)  # fmt: skip


def rand(*shape: int, seed: int = 0) -> Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed))


def texture(h: int, w: int, seed: int = 0) -> Tensor:
    """(1, 1, h, w) smooth random texture in [0, 1] (something a matcher can latch onto)."""
    base = rand(1, 1, max(h // 4, 1) + 2, max(w // 4, 1) + 2, seed=seed)
    img = torch.nn.functional.interpolate(base, size=(h, w), mode="bilinear", align_corners=False)
    return (img - img.min()) / (img.max() - img.min()).clamp_min(1e-6)


def assert_finite(data: dict) -> None:
    for key, value in data.items():
        if isinstance(value, Tensor) and value.is_floating_point():
            assert bool(torch.isfinite(value).all()), key


@pytest.fixture(scope="module")
def host() -> ELoFTRHost:
    torch.manual_seed(0)
    return ELoFTRHost(**TINY).eval()


def forward(host: ELoFTRHost, data: dict) -> dict:
    with torch.no_grad():
        host(data)
    return data


# ----- the reference host: forward(data) ---------------------------------------------------------
def test_forward_colour_images_get_a_grayscale_hint(host):
    with pytest.raises(ValueError, match=r"data\['image0'\].*grayscale.*3 channels.*0\.299"):
        forward(host, {"image0": rand(1, 3, 64, 64), "image1": rand(1, 1, 64, 64)})
    with pytest.raises(ValueError, match=r"data\['image1'\].*grayscale.*4 channels"):
        forward(host, {"image0": rand(1, 1, 64, 64), "image1": rand(1, 4, 64, 64)})


@pytest.mark.parametrize("hw", [(40, 64), (64, 72), (8, 8)])
def test_forward_sides_not_multiples_of_32(host, hw):
    with pytest.raises(ValueError, match=rf"image0.*multiples of 32.*{hw[0]} x {hw[1]}"):
        forward(host, {"image0": rand(1, 1, *hw), "image1": rand(1, 1, 64, 64)})


@pytest.mark.parametrize(
    "image0, match",
    [
        (torch.zeros(1, 1, 64, 64, dtype=torch.uint8), "floating point"),
        (torch.full((1, 1, 64, 64), float("nan")), "NaN or Inf"),
        (torch.zeros(0, 1, 64, 64), "at least one image"),
        (torch.zeros(1, 64, 64), r"expected shape \(\*, 1, \*, \*\)"),
    ],
)
def test_forward_rejects_bad_images_naming_the_key(host, image0, match):
    with pytest.raises(ValueError, match=rf"data\['image0'\]: .*{match}"):
        forward(host, {"image0": image0, "image1": rand(1, 1, 64, 64)})
    with pytest.raises(TypeError, match=r"data\['image1'\].*NoneType"):
        forward(host, {"image0": rand(1, 1, 64, 64)})


def test_forward_mismatched_batch_sizes(host):
    with pytest.raises(ValueError, match=r"data\['image1'\]: expected batch size 2"):
        forward(host, {"image0": rand(2, 1, 64, 64), "image1": rand(1, 1, 64, 64)})


def test_forward_casts_images_to_the_host_dtype(host):
    img0, img1 = texture(64, 64, seed=1), texture(64, 64, seed=2)
    ref = forward(host, {"image0": img0, "image1": img1})["conf_matrix"]
    for dtype in (torch.float64, torch.float16):
        d = {"image0": img0.to(dtype), "image1": img1.to(torch.float32)}
        conf = forward(host, d)["conf_matrix"]
        assert conf.dtype == torch.float32
        assert d["image0"].dtype == dtype  # the caller's tensors are not modified
        tol = 1e-5 if dtype == torch.float64 else 5e-2
        assert torch.allclose(conf, ref, atol=tol * float(ref.max())), dtype


def _masks(B: int, hw: tuple, **kw) -> dict:
    return {k: torch.ones(B, *hw, dtype=torch.bool, **kw) for k in ("mask0", "mask1")}


@pytest.mark.parametrize(
    "mask_hw, match",
    [((64, 64), "image resolution"), ((64,), r"\(B, H/8, W/8\) = \(1, 8, 8\)")],
)
def test_forward_masks_at_the_wrong_scale(host, mask_hw, match):
    data = {"image0": rand(1, 1, 64, 64), "image1": rand(1, 1, 64, 64), **_masks(1, mask_hw)}
    with pytest.raises(
        ValueError, match=rf"data\['mask0'\]: expected the coarse padding mask.*{match}"
    ):
        forward(host, data)


def test_forward_mask_batch_one_mask_and_non_tensor(host):
    imgs = {"image0": rand(2, 1, 64, 64), "image1": rand(2, 1, 64, 64)}
    with pytest.raises(ValueError, match=r"data\['mask0'\].*\(2, 8, 8\).*got \(1, 8, 8\)"):
        forward(host, {**imgs, **_masks(1, (8, 8))})
    with pytest.raises(ValueError, match="both padding masks or neither"):
        forward(host, {**imgs, "mask0": torch.ones(2, 8, 8, dtype=torch.bool)})
    with pytest.raises(TypeError, match=r"data\['mask0'\].*ndarray"):
        forward(host, {**imgs, "mask0": torch.ones(2, 8, 8).numpy(), "mask1": None})


def test_forward_fully_masked_item_and_float_masks(host):
    img0, img1 = texture(64, 64, seed=3), texture(64, 64, seed=3)
    masks = _masks(2, (8, 8))
    masks["mask0"][1] = False  # item 1: nothing valid in image 0
    data = forward(
        host, {"image0": img0.repeat(2, 1, 1, 1), "image1": img1.repeat(2, 1, 1, 1), **masks}
    )
    assert_finite(data)
    assert float(data["conf_matrix"][1].abs().max()) == 0.0  # exactly 0 at invalid entries
    assert not bool((data["m_bids"] == 1).any())
    # 0/1 float masks read as bool masks
    floats = {k: v.float() for k, v in masks.items()}
    same = forward(
        host, {"image0": img0.repeat(2, 1, 1, 1), "image1": img1.repeat(2, 1, 1, 1), **floats}
    )
    assert torch.equal(same["conf_matrix"], data["conf_matrix"])


def test_forward_constant_images_give_no_matches_and_no_nan(host):
    for value in (0.0, 0.5):
        data = forward(host, {"image0": torch.full((1, 1, 64, 64), value),
                              "image1": torch.full((1, 1, 64, 64), value)})  # fmt: skip
        assert_finite(data)
        assert data["mconf"].shape == (0,) and data["mkpts1_f"].shape == (0, 2)


# ----- the reference host: match_pair -------------------------------------------------------------
@pytest.mark.parametrize("hw", [(1, 1), (5, 5), (8, 8), (16, 16), (20, 20), (37, 53)])
def test_match_pair_tiny_and_odd_sizes(host, hw):
    out = match_pair(host, texture(*hw, seed=4)[0], texture(*hw, seed=4)[0], threshold=0.0)
    assert_finite(out)
    H, W = hw
    assert out["image0"].shape[-2:] == (-(-H // 32) * 32, -(-W // 32) * 32)
    pts = out["mkpts0_f"]
    assert bool((pts[:, 0] < W).all()) and bool((pts[:, 1] < H).all())  # never in the padding
    if min(-(-H // 8), -(-W // 8)) < 3:  # no cell inside border_rm=1: no match at all
        assert out["mconf"].shape == (0,) and pts.shape == (0, 2)


def test_match_pair_accepts_2d_and_3d_images_and_casts(host):
    img = texture(40, 48, seed=5)
    ref = match_pair(host, img[0], img[0])["conf_matrix"]
    assert torch.equal(match_pair(host, img[0, 0], img[0, 0])["conf_matrix"], ref)
    assert torch.equal(match_pair(host, img, img)["conf_matrix"], ref)
    got = match_pair(host, img[0].double(), img[0])["conf_matrix"]
    assert torch.allclose(got, ref, atol=1e-5 * float(ref.max()))


@pytest.mark.parametrize(
    "image0, kwargs, match",
    [
        (rand(3, 40, 40), {}, r"image0: expected a grayscale image.*3 channels"),
        (rand(2, 1, 40, 40), {}, r"image0: expected shape \(1, 1, \*, \*\)"),
        (torch.zeros(1, 0, 40), {}, "image0: expected an image of at least 1 x 1"),
        (torch.full((1, 40, 40), float("inf")), {}, "image0: contains NaN or Inf"),
        (rand(1, 40, 40), {"threshold": float("nan")}, "threshold: expected a finite number"),
        (rand(1, 40, 40), {"threshold": "0.2"}, "threshold: expected a finite number"),
    ],
)
def test_match_pair_bad_inputs(host, image0, kwargs, match):
    with pytest.raises(ValueError, match=match):
        match_pair(host, image0, rand(1, 40, 40), **kwargs)
    assert host.coarse_matching.thr == host.config.thr  # nothing left changed


def test_match_pair_constant_image(host):
    out = match_pair(host, torch.full((1, 50, 70), 0.3), texture(50, 70)[0])
    assert_finite(out)
    assert out["mconf"].shape == (0,)


def test_pad_to_multiple_masks_every_real_pixel():
    img = rand(1, 1, 17, 33)
    padded, mask = pad_to_multiple(img)
    assert padded.shape == (1, 1, 32, 64) and mask.shape == (1, 4, 8)
    assert int(mask.sum()) == 3 * 5 and torch.equal(padded[..., :17, :33], img)


# ----- the eloftr adapter's tap -------------------------------------------------------------------
C = S.DEFAULT_CONFIG["coarse_dim"]


@pytest.fixture(scope="module")
def standin() -> S.LoFTR:
    torch.manual_seed(0)
    return S.LoFTR(S.make_config()).eval()


def tap(standin, *, f0=None, f1=None, data=None, conf=None, **masks):
    """Call the eloftr adapter's extract on a coarse_matching call (4 x 4 grids, B = 1)."""
    f0 = torch.randn(1, 16, C) if f0 is None else f0
    f1 = torch.randn(1, 16, C) if f1 is None else f1
    d = {"hw0_i": (32, 32), "hw1_i": (32, 32), "hw0_c": (4, 4), "hw1_c": (4, 4), **(data or {})}
    d.setdefault("conf_matrix", torch.full((f0.shape[0], f0.shape[1], f1.shape[1]), 0.01)
                 if conf is None else conf)  # fmt: skip
    kwargs = {"mask_c0": masks.get("m0"), "mask_c1": masks.get("m1")}
    return ELoFTRAdapter().extract(standin.coarse_matching, (f0, f1, d), kwargs, None)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"data": {"hw0_c": (4, 5)}}, r"data\['hw0_c'\]: grid \(4, 5\) has 20 cells"),
        ({"m0": torch.ones(1, 1024, dtype=torch.bool)}, r"mask_c0: expected shape \(B, L\)"),
        ({"m0": torch.ones(1, 32, 32, dtype=torch.bool)}, r"mask_c0: .*got \(1, 32, 32\)"),
        ({"m1": torch.ones(2, 16, dtype=torch.bool)}, r"mask_c1: .*\(1, 16\), got \(2, 16\)"),
        ({"f1": torch.randn(2, 16, C)}, r"feat_c1: expected \(B, L1, C\) with B=1"),
        ({"f1": torch.randn(1, 16, C + 1)}, rf"feat_c1: .*C={C}"),
        ({"f0": torch.randn(1, C, 4, 4)}, r"feat_c0: expected coarse features \(B, L, C\)"),
        ({"f0": torch.full((1, 16, C), float("nan"))}, r"feat_c0: .*NaN.*data\['image0'\]"),
        ({"conf": torch.full((1, 16, 16), float("nan"))}, r"data\['conf_matrix'\]: .*NaN"),
        ({"data": {"conf_matrix_gt": torch.zeros(1, 16, 15)}}, r"data\['conf_matrix_gt'\]"),
        ({"data": {"scale0": torch.ones(1, 3)}}, r"data\['scale0'/'scale1'\]"),
    ],
)
def test_eloftr_tap_rejects_bad_inputs(standin, kwargs, match):
    with pytest.raises(ValueError, match=match):
        tap(standin, **kwargs)


def test_eloftr_tap_accepts_coarse_grid_masks_and_float_masks(standin):
    flat = torch.ones(1, 16, dtype=torch.bool)
    flat[0, :4] = False
    ref = tap(standin, m0=flat).cond
    for mask in (flat.reshape(1, 4, 4), flat.float()):
        cond = tap(standin, m0=mask).cond
        assert cond.mask0.dtype == torch.bool and torch.equal(cond.mask0, ref.mask0)
    empty = tap(standin, f0=torch.randn(1, 0, C), data={"hw0_c": (0, 4)}).cond
    assert empty.shape == (1, 0, 16)


@pytest.fixture(scope="module")
def wrapped_standin(standin):
    host = copy.deepcopy(standin)
    torch.manual_seed(0)
    head = drp.create_denoiser("image2d", feat_dim=C, d_model=16, n_heads=2, n_layers=2)
    drp.wrap(host, "eloftr", head, num_steps=2)
    return host.eval()


@pytest.mark.parametrize(
    "hw0, hw1",
    [((72, 88), (72, 88)), ((64, 96), (96, 64)), ((16, 16), (16, 16)), ((24, 40), (40, 24))],
)
def test_eloftr_image2d_head_on_odd_and_tiny_grids(wrapped_standin, hw0, hw1):
    data = {"image0": texture(*hw0, seed=6), "image1": texture(*hw1, seed=7)}
    forward(wrapped_standin, data)
    assert_finite(data)
    L0 = (hw0[0] // 8) * (hw0[1] // 8)
    L1 = (hw1[0] // 8) * (hw1[1] // 8)
    assert data["conf_matrix"].shape == (1, L0, L1)
    sample = drp.get_state(wrapped_standin).last_sample.matrix
    assert torch.equal(data["conf_matrix"], sample)  # the head's matrix was written back
    assert float(sample.min()) >= 0 and float(sample.max()) <= 1


def test_eloftr_image2d_head_constant_and_fully_padded(wrapped_standin):
    const = {"image0": torch.full((1, 1, 64, 64), 0.5), "image1": torch.full((1, 1, 64, 64), 0.5)}
    assert_finite(forward(wrapped_standin, const))
    data = S.make_pair(2, 64, pad=True)
    data["mask0"][1] = False
    forward(wrapped_standin, data)
    assert_finite(data)
    assert float(data["conf_matrix"][1].abs().max()) == 0.0
    assert not bool((data["m_bids"] == 1).any())


# ----- the kornia_loftr adapter (real kornia LoFTR, random weights, tiny images) ------------------
@pytest.fixture(scope="module")
def kornia_matcher():
    kornia_feature = pytest.importorskip("kornia.feature")
    default_cfg = pytest.importorskip("kornia.feature.loftr.loftr").default_cfg
    config = copy.deepcopy(default_cfg)
    config["match_coarse"]["border_rm"] = 0
    torch.manual_seed(0)
    matcher = kornia_feature.LoFTR(pretrained=None, config=config)
    head = drp.create_denoiser("image2d", feat_dim=256, d_model=16, n_heads=2, n_layers=2)
    drp.wrap(matcher, "kornia_loftr", head, num_steps=2)
    return matcher.eval()


def kornia_eval(matcher, data: dict) -> dict:
    matcher.eval()
    with torch.no_grad():
        return matcher(data)


@pytest.mark.parametrize("hw", [(36, 44), (16, 16), (8, 8), (5, 5)])
def test_kornia_sizes_not_multiples_of_8_and_tiny(kornia_matcher, hw):
    out = kornia_eval(kornia_matcher, {"image0": texture(*hw), "image1": texture(*hw)})
    assert_finite(out)
    cells = -(-hw[0] // 8) * -(-hw[1] // 8)  # kornia rounds the coarse grid up
    assert drp.get_state(kornia_matcher).last_sample.matrix.shape == (1, cells, cells)
    assert out["keypoints0"].shape == out["keypoints1"].shape
    assert out["keypoints0"].shape[0] == out["confidence"].shape[0]


def test_kornia_constant_images(kornia_matcher):
    const = torch.full((1, 1, 32, 32), 0.5)
    out = kornia_eval(kornia_matcher, {"image0": const, "image1": const.clone()})
    assert_finite(out)
    assert bool(torch.isfinite(drp.get_state(kornia_matcher).last_sample.matrix).all())


def test_kornia_nan_image_names_the_image(kornia_matcher):
    data = {"image0": torch.full((1, 1, 32, 32), float("nan")), "image1": texture(32, 32)}
    with pytest.raises(ValueError, match=r"feat_c0: .*NaN.*data\['image0'\]"):
        kornia_eval(kornia_matcher, data)


def test_kornia_ground_truth_on_rounded_grids(kornia_matcher):
    from diffreg_plugin.adapters.kornia_loftr import set_train_mode

    img = texture(36, 44)
    gt = torch.zeros(1, 30, 30)  # ceil(36 / 8) * ceil(44 / 8) = 5 * 6 cells
    gt[0, torch.arange(30), torch.arange(30)] = 1.0
    set_train_mode(kornia_matcher)
    try:
        kornia_matcher({"image0": img, "image1": img.clone(), "conf_matrix_gt": gt})
        loss = drp.pop_diffusion_loss(kornia_matcher)
        assert loss is not None and bool(torch.isfinite(loss))
        bad = {"image0": img, "image1": img.clone(), "conf_matrix_gt": gt[:, :, :29]}
        with pytest.raises(ValueError, match=r"data\['conf_matrix_gt'\]: .*\(1, 30, 30\)"):
            kornia_matcher(bad)
    finally:
        drp.pop_diffusion_loss(kornia_matcher)
        kornia_matcher.eval()


# ----- the image2d head on a MatchingCondition ---------------------------------------------------
@pytest.fixture(scope="module")
def head():
    torch.manual_seed(0)
    return drp.create_denoiser("image2d", feat_dim=16, d_model=32, n_heads=2, n_layers=2).eval()


def grid_cond(hw0, hw1, B: int = 1, C: int = 16, feats=None, **kwargs) -> MatchingCondition:
    g = torch.Generator().manual_seed(0)
    M, N = hw0[0] * hw0[1], hw1[0] * hw1[1]
    f0, f1 = feats if feats is not None else (torch.randn(B, M, C, generator=g),
                                              torch.randn(B, N, C, generator=g))  # fmt: skip
    return MatchingCondition(f0, f1, extras={"hw0_c": hw0, "hw1_c": hw1}, **kwargs)


def sample(head, cond, **kwargs) -> Tensor:
    with torch.no_grad():
        out = head.sample(cond, num_steps=2, generator=torch.Generator().manual_seed(0), **kwargs)
    return out.matrix


@pytest.mark.parametrize(
    "hw0, hw1",
    [((3, 5), (5, 3)), ((1, 1), (1, 1)), ((1, 1), (4, 4)), ((2, 2), (6, 10)), ((0, 4), (4, 4))],
)
def test_image2d_any_grid_size(head, hw0, hw1):
    """Grids smaller than one aggregation window (agg_size 4) or than one cell per side."""
    m = sample(head, grid_cond(hw0, hw1))
    assert m.shape == (1, hw0[0] * hw0[1], hw1[0] * hw1[1])
    assert bool(torch.isfinite(m).all())
    if m.numel():
        assert float(m.min()) >= 0 and float(m.sum(-1).max()) <= 1 + 1e-5  # dual softmax


def test_image2d_constant_features_and_masks(head):
    for value in (0.0, 1.0):
        feats = (torch.full((1, 16, 16), value), torch.full((1, 16, 16), value))
        assert bool(torch.isfinite(sample(head, grid_cond((4, 4), (4, 4), feats=feats))).all())
    mask0 = torch.ones(1, 16, dtype=torch.bool)
    mask0[0, 8:] = False
    m = sample(head, grid_cond((4, 4), (4, 4), mask0=mask0))
    assert bool(torch.isfinite(m).all()) and float(m[0, 8:].abs().max()) == 0.0
    none = sample(head, grid_cond((4, 4), (4, 4), mask0=torch.zeros(1, 16, dtype=torch.bool)))
    assert float(none.abs().max()) == 0.0
    gt = torch.zeros(1, 16, 16)
    loss = head.training_loss(grid_cond((1, 4), (4, 1), feats=None), gt[:, :4, :4]).loss
    assert bool(torch.isfinite(loss))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: MatchingCondition(torch.randn(1, 16, 16), torch.randn(1, 16, 16)),
         r"cond.extras\['hw0_c'\]"),
        (lambda: grid_cond((4, 5), (4, 4), feats=(torch.randn(1, 16, 16), torch.randn(1, 16, 16))),
         r"extras\['hw0_c'\] = \(4, 5\) gives 20 cells"),
        (lambda: grid_cond((2.5, 6.4), (4, 4), feats=(torch.randn(1, 16, 16),
                                                       torch.randn(1, 16, 16))),
         r"extras\['hw0_c'\]: expected the coarse grid size"),
        (lambda: grid_cond((4, 4), (4, 4), C=8), "feats0: expected 16 channels"),
        (lambda: grid_cond((4, 4), (4, 4), mask0=torch.ones(1, 4, 4, dtype=torch.bool)),
         r"mask0: expected shape \(1, 16\)"),
        (lambda: grid_cond((4, 4), (4, 4), mask0=torch.ones(1, 16)), "mask0: expected dtype"),
        (lambda: MatchingCondition(torch.randn(2, 16, 16), torch.randn(1, 16, 16),
                                   extras={"hw0_c": (4, 4), "hw1_c": (4, 4)}),
         "feats1: expected shape"),
        (lambda: grid_cond((4, 4), (4, 4), feats=(torch.full((1, 16, 16), float("nan")),
                                                  torch.randn(1, 16, 16))),
         "feats0: contains NaN"),
    ],
)  # fmt: skip
def test_image2d_bad_conditions(head, make, match):
    with pytest.raises(ValueError, match=match):
        sample(head, make())


def test_image2d_float64_features_with_a_float32_head(head):
    feats = (
        torch.randn(1, 16, 16, dtype=torch.float64),
        torch.randn(1, 16, 16, dtype=torch.float64),
    )
    cond = grid_cond((4, 4), (4, 4), feats=feats)
    with pytest.raises(ValueError, match=r"feats0/feats1: dtype torch.float64 differs"):
        sample(head, cond)
    m = sample(copy.deepcopy(head).double(), cond)  # the remedy the message names
    assert m.dtype == torch.float64 and bool(torch.isfinite(m).all())


def test_host_condition_renames_only_the_mapped_fields():
    from diffreg_plugin.adapter import host_condition

    names = {"feats0": ("feat_c0", "a hint")}
    nan = torch.full((1, 4, 8), float("nan"))
    with pytest.raises(ValueError, match=r"^feat_c0: contains NaN or Inf values \(a hint\)$"):
        host_condition(names, nan, torch.zeros(1, 4, 8))
    with pytest.raises(ValueError, match=r"^feats1: contains NaN"):  # not mapped: unchanged
        host_condition(names, torch.zeros(1, 4, 8), nan)
    cond = host_condition(names, torch.zeros(1, 4, 8), torch.zeros(1, 5, 8))
    assert cond.shape == (1, 4, 5)
