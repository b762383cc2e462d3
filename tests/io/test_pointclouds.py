"""Readers of users' point-cloud and mesh files (diffreg_plugin.io.pointclouds)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from diffreg_plugin.io.pointclouds import (
    fan_triangulate,
    load_point_cloud,
    normalize_unit_diameter,
    read_mesh_file,
)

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
    _check_cube(*read_mesh_file(ascii_path))
    for order in "<>":
        for varied in (False, True):
            path = tmp_path / f"cube_{order == '<'}_{varied}.ply"
            _write_ply_binary(path, order, varied)
            _check_cube(*read_mesh_file(path))
    # ASCII rows of different lengths, and a face element with an extra scalar property.
    mixed = tmp_path / "cube_mixed.ply"
    tris = fan_triangulate(CUBE_Q[:1])
    lines = lines[:6] + [f"element face {len(CUBE_Q) + 1}"]
    lines += ["property list uchar int vertex_indices", "property uchar flag", "end_header"]
    lines += [" ".join(map(str, v)) for v in CUBE_V]
    lines += ["3 " + " ".join(map(str, t)) + " 1" for t in tris]
    lines += ["4 " + " ".join(map(str, q)) + " 0" for q in CUBE_Q[1:]]
    mixed.write_text("\n".join(lines) + "\n")
    _check_cube(*read_mesh_file(mixed))
    # A PLY with vertices only is a point cloud.
    cloud = tmp_path / "cloud.ply"
    cloud.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 2 3\n"
    )
    verts, faces = read_mesh_file(cloud)
    assert faces is None and np.allclose(verts, [[0, 0, 0], [1, 2, 3]])


def test_obj_off_stl_xyz_npy(tmp_path):
    obj = tmp_path / "cube.obj"
    text = "# cube\no cube\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in CUBE_V) + "vt 0 0\n"
    text += "".join("f " + " ".join(f"{i - 8}/1/1" for i in q) + "\n" for q in CUBE_Q[:3])
    text += "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in CUBE_Q[3:])
    obj.write_text(text)
    _check_cube(*read_mesh_file(obj))

    off = tmp_path / "cube.off"
    body = "".join(f"{x} {y} {z}\n" for x, y, z in CUBE_V)
    body += "".join("4 " + " ".join(map(str, q)) + "\n" for q in CUBE_Q)
    off.write_text(f"OFF\n8 6 0\n{body}")
    _check_cube(*read_mesh_file(off))
    off.write_text(f"OFF8 6 0\n{body}")  # ModelNet's glued header
    _check_cube(*read_mesh_file(off))

    tris = fan_triangulate(CUBE_Q)
    stl = tmp_path / "cube.stl"
    rec = b"".join(struct.pack("<12fH", 0, 0, 0, *CUBE_V[t].ravel(), 0) for t in tris)
    stl.write_bytes(b"\0" * 80 + struct.pack("<I", len(tris)) + rec)
    verts, faces = read_mesh_file(stl)
    assert faces.shape == (12, 3) and np.allclose(verts[faces], CUBE_V[tris])
    stl_ascii = tmp_path / "cube_ascii.stl"
    facets = "".join(
        "facet normal 0 0 0\nouter loop\n"
        + "".join("vertex {} {} {}\n".format(*CUBE_V[i]) for i in t)
        + "endloop\nendfacet\n"
        for t in tris
    )
    stl_ascii.write_text(f"solid cube\n{facets}endsolid cube\n")
    verts, faces = read_mesh_file(stl_ascii)
    assert np.allclose(verts[faces], CUBE_V[tris])

    xyz = tmp_path / "cloud.xyz"
    xyz.write_text("x y z\n# comment\n0, 0, 0\n1 2 3 0.5\n\n4 5 6\n")
    verts, faces = read_mesh_file(xyz)
    assert faces is None and np.allclose(verts, [[0, 0, 0], [1, 2, 3], [4, 5, 6]])

    npy = tmp_path / "cloud.npy"
    np.save(npy, np.arange(12.0).reshape(3, 4))
    assert np.allclose(load_point_cloud(npy), np.arange(12.0).reshape(3, 4)[:, :3])


def test_load_point_cloud_samples_meshes_and_subsamples_clouds(tmp_path):
    path = tmp_path / "cube.off"
    body = "".join(f"{x} {y} {z}\n" for x, y, z in CUBE_V)
    path.write_text(
        "OFF\n8 6 0\n" + body + "".join("4 " + " ".join(map(str, q)) + "\n" for q in CUBE_Q)
    )
    pts = load_point_cloud(path, points=500, seed=1)
    assert pts.shape == (500, 3)
    on_face = np.isclose(pts, 0).any(1) | np.isclose(pts, [1, 2, 3]).any(1)
    assert on_face.all()  # every point lies on the box's surface
    assert np.array_equal(pts, load_point_cloud(path, points=500, seed=1))
    unit = load_point_cloud(path, points=500, seed=1, normalize=True)
    assert np.linalg.norm(unit[:, None] - unit[None], axis=-1).max() <= 1.0 + 1e-9
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(300, 3)))
    assert load_point_cloud(cloud, points=100).shape == (100, 3)
    assert load_point_cloud(cloud).shape == (300, 3)


def test_bad_files_raise_naming_the_path(tmp_path):
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    for suffix in [".ply", ".obj", ".xyz", ".off", ".stl"]:
        path = empty.with_suffix(suffix)
        path.write_bytes(b"")
        with pytest.raises(ValueError, match="path"):
            load_point_cloud(path)
    only_comments = tmp_path / "c.xyz"
    only_comments.write_text("# nothing\n")
    with pytest.raises(ValueError, match="path.*no points"):
        load_point_cloud(only_comments)
    with pytest.raises(ValueError, match="path.*unsupported"):
        load_point_cloud(tmp_path / "x.abc")
    with pytest.raises(ValueError, match="path.*no such file"):
        load_point_cloud(tmp_path / "missing.ply")
    truncated = tmp_path / "t.ply"
    truncated.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 5\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n\0\0"
    )
    with pytest.raises(ValueError, match="path.*truncated"):
        load_point_cloud(truncated)
    bad_faces = tmp_path / "bad.obj"
    bad_faces.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ValueError, match="path.*out of range"):
        load_point_cloud(bad_faces)
    with pytest.raises(ValueError, match="points"):
        normalize_unit_diameter(np.zeros((4, 3)))
