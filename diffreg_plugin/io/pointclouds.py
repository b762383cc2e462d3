"""Readers of users' point-cloud and mesh files (numpy only; scipy for the diameter).

:func:`load_point_cloud` reads PLY (ASCII, binary little/big endian), OBJ, OFF, STL (ASCII,
binary), XYZ/TXT/PTS/CSV and NPY, sampling the surface of files that hold faces;
:func:`read_mesh_file` returns the vertices and faces as stored; :func:`normalize_unit_diameter`
scales a cloud to object diameter = 1 (the unit the shipped weights were trained in).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from diffreg_plugin._checks import check_int

__all__ = [
    "CLOUD_SUFFIXES",
    "MESH_SUFFIXES",
    "load_point_cloud",
    "normalize_unit_diameter",
    "read_mesh_file",
    "sample_surface",
]

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")
CLOUD_SUFFIXES = (".xyz", ".txt", ".pts", ".csv", ".npy")


def scipy_spatial():
    """scipy.spatial, imported on first use (scipy is not a core dependency)."""
    try:
        import scipy.spatial
    except ImportError as err:
        raise ImportError(
            "diffreg_plugin.io.pointclouds needs scipy: install the 'bench3d' extra "
            f"(pip install 'diffreg-plugin[bench3d]') or pip install scipy ({err})"
        ) from err
    return scipy.spatial


def check_points(name: str, points: object, minimum: int = 0) -> np.ndarray:
    """``points`` as a finite (N, 3) float64 array of at least ``minimum`` points; else an error
    naming ``name``."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected an (N, 3) array, got {type(points).__name__}") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an array of shape (N, 3), got {arr.shape}")
    if len(arr) < minimum:
        raise ValueError(f"{name}: expected at least {minimum} points, got {len(arr)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or Inf values")
    return arr


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def fan_triangulate(polygons: Sequence[Sequence[int]]) -> np.ndarray:
    """Split polygons (vertex index lists) into triangles (F, 3) by fans around the first vertex."""
    tris = [(p[0], p[k], p[k + 1]) for p in polygons for k in range(1, len(p) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


class _PlyCursor:
    """Sequential reader over a PLY body, ASCII tokens or binary bytes."""

    def __init__(self, data: bytes, offset: int, fmt: str) -> None:
        self.ascii = fmt == "ascii"
        self.order = ">" if fmt == "binary_big_endian" else "<"
        self.data = data
        self.tokens = data[offset:].split() if self.ascii else None
        self.pos = 0 if self.ascii else offset

    def scalars(self, types: Sequence[str], count: int) -> np.ndarray:
        """``count`` rows of scalar properties as float64 (count, len(types))."""
        width = len(types)
        if self.ascii:
            flat = self.tokens[self.pos : self.pos + count * width]
            if len(flat) != count * width:
                raise EOFError
            self.pos += count * width
            return np.asarray(flat, dtype=np.float64).reshape(count, width)
        dtype = np.dtype([(f"p{j}", self.order + t) for j, t in enumerate(types)])
        if self.pos + count * dtype.itemsize > len(self.data):
            raise EOFError
        rec = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += count * dtype.itemsize
        return np.stack([rec[f"p{j}"].astype(np.float64) for j in range(width)], axis=1)

    def uniform_lists(self, ctype: str, itype: str, count: int) -> Optional[np.ndarray]:
        """``count`` lists that all have the first one's length as (count, n), else None."""
        if count == 0:
            return np.zeros((0, 3), dtype=np.int64)
        if self.ascii:
            if self.pos >= len(self.tokens):
                raise EOFError
            n = int(self.tokens[self.pos])
            flat = self.tokens[self.pos : self.pos + count * (n + 1)]
            if len(flat) != count * (n + 1):
                return None
            block = np.asarray(flat, dtype=np.int64).reshape(count, n + 1)
            if not (block[:, 0] == n).all():
                return None
            self.pos += count * (n + 1)
            return block[:, 1:]
        ct = np.dtype(self.order + ctype)
        if self.pos + ct.itemsize > len(self.data):
            raise EOFError
        n = int(np.frombuffer(self.data, dtype=ct, count=1, offset=self.pos)[0])
        dtype = np.dtype([("n", ct), ("v", self.order + itype, (n,))])
        if self.pos + count * dtype.itemsize > len(self.data):
            return None
        rec = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        if not (rec["n"] == n).all():
            return None
        self.pos += count * dtype.itemsize
        return rec["v"].astype(np.int64).reshape(count, n)

    def one_scalar(self, t: str) -> float:
        if self.ascii:
            self.pos += 1
            return float(self.tokens[self.pos - 1])
        dt = np.dtype(self.order + t)
        if self.pos + dt.itemsize > len(self.data):
            raise EOFError
        value = np.frombuffer(self.data, dtype=dt, count=1, offset=self.pos)[0]
        self.pos += dt.itemsize
        return float(value)

    def one_list(self, ctype: str, itype: str) -> List[int]:
        if self.ascii:
            n = int(self.tokens[self.pos])
            values = [int(float(v)) for v in self.tokens[self.pos + 1 : self.pos + 1 + n]]
            self.pos += 1 + n
            return values
        n = int(self.one_scalar(ctype))
        it = np.dtype(self.order + itype)
        if self.pos + n * it.itemsize > len(self.data):
            raise EOFError
        values = np.frombuffer(self.data, dtype=it, count=n, offset=self.pos).tolist()
        self.pos += n * it.itemsize
        return [int(v) for v in values]


def _read_ply(path: Path, data: bytes) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"path: {path} is not a PLY file (no 'ply' magic or 'end_header')")
    # The body starts after the header's last newline ("\n" or "\r\n"); binary data may begin
    # with any byte, so nothing else is skipped.
    newline = data.find(b"\n", end)
    body = len(data) if newline < 0 else newline + 1
    fmt: Optional[str] = None
    elements: List[Tuple[str, int, List[Tuple[str, ...]]]] = []
    for number, raw in enumerate(data[:end].decode("latin-1").splitlines(), 1):
        tok = raw.split()
        if not tok or tok[0] in ("ply", "comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append((tok[1], int(tok[2]), []))
            elif tok[0] == "property" and tok[1] == "list":
                elements[-1][2].append(("list", tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            elif tok[0] == "property":
                elements[-1][2].append(("scalar", tok[2], _PLY_TYPES[tok[1]]))
        except (IndexError, KeyError, ValueError):
            raise ValueError(
                f"path: {path}: line {number}: malformed PLY header line {raw.strip()!r}"
            ) from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"path: {path}: unsupported PLY format {fmt!r}")
    room = len(data) - body  # every element takes at least one byte, in any format
    for name, count, _ in elements:
        if count < 0 or count > room:
            raise ValueError(
                f"path: {path}: the PLY header declares {count} {name!r} elements, but "
                + (
                    "a count cannot be negative"
                    if count < 0
                    else f"the body holds only {room} bytes: "
                    "the file is truncated or its header is wrong"
                )
            )
    cursor = _PlyCursor(data, body, fmt)
    vertices: Optional[np.ndarray] = None
    faces: Optional[np.ndarray] = None
    try:
        for name, count, props in elements:
            values: Dict[str, object] = {}
            if all(p[0] == "scalar" for p in props):
                block = cursor.scalars([p[2] for p in props], count)
                values = {p[1]: block[:, j] for j, p in enumerate(props)}
            else:
                block = None
                if len(props) == 1:
                    block = cursor.uniform_lists(props[0][2], props[0][3], count)
                if block is not None:
                    values = {props[0][1]: block}
                else:  # general rows: mixed scalars and lists, or polygons of varied sizes
                    rows: Dict[str, list] = {p[1]: [] for p in props}
                    for _ in range(count):
                        for p in props:
                            item = (
                                cursor.one_scalar(p[2])
                                if p[0] == "scalar"
                                else cursor.one_list(p[2], p[3])
                            )
                            rows[p[1]].append(item)
                    values = dict(rows)
            if name == "vertex":
                if not all(k in values for k in "xyz"):
                    raise ValueError(f"path: {path}: PLY vertex element lacks x, y or z")
                vertices = np.stack([np.asarray(values[k], dtype=np.float64) for k in "xyz"], 1)
            elif name == "face":
                key = next((k for k in ("vertex_indices", "vertex_index") if k in values), None)
                if key is not None:
                    polys = values[key]
                    if isinstance(polys, np.ndarray) and polys.shape[1] == 3:
                        faces = polys.astype(np.int64)
                    else:
                        faces = fan_triangulate([list(p) for p in polys])  # type: ignore[union-attr]
    except (EOFError, IndexError, struct.error):
        raise ValueError(
            f"path: {path}: PLY body is truncated or does not match its header"
        ) from None
    if vertices is None:
        raise ValueError(f"path: {path}: PLY file has no vertex element")
    return vertices, faces


def _read_obj(path: Path, text: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    verts: List[List[float]] = []
    polys: List[List[int]] = []
    for number, line in enumerate(text.splitlines(), 1):
        try:
            if line.startswith("v "):
                parts = line.split()
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif line.startswith("f "):
                idx = []
                for ref in line.split()[1:]:
                    k = int(ref.split("/")[0])
                    idx.append(k - 1 if k > 0 else len(verts) + k)  # 1-based; negative = relative
                polys.append(idx)
        except (IndexError, ValueError):
            raise ValueError(
                f"path: {path}: line {number}: malformed OBJ line {line.strip()!r}"
            ) from None
    vertices = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    return vertices, (fan_triangulate(polys) if polys else None)


def _read_off(path: Path, text: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    numbered = [(k, ln.split("#")[0].strip()) for k, ln in enumerate(text.splitlines(), 1)]
    numbered = [(k, ln) for k, ln in numbered if ln]
    lines = [ln for _, ln in numbered]
    if not lines or not lines[0].upper().startswith("OFF"):
        raise ValueError(f"path: {path} is not an OFF file (no 'OFF' header)")
    # Some files (ModelNet) glue the counts onto the header: "OFF490 518 0".
    head = lines[0][3:].split()
    rest = lines[1:]
    if not head:
        head, rest = rest[0].split(), rest[1:]
    current = (0, "")  # the data line being parsed, for the error message
    try:
        nv, nf = int(head[0]), int(head[1])
        if nv < 0 or nf < 0 or nv + nf > len(rest):
            raise ValueError(
                f"path: {path}: the OFF header declares {nv} vertices and {nf} faces, but the "
                f"file has {len(rest)} data lines"
            )
        first = len(lines) - len(rest)  # index of the first data line in ``numbered``
        rows = []
        for k, ln in enumerate(rest[:nv]):
            current = numbered[first + k]
            values = ln.split()[:3]
            if len(values) < 3:
                raise ValueError("expected x y z")
            rows.append([float(v) for v in values])
        verts = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
        polys = []
        for k, ln in enumerate(rest[nv : nv + nf]):
            current = numbered[first + nv + k]
            parts = ln.split()
            n = int(parts[0])
            polys.append([int(v) for v in parts[1 : 1 + n]])
    except (IndexError, ValueError) as err:
        if str(err).startswith("path:"):
            raise
        where = f"line {current[0]}: " if current[0] else ""
        raise ValueError(f"path: {path}: {where}malformed OFF file ({err})") from None
    if len(verts) != nv:
        raise ValueError(f"path: {path}: OFF file is truncated ({len(verts)} of {nv} vertices)")
    return verts, (fan_triangulate(polys) if polys else None)


def _read_stl(path: Path, data: bytes) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    if len(data) >= 84:
        n = struct.unpack("<I", data[80:84])[0]
        if len(data) == 84 + 50 * n:  # binary: 12 floats + 2 bytes per facet
            dtype = np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])
            rec = np.frombuffer(data, dtype=dtype, count=n, offset=84)
            verts = rec["v"].reshape(-1, 3).astype(np.float64)
            return verts, np.arange(3 * n, dtype=np.int64).reshape(n, 3)
    text = data.decode("latin-1")
    if not text.lstrip().lower().startswith("solid"):
        raise ValueError(f"path: {path} is neither a binary nor an ASCII STL file")
    verts_l = [ln.split()[1:4] for ln in text.splitlines() if ln.strip().startswith("vertex")]
    try:
        verts = np.asarray(verts_l, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise ValueError(f"path: {path}: malformed ASCII STL vertex line") from None
    n = len(verts) // 3
    return verts[: 3 * n], np.arange(3 * n, dtype=np.int64).reshape(n, 3)


def _read_xyz(path: Path, text: str) -> np.ndarray:
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        parts = line.split("#")[0].replace(",", " ").replace(";", " ").split()
        if len(parts) < 3:
            if rows and parts:  # a short line inside the data (blank lines pass)
                raise ValueError(f"path: {path}: line {number}: expected x y z, got {line!r}")
            continue  # blank, comment, or a PTS point count
        try:
            rows.append([float(parts[0]), float(parts[1]), float(parts[2])])
        except ValueError:
            if rows:  # before the data a line such as "x y z" is a header; after, an error
                raise ValueError(
                    f"path: {path}: line {number}: not three numbers: {line.strip()!r}"
                ) from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def read_mesh_file(path: Union[str, Path]) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Read the vertices, and faces where the format has them, of a mesh or point-cloud file.

    Formats (by suffix, case-insensitive): ``.ply`` (ASCII, binary little or big endian; other
    elements and properties are skipped), ``.obj`` (``v``/``f`` records, negative indices),
    ``.off``, ``.stl`` (binary or ASCII), ``.xyz``/``.txt``/``.pts``/``.csv`` (the first three
    numeric columns of each line) and ``.npy`` (an (P, >= 3) array; the first 3 columns).
    Polygons are split into triangle fans.

    Args:
        path: the file.

    Returns:
        ``(vertices, faces)``: (V, 3) float64 in the file's units, and (F, 3) int64 vertex
        indices or None for point clouds.

    Raises:
        ValueError: naming ``path`` for a missing, empty, malformed or unsupported file, face
            indices out of range, or non-finite coordinates.
    """
    if not isinstance(path, (str, Path)):
        raise TypeError(f"path: expected a str or pathlib.Path, got {type(path).__name__}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES + CLOUD_SUFFIXES:
        raise ValueError(
            f"path: unsupported file type {suffix!r} ({path}); "
            f"supported: {', '.join(MESH_SUFFIXES + CLOUD_SUFFIXES)}"
        )
    if not path.is_file():
        raise ValueError(f"path: no such file: {path}")
    faces: Optional[np.ndarray] = None
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise ValueError(f"path: {path}: not a readable .npy array ({err})") from None
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise ValueError(f"path: {path}: expected an array of shape (P, >= 3), got {arr.shape}")
        vertices = np.asarray(arr[:, :3], dtype=np.float64)
    else:
        data = path.read_bytes()
        if not data.strip():
            raise ValueError(f"path: {path} is empty")
        if suffix == ".ply":
            vertices, faces = _read_ply(path, data)
        elif suffix == ".stl":
            vertices, faces = _read_stl(path, data)
        elif suffix == ".obj":
            vertices, faces = _read_obj(path, data.decode("latin-1"))
        elif suffix == ".off":
            vertices, faces = _read_off(path, data.decode("latin-1"))
        else:
            vertices = _read_xyz(path, data.decode("latin-1"))
    if len(vertices) == 0:
        raise ValueError(f"path: {path} contains no points")
    if not np.isfinite(vertices).all():
        raise ValueError(f"path: {path}: contains NaN or Inf coordinates")
    if faces is not None:
        if len(faces) == 0:
            faces = None
        elif faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"path: {path}: face indices out of range [0, {len(vertices)})")
    return vertices, faces


def as_rng(seed: Union[int, np.random.Generator], name: str = "seed") -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(check_int(name, seed, 0))


def _diameter(points: np.ndarray) -> float:
    """Largest distance between two of ``points`` (exact up to 4096 hull vertices)."""
    cand = points
    if len(points) >= 5:
        spatial = scipy_spatial()
        try:
            cand = points[spatial.ConvexHull(points).vertices]
        except (getattr(spatial, "QhullError", RuntimeError), ValueError):
            cand = points  # flat or degenerate sets: qhull refuses them; use all points
    if len(cand) > 4096:  # deterministic thinning keeps the cost bounded
        cand = cand[:: int(math.ceil(len(cand) / 4096))]
    best = 0.0
    for start in range(0, len(cand), 512):
        block = cand[start : start + 512]
        d2 = ((block[:, None, :] - cand[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return math.sqrt(best)


def normalize_unit_diameter(points: np.ndarray) -> Tuple[np.ndarray, np.ndarray, float]:
    """Centre points on their bounding-box centre and scale them to diameter 1.

    Args:
        points: (P, 3) points in any unit.

    Returns:
        ``(normalized, center, scale)``: (P, 3) float64 with ``normalized = (points - center) /
        scale``, whose largest pairwise distance is 1 ("object diameter = 1"); ``center`` (3,);
        ``scale`` the original diameter.

    Raises:
        ValueError: naming ``points`` for a wrong shape, non-finite values or coincident points.
    """
    pts = check_points("points", points)
    if len(pts) == 0:
        raise ValueError("points: expected at least one point, got an empty array")
    center = 0.5 * (pts.min(0) + pts.max(0))
    scale = _diameter(pts - center)
    if not scale > 0:
        raise ValueError("points: all points coincide; the diameter is 0")
    return (pts - center) / scale, center, scale


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: Union[int, np.random.Generator] = 0
) -> np.ndarray:
    """Sample points uniformly on a triangle mesh's surface (area-weighted).

    Args:
        vertices: (V, 3) vertex positions.
        faces: (F, 3) integer vertex indices.
        n: number of points.
        seed: an int seed or a ``np.random.Generator`` (advanced in place).

    Returns:
        (n, 3) float64 points on the surface, in the unit of ``vertices``.

    Raises:
        ValueError: naming the argument for bad shapes, out-of-range indices or zero area.
    """
    verts = check_points("vertices", vertices)
    tri = np.asarray(faces)
    if tri.ndim != 2 or tri.shape[1] != 3 or not np.issubdtype(tri.dtype, np.integer):
        raise ValueError(f"faces: expected an integer array of shape (F, 3), got {tri.shape}")
    if len(tri) and (tri.min() < 0 or tri.max() >= len(verts)):
        raise ValueError(f"faces: indices out of range [0, {len(verts)})")
    n = check_int("n", n, 0)
    rng = as_rng(seed)
    a, b, c = verts[tri[:, 0]], verts[tri[:, 1]], verts[tri[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError("faces: the mesh has zero surface area")
    cdf = np.cumsum(area) / total
    face = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(tri) - 1)
    u, v = rng.random(n), rng.random(n)
    su = np.sqrt(u)  # the square-root trick makes the barycentric draw uniform on the triangle
    w0, w1, w2 = 1.0 - su, su * (1.0 - v), su * v
    return w0[:, None] * a[face] + w1[:, None] * b[face] + w2[:, None] * c[face]


def load_point_cloud(
    path: Union[str, Path],
    points: Optional[int] = None,
    seed: int = 0,
    normalize: bool = False,
) -> np.ndarray:
    """Load a point cloud, or sample the surface of a mesh, from a file.

    Args:
        path: a PLY, OBJ, OFF, STL, XYZ/TXT/PTS/CSV or NPY file (see :func:`read_mesh_file`).
        points: for a mesh, the number of surface points (default 20000, area-weighted); for a
            cloud, keep a random subset of this many points (all points when None or when the
            cloud is smaller).
        seed: seed of the sampling (>= 0).
        normalize: centre and scale the result to object diameter = 1.

    Returns:
        (P, 3) float64 points, in the file's unit unless ``normalize``.

    Raises:
        ValueError: naming ``path`` for a missing, empty, malformed or unsupported file.
    """
    verts, faces = read_mesh_file(path)
    rng = as_rng(seed)
    if points is not None:
        points = check_int("points", points, 1)
    if faces is not None:
        try:
            cloud = sample_surface(verts, faces, 20000 if points is None else points, rng)
        except ValueError:  # zero-area faces: fall back to the vertices
            cloud = verts
    else:
        cloud = verts
    if faces is None and points is not None and points < len(cloud):
        cloud = cloud[rng.choice(len(cloud), points, replace=False)]
    if normalize:
        try:
            cloud = normalize_unit_diameter(cloud)[0]
        except ValueError as err:
            raise ValueError(f"path: {path}: {err}") from None
    return cloud
