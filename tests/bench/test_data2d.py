"""Offline 2D data (homography pairs, the motorcycle stereo pair) and the classical baselines."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from diffreg_plugin.bench.baselines import classical2d as BL
from diffreg_plugin.bench.data import images2d as D
from diffreg_plugin.metrics import homography_corner_error


def smooth_photo(seed: int = 0, size: int = 400) -> torch.Tensor:
    """A textured photo-like image (H, W) in [0, 1]: smoothed noise at two scales."""
    g = torch.Generator().manual_seed(seed)
    fine = F.avg_pool2d(torch.rand(1, 1, size, size, generator=g), 5, 1, 2)
    coarse = F.interpolate(torch.rand(1, 1, size // 16, size // 16, generator=g), size=(size, size),
                           mode="bicubic", align_corners=False)  # fmt: skip
    img = 0.6 * fine + 0.4 * coarse
    img = (img - img.min()) / (img.max() - img.min())
    return img[0, 0]


def sample_at(image: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Bilinear values of (H, W) at pixel points (K, 2) (x, y), pixel centres at integers."""
    H, W = image.shape
    grid = torch.stack([2 * pts[:, 0] / (W - 1) - 1, 2 * pts[:, 1] / (H - 1) - 1], -1)
    return F.grid_sample(image[None, None], grid[None, None].float(), align_corners=True)[0, 0, 0]


# ----- homographies ------------------------------------------------------------------------------
def test_homography_from_corners_is_exact():
    src = torch.tensor([[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0]], dtype=torch.float64)
    H = torch.tensor([[1.1, 0.1, 3.0], [-0.05, 0.9, 2.0], [1e-3, -2e-3, 1.0]], dtype=torch.float64)
    dst = D.apply_homography(H, src)
    assert torch.allclose(D.homography_from_corners(src, dst), H, atol=1e-10)


def test_pair_geometry_maps_corners():
    g = torch.Generator().manual_seed(5)
    cfg = D.HomographyConfig(size=(96, 128), base_side=256)
    for _ in range(5):
        geo = D.sample_pair_geometry((256, 300), cfg, g)
        corners = torch.tensor([[0.0, 0.0], [127.0, 0.0], [127.0, 95.0], [0.0, 95.0]],
                               dtype=torch.float64)  # fmt: skip
        # G sends image 1's corners onto the drawn quadrilateral, which lies inside the photo.
        assert torch.allclose(D.apply_homography(geo.G, corners), geo.quad, atol=1e-8)
        assert bool((geo.quad >= 0).all()) and bool((geo.quad[:, 0] <= 299).all())
        assert bool((geo.quad[:, 1] <= 255).all())
        # H_0to1 sends image 0's corners to the points of image 1 that show the same photo point.
        in_photo = D.apply_homography(geo.A0, corners)
        in_image1 = D.apply_homography(geo.H_0to1, corners)
        assert torch.allclose(D.apply_homography(geo.G, in_image1), in_photo, atol=1e-8)
        assert math.isclose(float(geo.H_0to1[2, 2]), 1.0)


def test_pair_is_photo_consistent_under_gt_homography():
    cfg = D.HomographyConfig(size=(128, 128), base_side=256, photometric=False)
    pair = D.make_homography_pair(smooth_photo(1), cfg, torch.Generator().manual_seed(2))
    assert pair["image0"].shape == (1, 128, 128) and pair["image1"].shape == (1, 128, 128)
    assert pair["H_0to1"].dtype == torch.float64
    ys, xs = torch.meshgrid(torch.arange(8.0, 120.0, 4), torch.arange(8.0, 120.0, 4), indexing="ij")
    p0 = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).double()
    p1 = D.apply_homography(pair["H_0to1"], p0)
    inside = ((p1 >= 1) & (p1 <= 126)).all(-1)
    assert inside.float().mean() > 0.5
    v0 = pair["image0"][0][p0[inside, 1].long(), p0[inside, 0].long()]
    v1 = sample_at(pair["image1"][0], p1[inside])
    err = (v0 - v1).abs().mean()
    # A wrong homography (off by 2 px) is far less consistent: the test has teeth.
    v_off = sample_at(pair["image1"][0], p1[inside] + 2.0)
    assert err < 0.01 and (v0 - v_off).abs().mean() > 3 * err


def test_dataset_is_deterministic_and_order_free():
    cfg = D.HomographyConfig(size=(64, 64), base_side=128)
    photos = [smooth_photo(0, 200).numpy(), smooth_photo(1, 200).numpy()]
    a = D.HomographyPairs(num_pairs=6, seed=3, config=cfg, photos=photos)
    b = D.HomographyPairs(num_pairs=6, seed=3, config=cfg, photos=photos)
    c = D.HomographyPairs(num_pairs=6, seed=4, config=cfg, photos=photos)
    item_b = [b[k] for k in (5, 2, 0)]  # another access order
    for item, k in zip(item_b, (5, 2, 0)):
        ref = a[k]
        assert torch.equal(item["image0"], ref["image0"]) and torch.equal(
            item["image1"], ref["image1"]
        )
        assert torch.equal(item["H_0to1"], ref["H_0to1"])
    assert not torch.equal(a[0]["H_0to1"], c[0]["H_0to1"])
    assert a[1]["pair_names"] == ("photo1", "photo1")
    batch = D.collate_pairs([a[0], a[1]])
    assert batch["image0"].shape == (2, 1, 64, 64) and batch["H_0to1"].shape == (2, 3, 3)
    assert batch["pair_names"] == (["photo0", "photo1"], ["photo0", "photo1"])


def test_photometric_is_deterministic_and_bounded():
    img = smooth_photo(2, 64)
    cfg = D.HomographyConfig(blur_prob=1.0, noise_std=(0.05, 0.05))
    a = D.apply_photometric(img, cfg, torch.Generator().manual_seed(0))
    b = D.apply_photometric(img, cfg, torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.shape == img.shape
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0 and not torch.equal(a, img)


def test_config_is_strict():
    with pytest.raises(ValueError, match="did you mean 'perspective'"):
        D.HomographyConfig().replace(perspectiv=0.1)
    with pytest.raises(ValueError, match="base_side"):
        D.HomographyConfig(size=(160, 160), base_side=100)


def test_split_is_disjoint_by_photo():
    assert not set(D.PHOTOS_TRAIN) & set(D.PHOTOS_TEST)
    assert {"motorcycle_left", "motorcycle_right"} <= set(D.PHOTOS_TEST)
    assert D.photo_names("all") == D.PHOTOS_TRAIN + D.PHOTOS_TEST
    with pytest.raises(ValueError, match="split"):
        D.photo_names("val")


def test_load_photo_inputs():
    rgb = (torch.rand(20, 30, 3, generator=torch.Generator().manual_seed(0)) * 255).to(torch.uint8)
    gray = D.load_photo(rgb.numpy())
    assert gray.shape == (20, 30) and gray.dtype == torch.float32
    assert float(gray.min()) >= 0 and float(gray.max()) <= 1
    with pytest.raises(ValueError, match="source"):
        D.load_photo("no_such_photo_or_file")


# ----- real photos and the stereo pair (scikit-image) -------------------------------------------
skimage = pytest.importorskip("skimage")


def test_every_named_photo_loads():
    for name in D.photo_names("all"):
        photo = D.load_photo(name)
        assert photo.dim() == 2 and min(photo.shape) >= 160, name
        assert float(photo.std()) > 0.02, name
    pairs = D.HomographyPairs("train", num_pairs=2, seed=0)
    assert set(pairs.names) == set(D.PHOTOS_TRAIN)
    assert pairs[0]["image0"].shape == (1, 160, 160)


def test_stereo_calibration_matches_docstring_and_depth():
    doc = skimage.data.stereo_motorcycle.__doc__
    for text in ("994.978", "311.193", "254.877", "31.086", "193.001"):
        assert text in doc
    pair = D.load_stereo_motorcycle(scale=1 / 3, size=(160, 224))
    s = 1 / 3
    cal = D.MOTORCYCLE_CALIBRATION
    assert pair.image0.shape == (1, 160, 224) and pair.disparity0.shape == (160, 224)
    f = float(pair.K0[0, 0])
    assert math.isclose(f, cal["f"] * s) and math.isclose(pair.doffs, cal["doffs"] * s)
    assert math.isclose(float(pair.K1[0, 2] - pair.K0[0, 2]), pair.doffs)
    ok = torch.isfinite(pair.disparity0)
    assert 0.85 < float(ok.float().mean()) < 1.0
    y, x = (int(v) for v in torch.nonzero(ok)[len(torch.nonzero(ok)) // 2])
    d = float(pair.disparity0[y, x])
    assert math.isclose(
        float(pair.depth0[y, x]), f * cal["baseline"] / (d + pair.doffs), rel_tol=1e-5
    )
    assert bool((pair.depth0[~ok] == 0).all())
    expected = torch.eye(4, dtype=torch.float64)
    expected[0, 3] = -cal["baseline"]
    assert torch.equal(pair.T_0to1, expected)
    # Projecting a left pixel with its depth through K0, T_0to1, K1 lands at (x - d, y).
    X = torch.linalg.solve(pair.K0, torch.tensor([x, y, 1.0], dtype=torch.float64)) * float(
        pair.depth0[y, x]
    )
    q = pair.K1 @ (X + pair.T_0to1[:3, 3])
    assert abs(float(q[0] / q[2]) - (x - d)) < 1e-3 and abs(float(q[1] / q[2]) - y) < 1e-6


def test_stereo_disparity_sign_convention():
    """The left pixel (x, y) shows the right pixel (x - d, y), not (x + d, y)."""
    pair = D.load_stereo_motorcycle(scale=1 / 3, size=None)
    p0, p1 = D.stereo_gt_matches(pair.disparity0, step=3)
    v0 = pair.image0[0][p0[:, 1].long(), p0[:, 0].long()]
    right = sample_at(pair.image1[0], p1)
    mirrored = torch.stack([2 * p0[:, 0] - p1[:, 0], p1[:, 1]], -1)  # x + d
    keep = mirrored[:, 0] <= pair.image1.shape[-1] - 1
    wrong = sample_at(pair.image1[0], mirrored[keep])
    assert (v0 - right).abs().mean() < 0.5 * (v0[keep] - wrong).abs().mean()


def test_stereo_precision_of_gt_matches():
    pair = D.load_stereo_motorcycle()
    p0, p1 = D.stereo_gt_matches(pair.disparity0, step=4)
    assert p0.shape[0] > 1000
    res = D.stereo_match_precision(p0, p1, pair.disparity0, threshold=0.5)
    assert res.precision == 1.0 and res.evaluated == res.total == p0.shape[0]
    shifted = D.stereo_match_precision(p0, p1 + torch.tensor([2.0, 0.0]), pair.disparity0, 1.0)
    assert shifted.precision == 0.0
    # Points without a known disparity are not evaluated.
    y, x = (int(v) for v in torch.nonzero(~torch.isfinite(pair.disparity0))[0])
    q = torch.tensor([[float(x), float(y)]])
    none = D.stereo_match_precision(q, q, pair.disparity0)
    assert none.evaluated == 0 and math.isnan(none.precision)
    # depth1 is depth0 seen from the right camera (pure x translation: same depth).
    x1 = p1[:, 0].round().long()
    z1 = pair.depth1[p1[:, 1].long(), x1]
    z0 = pair.depth0[p0[:, 1].long(), p0[:, 0].long()]
    agree = (z1 > 0) & ((z1 - z0).abs() < 0.01 * z0)
    assert agree.float().mean() > 0.8


def test_relative_pose_on_stereo_gt_matches():
    pair = D.load_stereo_motorcycle()
    p0, p1 = D.stereo_gt_matches(pair.disparity0, step=8)
    pose = BL.estimate_relative_pose(p0, p1, pair.K0, pair.K1, threshold=1.0)
    assert pose.R is not None
    assert torch.allclose(pose.R, torch.eye(3, dtype=torch.float64), atol=1e-3)
    assert float(pose.t @ torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64)) > 0.999


# ----- classical baselines -----------------------------------------------------------------------
def test_sift_recovers_a_known_homography():
    easy = dict(max_rotation_deg=15, perspective=0.05, scale_range=(0.9, 1.1))
    cfg = D.HomographyConfig(size=(192, 192), base_side=384, photometric=False, **easy)
    pair = D.make_homography_pair(smooth_photo(0, 520), cfg, torch.Generator().manual_seed(0))
    before = torch.random.get_rng_state()
    res = BL.sift_homography(pair["image0"], pair["image1"], num_features=512)
    assert torch.equal(torch.random.get_rng_state(), before)  # seeded RANSAC: global RNG untouched
    assert res.H is not None and res.mkpts0.shape[0] >= 50
    assert int(res.inliers.sum()) >= 40
    assert homography_corner_error(res.H, pair["H_0to1"], 192, 192) < 1.0
    assert set(res.timings) == {"detect", "match", "ransac", "total"}


def test_estimate_homography_rejects_outliers():
    g = torch.Generator().manual_seed(0)
    H = torch.tensor([[0.9, 0.1, 5.0], [-0.1, 1.05, -3.0], [1e-4, 2e-4, 1.0]], dtype=torch.float64)
    p0 = torch.rand(80, 2, generator=g, dtype=torch.float64) * 160
    p1 = D.apply_homography(H, p0)
    p1[:20] = torch.rand(20, 2, generator=g, dtype=torch.float64) * 160  # 25 % outliers
    H_est, inliers = BL.estimate_homography(p0.float(), p1.float(), threshold=1.0)
    assert H_est is not None and bool(inliers[20:].all()) and int(inliers[:20].sum()) <= 2
    assert homography_corner_error(H_est, H, 160, 160) < 0.05
    none, mask = BL.estimate_homography(p0[:3].float(), p1[:3].float())
    assert none is None and not bool(mask.any())
    with pytest.raises(ValueError, match="mkpts1"):
        BL.estimate_homography(p0.float(), p1[:10].float())
