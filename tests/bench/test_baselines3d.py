"""Classical 3D baselines: FPFH + RANSAC (open3d) and non-rigid CPD (pycpd)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from diffreg_plugin.bench.baselines import classical3d as baselines3d
from diffreg_plugin.bench.data import pairs3d as data3d


def _rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def test_fpfh_ransac_recovers_a_known_transform_on_easy_pairs():
    pytest.importorskip("open3d")
    pairs = data3d.make_rigid_pairs(
        ["procedural/00", "procedural/03"],
        2,
        (0.7, 1.0),
        points=1024,
        max_rotation_deg=60,
        noise=0.003,
        outlier_ratio=0.02,
        seed=0,
    )
    for p in pairs:
        R, t, seconds = baselines3d.fpfh_ransac(p.src, p.tgt, 0.03, seed=0)
        assert R.shape == (3, 3) and t.shape == (3,) and seconds > 0
        assert _rotation_error_deg(R, p.R) < 3.0
        assert np.linalg.norm(t - p.t) < 0.02
        # Without ICP the RANSAC estimate alone is already close.
        R0, t0, _ = baselines3d.fpfh_ransac(p.src, p.tgt, 0.03, icp=False, seed=0)
        assert _rotation_error_deg(R0, p.R) < 15.0


def test_fpfh_ransac_checks_its_arguments():
    pts = np.zeros((20, 3))
    with pytest.raises(ValueError, match="voxel_size"):
        baselines3d.fpfh_ransac(pts, pts, 0.0)
    with pytest.raises(ValueError, match="src"):
        baselines3d.fpfh_ransac(np.zeros((20, 2)), pts, 0.1)
    with pytest.raises(ValueError, match="tgt"):
        baselines3d.fpfh_ransac(pts, np.full((20, 3), np.nan), 0.1)
    with pytest.raises(ValueError, match="confidence"):
        baselines3d.fpfh_ransac(pts, pts, 0.1, confidence=1.5)


def test_missing_packages_raise_import_errors_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` fail
    monkeypatch.setitem(sys.modules, "pycpd", None)
    pts = np.random.default_rng(0).normal(size=(30, 3))
    with pytest.raises(ImportError, match=r"needs open3d.*diffreg-plugin\[open3d\]"):
        baselines3d.fpfh_ransac(pts, pts, 0.1)
    with pytest.raises(ImportError, match=r"pycpd.*bench3d"):
        baselines3d.cpd_nonrigid(pts, pts)


def test_cpd_reduces_the_error_on_a_smooth_deformation():
    pytest.importorskip("pycpd")
    pairs = data3d.make_nonrigid_pairs(
        ["procedural/00", "procedural/05"],
        2,
        (0.75, 1.0),
        points=256,
        max_rotation_deg=10,
        max_translation=0.05,
        noise=0.002,
        bend_prob=0.0,
        seed=1,
    )
    for p in pairs:
        flow, seconds = baselines3d.cpd_nonrigid(p.src, p.tgt, max_iterations=40)
        assert flow.shape == (256, 3) and seconds > 0
        m = p.src_inlier
        before = np.linalg.norm(p.flow[m], axis=1).mean()  # error of "no motion"
        after = np.linalg.norm(flow[m] - p.flow[m], axis=1).mean()
        assert after < 0.5 * before, (p.mesh_id, before, after)
    # The result is deterministic.
    again, _ = baselines3d.cpd_nonrigid(p.src, p.tgt, max_iterations=40)
    assert np.array_equal(flow, again)


def test_cpd_subsamples_large_clouds_and_still_returns_a_flow_for_every_point():
    pytest.importorskip("pycpd")
    p = data3d.make_nonrigid_pairs(
        ["procedural/00"], 1, (0.75, 1.0), points=600, bend_prob=0.0, max_rotation_deg=5, seed=2
    )[0]
    flow, _ = baselines3d.cpd_nonrigid(p.src, p.tgt, max_points=200, max_iterations=40)
    assert flow.shape == (600, 3)
    before = np.linalg.norm(p.flow, axis=1).mean()
    assert np.linalg.norm(flow - p.flow, axis=1).mean() < 0.6 * before


def test_cpd_checks_its_arguments():
    pts = np.zeros((10, 3))
    with pytest.raises(ValueError, match="w"):
        baselines3d.cpd_nonrigid(pts, pts, w=1.0)
    with pytest.raises(ValueError, match="beta"):
        baselines3d.cpd_nonrigid(pts, pts, beta=0)
    with pytest.raises(ValueError, match="src"):
        baselines3d.cpd_nonrigid(np.zeros((2, 3)), pts)
    with pytest.raises(ValueError, match="max_points"):
        baselines3d.cpd_nonrigid(pts, pts, max_points=2)
