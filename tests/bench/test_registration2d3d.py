"""The 2D-3D registration benchmark: the stereo pair's geometry and the quick run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("skimage")
pytest.importorskip("scipy")

from diffreg_plugin.bench.data import images2d as data2d  # noqa: E402
from diffreg_plugin.bench.runners import registration2d3d as R  # noqa: E402


@pytest.fixture(scope="module")
def stereo() -> data2d.StereoPair:
    return data2d.load_stereo_motorcycle(scale=1.0 / 3.0, size=None)


def test_gt_correspondence_reprojects_within_a_pixel(stereo: data2d.StereoPair) -> None:
    d = stereo.disparity0
    vs, us = torch.nonzero(torch.isfinite(d), as_tuple=True)
    for k in (0, vs.numel() // 3, vs.numel() // 2, vs.numel() - 1):
        u, v = int(us[k]), int(vs[k])
        gt = R.motorcycle_cloud_correspondence(u, v, stereo)
        assert gt["point"][2] > 0.3 and gt["point"][2] < 5.0  # metres, a ~1-3 m deep scene
        expected = torch.tensor([u - gt["disparity"], v], dtype=torch.float64)
        assert torch.linalg.vector_norm(gt["projected"] - expected) < 1.0


def test_test_pairs_pose_is_the_baseline(stereo: data2d.StereoPair) -> None:
    cfg = R.make_config(True, test_pairs=2)
    pairs = R.make_test_pairs(cfg)
    assert stereo.T_0to1[0, 3] == pytest.approx(-0.193001)
    for p in pairs:
        T = p["transform"].double()
        assert torch.linalg.vector_norm(T[:3, 3]).item() == pytest.approx(0.193001, rel=1e-5)
        ang = math.degrees(math.atan2(float(T[1, 0]), float(T[0, 0])))
        assert ang == pytest.approx(p["roll_deg"], abs=1e-3)
        assert 0.2 < p["overlap"] <= 1.0
        # the GT pose projects the cloud onto the image depth (the warped RGB-D depth)
        assert p["image"].shape == (cfg.height, cfg.width)


def test_pnp_ransac_recovers_a_pose() -> None:
    g = torch.Generator().manual_seed(0)
    P = torch.rand(200, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 1.5, 1.0])
    P = P - torch.tensor([1.0, 0.75, -1.5], dtype=torch.float64)
    K = torch.tensor([[200.0, 0, 64], [0, 200.0, 48], [0, 0, 1]], dtype=torch.float64)
    t_gt = torch.tensor([-0.193, 0.0, 0.0], dtype=torch.float64)
    X = P + t_gt
    uv = torch.stack(
        [K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], -1
    )
    uv[:60] += torch.rand(60, 2, generator=g, dtype=torch.float64) * 40 + 10  # outliers
    Rm, t, n = R.pnp_ransac(P, uv, K, iterations=128, generator=g)
    assert n >= 130
    assert torch.allclose(Rm, torch.eye(3, dtype=torch.float64), atol=1e-3)
    assert torch.allclose(t, t_gt, atol=1e-3)


@pytest.fixture(scope="module")
def quick_result() -> dict:
    return R.run(quick=True, seeds=(0,), progress=False, verbose=False, figure=False)


def test_quick_run_has_every_row_with_finite_numbers(quick_result: dict, tmp_path) -> None:
    assert set(quick_result["rows"]) == set(R.ROWS)
    for row in R.ROWS:
        mean = quick_result["rows"][row]["mean"]
        for col in R.COLUMNS:
            assert np.isfinite(mean[col]), (row, col)
        assert 0.0 <= mean["IR"] <= 1.0 and 0.0 <= mean["RR"] <= 1.0
    assert quick_result["rows"]["baseline"]["mean"]["matches"] > 0
    assert "cross2d3d" in R.format_table(quick_result)
    paths = R.write_outputs(quick_result, tmp_path, figure=False, verbose=False)
    assert paths["json"].exists()


def test_quick_run_is_reproducible(quick_result: dict) -> None:
    again = R.run(quick=True, seeds=(0,), progress=False, verbose=False, figure=False)
    for row in R.ROWS:
        a, b = quick_result["rows"][row]["mean"], again["rows"][row]["mean"]
        for col in ("IR", "FMR", "RR", "RRE", "RTE", "matches"):
            assert a[col] == pytest.approx(b[col], abs=1e-9), (row, col)
    assert quick_result["training"][0]["joint"]["losses"] == again["training"][0]["joint"]["losses"]
