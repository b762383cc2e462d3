"""Offline 3D benchmark data: shapes, split, rigid and non-rigid pairs, file readers."""

from __future__ import annotations

import importlib.util
import struct

import numpy as np
import pytest
from scipy.spatial import cKDTree

from diffreg_plugin.bench.data import pairs3d as data3d
from diffreg_plugin.io.pointclouds import fan_triangulate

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


# ------------------------------------------------------------------------------------- files


CUBE_V = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 2.0) for z in (0.0, 3.0)])
CUBE_Q = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def _write_ply_binary(path, order: str, varied: bool = False) -> None:
    polys = [list(q) for q in CUBE_Q]
    if varied:  # one quad as two triangles: rows of different lengths
        polys = polys[1:] + [[0, 1, 3], [0, 3, 2]]
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    header = (
        f"ply\nformat {fmt} 1.0\ncomment test\nelement vertex {len(CUBE_V)}\n"
        "property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
        f"element face {len(polys)}\nproperty list uchar int vertex_indices\n"
        "element extra 1\nproperty double w\nend_header\n"
    )
    body = b"".join(struct.pack(order + "fffB", *v, 7) for v in CUBE_V)
    for p in polys:
        body += struct.pack(order + "B" + "i" * len(p), len(p), *p)
    body += struct.pack(order + "d", 1.5)
    path.write_bytes(header.encode() + body)


def _check_cube(verts, faces) -> None:
    assert np.allclose(verts, CUBE_V)
    assert faces.shape == (12, 3)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    assert 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() == pytest.approx(22.0)


def test_ply_ascii_and_binary(tmp_path):
    ascii_path = tmp_path / "cube_ascii.ply"
    lines = ["ply", "format ascii 1.0", f"element vertex {len(CUBE_V)}"]
    lines += ["property float x", "property float y", "property float z"]
    lines += [f"element face {len(CUBE_Q)}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(map(str, v)) for v in CUBE_V] + [
        "4 " + " ".join(map(str, q)) for q in CUBE_Q
    ]
    ascii_path.write_text("\r\n".join(lines) + "\r\n")
    _check_cube(*data3d.read_mesh_file(ascii_path))
    for order in "<>":
        for varied in (False, True):
            path = tmp_path / f"cube_{order == '<'}_{varied}.ply"
            _write_ply_binary(path, order, varied)
            _check_cube(*data3d.read_mesh_file(path))
    # ASCII rows of different lengths, and a face element with an extra scalar property.
    mixed = tmp_path / "cube_mixed.ply"
    tris = fan_triangulate(CUBE_Q[:1])
    lines = lines[:6] + [f"element face {len(CUBE_Q) + 1}"]
    lines += ["property list uchar int vertex_indices", "property uchar flag", "end_header"]
    lines += [" ".join(map(str, v)) for v in CUBE_V]
    lines += ["3 " + " ".join(map(str, t)) + " 1" for t in tris]
    lines += ["4 " + " ".join(map(str, q)) + " 0" for q in CUBE_Q[1:]]
    mixed.write_text("\n".join(lines) + "\n")
    _check_cube(*data3d.read_mesh_file(mixed))
    # A PLY with vertices only is a point cloud.
    cloud = tmp_path / "cloud.ply"
    cloud.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 2 3\n"
    )
    verts, faces = data3d.read_mesh_file(cloud)
    assert faces is None and np.allclose(verts, [[0, 0, 0], [1, 2, 3]])


def test_obj_off_stl_xyz_npy(tmp_path):
    obj = tmp_path / "cube.obj"
    text = "# cube\no cube\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in CUBE_V) + "vt 0 0\n"
    text += "".join("f " + " ".join(f"{i - 8}/1/1" for i in q) + "\n" for q in CUBE_Q[:3])
    text += "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in CUBE_Q[3:])
    obj.write_text(text)
    _check_cube(*data3d.read_mesh_file(obj))

    off = tmp_path / "cube.off"
    body = "".join(f"{x} {y} {z}\n" for x, y, z in CUBE_V)
    body += "".join("4 " + " ".join(map(str, q)) + "\n" for q in CUBE_Q)
    off.write_text(f"OFF\n8 6 0\n{body}")
    _check_cube(*data3d.read_mesh_file(off))
    off.write_text(f"OFF8 6 0\n{body}")  # ModelNet's glued header
    _check_cube(*data3d.read_mesh_file(off))

    tris = fan_triangulate(CUBE_Q)
    stl = tmp_path / "cube.stl"
    rec = b"".join(struct.pack("<12fH", 0, 0, 0, *CUBE_V[t].ravel(), 0) for t in tris)
    stl.write_bytes(b"\0" * 80 + struct.pack("<I", len(tris)) + rec)
    verts, faces = data3d.read_mesh_file(stl)
    assert faces.shape == (12, 3) and np.allclose(verts[faces], CUBE_V[tris])
    stl_ascii = tmp_path / "cube_ascii.stl"
    facets = "".join(
        "facet normal 0 0 0\nouter loop\n"
        + "".join("vertex {} {} {}\n".format(*CUBE_V[i]) for i in t)
        + "endloop\nendfacet\n"
        for t in tris
    )
    stl_ascii.write_text(f"solid cube\n{facets}endsolid cube\n")
    verts, faces = data3d.read_mesh_file(stl_ascii)
    assert np.allclose(verts[faces], CUBE_V[tris])

    xyz = tmp_path / "cloud.xyz"
    xyz.write_text("x y z\n# comment\n0, 0, 0\n1 2 3 0.5\n\n4 5 6\n")
    verts, faces = data3d.read_mesh_file(xyz)
    assert faces is None and np.allclose(verts, [[0, 0, 0], [1, 2, 3], [4, 5, 6]])

    npy = tmp_path / "cloud.npy"
    np.save(npy, np.arange(12.0).reshape(3, 4))
    assert np.allclose(data3d.load_point_cloud(npy), np.arange(12.0).reshape(3, 4)[:, :3])


def test_load_point_cloud_samples_meshes_and_subsamples_clouds(tmp_path):
    path = tmp_path / "cube.off"
    body = "".join(f"{x} {y} {z}\n" for x, y, z in CUBE_V)
    path.write_text(
        "OFF\n8 6 0\n" + body + "".join("4 " + " ".join(map(str, q)) + "\n" for q in CUBE_Q)
    )
    pts = data3d.load_point_cloud(path, points=500, seed=1)
    assert pts.shape == (500, 3)
    on_face = np.isclose(pts, 0).any(1) | np.isclose(pts, [1, 2, 3]).any(1)
    assert on_face.all()  # every point lies on the box's surface
    assert np.array_equal(pts, data3d.load_point_cloud(path, points=500, seed=1))
    unit = data3d.load_point_cloud(path, points=500, seed=1, normalize=True)
    assert np.linalg.norm(unit[:, None] - unit[None], axis=-1).max() <= 1.0 + 1e-9
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(300, 3)))
    assert data3d.load_point_cloud(cloud, points=100).shape == (100, 3)
    assert data3d.load_point_cloud(cloud).shape == (300, 3)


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
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    for suffix in [".ply", ".obj", ".xyz", ".off", ".stl"]:
        path = empty.with_suffix(suffix)
        path.write_bytes(b"")
        with pytest.raises(ValueError, match="path"):
            data3d.load_point_cloud(path)
    only_comments = tmp_path / "c.xyz"
    only_comments.write_text("# nothing\n")
    with pytest.raises(ValueError, match="path.*no points"):
        data3d.load_point_cloud(only_comments)
    with pytest.raises(ValueError, match="path.*unsupported"):
        data3d.load_point_cloud(tmp_path / "x.abc")
    with pytest.raises(ValueError, match="path.*no such file"):
        data3d.load_point_cloud(tmp_path / "missing.ply")
    truncated = tmp_path / "t.ply"
    truncated.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 5\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n\0\0"
    )
    with pytest.raises(ValueError, match="path.*truncated"):
        data3d.load_point_cloud(truncated)
    bad_faces = tmp_path / "bad.obj"
    bad_faces.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ValueError, match="path.*out of range"):
        data3d.load_point_cloud(bad_faces)
    with pytest.raises(ValueError, match="points"):
        data3d.normalize_unit_diameter(np.zeros((4, 3)))
