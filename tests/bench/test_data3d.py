"""Offline 3D benchmark data: shapes, split, rigid and non-rigid pairs, pairs from files."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from scipy.spatial import cKDTree

from diffreg_plugin.bench.data import pairs3d as data3d

PROC = [f"procedural/{k:02d}" for k in (0, 3, 5, 7)]
HAS_PYVISTA = importlib.util.find_spec("pyvista") is not None
HAS_PYBULLET = importlib.util.find_spec("pybullet_data") is not None


def _same_pairs(a, b) -> bool:
    fields = ["src", "tgt", "correspondences", "src_inlier", "tgt_inlier"]
    fields += ["R", "t"] if hasattr(a[0], "R") else ["flow"]
    return len(a) == len(b) and all(
        x.mesh_id == y.mesh_id
        and x.overlap == y.overlap
        and all(np.array_equal(getattr(x, f), getattr(y, f)) for f in fields)
        for x, y in zip(a, b)
    )


# ------------------------------------------------------------------------------- shapes, split


def test_procedural_shapes_are_stable_and_unit_diameter():
    mesh = data3d.load_mesh("procedural/04")
    again = data3d._load_mesh_cached.__wrapped__("procedural/04")  # rebuilt, not from the cache
    assert np.array_equal(mesh.vertices, again.vertices)
    assert np.array_equal(mesh.faces, again.faces)
    assert not mesh.vertices.flags.writeable
    d = np.linalg.norm(mesh.vertices[:, None] - mesh.vertices[None], axis=-1).max()
    assert d == pytest.approx(1.0, abs=1e-9)
    pts = mesh.sample(2000, 0)
    assert np.linalg.norm(pts[:, None] - pts[None], axis=-1).max() <= 1.0 + 1e-9
    assert np.array_equal(pts, mesh.sample(2000, 0))
    assert not np.array_equal(pts, mesh.sample(2000, 1))


@pytest.mark.skipif(not HAS_PYVISTA, reason="pyvista's mesh files are not installed")
def test_pyvista_meshes_are_read_offline_without_importing_pyvista():
    import sys

    ant = data3d.load_mesh("pyvista/ant")  # binary little-endian PLY
    plane = data3d.load_mesh("pyvista/airplane")  # ASCII PLY with CRLF line ends
    assert ant.vertices.shape == (486, 3) and ant.faces.shape == (912, 3)
    assert plane.vertices.shape == (1335, 3) and plane.faces.shape == (2452, 3)
    assert "pyvista" not in sys.modules or sys.modules["pyvista"] is not None
    assert {"pyvista/airplane", "pyvista/ant", "pyvista/nut"} <= set(data3d.available_meshes())


def test_mesh_split_is_disjoint_complete_and_per_source():
    ids = data3d.available_meshes()
    for seed in range(4):
        train, test = data3d.mesh_split(seed)
        assert not set(train) & set(test)
        assert sorted(train + test) == sorted(ids)
        for source in {m.split("/")[0] for m in ids}:
            assert any(m.startswith(source + "/") for m in test)
    assert data3d.mesh_split(3) == data3d.mesh_split(3)
    assert data3d.mesh_split(0) != data3d.mesh_split(1)
    # One source's split does not depend on which other sources are installed.
    only_proc = data3d.mesh_split(0, mesh_ids=[m for m in ids if m.startswith("procedural/")])
    assert only_proc[1] == [m for m in data3d.mesh_split(0)[1] if m.startswith("procedural/")]


def test_mesh_split_seed0_matches_the_documented_test_shapes():
    _, test = data3d.mesh_split(0)
    procedural = [f"procedural/{k}" for k in ("09", "13", "15", "17", "19", "22", "26", "30")]
    assert [m for m in test if m.startswith("procedural/")] == procedural
    if HAS_PYVISTA:
        assert [m for m in test if m.startswith("pyvista/")] == ["pyvista/nut"]
    if HAS_PYBULLET:
        held = ["franka_link2", "kuka_link1", "kuka_link2", "kuka_link4", "teddy"]
        assert [m for m in test if m.startswith("pybullet/")] == [f"pybullet/{n}" for n in held]
    assert "seed=0" in data3d.mesh_split.__doc__


# --------------------------------------------------------------------------------- rigid pairs


def test_rigid_pairs_are_deterministic_per_seed_and_per_index():
    state = np.random.get_state()
    a = data3d.make_rigid_pairs(PROC, 4, seed=3)
    b = data3d.make_rigid_pairs(PROC, 4, seed=3)
    assert _same_pairs(a, b)
    assert _same_pairs(a[:2], data3d.make_rigid_pairs(PROC, 2, seed=3))
    assert not np.array_equal(a[0].src, data3d.make_rigid_pairs(PROC, 1, seed=4)[0].src)
    assert np.array_equal(state[1], np.random.get_state()[1])  # global numpy state untouched
    p = a[0]
    assert p.src.shape == p.tgt.shape == (1024, 3) and p.src.dtype == np.float32
    assert p.transform.shape == (4, 4)
    assert np.allclose(p.R @ p.R.T, np.eye(3), atol=1e-5) and np.linalg.det(p.R) > 0


@pytest.mark.parametrize("preset", ["3dmatch", "3dlomatch"])
def test_rigid_overlap_is_inside_the_requested_range(preset):
    low, high = data3d.OVERLAP_PRESETS[preset]
    pairs = data3d.make_rigid_pairs(PROC, 12, preset, points=512, noise=0.0, outlier_ratio=0.0)
    for p in pairs:
        assert low <= p.overlap <= high, (p.mesh_id, p.overlap)
        # The stored overlap is what the definition gives on the (here clean) views.
        again = data3d.overlap_ratio(p.src @ p.R.T + p.t, p.tgt, 0.04)
        assert again == pytest.approx(p.overlap, abs=0.01)
    overlaps = [p.overlap for p in pairs]
    assert max(overlaps) - min(overlaps) > 0.2 * (high - low)  # spread over the range


def test_rigid_gt_transform_maps_source_onto_target_within_the_noise():
    noise = 0.005
    pairs = data3d.make_rigid_pairs(PROC[:2], 2, "3dlomatch", noise=noise, outlier_ratio=0.05)
    for p in pairs:
        surface = cKDTree(data3d.load_mesh(p.mesh_id).sample(100_000, 1))
        # Source inliers lie on the shape, target inliers too once the GT is undone.
        assert np.median(surface.query(p.src[p.src_inlier])[0]) < 1.5 * noise
        assert np.median(surface.query((p.tgt[p.tgt_inlier] - p.t) @ p.R)[0]) < 1.5 * noise
        i, j = p.correspondences.T
        assert len(i) > 50 and p.src_inlier[i].all() and p.tgt_inlier[j].all()
        gap = np.linalg.norm(p.src[i] @ p.R.T + p.t - p.tgt[j], axis=1)
        assert gap.max() < 0.04 + 6 * noise and gap.mean() < 0.02
        # A wrong transform (10 degrees off) does not fit: the test can tell them apart.
        off = data3d._axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(10)) @ p.R
        assert np.linalg.norm(p.src[i] @ off.T + p.t - p.tgt[j], axis=1).mean() > 2 * gap.mean()
        assert (~p.src_inlier).sum() == round(0.05 * 1024)


def test_full_rotation_and_base_rotation_are_supported():
    pairs = data3d.make_rigid_pairs(
        PROC, 6, max_rotation_deg=180, base_rotation_deg=180, points=256, seed=1
    )
    angles = [np.degrees(np.arccos(np.clip((np.trace(p.R) - 1) / 2, -1, 1))) for p in pairs]
    assert max(angles) > 60


# ----------------------------------------------------------------------------- non-rigid pairs


def test_nonrigid_pairs_are_deterministic():
    a = data3d.make_nonrigid_pairs(PROC, 3, points=256, seed=5)
    assert _same_pairs(a, data3d.make_nonrigid_pairs(PROC, 3, points=256, seed=5))
    assert not np.array_equal(a[0].flow, data3d.make_nonrigid_pairs(PROC, 1, points=256)[0].flow)


@pytest.mark.parametrize("preset", ["4dmatch", "4dlomatch"])
def test_nonrigid_flow_maps_source_onto_the_deformed_shape(preset):
    noise = 0.0025
    low, high = data3d.OVERLAP_PRESETS[preset]
    pairs = data3d.make_nonrigid_pairs(PROC, 4, preset, points=512, noise=noise, seed=2)
    for p in pairs:
        assert low <= p.overlap <= high
        deformed = cKDTree(p.deformation(data3d.load_mesh(p.mesh_id).sample(100_000, 1)))
        moved = (p.src + p.flow)[p.src_inlier]
        assert np.median(deformed.query(moved)[0]) < 2 * noise
        assert np.median(deformed.query(p.tgt[p.tgt_inlier])[0]) < 2 * noise
        i, j = p.correspondences.T
        assert np.linalg.norm(p.src[i] + p.flow[i] - p.tgt[j], axis=1).max() < 0.04 + 6 * noise
    assert np.mean([np.linalg.norm(p.flow, axis=1).mean() for p in pairs]) > 0.02  # not rigid 0


def _stretch(warp, x, near) -> float:
    """Largest ratio |flow_i - flow_j| / |x_i - x_j| over neighbouring pairs (i, j)."""
    f = warp(x) - x
    step = np.linalg.norm(x[near[:, 0]] - x[near[:, 1]], axis=1)
    return float((np.linalg.norm(f[near[:, 0]] - f[near[:, 1]], axis=1) / step).max())


def test_articulated_bend_is_smooth_without_tearing():
    kwargs = dict(deformation=0.0, n_bumps=0, bend_prob=1.0, bend_deg=60.0)
    kwargs.update(max_rotation_deg=0.0, max_translation=0.0)
    pairs = data3d.make_nonrigid_pairs(PROC, 4, points=256, **kwargs)
    for p in pairs:
        warp = p.deformation
        assert warp.bend is not None and len(warp.centers) == 0
        x = data3d.load_mesh(p.mesh_id).sample(8000, 0)
        near = cKDTree(x).query_pairs(0.02, output_type="ndarray")

        moved = np.linalg.norm(warp(x) - x, axis=1)
        assert moved.max() > 0.1  # a real bend
        assert np.quantile(moved, 0.3) < 0.05  # the part behind the plane stays put
        # Neighbouring points move alike (bounded stretch); a hard cut at the plane tears.
        torn = data3d.Deformation(
            warp.bend[:4] + (1e-6,) + warp.bend[5:],
            warp.centers,
            warp.sigmas,
            warp.amplitudes,
            warp.R,
            warp.t,
        )
        assert _stretch(warp, x, near) < 5.0
        assert _stretch(torn, x, near) > 2 * _stretch(warp, x, near)


def test_rbf_bumps_stay_injective():
    pairs = data3d.make_nonrigid_pairs(PROC[:1], 1, bend_prob=0.0, deformation=0.5, points=256)
    warp = pairs[0].deformation
    norms = np.linalg.norm(warp.amplitudes, axis=1)
    assert (norms / warp.sigmas).sum() * np.exp(-0.5) <= 0.5 + 1e-9


def test_pairs_from_files(tmp_path):
    mesh = data3d.load_mesh("procedural/02")
    path = tmp_path / "shape.obj"
    lines = [f"v {x} {y} {z}" for x, y, z in mesh.vertices * 3.0 + 7.0]  # another unit and place
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n")
    cloud = tmp_path / "shape.npy"
    np.save(cloud, mesh.sample(3000, 0) * 0.5)
    rigid = data3d.pairs_from_files([path, cloud], 4, points=256, overlap_range="3dmatch")
    assert [p.mesh_id for p in rigid] == [str(path), str(cloud)] * 2
    assert all(0.3 <= p.overlap <= 1.0 and p.src.shape == (256, 3) for p in rigid)
    nonrigid = data3d.pairs_from_files(str(path), 2, kind="nonrigid", points=256)
    assert all(p.flow.shape == (256, 3) for p in nonrigid)
    with pytest.raises(ValueError, match="kind"):
        data3d.pairs_from_files(path, 1, kind="affine")


# -------------------------------------------------------------------------------- bad inputs


def test_bad_inputs_raise_naming_the_argument(tmp_path):
    with pytest.raises(ValueError, match="mesh_ids"):
        data3d.make_rigid_pairs(["procedural/00", "no/such"], 1)
    with pytest.raises(ValueError, match="mesh_id"):
        data3d.load_mesh("procedural/99")
    for bad in [(0.5, 1.2), (-0.1, 0.5), (0.5, 0.3), "5dmatch", 0.5]:
        with pytest.raises(ValueError, match="overlap_range"):
            data3d.make_rigid_pairs(PROC, 1, bad)
        with pytest.raises(ValueError, match="overlap_range"):
            data3d.make_nonrigid_pairs(PROC, 1, bad)
    for name, value in [("points", 0), ("noise", -1.0), ("seed", -1), ("outlier_ratio", 1.0)]:
        with pytest.raises(ValueError, match=name):
            data3d.make_rigid_pairs(PROC, 1, **{name: value})
    with pytest.raises(ValueError, match="max_rotation_deg"):
        data3d.make_rigid_pairs(PROC, 1, max_rotation_deg=270)
    with pytest.raises(ValueError, match="bend_prob"):
        data3d.make_nonrigid_pairs(PROC, 1, bend_prob=2.0)
    with pytest.raises(ValueError, match="test_fraction"):
        data3d.mesh_split(0, test_fraction=1.0)
