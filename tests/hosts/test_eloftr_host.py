"""The ELoFTR-style reference host: interfaces, supervision, matching, loss, a smoke training."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from diffreg_plugin.bench.data import images2d as D
from diffreg_plugin.hosts.eloftr import (
    CoarseMatching,
    ELoFTRHost,
    ELoFTRHostConfig,
    ELoFTRHostLoss,
    match_pair,
    pad_to_multiple,
    spvs_coarse,
    spvs_fine,
    train_host,
    training_step,
)

# Small enough for 2 shared CPU cores; the default resnet18 host is exercised once below.
TINY = dict(backbone="tiny", d_model=32, n_heads=2, n_layers=2, fine_dim=16, fine_heads=2,
            fine_layers=2, fine_window=5, train_pad_num_gt_min=8)  # fmt: skip


def texture(seed: int, size: int = 256) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    fine = F.avg_pool2d(torch.rand(1, 1, size, size, generator=g), 3, 1, 1)
    coarse = F.interpolate(torch.rand(1, 1, size // 16, size // 16, generator=g), size=(size, size),
                           mode="bicubic", align_corners=False)  # fmt: skip
    img = 0.5 * fine + 0.5 * coarse
    return ((img - img.min()) / (img.max() - img.min()))[0, 0]


def homography_batch(B: int = 2, size: int = 64, seed: int = 0, **cfg) -> dict:
    config = D.HomographyConfig(size=(size, size), base_side=2 * size, **cfg)
    seeds = [seed * 10 + b for b in range(B)]
    items = [
        D.make_homography_pair(texture(s), config, torch.Generator().manual_seed(s)) for s in seeds
    ]
    return D.collate_pairs(items)


def fixed_batch(H: torch.Tensor, B: int = 1, size: int = 64) -> dict:
    img = texture(0, size)[None, None].repeat(B, 1, 1, 1)
    return {"image0": img, "image1": img.clone(), "H_0to1": H.double().expand(B, 3, 3).clone()}


def translation(dx: float, dy: float) -> torch.Tensor:
    return torch.tensor([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]], dtype=torch.float64)


# ----- forward / backward -------------------------------------------------------------------------
def test_forward_backward_keys_shapes_and_gradients():
    torch.manual_seed(0)  # module initialisation only
    host = ELoFTRHost()  # the default: timm resnet18 truncated at stride 8
    loss_fn = ELoFTRHostLoss(host.config)
    data = homography_batch(B=2, size=64)
    image0 = data["image0"].clone()
    spvs_coarse(data, host.config)
    assert host(data) is None  # ELoFTR: everything goes into data
    loss_fn(data)
    assert torch.equal(data["image0"], image0)  # the caller's tensors are untouched
    assert data["bs"] == 2 and tuple(data["hw0_i"]) == (64, 64)
    assert tuple(data["hw0_c"]) == (8, 8) and tuple(data["hw1_c"]) == (8, 8)
    assert tuple(data["hw0_f"]) == (32, 32)
    assert data["conf_matrix"].shape == (2, 64, 64)
    conf = data["conf_matrix"].detach()
    assert float(conf.min()) >= 0 and float(conf.max()) <= 1
    M_all, M = data["b_ids"].shape[0], data["mconf"].shape[0]
    for key in ("b_ids", "i_ids", "j_ids"):
        assert data[key].shape == (M_all,) and data[key].dtype == torch.int64
    assert M_all > 0  # training: ground-truth pads feed the fine stage
    for key in ("mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f"):
        assert data[key].shape == (M, 2)
    assert data["m_bids"].shape == (M,) and data["expec_f"].shape == (M_all, 2)
    assert data["W"] == host.config.fine_window
    assert not any(k.startswith("feats_x") for k in data)  # consumed by the fine stage
    data["loss"].backward()
    no_grad = [n for n, p in host.named_parameters() if p.requires_grad and p.grad is None]
    assert no_grad == []
    assert host.coarse_matching.log_temperature.grad is not None
    assert math.isclose(host.coarse_matching.temperature, 0.5, rel_tol=1e-6)


def test_different_image_sizes_and_eval_without_gt():
    torch.manual_seed(0)
    host = ELoFTRHost(**TINY).eval()
    data = {"image0": torch.rand(1, 1, 64, 96), "image1": torch.rand(1, 1, 96, 64)}
    with torch.no_grad():
        host(data)
    assert data["conf_matrix"].shape == (1, 8 * 12, 12 * 8)
    assert data["mkpts0_f"].shape == data["mkpts1_f"].shape
    assert data["b_ids"].shape[0] == data["mconf"].shape[0]  # no pads outside training


def test_image_sides_must_be_multiples_of_32():
    host = ELoFTRHost(**TINY)
    with pytest.raises(ValueError, match=r"image0.*multiples of 32.*pad_to_multiple"):
        host({"image0": torch.rand(1, 1, 60, 64), "image1": torch.rand(1, 1, 64, 64)})
    with pytest.raises(ValueError, match="image1"):
        host({"image0": torch.rand(1, 1, 64, 64), "image1": torch.rand(1, 64, 64)})


def test_config_is_strict():
    with pytest.raises(ValueError, match="did you mean 'd_model'"):
        ELoFTRHost(d_modle=32)
    with pytest.raises(ValueError, match="fine_window"):
        ELoFTRHostConfig(fine_window=6)
    with pytest.raises(ValueError, match="resolution"):
        ELoFTRHostConfig(resolution=(8, 1))
    cfg = ELoFTRHostConfig(**TINY)
    assert ELoFTRHostConfig.from_json(cfg.to_json()) == cfg


# ----- supervision --------------------------------------------------------------------------------
def test_identity_homography_gives_identity_matching():
    data = fixed_batch(torch.eye(3), B=2)
    spvs_coarse(data)
    L = 64
    assert torch.equal(data["conf_matrix_gt"], torch.eye(L).expand(2, L, L))
    assert torch.equal(data["spv_i_ids"], data["spv_j_ids"])
    assert data["spv_b_ids"].shape == (2 * L,)


@pytest.mark.parametrize("dx,dy", [(8.0, 0.0), (0.0, 8.0), (-8.0, 8.0)])
def test_one_cell_shift_shifts_the_gt(dx, dy):
    data = fixed_batch(translation(dx, dy))
    spvs_coarse(data)
    gt = data["conf_matrix_gt"][0]
    w = h = 8
    sx, sy = int(dx // 8), int(dy // 8)
    for i in range(h * w):
        x, y = i % w, i // w
        xt, yt = x + sx, y + sy
        if 0 <= xt < w and 0 <= yt < h:
            assert gt[i].sum() == 1 and gt[i, yt * w + xt] == 1
        else:
            assert gt[i].sum() == 0
    assert torch.allclose(data["spv_w_pt0_i"][0, 9], torch.tensor([8.0 + dx, 8.0 + dy]))


def test_depth_pose_supervision_matches_the_equivalent_homography():
    """A fronto-parallel plane at depth Z translated by t_x = -8 Z / f moves every pixel by +8."""
    f, Z, size = 100.0, 2.0, 64
    K = torch.tensor([[f, 0.0, 31.5], [0.0, f, 31.5], [0.0, 0.0, 1.0]])
    T = torch.eye(4)
    T[0, 3] = 8.0 * Z / f  # X1 = X0 + t: the image moves by f t / Z = 8 px
    data = fixed_batch(translation(8.0, 0.0))
    spvs_coarse(data)
    ref = data["conf_matrix_gt"]
    depth = torch.full((1, size, size), Z)
    ddata = {"image0": data["image0"], "image1": data["image1"], "depth0": depth, "depth1": depth,
             "K0": K[None], "K1": K[None], "T_0to1": T[None]}  # fmt: skip
    spvs_coarse(ddata)
    got = ddata["conf_matrix_gt"]
    # ELoFTR's covisibility test is strict (0 < x < W - 1): keypoints on row 0 are never matched.
    rows = torch.arange(64) // 8 >= 1
    assert torch.equal(got[0, rows], ref[0, rows]) and got[0, ~rows].sum() == 0
    assert torch.allclose(ddata["spv_w_pt0_i"][0, 9], torch.tensor([16.0, 8.0]), atol=1e-3)
    with pytest.raises(ValueError, match="H_0to1"):
        spvs_coarse({"image0": data["image0"], "image1": data["image1"]})


def test_depth_supervision_on_the_real_stereo_pair():
    pytest.importorskip("skimage")
    pair = D.load_stereo_motorcycle()  # 160 x 224, a real Middlebury pair
    data = D.stereo_batch(pair)
    spvs_coarse(data)
    w = 224 // 8
    i, j = data["spv_i_ids"], data["spv_j_ids"]
    assert i.numel() > 300  # of 560 cells
    x0, y0 = (i % w) * 8, (i // w) * 8
    x1, y1 = (j % w) * 8, (j // w) * 8
    d = pair.disparity0[y0, x0]
    assert bool(torch.isfinite(d).all())
    assert bool(((x0 - d - x1).abs() <= 4.0 + 1e-3).all()) and torch.equal(y0, y1)
    warped = data["spv_w_pt0_i"][0, i]
    assert torch.allclose(warped[:, 0], x0 - d, atol=1e-2)
    assert torch.allclose(warped[:, 1], y0.float(), atol=1e-2)


def test_padding_masks_in_supervision_and_matching():
    torch.manual_seed(0)
    img, mask = pad_to_multiple(texture(1, 64)[None, None, :, :40])
    assert img.shape == (1, 1, 64, 64) and mask.shape == (1, 8, 8)
    assert bool(mask[:, :, :5].all()) and not bool(mask[:, :, 5:].any())
    data = {"image0": img, "image1": img.clone(), "mask0": mask, "mask1": mask.clone(),
            "H_0to1": torch.eye(3, dtype=torch.float64)[None]}  # fmt: skip
    spvs_coarse(data)
    valid = mask.reshape(1, -1)
    gt = data["conf_matrix_gt"]
    assert torch.equal(gt[0].diagonal().bool(), valid[0])
    host = ELoFTRHost(**TINY).eval()
    with torch.no_grad():
        host(data)
    conf = data["conf_matrix"]
    assert (
        float(conf[:, ~valid[0]].abs().sum()) == 0 and float(conf[:, :, ~valid[0]].abs().sum()) == 0
    )
    assert bool((data["mkpts0_c"][:, 0] < 40).all()) and bool((data["mkpts1_c"][:, 0] < 40).all())


def test_spvs_fine_window_units():
    cfg = ELoFTRHostConfig(**TINY)  # window 5, fine stride 2: one window unit = 4 px
    data = fixed_batch(translation(2.0, -1.0))
    spvs_coarse(data, cfg)
    data.update(b_ids=data["spv_b_ids"], i_ids=data["spv_i_ids"], j_ids=data["spv_j_ids"])
    spvs_fine(data, cfg)
    gt = data["expec_f_gt"]
    assert torch.allclose(gt, torch.tensor([0.5, -0.25]).expand_as(gt), atol=1e-5)
    assert bool(data["spv_fine_valid"].all())


# ----- coarse matching ----------------------------------------------------------------------------
def _match_data(h: int = 4, w: int = 4) -> dict:
    return {"hw0_i": (8 * h, 8 * w), "hw1_i": (8 * h, 8 * w), "hw0_c": (h, w), "hw1_c": (h, w)}


def test_get_coarse_match_mutual_and_threshold():
    cm = CoarseMatching(ELoFTRHostConfig(border_rm=0, thr=0.2)).eval()
    conf = torch.zeros(1, 16, 16)
    conf[0, 1, 2] = 0.9  # mutual, above threshold: kept
    conf[0, 5, 6] = 0.5  # row 5's best, but column 6 prefers row 7: not mutual
    conf[0, 7, 6] = 0.6  # mutual: kept
    conf[0, 9, 9] = 0.1  # mutual but under the threshold
    out = cm.get_coarse_match(conf, _match_data())
    assert out["i_ids"].tolist() == [1, 7] and out["j_ids"].tolist() == [2, 6]
    assert torch.allclose(out["mconf"], torch.tensor([0.9, 0.6]))
    # cell i sits at pixel 8 * (i % w, i // w)
    assert out["mkpts0_c"].tolist() == [[8.0, 0.0], [24.0, 8.0]]
    assert out["mkpts1_c"].tolist() == [[16.0, 0.0], [16.0, 8.0]]
    cm.thr = 0.7  # the adapter sets thr for a call
    assert cm.get_coarse_match(conf, _match_data())["i_ids"].tolist() == [1]


def test_get_coarse_match_border_removal():
    cm = CoarseMatching(ELoFTRHostConfig(border_rm=1)).eval()
    conf = torch.eye(16)[None] * 0.9
    out = cm.get_coarse_match(conf, _match_data())
    assert sorted(out["i_ids"].tolist()) == [5, 6, 9, 10]  # the inner 2 x 2 cells of 4 x 4
    data = _match_data()
    mask = torch.zeros(1, 4, 4, dtype=torch.bool)
    mask[:, :3, :3] = True  # a 3 x 3 valid region: only its centre survives border_rm=1
    data.update(mask0=mask, mask1=mask)
    assert cm.get_coarse_match(conf, data)["i_ids"].tolist() == [5]


def test_training_pads_fine_samples_with_gt():
    cfg = ELoFTRHostConfig(border_rm=0, train_coarse_percent=0.5, train_pad_num_gt_min=3)
    data = _match_data()
    data.update(spv_b_ids=torch.zeros(4, dtype=torch.long), spv_i_ids=torch.tensor([0, 1, 2, 3]),
                spv_j_ids=torch.tensor([0, 1, 2, 3]))  # fmt: skip
    conf = torch.eye(16)[None] * 0.9
    runs = []
    for _ in range(2):
        cm = CoarseMatching(cfg).train()
        out = cm.get_coarse_match(conf, data)
        runs.append(out)
        n_train = int(16 * 0.5)
        assert out["b_ids"].shape[0] == n_train
        assert out["mconf"].shape[0] == n_train - 3  # predictions first, then >= 3 GT pads
        assert set(out["i_ids"][n_train - 3 :].tolist()) <= {0, 1, 2, 3}
    assert torch.equal(runs[0]["i_ids"], runs[1]["i_ids"])  # the private generator is seeded
    before = torch.random.get_rng_state()
    CoarseMatching(cfg).train().get_coarse_match(conf, data)
    assert torch.equal(before, torch.random.get_rng_state())


# ----- loss and training --------------------------------------------------------------------------
def test_loss_writes_loss_and_scalars():
    torch.manual_seed(0)
    host = ELoFTRHost(**TINY)
    loss_fn = ELoFTRHostLoss(host.config)
    data = homography_batch(B=2)
    scalars = training_step(host, loss_fn, data)
    assert set(data["loss_scalars"]) == {"loss_c", "loss_f", "loss"}
    assert data["loss"].dim() == 0 and data["loss"].requires_grad
    assert all(
        v.device.type == "cpu" and not v.requires_grad for v in data["loss_scalars"].values()
    )
    total = (
        scalars["loss_c"] * host.config.coarse_weight + scalars["loss_f"] * host.config.fine_weight
    )
    assert math.isclose(scalars["loss"], total, rel_tol=1e-5)
    assert data["expec_f_gt"].shape == data["expec_f"].shape  # spvs_fine ran inside the loss
    with pytest.raises(ValueError, match="conf_matrix_gt"):
        loss_fn({"conf_matrix": data["conf_matrix"]})


def test_smoke_training_reduces_the_loss():
    torch.manual_seed(0)
    host = ELoFTRHost(**TINY)
    loss_fn = ELoFTRHostLoss(host.config)
    batches = [homography_batch(B=4, seed=s, max_rotation_deg=10) for s in range(4)]

    def batch(k: int) -> dict:
        src = batches[k % len(batches)]
        return {key: v for key, v in src.items() if key in ("image0", "image1", "H_0to1")}

    history = train_host(host, loss_fn, batch, steps=30, lr=3e-3, warmup=5)
    first = sum(h["loss"] for h in history[:4]) / 4
    last = sum(h["loss"] for h in history[-4:]) / 4
    assert last < 0.8 * first, (first, last)
    assert all(math.isfinite(h["loss"]) for h in history)


def test_match_pair_pads_and_restores_mode():
    torch.manual_seed(0)
    host = ELoFTRHost(**TINY).train()
    img = texture(3, 80)[None, :70, :90]
    out = match_pair(host, img, img, threshold=0.0)
    assert host.training and host.coarse_matching.thr == host.config.thr
    assert out["image0"].shape == (1, 1, 96, 96) and out["mask0"].shape == (1, 12, 12)
    assert bool((out["mkpts0_f"][:, 0] < 90).all()) and bool((out["mkpts0_f"][:, 1] < 70).all())


# ----- weights ------------------------------------------------------------------------------------
def test_local_weights_load_strictly_and_freeze(tmp_path):
    torch.manual_seed(0)
    src = ELoFTRHost(d_model=32, n_heads=2, n_layers=0, fine_dim=16, fine_heads=2, fine_layers=0)
    path = tmp_path / "body.pt"
    state = dict(src.backbone.body.state_dict())
    state["fc.weight"] = torch.zeros(3)  # extra keys (later stages, a classifier) are ignored
    torch.save(state, path)
    host = ELoFTRHost(src.config.replace(weights_path=str(path), freeze_backbone=True))
    for (k, a), b in zip(
        src.backbone.body.state_dict().items(), host.backbone.body.state_dict().values()
    ):
        assert torch.equal(a, b), k
    assert not any(p.requires_grad for p in host.backbone.body.parameters())
    assert all(p.requires_grad for p in host.backbone.proj.parameters())
    host.train()
    assert not host.backbone.body.training and host.loftr_coarse.training
    # An RGB stem is summed to one channel.
    rgb = dict(state)
    rgb["conv1.weight"] = torch.ones(64, 3, 7, 7)
    torch.save(rgb, path)
    host = ELoFTRHost(src.config.replace(weights_path=str(path)))
    assert torch.equal(host.backbone.body.conv1.weight, torch.full((64, 1, 7, 7), 3.0))
    del rgb["layer1.0.conv1.weight"]
    torch.save(rgb, path)
    with pytest.raises(ValueError, match="missing"):
        ELoFTRHost(src.config.replace(weights_path=str(path)))
    with pytest.raises(ValueError, match="weights_path"):
        ELoFTRHost(src.config.replace(weights_path=str(tmp_path / "nope.pt")))


# ----- the eloftr adapter attaches to this host ---------------------------------------------------
def test_eloftr_adapter_attaches():
    import diffreg_plugin as drp

    torch.manual_seed(0)
    host = ELoFTRHost(**TINY)
    loss_fn = ELoFTRHostLoss(host.config)
    head = drp.create_denoiser("generic", feat_dim=32, d_model=16, n_layers=2, n_heads=2)
    drp.wrap(host, "eloftr", head, loss_module=loss_fn, num_steps=2)
    data = homography_batch(B=2)
    training_step(host, loss_fn, data)
    assert "loss_diffreg" in data["loss_scalars"]
    data["loss"].backward()
    assert any(p.grad is not None for p in host.diffreg_head.parameters())
    host.eval()
    test = homography_batch(B=1, seed=5)
    with torch.no_grad():
        host(test)
    assert test["conf_matrix"].shape == (1, 64, 64) and "mkpts1_f" in test
    drp.unwrap(host)
    assert not hasattr(host, "diffreg_head")


# ----- the reference recipe on the real photos (minutes) ----------------------------------------
@pytest.mark.slow
def test_reference_host_learns_real_homographies():
    """The default host, 200 steps of batch 8 on the training photos, scored on held-out ones.

    Measured on this 2-core machine with this recipe: coarse precision 0.78 (<= 8 px), AUC@10
    0.525 from the refined matches against 0.22 from the coarse ones (at 400 steps: 0.84,
    AUC@3/5/10 = 0.33/0.47/0.64; SIFT + RANSAC on the same pairs 0.34/0.49/0.64).
    """
    pytest.importorskip("skimage")
    from diffreg_plugin.bench.baselines.classical2d import estimate_homography
    from diffreg_plugin.metrics import homography_auc, homography_corner_error

    torch.manual_seed(0)
    host = ELoFTRHost()
    loss_fn = ELoFTRHostLoss(host.config)
    train = D.HomographyPairs("train", 200 * 8, seed=0)
    test = D.HomographyPairs("test", 48, seed=1)
    train_host(host, loss_fn, lambda k: D.collate_pairs([train[k * 8 + i] for i in range(8)]), 200)
    prec, err_f, err_c = [], [], []
    for k in range(len(test)):
        item = test[k]
        out = match_pair(host, item["image0"], item["image1"])
        if out["mkpts0_c"].shape[0]:
            w = D.apply_homography(item["H_0to1"], out["mkpts0_c"].double())
            prec.append(float(((w - out["mkpts1_c"]).abs().amax(-1) <= 8).float().mean()))
        for key, errs in (("f", err_f), ("c", err_c)):
            H, _ = estimate_homography(out[f"mkpts0_{key}"], out[f"mkpts1_{key}"], 3.0)
            errs.append(homography_corner_error(H, item["H_0to1"], 160, 160))
    auc_f, auc_c = homography_auc(err_f), homography_auc(err_c)
    assert sum(prec) / len(prec) > 0.6
    assert auc_f[2] > 0.35 and auc_f[2] > auc_c[2] + 0.1
