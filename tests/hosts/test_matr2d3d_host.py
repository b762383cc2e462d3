"""The 2D3D-MATR-style reference host: data, ground truth, forward/backward, training, wrap."""

from __future__ import annotations

import copy

import diffreg_plugin.adapters.matr2d3d  # noqa: F401  (registers "matr2d3d")
import pytest
import torch
from diffreg_plugin.adapters.matr2d3d_geometry import patch_pixel_indices, select_correspondences
from matr2d3d_standin import SuperPointMatchingMutualTopk as RealMatcher
from torch import Tensor

from diffreg_plugin import create_denoiser
from diffreg_plugin.hosts.matr2d3d import (
    Matr2D3DHost,
    Matr2D3DHostConfig,
    Matr2D3DHostLoss,
    SuperPointMatchingMutualTopk,
    back_project,
    make_matr2d3d_batch,
    make_synthetic_scene,
    node_correspondences,
    point_correspondences,
    point_to_node_partition,
    render,
)
from diffreg_plugin.wrap import get_state, wrap

try:
    import diffreg_plugin.heads.cross2d3d  # noqa: F401

    HEAD = "cross2d3d"
except ImportError:  # pragma: no cover
    HEAD = "generic"

TINY = dict(d_model=32, fine_dim=16, n_layers=2, img_grid=(6, 8), num_levels=2, knn=16,
            pcd_num_points_in_patch=32, num_correspondences=8)  # fmt: skip


def scene(seed: int = 0, h: int = 48, w: int = 64, n: int = 600) -> dict:
    return make_synthetic_scene(h, w, num_points=n, generator=torch.Generator().manual_seed(seed))


def batch(seed: int = 0, num_nodes: int = 24, **kwargs) -> dict:
    s = scene(seed, **kwargs)
    return make_matr2d3d_batch(
        s["image"], s["depth"], s["intrinsics"], s["points"], s["transform"], num_nodes=num_nodes
    )


def small_host(seed: int = 0, **overrides) -> Matr2D3DHost:
    torch.manual_seed(seed)
    return Matr2D3DHost(**{**TINY, **overrides})


def make_head(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    if HEAD == "cross2d3d":
        return create_denoiser(HEAD, feat_dim=32, feat_dim1=32, d_model=32, n_layers=2)
    return create_denoiser(HEAD, feat_dim=32, d_model=32, n_layers=2)  # pragma: no cover


# ----- data and ground truth ---------------------------------------------------------------------
def test_synthetic_scene_and_batch_layout():
    s = scene()
    assert s["image"].shape == (48, 64) and s["depth"].shape == (48, 64)
    assert bool((s["depth"] > 0).all()) and float(s["image"].min()) >= 0
    T = s["transform"]
    cam = s["points"] @ T[:3, :3].T + T[:3, 3]
    # the cloud moved back into the camera lies on the depth map (up to the added noise)
    px = render(s["points"], s["intrinsics"], T).round().long()
    inside = (px[:, 0] >= 0) & (px[:, 0] < 48) & (px[:, 1] >= 0) & (px[:, 1] < 64)
    z = s["depth"][px[inside, 0], px[inside, 1]]
    assert float((cam[inside, 2] - z).abs().median()) < 0.02
    data = make_matr2d3d_batch(
        s["image"], s["depth"], s["intrinsics"], s["points"], T, num_nodes=20
    )
    assert data["image"].shape == (1, 48, 64) and abs(float(data["image"].mean())) < 1e-5
    torch.testing.assert_close(data["depth"][0], s["depth"] * 1000.0)
    assert data["points"][0].shape == (600, 3) and data["points"][1].shape == (20, 3)
    assert data["feats"].shape == (600, 1) and data["batch_size"] == 1
    assert (data["image_h"], data["image_w"]) == (48, 64)
    pix, idx = data["img_corr_pixels"], data["pcd_corr_indices"]
    assert pix.dtype == torch.int64 and pix.shape[1] == 2 and idx.shape == (pix.shape[0],)
    assert torch.equal(data["img_corr_indices"], pix[:, 0] * 64 + pix[:, 1])
    plain = make_matr2d3d_batch(s["image"], s["depth"], s["intrinsics"], s["points"])
    assert "transform" not in plain and "img_corr_pixels" not in plain
    rgb = make_matr2d3d_batch(
        s["image"].expand(3, -1, -1), s["depth"], s["intrinsics"], s["points"]
    )
    torch.testing.assert_close(rgb["image"], plain["image"], atol=1e-5, rtol=0)


def test_batch_input_errors_name_the_argument():
    s = scene()
    args = (s["image"], s["depth"], s["intrinsics"], s["points"])
    with pytest.raises(ValueError, match="depth"):
        make_matr2d3d_batch(s["image"], s["depth"][:10], *args[2:])
    with pytest.raises(ValueError, match="intrinsics"):
        make_matr2d3d_batch(*args[:2], torch.eye(4), args[3])
    with pytest.raises(ValueError, match="points"):
        make_matr2d3d_batch(*args[:3], torch.rand(5, 2))
    with pytest.raises(ValueError, match="transform"):
        make_matr2d3d_batch(*args, torch.eye(3))
    with pytest.raises(ValueError, match="num_nodes"):
        make_matr2d3d_batch(*args, num_nodes=0)
    with pytest.raises(ValueError, match="image"):
        make_matr2d3d_batch(torch.rand(2, 48, 64), *args[1:])
    with pytest.raises(ValueError, match="matching_radius_3d"):
        make_matr2d3d_batch(*args, matching_radius_3d=-1.0)


def test_point_ground_truth_against_brute_force():
    s = scene(1, 24, 32, 300)
    K, T = s["intrinsics"], s["transform"]
    pix, idx = point_correspondences(s["depth"], s["points"], K, T, 8.0, 0.0375, chunk=100)
    cam, valid = back_project(s["depth"], K, scale=1.0, limit=None)
    pixels = torch.nonzero(valid).squeeze(1)
    cloud = s["points"] @ T[:3, :3].T + T[:3, 3]
    d = torch.cdist(cam[pixels], cloud)
    expected = []
    for i in range(len(pixels)):
        j = int(d[i].argmin())
        if int(d[:, j].argmin()) != i or float(d[i, j]) >= 0.0375:
            continue
        rc = torch.tensor([int(pixels[i]) // 32, int(pixels[i]) % 32]).float()
        if float((render(cloud[j : j + 1], K)[0] - rc).norm()) < 8.0:
            expected.append((int(pixels[i]), j))
    found = sorted(zip((pix[:, 0] * 32 + pix[:, 1]).tolist(), idx.tolist()))
    assert found == sorted(expected) and len(found) > 100
    # a wrong pose finds (almost) nothing
    shifted = T.clone()
    shifted[:3, 3] += 0.5
    assert point_correspondences(s["depth"], s["points"], K, shifted)[1].numel() < 10


def _brute_node_gt(img_idx, img_points, img_pixels, img_masks, pcd_knn, pcd_masks, points, pixels,
                   T, r2, r3):  # fmt: skip
    """Every superpixel x superpoint pair with both overlap ratios > 0 (no prefilter)."""
    cam = points @ T[:3, :3].T + T[:3, 3]
    out = {}
    for a in range(img_idx.shape[0]):
        ia = img_idx[a][img_masks[img_idx[a]]]
        if ia.numel() == 0:
            continue
        for b in range(pcd_knn.shape[0]):
            pb = pcd_knn[b][pcd_masks[b]]
            if pb.numel() == 0:
                continue
            d = torch.cdist(img_points[ia], cam[pb])
            ok_i = (d.min(1).values < r3) & (
                (img_pixels[ia] - pixels[pb][d.argmin(1)]).norm(dim=-1) < r2
            )
            ok_p = (d.min(0).values < r3) & (
                (pixels[pb] - img_pixels[ia][d.argmin(0)]).norm(dim=-1) < r2
            )
            if ok_i.any() and ok_p.any():
                out[(a, b)] = (float(ok_i.float().mean()), float(ok_p.float().mean()))
    return out


def test_node_ground_truth_against_brute_force():
    data = batch(2, num_nodes=16, h=24, w=32, n=300)
    depth = data["depth"][0].clone()
    depth[:, :8] = 0.0  # invalid pixels must not count
    K, T = data["intrinsics"], data["transform"]
    img_points, img_masks = back_project(depth, K)
    img_pixels = torch.cartesian_prod(torch.arange(24.0), torch.arange(32.0))
    pts, nodes = data["points"]
    _, sizes, node_masks, knn, knn_masks = point_to_node_partition(pts, nodes, 16)
    node_masks = node_masks & (sizes > 5)
    pixels = render(pts, K, T)
    pad_px = torch.cat([pixels, pixels.new_full((1, 2), 1e10)])
    pad_pts = torch.cat([pts, pts.new_full((1, 3), 1e10)])
    for grid in ((6, 8), (3, 4)):
        idx = patch_pixel_indices((24, 32), grid, 2)
        i, p, io, po = node_correspondences(
            img_masks[idx].any(1), img_points[idx], img_pixels[idx], img_masks[idx], node_masks,
            pad_pts[knn], pad_px[knn], knn_masks, T, 8.0, 0.0375, chunk=7,
        )  # fmt: skip
        found = {(int(a), int(b)): (float(x), float(y)) for a, b, x, y in zip(i, p, io, po)}
        masked = knn.masked_fill(~knn_masks, 0)
        valid = knn_masks & node_masks[:, None]
        brute = _brute_node_gt(
            idx, img_points, img_pixels, img_masks, masked, valid, pts, pixels, T, 8.0, 0.0375
        )
        assert set(found) == set(brute) and len(found) > 5
        for key, (x, y) in brute.items():
            assert found[key] == pytest.approx((x, y), abs=1e-6)
        empty = torch.nonzero(~img_masks[idx].any(1)).squeeze(1).tolist()  # no depth at all
        assert empty and not any(a in empty for a, _ in found)


def test_partition_keeps_the_nearest_points_of_each_node():
    pts = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.3, 0, 0], [5.0, 0, 0], [5.2, 0, 0]])
    nodes = torch.tensor([[0.0, 0, 0], [5.0, 0, 0], [9.0, 0, 0]])
    owner, sizes, masks, knn, knn_masks = point_to_node_partition(pts, nodes, 2)
    assert owner.tolist() == [0, 0, 0, 1, 1] and sizes.tolist() == [3, 2, 0]
    assert masks.tolist() == [True, True, False]
    assert knn.tolist() == [[0, 1], [3, 4], [5, 5]] and knn_masks[2].tolist() == [False, False]


# ----- the host ----------------------------------------------------------------------------------
def test_forward_backward_and_output_keys():
    host, loss_fn = small_host(), Matr2D3DHostLoss()
    data = batch()
    host.train()
    out = host(data)
    assert out["img_feats_c"].shape == (48 + 12, 32) and out["pcd_feats_c"].shape == (24, 32)
    for key in ("img_feats_c", "pcd_feats_c", "img_feats_f", "pcd_feats_f"):
        torch.testing.assert_close(out[key].norm(dim=1), torch.ones(out[key].shape[0]))
    assert out["img_num_nodes"] == 60 and out["pcd_num_nodes"] == 24
    assert torch.equal(out["pcd_points_c"], data["points"][-1])
    assert "img_node_corr_indices" not in out  # no coarse matching in training
    ov = out["gt_node_corr_min_overlaps"]
    assert bool((ov > 0.3).any()) and bool((ov <= out["gt_node_corr_max_overlaps"]).all())
    info = loss_fn(data, out)
    assert set(info) == {"loss", "c_loss", "f_loss", "f_recall"}
    assert float(info["c_loss"].detach()) > 0 and float(info["f_loss"].detach()) > 0
    info["loss"].backward()
    missing = [n for n, p in host.named_parameters() if p.grad is None]
    assert not missing, missing
    host.eval()
    with torch.no_grad():
        ev = host(data)
    assert ev["img_node_corr_indices"].shape == ev["pcd_node_corr_indices"].shape
    assert ev["img_node_corr_indices"].numel() >= 8  # the fallback count
    assert torch.equal(ev["img_node_corr_levels"], (ev["img_node_corr_indices"] >= 48).long())
    for key in ("img_corr_points", "img_corr_pixels", "pcd_corr_points", "pcd_corr_pixels",
                "corr_scores"):  # fmt: skip
        assert key in ev
    with pytest.raises(KeyError, match="points"):
        host({k: v for k, v in data.items() if k != "points"})
    plain = {k: v for k, v in data.items() if k != "transform"}
    assert "gt_img_node_corr_indices" not in host(plain)
    with pytest.raises(KeyError, match="ground truth"):
        loss_fn(plain, host(plain))


def test_coarse_matcher_has_vision3d_semantics():
    g = torch.Generator().manual_seed(0)
    src = torch.nn.functional.normalize(torch.randn(30, 8, generator=g), dim=1)
    tgt = torch.nn.functional.normalize(torch.randn(20, 8, generator=g), dim=1)
    sm = torch.rand(30, generator=g) > 0.2
    tm = torch.rand(20, generator=g) > 0.2
    for threshold, n in ((None, 5), (1.2, 3), (0.2, 6)):
        ours = SuperPointMatchingMutualTopk(n, k=3, threshold=threshold)(src, tgt, sm, tm)
        real = RealMatcher(n, k=3, threshold=threshold)(src, tgt, sm, tm)
        key = lambda r: sorted(zip(r[0].tolist(), r[1].tolist()))  # noqa: E731
        assert key(ours) == key(real)
        assert bool(sm[ours[0]].all()) and bool(tm[ours[1]].all())


def test_config_errors():
    with pytest.raises(ValueError, match="did you mean 'img_grid'"):
        Matr2D3DHostConfig().replace(img_gird=(6, 8))
    with pytest.raises(ValueError, match="divisible by 2"):
        Matr2D3DHost(img_grid=(6, 8), num_levels=3)
    with pytest.raises(ValueError, match="n_heads"):
        Matr2D3DHost(d_model=30)
    with pytest.raises(ValueError, match="input_features"):
        Matr2D3DHost(input_features="normals")
    with pytest.raises(TypeError, match="config"):
        Matr2D3DHost(config={"d_model": 32})


def test_smoke_training_reduces_the_loss():
    batches = [batch(seed) for seed in (3, 4)]
    host, loss_fn = small_host(seed=1), Matr2D3DHostLoss()
    optimizer = torch.optim.Adam(host.parameters(), lr=2e-3)
    host.train()
    losses = []
    for step in range(30):
        data = batches[step % 2]
        optimizer.zero_grad()
        info = loss_fn(data, host(data))
        info["loss"].backward()
        torch.nn.utils.clip_grad_norm_(host.parameters(), 1.0)
        optimizer.step()
        losses.append(float(info["loss"].detach()))
    first, last = sum(losses[:6]) / 6, sum(losses[-6:]) / 6
    assert last < 0.8 * first, (first, last)


# ----- the adapter attaches as to 2D3D-MATR ------------------------------------------------------
def _same(a, b) -> None:
    assert set(a) == set(b)
    for key in a:
        if isinstance(a[key], Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def test_adapter_attaches_to_the_reference_host_as_to_2d3dmatr():
    plain = small_host()
    plain.config = plain.config.replace(fine_threshold=-1.0)  # fine matches with random weights
    host, loss_fn = copy.deepcopy(plain), Matr2D3DHostLoss()
    wrap(host, "matr2d3d", make_head(), loss_module=loss_fn, num_steps=2, seed=1)
    data = batch()
    host.train()
    info = loss_fn(data, host(data))
    assert float(info["loss_diffreg"]) > 0
    info["loss"].backward()
    assert host.img_backbone.coarse.weight.grad is not None
    assert host.pcd_backbone.coarse.out.weight.grad is not None
    assert all(p.grad is not None for p in host.diffreg_head.parameters())
    host.eval()
    plain.eval()
    with torch.no_grad():
        out = host(data)
    calls = []
    host.coarse_matching.register_forward_hook(lambda m, a, o: calls.append((a, o)))
    with torch.no_grad():
        out = host(data)
    (img_feats, pcd_feats, img_masks, pcd_masks), (img_idx, pcd_idx, scores) = calls[0]
    sample = get_state(host).last_sample.matrix[0]
    assert sample.shape == (24, 60)
    cm = host.coarse_matching
    rows, cols, _ = select_correspondences(
        sample, cm.k, True, cm.num_correspondences, 0.2, pcd_masks, img_masks
    )
    assert torch.equal(img_idx, cols) and torch.equal(pcd_idx, rows)
    assert torch.equal(out["img_node_corr_indices"], img_idx)
    fed = copy.deepcopy(plain)  # the host's weights and BatchNorm statistics, no head
    state = {k: v for k, v in host.state_dict().items() if not k.startswith("diffreg_head.")}
    fed.load_state_dict(state, strict=True)
    fed.coarse_matching.forward = lambda *a, **k: (img_idx, pcd_idx, scores)
    with torch.no_grad():
        expected = fed(data)
    assert out["img_corr_indices"].numel() > 0
    _same(out, expected)  # the fine stage used the refined coarse pairs
