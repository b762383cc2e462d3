"""Mesh headers and image files are checked before they are trusted (sizes, counts, formats)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from diffreg_plugin import cli
from diffreg_plugin.io import images
from diffreg_plugin.io.pointclouds import read_mesh_file

PLY_XYZ = "property float x\nproperty float y\nproperty float z\nend_header\n"


@pytest.mark.parametrize(
    "name, data, message",
    [
        ("neg.ply", ("ply\nformat binary_little_endian 1.0\nelement vertex -1\n" + PLY_XYZ).encode()
         + struct.pack("<3f", 1, 2, 3), "declares -1 'vertex' elements, but a count cannot"),
        ("huge.ply", ("ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n"
                      + PLY_XYZ).encode() + struct.pack("<3f", 1, 2, 3), "holds only 12 bytes"),
        ("huge_ascii.ply", ("ply\nformat ascii 1.0\nelement vertex 99999\n" + PLY_XYZ
                            + "1 2 3\n").encode(), "declares 99999 'vertex' elements"),
        ("header.ply", b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n",
         "line 3: malformed PLY header line"),
        ("neg.off", b"OFF\n-5 0 0\n1 2 3\n", "declares -5 vertices"),
        ("huge.off", b"OFF\n99999999 0 0\n1 2 3\n", "the file has 1 data lines"),
        ("vertex.obj", b"v 1 2 3\nv 1 2\n", "line 2: malformed OBJ line 'v 1 2'"),
        ("face.obj", b"v 1 2 3\nf 1 x 3\n", "line 2: malformed OBJ line 'f 1 x 3'"),
        ("vertex.off", b"OFF\n3 1 0\n0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n", "line 4: malformed OFF"),
        ("face.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 q\n", "line 6: malformed OFF"),
        ("data.xyz", b"x y z\n1 2 3\n4 5 6\n7 8 abc\n", "line 4: not three numbers"),
        ("short.xyz", b"1 2 3\n4 5\n", "line 2: expected x y z"),
    ],
)  # fmt: skip
def test_mesh_headers_and_parse_errors_name_the_file(tmp_path, name, data, message):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(ValueError, match=message) as info:
        read_mesh_file(path)
    assert str(path) in str(info.value)
    assert cli.main(["register", str(path), str(path)]) == 2  # one line, exit 2


def _save(tmp_path, array, mode=None, name="img.png"):
    from PIL import Image

    image = Image.fromarray(array, mode=mode) if mode else Image.fromarray(array)
    path = tmp_path / name
    image.save(path)
    return path


def test_16_bit_and_signed_images_use_their_real_range(tmp_path):
    ramp = np.linspace(0, 65535, 64 * 48).reshape(48, 64).astype(np.uint16)
    image, _ = images.load_image(_save(tmp_path, ramp), "IMG0", 0)
    assert abs(float(image.max()) - 1.0) < 1e-6 and float(image.min()) == 0.0
    assert len(np.unique(image.numpy().round(4))) > 1000  # not saturated at 255 / 65535
    signed = np.linspace(-70000, 70000, 64 * 48).reshape(48, 64).astype(np.int32)
    image, _ = images.load_image(_save(tmp_path, signed, "I", name="s.tif"), "IMG0", 0)
    assert float(image.min()) == 0.0 and abs(float(image.max()) - 1.0) < 1e-6
    assert 0.45 < float(image[0, 24, 32]) < 0.55  # the middle of the range, not clipped


def test_huge_images_are_refused_from_the_header(tmp_path, monkeypatch):
    path = _save(tmp_path, np.zeros((48, 64), dtype=np.uint8))
    monkeypatch.setattr(images, "MAX_PIXELS", 1000)
    with pytest.raises(ValueError, match="is 64 x 48 = 0 megapixels; images above 0 megapix"):
        images.load_image(path, "IMG0", 0)
    from PIL import Image

    monkeypatch.setattr(images, "MAX_PIXELS", 10**12)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100)  # PIL's own bomb guard: 2x -> error
    with pytest.raises(ValueError, match="IMG0: .* is not a readable image"):
        images.load_image(path, "IMG0", 0)


# ----- registration numerics (class 5) -------------------------------------------------------
@pytest.fixture(scope="module")
def view():
    from diffreg_plugin.bench.data import pairs3d

    mesh = pairs3d.load_mesh(pairs3d.available_meshes()[0])
    return pairs3d.sample_surface(mesh.vertices, mesh.faces, 600, seed=0)


@pytest.mark.parametrize("unit", [1.0, 1e20, 1e200, 1e-200])
def test_register_a_cloud_onto_itself_in_any_unit(view, unit):
    from diffreg_plugin.pipelines.registration import register_clouds

    cloud = view * unit + 3.0 * unit
    result = register_clouds(cloud, cloud.copy(), seed=0)
    assert result["valid"], result["message"]
    T = result["transform"]
    assert np.isfinite(T).all() and np.abs(T[:3, :3] - np.eye(3)).max() < 0.05
    assert np.abs(T[:3, 3]).max() < 0.05 * unit * 3.5
    assert np.isfinite(result["src_corr"]).all()


def test_duplicate_points_register_like_the_distinct_cloud(view):
    from diffreg_plugin.pipelines.registration import register_clouds

    repeated = np.concatenate([view, np.repeat(view[:5], 4000, axis=0)])  # 20000 copies of 5
    result = register_clouds(repeated, repeated.copy(), seed=0)
    distinct = register_clouds(view, view.copy(), seed=0)
    assert result["valid"], result["message"]
    assert np.abs(result["transform"][:3, :3] - np.eye(3)).max() < 0.05
    # before the fix the copies crowded the subsample: 17 correspondences against 62
    assert len(result["score"]) >= 0.8 * len(distinct["score"])
