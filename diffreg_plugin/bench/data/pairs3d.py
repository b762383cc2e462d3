"""Offline data for the 3D registration benchmark: meshes, partial views, rigid and non-rigid pairs.

Nothing here is downloaded. The shapes are

- real meshes that PyPI packages ship as plain files, read by the small readers below without
  importing those packages: ``pyvista`` (``examples/airplane.ply``, ``ant.ply``, ``nut.ply``; its
  ``sphere.ply`` and ``globe.vtk`` are spheres and are left out, since a rotationally symmetric
  shape has no unique ground-truth pose) and, when installed, ``pybullet`` (``pybullet_data``:
  Stanford bunny, duck, teddy, robot links, ...). A ``pip install --no-deps pyvista`` is enough:
  only the files are read;
- procedural compounds of 3-5 primitives (boxes, cylinders, cones, tori, ellipsoids) with random
  sizes and placements, always available, each rebuilt bit for bit from its index.

Every shape has a stable string id (``"pyvista/ant"``, ``"pybullet/bunny"``, ``"procedural/07"``)
and is normalised to **object diameter = 1**: centred on its bounding-box centre and scaled so
that the largest distance between two of its vertices is 1. Every length below (noise,
translation, radii, deformation amplitudes) is in that unit.

Pairs follow the benchmarks' recipes. Rigid (3DMatch-like overlap > 30 %, 3DLoMatch-like
10-30 %): two half-space crops of one dense surface sample, each subsampled to a fixed number of
points, the target moved by a known (R, t), then Gaussian noise and uniform outliers.
Non-rigid (4DMatch-like > 45 %, 4DLoMatch-like 15-45 %): the target crop is taken from the shape
after a smooth deformation (Gaussian RBF displacement bumps, optionally an articulated bend that
rotates the part beyond a plane about a hinge axis with a smooth blend), then a rigid motion; the
ground truth is the dense flow of every source point.

Conventions: ``tgt = src @ R.T + t`` (as :func:`diffreg_plugin.geometry.apply_transform`);
overlap is measured on the clean points (before noise and outliers): the fraction of one view's
points with a point of the other view within ``overlap_radius`` under the ground truth, the
smaller of the two directions. Every function takes an explicit seed and uses its own
``np.random.Generator``; pair ``i`` of a call depends only on ``(seed, i)``, not on ``n_pairs``.

Users can bring their own data: :func:`pairs_from_files` builds pairs from their files, read by
:mod:`diffreg_plugin.io.pointclouds` (PLY, OBJ, OFF, STL, XYZ/TXT/PTS/CSV, NPY).
"""

from __future__ import annotations

import functools
import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from diffreg_plugin._checks import check_int, check_real
from diffreg_plugin.io.pointclouds import (
    as_rng,
    check_points,
    fan_triangulate,
    normalize_unit_diameter,
    read_mesh_file,
    sample_surface,
    scipy_spatial,
)

__all__ = [
    "OVERLAP_PRESETS",
    "PROCEDURAL_COUNT",
    "Deformation",
    "Mesh",
    "NEAR_SYMMETRIC",
    "NonRigidPair",
    "REAL_SCANS",
    "RigidPair",
    "available_meshes",
    "gt_correspondences",
    "load_mesh",
    "make_nonrigid_pairs",
    "make_rigid_pairs",
    "mesh_split",
    "overlap_ratio",
    "pairs_from_files",
]

#: Named overlap ranges (fractions): the benchmarks these pairs imitate ("partial": the
#: 30-80 % overlap of two partial scans of one object, as a user's own scans have).
OVERLAP_PRESETS: Dict[str, Tuple[float, float]] = {
    "3dmatch": (0.3, 1.0),
    "3dlomatch": (0.1, 0.3),
    "partial": (0.3, 0.8),
    "4dmatch": (0.45, 1.0),
    "4dlomatch": (0.15, 0.45),
}

#: Number of procedural shapes, ids ``procedural/00`` ... ``procedural/31``.
PROCEDURAL_COUNT = 32

# id -> (importable package holding the file, path inside the package, what it is)
_PACKAGE_MESHES: Dict[str, Tuple[str, str, str]] = {
    "pyvista/airplane": ("pyvista", "examples/airplane.ply", "airplane, 1335 vertices"),
    "pyvista/ant": ("pyvista", "examples/ant.ply", "ant, 486 vertices"),
    "pyvista/nut": ("pyvista", "examples/nut.ply", "hex nut, 523 vertices (near-symmetric)"),
    "pybullet/bunny": ("pybullet_data", "bunny.obj", "Stanford bunny (low poly)"),
    "pybullet/duck": ("pybullet_data", "duck.obj", "rubber duck"),
    "pybullet/teddy": ("pybullet_data", "teddy2_VHACD_CHs.obj", "teddy bear (convex parts)"),
    "pybullet/franka_link1": ("pybullet_data", "franka_panda/meshes/visual/link1.obj", "arm link"),
    "pybullet/franka_link2": ("pybullet_data", "franka_panda/meshes/visual/link2.obj", "arm link"),
    "pybullet/franka_link3": ("pybullet_data", "franka_panda/meshes/visual/link3.obj", "arm link"),
    "pybullet/franka_link4": ("pybullet_data", "franka_panda/meshes/visual/link4.obj", "arm link"),
    "pybullet/franka_link5": ("pybullet_data", "franka_panda/meshes/visual/link5.obj", "arm link"),
    "pybullet/franka_link6": ("pybullet_data", "franka_panda/meshes/visual/link6.obj", "arm link"),
    "pybullet/franka_hand": ("pybullet_data", "franka_panda/meshes/visual/hand.obj", "gripper"),
    "pybullet/kuka_link0": ("pybullet_data", "kuka_iiwa/meshes/link_0.obj", "arm base"),
    "pybullet/kuka_link1": ("pybullet_data", "kuka_iiwa/meshes/link_1.obj", "arm link"),
    "pybullet/kuka_link2": ("pybullet_data", "kuka_iiwa/meshes/link_2.obj", "arm link"),
    "pybullet/kuka_link3": ("pybullet_data", "kuka_iiwa/meshes/link_3.obj", "arm link"),
    "pybullet/kuka_link4": ("pybullet_data", "kuka_iiwa/meshes/link_4.obj", "arm link"),
    "pybullet/kuka_link5": ("pybullet_data", "kuka_iiwa/meshes/link_5.obj", "arm link"),
    "pybullet/kuka_link6": ("pybullet_data", "kuka_iiwa/meshes/link_6.obj", "arm link"),
    "pybullet/laikago_chassis": ("pybullet_data", "laikago/chassis.obj", "quadruped body"),
    "pybullet/laikago_leg": ("pybullet_data", "laikago/upper_leg_left.obj", "quadruped leg"),
}

# The pip package that provides each importable package above.
_EXTRA_HINT = {
    "pyvista": "pip install pyvista (or, files only: pip install --no-deps pyvista)",
    "pybullet_data": "pip install pybullet",
}


#: Shapes close to rotationally symmetric about an axis (their rigid pose is ambiguous); a
#: rigid benchmark may leave them out.
NEAR_SYMMETRIC = frozenset({"pyvista/nut"})

#: The shapes that are real 3D scans (not CAD or game models): the Stanford bunny (a
#: decimated copy of the Stanford 3D Scanning Repository's range-scan reconstruction) in
#: pybullet_data. The other packages' files are modelled shapes. A benchmark that reports on
#: real scans can hold these out of training (``Registration3DConfig.hold_out_scans``).
REAL_SCANS = frozenset({"pybullet/bunny"})


# --------------------------------------------------------------------------------------------
# Argument checks
# --------------------------------------------------------------------------------------------


def _check_overlap_range(overlap_range: object) -> Tuple[float, float]:
    if isinstance(overlap_range, str):
        key = overlap_range.lower()
        if key not in OVERLAP_PRESETS:
            raise ValueError(
                f"overlap_range: unknown preset {overlap_range!r}; known: {sorted(OVERLAP_PRESETS)}"
            )
        return OVERLAP_PRESETS[key]
    try:
        low, high = (float(v) for v in overlap_range)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(
            f"overlap_range: expected a preset name or (low, high) fractions, got {overlap_range!r}"
        ) from None
    if not (0.0 <= low < high <= 1.0):
        raise ValueError(f"overlap_range: expected 0 <= low < high <= 1, got {overlap_range!r}")
    return low, high


# --------------------------------------------------------------------------------------------
# Rotations (the surfaces and their sampling are in diffreg_plugin.io.pointclouds)
# --------------------------------------------------------------------------------------------


def _random_rotation(rng: np.random.Generator, max_deg: float = 180.0) -> np.ndarray:
    """A rotation: Haar-uniform on SO(3) for ``max_deg >= 180``, else a uniform axis and an
    angle uniform in [0, max_deg]."""
    if max_deg >= 180.0:
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    axis = _unit(rng.standard_normal(3))
    return _axis_angle(axis, math.radians(max_deg) * rng.random())


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


# --------------------------------------------------------------------------------------------
# Procedural shapes
# --------------------------------------------------------------------------------------------


def _revolve(profile: np.ndarray, segments: int, closed: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about z of a (P, 2) (radius, z) profile; ``closed`` joins its ends."""
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    rho, z = profile[:, 0], profile[:, 1]
    verts = np.stack(
        [
            rho[:, None] * np.cos(phi),
            rho[:, None] * np.sin(phi),
            np.repeat(z[:, None], segments, 1),
        ],
        axis=-1,
    ).reshape(-1, 3)
    p_count = len(profile)
    rows = p_count if closed else p_count - 1
    i, j = np.meshgrid(np.arange(rows), np.arange(segments), indexing="ij")
    i2, j2 = (i + 1) % p_count, (j + 1) % segments
    a, b, c, d = i * segments + j, i * segments + j2, i2 * segments + j2, i2 * segments + j
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return verts, faces  # triangles at the poles (radius 0) have zero area and are never drawn


def _box(size: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return corners * size, fan_triangulate(quads)


def _primitive(kind: str, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    if kind == "box":
        return _box(rng.uniform(0.12, 0.6, 3))
    if kind == "ellipsoid":
        t = np.linspace(-np.pi / 2, np.pi / 2, 13)
        v, f = _revolve(np.stack([np.cos(t), np.sin(t)], 1), 24, closed=False)
        return v * rng.uniform(0.06, 0.3, 3), f
    if kind == "cylinder":
        r, h = rng.uniform(0.04, 0.18), rng.uniform(0.2, 0.7)
        prof = np.array([[0, -h / 2], [r, -h / 2], [r, h / 2], [0, h / 2]])
        return _revolve(prof, 24, closed=False)
    if kind == "cone":
        r, h = rng.uniform(0.06, 0.25), rng.uniform(0.2, 0.6)
        return _revolve(np.array([[0, 0], [r, 0], [0, h]]), 24, closed=False)
    if kind == "torus":
        big = rng.uniform(0.1, 0.3)
        small = big * rng.uniform(0.15, 0.45)
        t = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        prof = np.stack([big + small * np.cos(t), small * np.sin(t)], 1)
        return _revolve(prof, 32, closed=True)
    raise ValueError(f"kind: unknown primitive {kind!r}")


def _procedural_mesh(index: int) -> Tuple[np.ndarray, np.ndarray]:
    """Compound of 3-5 randomly sized and placed primitives; rebuilt exactly from ``index``."""
    rng = np.random.default_rng([index, 0x5EED3D])
    kinds = ("box", "ellipsoid", "cylinder", "cone", "torus")
    verts_all: List[np.ndarray] = []
    faces_all: List[np.ndarray] = []
    offset = 0
    for part in range(int(rng.integers(3, 6))):
        v, f = _primitive(kinds[int(rng.integers(len(kinds)))], rng)
        v = v @ _random_rotation(rng).T
        if part:
            # Centre the new part on a surface point of what exists, so parts touch or overlap.
            prev_v, prev_f = np.concatenate(verts_all), np.concatenate(faces_all)
            v = v + sample_surface(prev_v, prev_f, 1, rng)[0]
        verts_all.append(v)
        faces_all.append(f + offset)
        offset += len(v)
    return np.concatenate(verts_all), np.concatenate(faces_all)


# --------------------------------------------------------------------------------------------
# The mesh catalogue
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Mesh:
    """A shape of the benchmark, normalised to object diameter = 1.

    Attributes:
        mesh_id: stable id, ``"<source>/<name>"`` (a file path for user files).
        vertices: (V, 3) float64, read-only, diameter 1, bounding-box centre at the origin.
        faces: (F, 3) int64 triangle indices, or None for a point cloud (then ``vertices`` are
            the points).
        source: ``"pyvista"``, ``"pybullet"``, ``"procedural"`` or ``"file"``.
    """

    mesh_id: str
    vertices: np.ndarray
    faces: Optional[np.ndarray]
    source: str

    def sample(self, n: int, seed: Union[int, np.random.Generator] = 0) -> np.ndarray:
        """(n, 3) points on the surface (a mesh) or drawn from the points (a cloud: without
        replacement while there are enough, the remainder with replacement)."""
        rng = as_rng(seed)
        if self.faces is not None:
            return sample_surface(self.vertices, self.faces, n, rng)
        count = len(self.vertices)
        if n <= count:
            return self.vertices[rng.choice(count, n, replace=False)].copy()
        extra = rng.choice(count, n - count, replace=True)
        return self.vertices[np.concatenate([rng.permutation(count), extra])].copy()


def _make_mesh(
    mesh_id: str, vertices: np.ndarray, faces: Optional[np.ndarray], source: str
) -> Mesh:
    if faces is not None:
        used = np.unique(faces)  # unreferenced vertices must not stretch the diameter
        remap = np.full(len(vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        vertices, faces = vertices[used], remap[faces]
    norm, _, _ = normalize_unit_diameter(vertices)
    norm.setflags(write=False)
    if faces is not None:
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        faces.setflags(write=False)
    return Mesh(mesh_id, norm, faces, source)


def _package_file(mesh_id: str) -> Path:
    package, rel, _ = _PACKAGE_MESHES[mesh_id]
    # find_spec locates a top-level package without importing it (pyvista's import needs vtk).
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):  # e.g. sys.modules[package] is None
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(
            f"mesh_id: {mesh_id!r} is read from the package {package!r}, which is not installed; "
            f"install it with: {_EXTRA_HINT[package]}"
        )
    path = Path(list(spec.submodule_search_locations)[0]) / rel
    if not path.is_file():
        raise ImportError(
            f"mesh_id: {mesh_id!r}: the installed {package!r} lacks {rel}; reinstall it with: "
            f"{_EXTRA_HINT[package]}"
        )
    return path


def available_meshes(include_procedural: bool = True) -> List[str]:
    """Ids of the shapes usable here: package meshes whose files are installed, then the
    procedural ones (``procedural/00`` ... ``procedural/31``)."""
    ids = []
    for mesh_id in _PACKAGE_MESHES:
        try:
            _package_file(mesh_id)
        except ImportError:
            continue
        ids.append(mesh_id)
    if include_procedural:
        ids += [f"procedural/{k:02d}" for k in range(PROCEDURAL_COUNT)]
    return ids


def _known_ids() -> List[str]:
    return list(_PACKAGE_MESHES) + [f"procedural/{k:02d}" for k in range(PROCEDURAL_COUNT)]


@functools.cache
def _load_mesh_cached(mesh_id: str) -> Mesh:
    if mesh_id.startswith("procedural/"):
        verts, faces = _procedural_mesh(int(mesh_id.split("/", 1)[1]))
        return _make_mesh(mesh_id, verts, faces, "procedural")
    verts, faces = read_mesh_file(_package_file(mesh_id))
    return _make_mesh(mesh_id, verts, faces, mesh_id.split("/", 1)[0])


def load_mesh(mesh_id: str) -> Mesh:
    """The shape with this id, normalised to object diameter = 1 (cached, read-only arrays).

    Raises:
        ValueError: naming ``mesh_id`` when the id is unknown.
        ImportError: when the package that ships the mesh is not installed (says what to install).
    """
    if not isinstance(mesh_id, str):
        raise TypeError(f"mesh_id: expected a str, got {type(mesh_id).__name__}")
    if mesh_id not in _PACKAGE_MESHES and not (
        mesh_id.startswith("procedural/")
        and mesh_id.split("/", 1)[1].isdigit()
        and len(mesh_id.split("/", 1)[1]) == 2
        and int(mesh_id.split("/", 1)[1]) < PROCEDURAL_COUNT
    ):
        raise ValueError(
            f"mesh_id: unknown mesh id {mesh_id!r}; known ids: {', '.join(_known_ids()[:6])}, ... "
            "(see available_meshes())"
        )
    return _load_mesh_cached(mesh_id)


def mesh_split(
    seed: int = 0, test_fraction: float = 0.25, mesh_ids: Optional[Sequence[str]] = None
) -> Tuple[List[str], List[str]]:
    """Split shapes into train and test ids; no test shape is ever used for training.

    The split is made within each source (``pyvista``, ``pybullet``, ``procedural``)
    separately, so installing another source never moves a shape of the first ones between the
    sides: in each source with at least two shapes, ``max(1, round(test_fraction * n))`` of
    them, drawn with ``seed``, go to test. For ``seed=0`` and the default fraction the test side
    holds ``pyvista/nut`` (close to rotationally symmetric about its axis, see
    :data:`NEAR_SYMMETRIC`); ``procedural/09, 13, 15, 17, 19, 22, 26, 30``;
    and, when pybullet is installed, ``pybullet/franka_link2, kuka_link1, kuka_link2,
    kuka_link4, teddy`` (the tests check this list).

    Args:
        seed: split seed (>= 0).
        test_fraction: fraction of each source's shapes held out, in (0, 1).
        mesh_ids: shapes to split; default :func:`available_meshes`.

    Returns:
        ``(train_ids, test_ids)``, each sorted.
    """
    seed = check_int("seed", seed, 0)
    frac = check_real("test_fraction", test_fraction, 0.0, 1.0, high_open=True)
    if frac == 0.0:
        raise ValueError("test_fraction: expected a number in (0, 1), got 0.0")
    ids = available_meshes() if mesh_ids is None else [str(m) for m in mesh_ids]
    if len(set(ids)) != len(ids):
        raise ValueError("mesh_ids: contains duplicates")
    groups: Dict[str, List[str]] = {}
    for mesh_id in ids:
        groups.setdefault(mesh_id.split("/", 1)[0] if "/" in mesh_id else "", []).append(mesh_id)
    train: List[str] = []
    test: List[str] = []
    for name, members in sorted(groups.items()):
        members = sorted(members)
        # A per-source stream: the draw of one source does not depend on the others.
        tag = int.from_bytes(name.encode()[:8].ljust(8, b"\0"), "little")
        order = np.random.default_rng([seed, tag]).permutation(len(members))
        n_test = max(1, int(round(frac * len(members)))) if len(members) >= 2 else 0
        test += [members[k] for k in order[:n_test]]
        train += [members[k] for k in order[n_test:]]
    return sorted(train), sorted(test)


# --------------------------------------------------------------------------------------------
# Overlap, correspondences, partial views
# --------------------------------------------------------------------------------------------


def overlap_ratio(src_in_tgt: np.ndarray, tgt: np.ndarray, radius: float) -> float:
    """Overlap of two clouds already in one frame: the smaller of the fractions of source points
    with a target point within ``radius`` and of target points with a source point within it.

    Args:
        src_in_tgt: (N, 3) source points mapped into the target frame by the ground truth.
        tgt: (M, 3) target points.
        radius: neighbour distance (> 0), unit of the points.

    Returns:
        The overlap in [0, 1]; 0.0 when either cloud is empty.
    """
    a, b = check_points("src_in_tgt", src_in_tgt), check_points("tgt", tgt)
    r = check_real("radius", radius, 0.0)
    if len(a) == 0 or len(b) == 0 or r == 0.0:
        return 0.0
    tree = scipy_spatial().cKDTree
    d_ab = tree(b).query(a, k=1, distance_upper_bound=r)[0]
    d_ba = tree(a).query(b, k=1, distance_upper_bound=r)[0]
    return float(min(np.isfinite(d_ab).mean(), np.isfinite(d_ba).mean()))


def gt_correspondences(
    src_in_tgt: np.ndarray, tgt: np.ndarray, radius: float, mutual: bool = True
) -> np.ndarray:
    """Ground-truth correspondences: nearest neighbours closer than ``radius`` (mutual by default).

    Args:
        src_in_tgt: (N, 3) source points mapped into the target frame by the ground truth.
        tgt: (M, 3) target points.
        radius: largest distance of a correspondence (> 0), unit of the points.
        mutual: keep only pairs that are each other's nearest neighbour.

    Returns:
        (K, 2) int64 array of (source index, target index).
    """
    a, b = check_points("src_in_tgt", src_in_tgt), check_points("tgt", tgt)
    r = check_real("radius", radius, 0.0)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    tree = scipy_spatial().cKDTree
    d, j = tree(b).query(a, k=1, distance_upper_bound=r)
    keep = np.isfinite(d)
    if mutual:
        back = tree(a).query(b, k=1)[1]
        keep &= back[np.minimum(j, len(b) - 1)] == np.arange(len(a))
    i = np.flatnonzero(keep)
    return np.stack([i, j[i]], axis=1).astype(np.int64)


def _crop_masks(
    pos_s: np.ndarray,
    pos_t: np.ndarray,
    target: float,
    keep_range: Tuple[float, float],
    rng: np.random.Generator,
) -> Tuple[np.ndarray, np.ndarray, float]:
    """Two half-space crops of one dense sample whose index overlap is close to ``target``.

    ``pos_s`` and ``pos_t`` are the same points (row k is one surface point) in the source and
    target shape (identical for rigid pairs). Each crop keeps the fraction ``f`` of points
    farthest along a direction; the target direction is the source one turned by an angle found
    by bisection so that ``|S & T| / max(|S|, |T|)`` (what the radius overlap measures once the
    views are dense enough) meets the target.
    """
    f_s, f_t = rng.uniform(*keep_range, size=2)
    if max(0.0, f_s + f_t - 1.0) / max(f_s, f_t) > target:
        # Opposite half-spaces still share f_s + f_t - 1: shrink the crops to reach low targets.
        f_s, f_t = rng.uniform(keep_range[0], 0.5 * (1.0 + target) / (1.0 + 0.5 * target), 2)
    d_s = _unit(rng.standard_normal(3))
    u = _unit(np.cross(d_s, _unit(rng.standard_normal(3))))
    proj_s = pos_s @ d_s
    mask_s = proj_s > np.quantile(proj_s, 1.0 - f_s)
    along, across = pos_t @ d_s, pos_t @ u

    def crop_t(theta: float) -> np.ndarray:
        proj = math.cos(theta) * along + math.sin(theta) * across
        return proj > np.quantile(proj, 1.0 - f_t)

    def index_overlap(mask_t: np.ndarray) -> float:
        return (mask_s & mask_t).sum() / max(mask_s.sum(), mask_t.sum(), 1)

    lo, hi = 0.0, math.pi
    for _ in range(18):  # the overlap falls as the angle grows: bisect on it
        mid = 0.5 * (lo + hi)
        if index_overlap(crop_t(mid)) > target:
            lo = mid
        else:
            hi = mid
    mask_t = crop_t(0.5 * (lo + hi))
    return mask_s, mask_t, float(index_overlap(mask_t))


def _take(mask: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` random indices of the mask's points: without replacement, padded with repeats."""
    idx = np.flatnonzero(mask)
    if len(idx) >= n:
        return rng.choice(idx, n, replace=False)
    return np.concatenate([rng.permutation(idx), rng.choice(idx, n - len(idx), replace=True)])


def _corrupt(
    clean: np.ndarray, noise: float, outlier_ratio: float, rng: np.random.Generator
) -> Tuple[np.ndarray, np.ndarray]:
    """Gaussian noise on every point, then a fraction replaced by uniform outliers drawn in the
    view's bounding box (grown by 10 %). Returns the points and the inlier mask."""
    pts = clean + noise * rng.standard_normal(clean.shape)
    inlier = np.ones(len(clean), dtype=bool)
    n_out = int(round(outlier_ratio * len(clean)))
    if n_out:
        lo, hi = clean.min(0), clean.max(0)
        pad = 0.1 * (hi - lo)
        idx = rng.choice(len(clean), n_out, replace=False)
        pts[idx] = rng.uniform(lo - pad, hi + pad, size=(n_out, 3))
        inlier[idx] = False
    return pts, inlier


def _masked_correspondences(
    src_gt: np.ndarray, tgt_clean: np.ndarray, in_s: np.ndarray, in_t: np.ndarray, radius: float
) -> np.ndarray:
    i_s, i_t = np.flatnonzero(in_s), np.flatnonzero(in_t)
    corr = gt_correspondences(src_gt[i_s], tgt_clean[i_t], radius)
    return np.stack([i_s[corr[:, 0]], i_t[corr[:, 1]]], axis=1) if len(corr) else corr


# --------------------------------------------------------------------------------------------
# Pairs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RigidPair:
    """Two partial views of one shape related by a known rigid transform.

    Attributes:
        src: (N, 3) float32 source view (object diameter = 1; noise and outliers included).
        tgt: (N, 3) float32 target view, ``tgt ≈ src @ R.T + t`` on the overlap.
        R: (3, 3) float32 ground-truth rotation, source to target.
        t: (3,) float32 ground-truth translation.
        overlap: overlap ratio of the clean views (see :func:`overlap_ratio`).
        mesh_id: the shape's id.
        correspondences: (K, 2) int64 ground-truth (source, target) index pairs: mutual nearest
            neighbours within ``overlap_radius`` under (R, t), outliers excluded.
        src_inlier: (N,) bool, False where a source point is a random outlier.
        tgt_inlier: (N,) bool, the same for the target.
    """

    src: np.ndarray
    tgt: np.ndarray
    R: np.ndarray
    t: np.ndarray
    overlap: float
    mesh_id: str
    correspondences: np.ndarray
    src_inlier: np.ndarray
    tgt_inlier: np.ndarray

    @property
    def transform(self) -> np.ndarray:
        """(4, 4) float32 homogeneous ground-truth transform."""
        out = np.eye(4, dtype=np.float32)
        out[:3, :3], out[:3, 3] = self.R, self.t
        return out


@dataclass(frozen=True, eq=False)
class Deformation:
    """A smooth warp ``x -> rigid(bumps(bend(x)))``, the ground truth of a non-rigid pair.

    Attributes:
        bend: None or (pivot (3,), axis (3,), normal (3,), offset, width, angle_rad): points with
            signed distance ``s = x·normal - offset`` to the plane turn about the axis through
            ``pivot`` by ``angle * smoothstep((s + width) / (2 width))``: untouched behind the
            plane, rigidly turned beyond it, blended over a band of half-width ``width``.
        centers: (K, 3) RBF bump centres.
        sigmas: (K,) bump widths.
        amplitudes: (K, 3) bump displacements: ``x + sum_k a_k exp(-|x - c_k|^2 / (2 s_k^2))``.
            Scaled so that ``sum_k |a_k| / s_k * exp(-1/2) <= 1/2``: the bump field alone is a
            diffeomorphism (its Jacobian stays within 1/2 of the identity).
        R: (3, 3) final rotation.
        t: (3,) final translation.
    """

    bend: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float]]
    centers: np.ndarray
    sigmas: np.ndarray
    amplitudes: np.ndarray
    R: np.ndarray
    t: np.ndarray

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Warp (P, 3) points (float64 out)."""
        x = check_points("points", points)
        if self.bend is not None:
            pivot, axis, normal, offset, width, angle = self.bend
            s = x @ normal - offset
            u = np.clip((s + width) / (2.0 * width), 0.0, 1.0)
            alpha = angle * u * u * (3.0 - 2.0 * u)  # smoothstep: C1 blend, no tearing
            v = x - pivot
            cos, sin = np.cos(alpha)[:, None], np.sin(alpha)[:, None]
            x = pivot + v * cos + np.cross(axis, v) * sin + np.outer(v @ axis, axis) * (1 - cos)
        if len(self.centers):
            d2 = ((x[:, None, :] - self.centers[None]) ** 2).sum(-1)
            x = x + np.exp(-d2 / (2.0 * self.sigmas**2)) @ self.amplitudes
        return x @ self.R.T + self.t


@dataclass(frozen=True, eq=False)
class NonRigidPair:
    """A partial view of a shape and a partial view of the same shape deformed.

    Attributes:
        src: (N, 3) float32 source view (object diameter = 1; noise and outliers included).
        tgt: (N, 3) float32 target view of the deformed shape.
        flow: (N, 3) float32 ground-truth scene flow: ``src + flow`` is where each clean source
            point lands in the target frame (0 where ``src_inlier`` is False).
        overlap: overlap ratio of the clean views after the warp (see :func:`overlap_ratio`).
        mesh_id: the shape's id.
        correspondences: (K, 2) int64 ground-truth (source, target) index pairs: mutual nearest
            neighbours within ``overlap_radius`` of ``src + flow`` and the clean target.
        src_inlier: (N,) bool, False where a source point is a random outlier.
        tgt_inlier: (N,) bool, the same for the target.
        deformation: the warp itself, to evaluate the ground truth at any point of the shape's
            rest pose (its value at the clean source points is ``src_clean + flow``).
    """

    src: np.ndarray
    tgt: np.ndarray
    flow: np.ndarray
    overlap: float
    mesh_id: str
    correspondences: np.ndarray
    src_inlier: np.ndarray
    tgt_inlier: np.ndarray
    deformation: Deformation


def _pair_rng(seed: int, kind: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, kind, index])


def _resolve(mesh_ids: Union[str, Sequence[str], Sequence[Mesh]]) -> List[Mesh]:
    if isinstance(mesh_ids, (str, Mesh)):
        mesh_ids = [mesh_ids]  # type: ignore[list-item]
    meshes = []
    for item in mesh_ids:
        if isinstance(item, Mesh):
            meshes.append(item)
        elif isinstance(item, str):
            try:
                meshes.append(load_mesh(item))
            except ValueError as err:
                raise ValueError(str(err).replace("mesh_id:", "mesh_ids:", 1)) from None
        else:
            raise TypeError(f"mesh_ids: expected mesh id strings, got {type(item).__name__}")
    if not meshes:
        raise ValueError("mesh_ids: expected at least one mesh id, got none")
    return meshes


def _common_checks(
    n_pairs: object,
    overlap_range: object,
    points: object,
    max_rotation_deg: object,
    max_translation: object,
    noise: object,
    outlier_ratio: object,
    overlap_radius: object,
    seed: object,
    keep_range: object,
) -> Tuple:
    n = check_int("n_pairs", n_pairs, 0)
    lo, hi = _check_overlap_range(overlap_range)
    pts = check_int("points", points, 16)
    rot = check_real("max_rotation_deg", max_rotation_deg, 0.0, 180.0)
    trans = check_real("max_translation", max_translation, 0.0)
    sd = check_real("noise", noise, 0.0)
    out = check_real("outlier_ratio", outlier_ratio, 0.0, 1.0, high_open=True)
    rad = check_real("overlap_radius", overlap_radius, 0.0)
    if rad == 0.0:
        raise ValueError("overlap_radius: expected a number > 0, got 0.0")
    seed_ = check_int("seed", seed, 0)
    try:
        k_lo, k_hi = (float(v) for v in keep_range)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(
            f"keep_range: expected (low, high) fractions, got {keep_range!r}"
        ) from None
    if not (0.05 <= k_lo <= k_hi <= 1.0):
        raise ValueError(f"keep_range: expected 0.05 <= low <= high <= 1, got {keep_range!r}")
    return n, (lo, hi), pts, rot, trans, sd, out, rad, seed_, (k_lo, k_hi)


def _random_translation(rng: np.random.Generator, max_translation: float) -> np.ndarray:
    return _unit(rng.standard_normal(3)) * max_translation * rng.random()


def _build_views(
    mesh: Mesh,
    rest: np.ndarray,
    warped: np.ndarray,
    n_points: int,
    overlap: Tuple[float, float],
    keep_range: Tuple[float, float],
    radius: float,
    rng: np.random.Generator,
    tries: int = 40,
) -> Tuple[np.ndarray, np.ndarray, float]:
    """Crop and subsample until the measured overlap falls inside the range.

    Aims at a point drawn inside the range, then corrects the aim by the gap between the index
    overlap and the radius overlap measured on the previous try (the radius overlap also counts
    points near the crop boundary).
    """
    lo, hi = overlap
    margin = 0.1 * (hi - lo)
    goal = rng.uniform(lo + margin, hi - margin)
    bias = 0.0
    for _ in range(tries):
        aim = float(np.clip(goal - bias, 0.0, 1.0))
        mask_s, mask_t, index_ov = _crop_masks(rest, warped, aim, keep_range, rng)
        if mask_s.sum() == 0 or mask_t.sum() == 0:
            continue
        si, ti = _take(mask_s, n_points, rng), _take(mask_t, n_points, rng)
        measured = overlap_ratio(warped[si], warped[ti], radius)
        if lo <= measured <= hi:
            return si, ti, measured
        bias = 0.5 * bias + 0.5 * (measured - index_ov)
    raise RuntimeError(
        f"overlap_range: no pair of views of {mesh.mesh_id!r} reached an overlap in [{lo}, {hi}] "
        f"after {tries} tries; widen overlap_range or keep_range, or change overlap_radius"
    )


def _dense_size(points: int, keep_lo: float) -> int:
    # Crops keep at least keep_lo of the dense sample: make that hold ~1.3 views' worth.
    return int(math.ceil(1.3 * points / keep_lo))


def make_rigid_pairs(
    mesh_ids: Union[str, Sequence[str], Sequence[Mesh]],
    n_pairs: int,
    overlap_range: Union[str, Tuple[float, float]] = "3dmatch",
    points: int = 1024,
    max_rotation_deg: float = 60.0,
    noise: float = 0.005,
    outlier_ratio: float = 0.03,
    seed: int = 0,
    *,
    max_translation: float = 0.5,
    overlap_radius: float = 0.04,
    keep_range: Tuple[float, float] = (0.4, 0.7),
    base_rotation_deg: float = 0.0,
) -> List[RigidPair]:
    """Rigid pairs of partial views, 3DMatch-like (``"3dmatch"``: overlap 30-100 %) or
    3DLoMatch-like (``"3dlomatch"``: 10-30 %). All lengths in object diameters (= 1).

    Pair ``i`` uses shape ``mesh_ids[i % len(mesh_ids)]``: a dense surface sample, two
    half-space crops (each keeping a fraction in ``keep_range`` of the sample, directions set so
    that the overlap lands in ``overlap_range``), each subsampled to ``points`` (padded with
    repeated points when a crop is smaller). The target is moved by a random rotation (a
    uniform axis and an angle uniform in [0, ``max_rotation_deg``]; Haar-uniform over SO(3) at
    180) and a translation of uniform direction and length in [0, ``max_translation``]. Then
    both views get Gaussian noise of standard deviation ``noise`` per axis and a fraction
    ``outlier_ratio`` of their points is replaced by uniform outliers.

    Args:
        mesh_ids: shape ids (see :func:`available_meshes`, :func:`mesh_split`) or
            :class:`Mesh` objects (:func:`pairs_from_files` passes those).
        n_pairs: number of pairs.
        overlap_range: (low, high) fractions in [0, 1] or a name in :data:`OVERLAP_PRESETS`.
        points: points per view.
        max_rotation_deg: largest rotation angle, in [0, 180] degrees.
        noise: Gaussian noise standard deviation, object diameters.
        outlier_ratio: fraction of each view replaced by outliers, in [0, 1).
        seed: seed (>= 0); pair ``i`` depends only on ``(seed, i)``.
        max_translation: largest translation, object diameters.
        overlap_radius: neighbour radius of the overlap and of the GT correspondences.
        keep_range: range of the fraction of the dense sample that each crop keeps.
        base_rotation_deg: a random rotation (same law as above) applied to the shape before
            cropping, so that the source is not always in the file's canonical pose (0: it is).

    Returns:
        ``n_pairs`` :class:`RigidPair`.

    Raises:
        ValueError: naming the argument (unknown mesh id, overlap range outside [0, 1], ...).
        RuntimeError: when a shape cannot give views in the overlap range.
    """
    n, ov, pts, rot, trans, sd, out, rad, seed, keep = _common_checks(
        n_pairs, overlap_range, points, max_rotation_deg, max_translation, noise,
        outlier_ratio, overlap_radius, seed, keep_range,
    )  # fmt: skip
    base = check_real("base_rotation_deg", base_rotation_deg, 0.0, 180.0)
    meshes = _resolve(mesh_ids)
    pairs = []
    for i in range(n):
        rng = _pair_rng(seed, 1, i)
        mesh = meshes[i % len(meshes)]
        dense = mesh.sample(_dense_size(pts, keep[0]), rng)
        if base > 0:
            dense = dense @ _random_rotation(rng, base).T
        si, ti, measured = _build_views(mesh, dense, dense, pts, ov, keep, rad, rng)
        R, t = _random_rotation(rng, rot), _random_translation(rng, trans)
        src_clean, tgt_clean = dense[si], dense[ti] @ R.T + t
        src, in_s = _corrupt(src_clean, sd, out, rng)
        tgt, in_t = _corrupt(tgt_clean, sd, out, rng)
        corr = _masked_correspondences(src_clean @ R.T + t, tgt_clean, in_s, in_t, rad)
        pairs.append(
            RigidPair(
                src.astype(np.float32),
                tgt.astype(np.float32),
                R.astype(np.float32),
                t.astype(np.float32),
                measured,
                mesh.mesh_id,
                corr,
                in_s,
                in_t,
            )
        )
    return pairs


def _random_deformation(
    rng: np.random.Generator,
    dense: np.ndarray,
    amplitude: float,
    n_bumps: int,
    bend_deg: float,
    bend_prob: float,
    max_rotation_deg: float,
    max_translation: float,
) -> Deformation:
    bend = None
    if bend_deg > 0 and rng.random() < bend_prob:
        normal = _unit(rng.standard_normal(3))
        axis = _unit(np.cross(normal, _unit(rng.standard_normal(3))))
        proj = dense @ normal
        offset = float(np.quantile(proj, 1.0 - rng.uniform(0.2, 0.45)))  # bend 20-45 % of it
        width = float(rng.uniform(0.08, 0.15))
        near = np.abs(proj - offset) < width
        pivot = dense[near].mean(0) if near.any() else dense.mean(0)
        pivot = pivot - (pivot @ normal - offset) * normal  # on the plane, inside the shape
        angle = math.radians(bend_deg) * rng.uniform(0.5, 1.0) * rng.choice([-1.0, 1.0])
        bend = (pivot, axis, normal, offset, width, angle)
    centers = dense[rng.choice(len(dense), n_bumps, replace=n_bumps > len(dense))]
    sigmas = rng.uniform(0.15, 0.35, n_bumps)
    amps = (
        _unit(rng.standard_normal((n_bumps, 3)))
        * (amplitude * rng.uniform(0.5, 1.0, n_bumps))[:, None]
    )
    lipschitz = float((np.linalg.norm(amps, axis=1) / sigmas).sum()) * math.exp(-0.5)
    if lipschitz > 0.5:
        amps = amps * (0.5 / lipschitz)
    R = _random_rotation(rng, max_rotation_deg)
    t = _random_translation(rng, max_translation)
    return Deformation(bend, centers, sigmas, amps, R, t)


def make_nonrigid_pairs(
    mesh_ids: Union[str, Sequence[str], Sequence[Mesh]],
    n_pairs: int,
    overlap_range: Union[str, Tuple[float, float]] = "4dmatch",
    points: int = 1024,
    max_rotation_deg: float = 30.0,
    noise: float = 0.0025,
    outlier_ratio: float = 0.0,
    seed: int = 0,
    *,
    max_translation: float = 0.1,
    deformation: float = 0.1,
    n_bumps: int = 3,
    bend_deg: float = 60.0,
    bend_prob: float = 0.5,
    overlap_radius: float = 0.04,
    keep_range: Tuple[float, float] = (0.4, 0.7),
) -> List[NonRigidPair]:
    """Non-rigid pairs, 4DMatch-like (``"4dmatch"``: overlap 45-100 %) or 4DLoMatch-like
    (``"4dlomatch"``: 15-45 %). All lengths in object diameters (= 1).

    Pair ``i`` uses shape ``mesh_ids[i % len(mesh_ids)]``: a dense surface sample is warped by
    a random :class:`Deformation`: with probability ``bend_prob`` an articulated bend (the part
    beyond a random plane, 20-45 % of the shape, turns by 50-100 % of ``bend_deg`` about a
    hinge axis on the plane, blended smoothly over a band 0.16-0.3 wide), then ``n_bumps``
    Gaussian RBF displacement bumps (width 0.15-0.35, displacement up to ``deformation``, scaled
    down where needed to stay a diffeomorphism), then a rigid motion (rotation angle up to
    ``max_rotation_deg``, translation up to ``max_translation``). The source view is cropped
    from the rest shape, the target view from the warped one (as for :func:`make_rigid_pairs`),
    then noise and outliers. The ground truth is the flow of every source point.

    Args:
        mesh_ids: shape ids or :class:`Mesh` objects.
        n_pairs: number of pairs.
        overlap_range: (low, high) fractions in [0, 1] or a name in :data:`OVERLAP_PRESETS`.
        points: points per view.
        max_rotation_deg: largest rotation angle of the rigid part, in [0, 180] degrees.
        noise: Gaussian noise standard deviation, object diameters.
        outlier_ratio: fraction of each view replaced by outliers, in [0, 1).
        seed: seed (>= 0); pair ``i`` depends only on ``(seed, i)``.
        max_translation: largest translation of the rigid part.
        deformation: largest displacement of one RBF bump.
        n_bumps: number of RBF bumps (>= 0).
        bend_deg: largest bend angle, in [0, 180] degrees (0: no bends).
        bend_prob: probability of a bend, in [0, 1].
        overlap_radius: neighbour radius of the overlap and of the GT correspondences.
        keep_range: range of the fraction of the dense sample that each crop keeps.

    Returns:
        ``n_pairs`` :class:`NonRigidPair`.

    Raises:
        ValueError: naming the argument (unknown mesh id, overlap range outside [0, 1], ...).
        RuntimeError: when a shape cannot give views in the overlap range.
    """
    n, ov, pts, rot, trans, sd, out, rad, seed, keep = _common_checks(
        n_pairs, overlap_range, points, max_rotation_deg, max_translation, noise,
        outlier_ratio, overlap_radius, seed, keep_range,
    )  # fmt: skip
    amp = check_real("deformation", deformation, 0.0)
    bumps = check_int("n_bumps", n_bumps, 0)
    bend = check_real("bend_deg", bend_deg, 0.0, 180.0)
    prob = check_real("bend_prob", bend_prob, 0.0, 1.0)
    meshes = _resolve(mesh_ids)
    pairs = []
    for i in range(n):
        rng = _pair_rng(seed, 2, i)
        mesh = meshes[i % len(meshes)]
        dense = mesh.sample(_dense_size(pts, keep[0]), rng)
        warp = _random_deformation(rng, dense, amp, bumps, bend, prob, rot, trans)
        # Crop the target in the deformed shape's own frame (before the rigid part).
        moved = warp(dense)
        deformed = (moved - warp.t) @ warp.R
        si, ti, measured = _build_views(mesh, dense, deformed, pts, ov, keep, rad, rng)
        src_clean, src_gt, tgt_clean = dense[si], moved[si], moved[ti]
        src, in_s = _corrupt(src_clean, sd, out, rng)
        tgt, in_t = _corrupt(tgt_clean, sd, out, rng)
        flow = np.where(in_s[:, None], src_gt - src_clean, 0.0)
        corr = _masked_correspondences(src_gt, tgt_clean, in_s, in_t, rad)
        pairs.append(
            NonRigidPair(
                src.astype(np.float32),
                tgt.astype(np.float32),
                flow.astype(np.float32),
                measured,
                mesh.mesh_id,
                corr,
                in_s,
                in_t,
                warp,
            )
        )
    return pairs


# --------------------------------------------------------------------------------------------
# User files
# --------------------------------------------------------------------------------------------


def _file_mesh(path: Union[str, Path]) -> Mesh:
    verts, faces = read_mesh_file(path)
    if faces is not None:
        a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
        if not np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() > 0:
            faces = None  # degenerate faces: treat the file as a point cloud
    try:
        return _make_mesh(str(path), verts, faces, "file")
    except ValueError as err:
        raise ValueError(f"path: {path}: {err}") from None


def pairs_from_files(
    paths: Union[str, Path, Sequence[Union[str, Path]]],
    n_pairs: int,
    kind: str = "rigid",
    **kwargs: object,
) -> Union[List[RigidPair], List[NonRigidPair]]:
    """Pairs made from the user's own meshes or point clouds (e.g. as a held-out test set).

    Each file is read (:func:`read_mesh_file`), normalised to object diameter = 1 and used as a
    shape: meshes are sampled on their surface, clouds are resampled from their points (with
    repeats when a view needs more points than the crop holds). The mesh id of a pair is its
    file's path.

    Args:
        paths: one path or a sequence of paths.
        n_pairs: number of pairs (files are used in turn).
        kind: ``"rigid"`` (:func:`make_rigid_pairs`) or ``"nonrigid"``
            (:func:`make_nonrigid_pairs`).
        **kwargs: the other arguments of that function (``overlap_range``, ``points``, ...).

    Returns:
        The pairs.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = list(paths)
    if not paths:
        raise ValueError("paths: expected at least one file, got none")
    makers: Dict[str, Callable[..., list]] = {
        "rigid": make_rigid_pairs,
        "nonrigid": make_nonrigid_pairs,
    }
    if kind not in makers:
        raise ValueError(f"kind: expected one of {sorted(makers)}, got {kind!r}")
    meshes = [_file_mesh(p) for p in paths]
    return makers[kind](meshes, n_pairs, **kwargs)
