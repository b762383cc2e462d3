"""Offline image pairs with exact ground truth: homographies of real photos, a real stereo pair.

Two kinds of data, both built from real images that scikit-image ships inside its wheel (the
``bench`` extra: ``pip install 'diffreg-plugin[bench]'``, i.e. ``scikit-image``); nothing is
downloaded.

1. Homography pairs (:class:`HomographyPairs`, :func:`make_homography_pair`): a photo is resized so
   that its short side is ``base_side`` pixels; image 0 is an axis-aligned crop of it, image 1 the
   photo sampled over a random quadrilateral (rotation about the crop centre, log-uniform scale,
   translation, independent perspective displacement of each corner); both then get independent
   photometric changes (gamma, contrast, brightness, blur, noise). The ground truth ``H_0to1``
   (3, 3) maps a pixel of image 0 to image 1 exactly (up to float64 rounding).
   The split is by photo: :data:`PHOTOS_TEST` are never used by ``split="train"``.
2. The Middlebury 2014 motorcycle pair (:func:`load_stereo_motorcycle`), with its ground-truth
   disparity and the calibration of ``skimage.data.stereo_motorcycle``'s docstring
   (:data:`MOTORCYCLE_CALIBRATION`): depth, intrinsics and the relative pose (pure translation by
   the baseline along x), and :func:`stereo_match_precision` to score matches against the
   disparity.

Conventions (those of ELoFTR's data): images (1, H, W) float32 in [0, 1], grayscale; pixel
coordinates ``(x, y)`` = (column, row) with the pixel centres at integers; a homography acts on
``[x, y, 1]``. Every random draw takes an explicit ``torch.Generator``; item ``k`` of a dataset
depends only on ``(seed, k)``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import Any, NamedTuple, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from diffreg_plugin._checks import check_tensor
from diffreg_plugin.config import Config

__all__ = [
    "MOTORCYCLE_CALIBRATION",
    "PHOTOS_TEST",
    "PHOTOS_TRAIN",
    "HomographyConfig",
    "HomographyPairs",
    "MatchPrecision",
    "PairGeometry",
    "StereoPair",
    "apply_homography",
    "apply_photometric",
    "collate_pairs",
    "depth_from_disparity",
    "homography_from_corners",
    "load_photo",
    "load_stereo_motorcycle",
    "make_homography_pair",
    "photo_names",
    "sample_pair_geometry",
    "stereo_batch",
    "stereo_gt_matches",
    "stereo_match_precision",
    "warp_image",
]

# Real photographs shipped in the scikit-image wheel (no download). Synthetic images (logo,
# colorwheel, checkerboard, binary horse) and the tiny microaneurysms crop are left out.
PHOTOS_TRAIN: tuple[str, ...] = (
    "astronaut", "brick", "cell", "clock", "grass", "gravel", "hubble_deep_field",
    "immunohistochemistry", "moon", "page", "retina", "rocket", "text",
)  # fmt: skip
"""Training photos (13)."""
PHOTOS_TEST: tuple[str, ...] = (
    "camera", "chelsea", "coffee", "coins", "motorcycle_left", "motorcycle_right",
)  # fmt: skip
"""Held-out photos (6), incl. both views of the stereo pair, so the stereo test is unseen too."""

_SKIMAGE_HINT = (
    "needs scikit-image (its wheel ships the photos): install the 'bench' extra "
    "(pip install 'diffreg-plugin[bench]') or the package itself (pip install scikit-image)"
)

MOTORCYCLE_CALIBRATION: dict[str, float] = {
    "f": 994.978,  # focal length, px (both cameras)
    "cx": 311.193,  # principal point of the left camera, px
    "cy": 254.877,
    "doffs": 31.086,  # cx_right - cx_left, px
    "baseline": 0.193001,  # metres (193.001 mm)
}
"""Calibration of ``skimage.data.stereo_motorcycle()`` (500 x 741, Middlebury 2014 downsampled by
4), from its docstring (scikit-image 0.26). Depth ``Z = f * baseline / (d + doffs)``."""


def _skimage() -> Any:
    try:
        import skimage.color
        import skimage.data  # noqa: F401  (lazy: an optional dependency)
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(f"diffreg_plugin.bench.data.images2d {_SKIMAGE_HINT}") from exc
    import skimage

    return skimage


def photo_names(split: str) -> tuple[str, ...]:
    """The photos of a split: ``"train"``, ``"test"`` or ``"all"``."""
    if split == "train":
        return PHOTOS_TRAIN
    if split == "test":
        return PHOTOS_TEST
    if split == "all":
        return PHOTOS_TRAIN + PHOTOS_TEST
    raise ValueError(f"split: expected 'train', 'test' or 'all', got {split!r}")


def _to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 / bool / float array (H, W), (H, W, 3) or (H, W, 4) -> float64 gray in [0, 1]."""
    image = np.asarray(image)
    if image.dtype == np.bool_:
        image = image.astype(np.float64)
    elif np.issubdtype(image.dtype, np.integer):
        image = image.astype(np.float64) / float(np.iinfo(image.dtype).max)
    else:
        image = image.astype(np.float64)
    if image.ndim == 3 and image.shape[-1] == 4:
        image = image[..., :3]  # drop alpha
    if image.ndim == 3 and image.shape[-1] == 3:
        # ITU-R 709 luma, the weights of skimage.color.rgb2gray.
        image = image @ np.array([0.2125, 0.7154, 0.0721])
    if image.ndim != 2:
        raise ValueError(f"image: expected (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    return np.clip(image, 0.0, 1.0)


@functools.lru_cache(maxsize=32)
def _named_photo(name: str) -> np.ndarray:
    skimage = _skimage()
    if name in ("motorcycle_left", "motorcycle_right"):
        left, right, _ = skimage.data.stereo_motorcycle()
        return _to_gray(left if name == "motorcycle_left" else right)
    if name not in photo_names("all"):
        raise ValueError(
            f"source: unknown photo {name!r}; expected a file path or one of {photo_names('all')}"
        )
    return _to_gray(getattr(skimage.data, name)())


def load_photo(source: Union[str, os.PathLike, np.ndarray, Tensor]) -> Tensor:
    """A grayscale photo as a float32 tensor in [0, 1].

    Args:
        source: a name of :func:`photo_names` ("all"), a path to an image file (read with
            ``skimage.io.imread``), or an array / tensor (H, W), (H, W, 3) or (H, W, 4) (uint8
            scaled by 1/255, floats taken as they are, clipped to [0, 1]).

    Returns:
        (H, W) float32. Names are cached; the returned tensor is always a fresh copy.
    """
    if isinstance(source, Tensor):
        return torch.from_numpy(_to_gray(source.detach().cpu().numpy())).float()
    if isinstance(source, np.ndarray):
        return torch.from_numpy(_to_gray(source)).float()
    if isinstance(source, str) and source in photo_names("all"):
        return torch.from_numpy(_named_photo(source).copy()).float()
    if isinstance(source, (str, os.PathLike)):
        if not os.path.isfile(source):
            raise ValueError(
                f"source: {os.fspath(source)!r} is neither a file nor one of {photo_names('all')}"
            )
        _skimage()  # the clear error when the extra is missing
        from skimage.io import imread

        return torch.from_numpy(_to_gray(imread(os.fspath(source)))).float()
    raise TypeError(f"source: expected a photo name, a path or an array, got {type(source)}")


# ----- homographies ------------------------------------------------------------------------------
def homography_from_corners(src: Tensor, dst: Tensor) -> Tensor:
    """The homography mapping 4 points exactly: ``dst_k ~ H [src_k, 1]``.

    Args:
        src: (4, 2) points, no three collinear.
        dst: (4, 2) points.

    Returns:
        (3, 3) float64 with ``H[2, 2] = 1``.
    """
    check_tensor("src", src, (4, 2), floating=True, finite=True)
    check_tensor("dst", dst, (4, 2), floating=True, finite=True)
    s, d = src.double(), dst.double()
    rows, rhs = [], []
    for (x, y), (u, v) in zip(s.tolist(), d.tolist()):
        rows.append([x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y])
        rows.append([0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y])
        rhs += [u, v]
    A = torch.tensor(rows, dtype=torch.float64)
    b = torch.tensor(rhs, dtype=torch.float64)
    h = torch.linalg.solve(A, b)
    return torch.cat([h, h.new_ones(1)]).reshape(3, 3)


def apply_homography(H: Tensor, points: Tensor) -> Tensor:
    """Map points by a homography: ``[x', y'] = (H [x, y, 1])[:2] / (H [x, y, 1])[2]``.

    Args:
        H: (3, 3) or (B, 3, 3).
        points: (..., 2) or (B, N, 2) for a batched H.

    Returns:
        The mapped points, shape of ``points``, dtype ``promote_types(H, points)``.
    """
    dtype = torch.promote_types(H.dtype, points.dtype)
    p = torch.cat([points.to(dtype), points.new_ones(points.shape[:-1] + (1,)).to(dtype)], -1)
    q = p @ H.to(dtype).transpose(-1, -2)
    return q[..., :2] / q[..., 2:]


@dataclasses.dataclass(frozen=True)
class HomographyConfig(Config):
    """How :func:`make_homography_pair` draws a pair.

    size: (H, W) of both images (multiples of 32 for ELoFTR-style hosts).
    base_side: photos are first resized (antialiased) so that their short side is this.
    max_rotation_deg: rotation uniform in [-max, max] about the crop centre.
    scale_range: zoom of image 1 relative to image 0, log-uniform in [lo, hi].
    max_translation: shift of image 1's centre, uniform per axis, fraction of the crop side.
    perspective: independent shift of each corner, uniform per axis, fraction of the crop side.
    max_tries: draws until the quadrilateral fits in the photo; then the distortion is halved.
    photometric: apply :func:`apply_photometric` to both images (independent draws).
    gamma_range, contrast_range, brightness, noise_std, blur_prob, blur_sigma: its ranges.
    """

    size: tuple[int, int] = (160, 160)
    base_side: int = 320
    max_rotation_deg: float = 30.0
    scale_range: tuple[float, float] = (0.75, 1.33)
    max_translation: float = 0.15
    perspective: float = 0.12
    max_tries: int = 50
    photometric: bool = True
    gamma_range: tuple[float, float] = (0.7, 1.4)
    contrast_range: tuple[float, float] = (0.7, 1.3)
    brightness: float = 0.1
    noise_std: tuple[float, float] = (0.0, 0.03)
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.2)

    def __post_init__(self) -> None:
        super().__post_init__()
        h, w = (int(v) for v in self.size)
        if len(self.size) != 2 or h < 8 or w < 8:
            raise ValueError(f"size: expected (H, W) with sides >= 8, got {self.size!r}")
        if self.base_side < max(h, w):
            raise ValueError(f"base_side={self.base_side} must be >= the crop side {max(h, w)}")
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"scale_range: expected 0 < lo <= hi, got {self.scale_range!r}")
        for name in ("max_rotation_deg", "max_translation", "perspective", "brightness"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if self.max_tries < 1:
            raise ValueError(f"max_tries: expected >= 1, got {self.max_tries}")
        if not 0 <= self.blur_prob <= 1:
            raise ValueError(f"blur_prob: expected in [0, 1], got {self.blur_prob}")


class PairGeometry(NamedTuple):
    """The geometry of one homography pair, all (3, 3) float64 on pixel coordinates.

    A0: image 0 -> photo (a translation: image 0 is a crop). G: image 1 -> photo (maps the
    corners of image 1 onto the drawn quadrilateral). H_0to1 = G^-1 A0: image 0 -> image 1.
    quad: (4, 2) the photo coordinates of image 1's corners (0, 0), (W-1, 0), (W-1, H-1), (0, H-1).
    """

    A0: Tensor
    G: Tensor
    H_0to1: Tensor
    quad: Tensor


def _uniform(generator: torch.Generator, lo: float, hi: float, n: int = 1) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64)


def _corners(h: int, w: int) -> Tensor:
    return torch.tensor(
        [[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]], dtype=torch.float64
    )


def sample_pair_geometry(
    photo_hw: Sequence[int],
    config: Optional[HomographyConfig] = None,
    generator: Optional[torch.Generator] = None,
) -> PairGeometry:
    """Draw the crop of image 0 and the quadrilateral of image 1 inside a photo.

    Args:
        photo_hw: (Hp, Wp) of the (resized) photo.
        config: the ranges; None = defaults.
        generator: the random source; None = a fresh generator seeded with 0.

    Returns:
        A :class:`PairGeometry`. Both regions lie inside the photo (pixel centres
        ``[0, Wp-1] x [0, Hp-1]``). If no draw fits in ``max_tries``, the distortion is halved
        and drawing goes on (an identity warp always fits since ``base_side >= size``).
    """
    config = HomographyConfig() if config is None else config
    generator = torch.Generator().manual_seed(0) if generator is None else generator
    Hp, Wp = (int(v) for v in photo_hw)
    h, w = (int(v) for v in config.size)
    if Hp < h or Wp < w:
        raise ValueError(f"photo_hw: the photo {(Hp, Wp)} is smaller than the crop {(h, w)}")
    corners = _corners(h, w)
    centre = torch.tensor([(w - 1) / 2, (h - 1) / 2], dtype=torch.float64)
    side = float(max(h, w))
    damp = 1.0
    while True:
        for _ in range(config.max_tries):
            ox = float(_uniform(generator, 0.0, Wp - w))
            oy = float(_uniform(generator, 0.0, Hp - h))
            angle = math.radians(float(_uniform(generator, -1.0, 1.0)) * config.max_rotation_deg)
            lo, hi = config.scale_range
            scale = math.exp(float(_uniform(generator, math.log(lo), math.log(hi))) * damp)
            shift = _uniform(generator, -1.0, 1.0, 2) * config.max_translation * side
            persp = _uniform(generator, -1.0, 1.0, 8).reshape(4, 2) * config.perspective * side
            angle, shift, persp = angle * damp, shift * damp, persp * damp
            c, s = math.cos(angle), math.sin(angle)
            rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
            # Image 1 sees the photo around crop 0's centre, rotated, zoomed by `scale` (a zoom
            # in covers a smaller region), shifted; then each corner moves on its own.
            quad = (corners - centre) @ rot.T / scale + centre + shift + persp
            quad = quad + torch.tensor([ox, oy], dtype=torch.float64)
            inside = (
                (quad[:, 0] >= 0) & (quad[:, 0] <= Wp - 1)
                & (quad[:, 1] >= 0) & (quad[:, 1] <= Hp - 1)
            )  # fmt: skip
            if bool(inside.all()):
                A0 = torch.tensor(
                    [[1.0, 0.0, ox], [0.0, 1.0, oy], [0.0, 0.0, 1.0]], dtype=torch.float64
                )
                G = homography_from_corners(corners, quad)
                H = torch.linalg.solve(G, A0)
                return PairGeometry(A0, G, H / H[2, 2], quad)
        damp *= 0.5


def warp_image(photo: Tensor, G: Tensor, size: Sequence[int]) -> Tensor:
    """Sample ``photo`` at ``G [x, y, 1]`` for every output pixel (bilinear, zeros outside).

    Args:
        photo: (Hp, Wp) or (C, Hp, Wp), floating.
        G: (3, 3) output pixel -> photo pixel.
        size: (H, W) of the output.

    Returns:
        (H, W) or (C, H, W), dtype of ``photo``.
    """
    if not isinstance(photo, Tensor) or photo.dim() not in (2, 3):
        raise ValueError("photo: expected a tensor (Hp, Wp) or (C, Hp, Wp)")
    check_tensor("G", G, (3, 3), floating=True, finite=True)
    squeeze = photo.dim() == 2
    img = photo[None, None] if squeeze else photo[None]
    Hp, Wp = img.shape[-2:]
    h, w = (int(v) for v in size)
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    src = apply_homography(G.double(), torch.stack([xs, ys], -1))
    # align_corners=True: -1 and +1 are the centres of the first and last pixels.
    grid = torch.stack(
        [2.0 * src[..., 0] / max(Wp - 1, 1) - 1.0, 2.0 * src[..., 1] / max(Hp - 1, 1) - 1.0], -1
    )
    out = F.grid_sample(
        img, grid[None].to(img.dtype), mode="bilinear", padding_mode="zeros", align_corners=True
    )[0]
    return out[0] if squeeze else out


def _gaussian_blur(image: Tensor, sigma: float) -> Tensor:
    """Separable Gaussian blur of (H, W) with reflect padding."""
    radius = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    img = F.pad(image[None, None], (radius, radius, radius, radius), mode="reflect")
    img = F.conv2d(img, k.reshape(1, 1, 1, -1))
    img = F.conv2d(img, k.reshape(1, 1, -1, 1))
    return img[0, 0]


def apply_photometric(
    image: Tensor,
    config: Optional[HomographyConfig] = None,
    generator: Optional[torch.Generator] = None,
) -> Tensor:
    """Random gamma, contrast, brightness, blur (with probability ``blur_prob``) and noise.

    Args:
        image: (H, W) in [0, 1].
        config: the ranges; None = defaults.
        generator: random source; None = seeded with 0.

    Returns:
        A new (H, W) tensor in [0, 1].
    """
    config = HomographyConfig() if config is None else config
    generator = torch.Generator().manual_seed(0) if generator is None else generator
    gamma = math.exp(float(_uniform(generator, *(math.log(v) for v in config.gamma_range))))
    contrast = float(_uniform(generator, *config.contrast_range))
    bright = float(_uniform(generator, -config.brightness, config.brightness))
    blur = float(torch.rand(1, generator=generator, dtype=torch.float64)) < config.blur_prob
    sigma = float(_uniform(generator, *config.blur_sigma))
    noise_std = float(_uniform(generator, *config.noise_std))
    noise = torch.randn(image.shape, generator=generator, dtype=torch.float64)
    out = image.double().clamp(0.0, 1.0) ** gamma
    out = (out - 0.5) * contrast + 0.5 + bright
    if blur:
        out = _gaussian_blur(out, sigma)
    out = out + noise_std * noise
    return out.clamp(0.0, 1.0).to(image.dtype)


def _resize_short_side(photo: Tensor, side: int) -> Tensor:
    Hp, Wp = photo.shape
    s = side / min(Hp, Wp)
    size = (max(side, round(Hp * s)), max(side, round(Wp * s)))
    if size == (Hp, Wp):
        return photo
    out = F.interpolate(
        photo[None, None].float(), size=size, mode="bilinear", antialias=s < 1, align_corners=False
    )
    return out[0, 0].clamp(0.0, 1.0)


def make_homography_pair(
    photo: Tensor,
    config: Optional[HomographyConfig] = None,
    generator: Optional[torch.Generator] = None,
) -> dict[str, Tensor]:
    """One homography pair from a photo.

    Args:
        photo: (Hp, Wp) grayscale in [0, 1] (see :func:`load_photo`); resized so its short side
            is ``config.base_side`` first.
        config: the ranges; None = defaults.
        generator: random source; None = seeded with 0.

    Returns:
        ``{'image0': (1, H, W) float32, 'image1': (1, H, W) float32, 'H_0to1': (3, 3) float64}``
        where ``H_0to1`` maps pixels of image 0 to image 1.
    """
    config = HomographyConfig() if config is None else config
    generator = torch.Generator().manual_seed(0) if generator is None else generator
    check_tensor("photo", photo, (None, None), floating=True, finite=True)
    base = _resize_short_side(photo, config.base_side)
    geo = sample_pair_geometry(base.shape, config, generator)
    size = tuple(int(v) for v in config.size)
    image0 = warp_image(base, geo.A0, size)
    image1 = warp_image(base, geo.G, size)
    if config.photometric:
        image0 = apply_photometric(image0, config, generator)
        image1 = apply_photometric(image1, config, generator)
    return {
        "image0": image0[None].float(),
        "image1": image1[None].float(),
        "H_0to1": geo.H_0to1,
    }


class HomographyPairs(torch.utils.data.Dataset):
    """A deterministic dataset of homography pairs from a set of photos.

    Item ``k`` uses photo ``k % len(photos)`` and a generator seeded with
    ``seed * 1_000_003 + k``: it depends only on ``(seed, k)``, not on the order of access.

    Args:
        split: "train" / "test" / "all" (see :func:`photo_names`); ignored when ``photos`` given.
        num_pairs: the dataset length.
        seed: the base seed.
        config: a :class:`HomographyConfig`; None = defaults.
        photos: explicit photos: names, paths or arrays (the user's own images).

    Items: ``image0``, ``image1`` (1, H, W), ``H_0to1`` (3, 3) float64, ``pair_names``
    (photo, photo), ``index``.
    """

    def __init__(
        self,
        split: str = "train",
        num_pairs: int = 256,
        seed: int = 0,
        config: Optional[HomographyConfig] = None,
        photos: Optional[Sequence[Any]] = None,
    ) -> None:
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, int) or num_pairs < 0:
            raise ValueError(f"num_pairs: expected an int >= 0, got {num_pairs!r}")
        self.config = HomographyConfig() if config is None else config
        self.seed = int(seed)
        self.num_pairs = num_pairs
        sources = list(photo_names(split) if photos is None else photos)
        if not sources:
            raise ValueError("photos: expected at least one photo")
        self.names = [s if isinstance(s, str) else f"photo{i}" for i, s in enumerate(sources)]
        self._sources = sources
        self._cache: dict[int, Tensor] = {}

    def __len__(self) -> int:
        return self.num_pairs

    def _photo(self, p: int) -> Tensor:
        if p not in self._cache:
            photo = load_photo(self._sources[p])
            self._cache[p] = _resize_short_side(photo, self.config.base_side)
        return self._cache[p]

    def __getitem__(self, k: int) -> dict[str, Any]:
        if not -self.num_pairs <= k < self.num_pairs:
            raise IndexError(f"index {k} out of range for {self.num_pairs} pairs")
        k = k % self.num_pairs
        p = k % len(self._sources)
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + k)
        item: dict[str, Any] = make_homography_pair(self._photo(p), self.config, generator)
        item["pair_names"] = (self.names[p], self.names[p])
        item["index"] = k
        return item


def collate_pairs(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack items into an ELoFTR-style batch: tensors gain a batch dim, the rest become lists.

    ``pair_names`` becomes a tuple of two lists (as PyTorch's default collate gives ELoFTR).
    """
    if not items:
        raise ValueError("items: expected at least one item")
    batch: dict[str, Any] = {}
    for key in items[0]:
        values = [it[key] for it in items]
        if isinstance(values[0], Tensor):
            batch[key] = torch.stack(values)
        elif key == "pair_names":
            batch[key] = tuple(list(v) for v in zip(*values))
        else:
            batch[key] = values
    return batch


# ----- the stereo pair ---------------------------------------------------------------------------
class StereoPair(NamedTuple):
    """The motorcycle pair at the working size (left = image 0, right = image 1).

    image0, image1: (1, H, W) float32 gray in [0, 1].
    disparity0: (H, W) float32 left disparity in working pixels, NaN where unknown; the left
        pixel (x, y) shows the same point as the right pixel (x - d, y).
    depth0: (H, W) float32 metres, 0 where unknown (``f * baseline / (d + doffs)``).
    depth1: (H, W) float32 metres, 0 where unknown: depth0 splatted to the right view (the
        nearest surface wins), holes where the right view sees what the left does not.
    K0, K1: (3, 3) float64 intrinsics (``K1``'s cx = cx0 + doffs).
    T_0to1: (4, 4) float64, ``X1 = R X0 + t`` with ``R = I``, ``t = (-baseline, 0, 0)``.
    baseline: metres. doffs: px at the working scale. scale: the resize factor. offset: the
        crop's (y, x) in the resized image.
    """

    image0: Tensor
    image1: Tensor
    disparity0: Tensor
    depth0: Tensor
    depth1: Tensor
    K0: Tensor
    K1: Tensor
    T_0to1: Tensor
    baseline: float
    doffs: float
    scale: float
    offset: tuple[int, int]


def depth_from_disparity(disparity: Tensor, f: float, baseline: float, doffs: float) -> Tensor:
    """Middlebury depth ``Z = f * baseline / (d + doffs)``; 0 where d is not finite or Z <= 0.

    Args:
        disparity: (..., H, W) in pixels (same scale as ``f`` and ``doffs``).
        f: focal length in pixels. baseline: in the unit of the returned depth. doffs: pixels.

    Returns:
        Depth, shape and dtype of ``disparity``.
    """
    denom = disparity + doffs
    ok = torch.isfinite(disparity) & (denom > 0)
    z = f * baseline / torch.where(ok, denom, torch.ones_like(denom))
    return torch.where(ok, z, torch.zeros_like(z))


def _splat_depth(depth0: Tensor, disparity0: Tensor) -> Tensor:
    """Forward-splat left depth to the right view at (round(x - d), y); nearest wins."""
    H, W = depth0.shape
    d = disparity0.numpy().astype(np.float64)
    z = depth0.numpy()
    ys, xs = np.nonzero(np.isfinite(d) & (z > 0))
    x1 = np.rint(xs - d[ys, xs]).astype(np.int64)
    keep = (x1 >= 0) & (x1 < W)
    ys, xs, x1 = ys[keep], xs[keep], x1[keep]
    order = np.argsort(d[ys, xs], kind="stable")  # ascending disparity: the nearest writes last
    out = np.zeros((H, W), dtype=np.float32)
    out[ys[order], x1[order]] = z[ys[order], xs[order]]
    return torch.from_numpy(out)


def load_stereo_motorcycle(
    scale: float = 1.0 / 3.0,
    size: Optional[Sequence[int]] = (160, 224),
    offset: Optional[Sequence[int]] = None,
) -> StereoPair:
    """The real Middlebury motorcycle pair, resized and cropped, with depth, K and the GT pose.

    Resizing uses antialiased bilinear interpolation with the half-pixel convention (a pixel
    ``x`` of the resized image samples ``(x + 0.5) / scale - 0.5`` of the shipped 500 x 741
    one), so ``f' = scale f``, ``c' = scale (c + 0.5) - 0.5 - offset``, ``d' = scale d`` and
    ``doffs' = scale doffs``; the disparity is resampled by nearest neighbour (no mixing across
    depth edges). Both views are cropped at the same offset, which keeps them rectified.
    The shipped calibration is taken to be in the shipped image's pixel frame (centres at
    integers).

    Args:
        scale: resize factor (1/3 gives 166 x 247; 1/k for an integer k is exact).
        size: (H, W) of the crop, e.g. multiples of 32; None = the whole resized image.
        offset: (y, x) of the crop; None = centred.

    Returns:
        A :class:`StereoPair`.
    """
    if not (isinstance(scale, (int, float)) and 0 < scale <= 1):
        raise ValueError(f"scale: expected a float in (0, 1], got {scale!r}")
    skimage = _skimage()
    left, right, disp = skimage.data.stereo_motorcycle()
    gray = [torch.from_numpy(_to_gray(v)).float() for v in (left, right)]
    disp = torch.from_numpy(np.asarray(disp, dtype=np.float32))
    disp = torch.where(torch.isfinite(disp), disp, torch.full_like(disp, float("nan")))
    H0, W0 = disp.shape
    Hs, Ws = int(math.floor(H0 * scale)), int(math.floor(W0 * scale))
    if scale != 1:
        gray = [
            F.interpolate(
                g[None, None], scale_factor=scale, mode="bilinear", antialias=True,
                align_corners=False, recompute_scale_factor=False,
            )[0, 0].clamp(0.0, 1.0)
            for g in gray
        ]  # fmt: skip
        Hs, Ws = gray[0].shape
        ys = ((torch.arange(Hs, dtype=torch.float64) + 0.5) / scale - 0.5).round().long()
        xs = ((torch.arange(Ws, dtype=torch.float64) + 0.5) / scale - 0.5).round().long()
        disp = disp[ys.clamp(0, H0 - 1)][:, xs.clamp(0, W0 - 1)] * scale
    h, w = (Hs, Ws) if size is None else (int(size[0]), int(size[1]))
    if h > Hs or w > Ws or h < 1 or w < 1:
        raise ValueError(f"size: {(h, w)} does not fit in the resized image {(Hs, Ws)}")
    if offset is None:
        oy, ox = (Hs - h) // 2, (Ws - w) // 2
    else:
        oy, ox = int(offset[0]), int(offset[1])
        if not (0 <= oy <= Hs - h and 0 <= ox <= Ws - w):
            raise ValueError(f"offset: {(oy, ox)} puts the crop {(h, w)} outside {(Hs, Ws)}")
    gray = [g[oy : oy + h, ox : ox + w].contiguous() for g in gray]
    disp = disp[oy : oy + h, ox : ox + w].contiguous()
    cal = MOTORCYCLE_CALIBRATION
    f = cal["f"] * scale
    cx = (cal["cx"] + 0.5) * scale - 0.5 - ox
    cy = (cal["cy"] + 0.5) * scale - 0.5 - oy
    doffs = cal["doffs"] * scale
    K0 = torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K1 = K0.clone()
    K1[0, 2] = cx + doffs
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = -cal["baseline"]  # the right camera sits +baseline along the left camera's x
    depth0 = depth_from_disparity(disp, f, cal["baseline"], doffs)
    depth1 = _splat_depth(depth0, disp)
    return StereoPair(
        gray[0][None], gray[1][None], disp, depth0, depth1, K0, K1, T,
        cal["baseline"], doffs, float(scale), (oy, ox),
    )  # fmt: skip


def stereo_batch(pair: StereoPair) -> dict[str, Any]:
    """An ELoFTR-style batch of one stereo pair (what depth+pose supervision reads).

    Returns:
        ``image0``/``image1`` (1, 1, H, W), ``depth0``/``depth1`` (1, H, W), ``K0``/``K1``
        (1, 3, 3), ``T_0to1``/``T_1to0`` (1, 4, 4), ``pair_names``.
    """
    return {
        "image0": pair.image0[None],
        "image1": pair.image1[None],
        "depth0": pair.depth0[None],
        "depth1": pair.depth1[None],
        "K0": pair.K0[None],
        "K1": pair.K1[None],
        "T_0to1": pair.T_0to1[None],
        "T_1to0": torch.linalg.inv(pair.T_0to1)[None],
        "pair_names": (["motorcycle_left"], ["motorcycle_right"]),
    }


def stereo_gt_matches(
    disparity0: Tensor, step: int = 4, width1: Optional[int] = None
) -> tuple[Tensor, Tensor]:
    """Ground-truth matches from the disparity on a pixel grid.

    Args:
        disparity0: (H, W) left disparity (NaN = unknown).
        step: grid spacing in pixels.
        width1: width of the right image (default W): matches leaving it are dropped.

    Returns:
        mkpts0, mkpts1: (K, 2) float32 pixel coordinates ``(x, y)`` and ``(x - d, y)``.
    """
    check_tensor("disparity0", disparity0, (None, None), floating=True)
    H, W = disparity0.shape
    width1 = W if width1 is None else int(width1)
    ys, xs = torch.meshgrid(torch.arange(0, H, step), torch.arange(0, W, step), indexing="ij")
    ys, xs = ys.reshape(-1), xs.reshape(-1)
    d = disparity0[ys, xs]
    x1 = xs.to(d.dtype) - d
    ok = torch.isfinite(d) & (x1 >= 0) & (x1 <= width1 - 1)
    p0 = torch.stack([xs, ys], -1).to(torch.float32)[ok]
    p1 = torch.stack([x1, ys.to(d.dtype)], -1).to(torch.float32)[ok]
    return p0, p1


class MatchPrecision(NamedTuple):
    """precision = correct / evaluated (NaN when nothing could be evaluated); ``evaluated`` counts
    matches whose left point has a known disparity; ``total`` all matches; ``errors`` (K,) the
    Chebyshev error ``max(|x0 - d - x1|, |y0 - y1|)`` per match (NaN where not evaluated)."""

    precision: float
    correct: int
    evaluated: int
    total: int
    errors: Tensor


def stereo_match_precision(
    mkpts0: Tensor, mkpts1: Tensor, disparity0: Tensor, threshold: float = 1.0
) -> MatchPrecision:
    """Precision of left -> right matches against the ground-truth disparity.

    A match ``(x0, y0) -> (x1, y1)`` is correct when ``|x0 - d - x1| <= threshold`` and
    ``|y0 - y1| <= threshold``, with ``d`` the disparity at the nearest pixel of ``(x0, y0)``
    (nearest, not bilinear: no mixing across depth edges). Matches whose left point is outside
    the image or has no known disparity are not evaluated.

    Args:
        mkpts0: (K, 2) left points (x, y), pixels of the working image.
        mkpts1: (K, 2) right points.
        disparity0: (H, W) left disparity (NaN unknown), e.g. ``StereoPair.disparity0``.
        threshold: pixels (> 0).

    Returns:
        A :class:`MatchPrecision`.
    """
    sizes: dict = {}
    check_tensor("mkpts0", mkpts0, ("K", 2), sizes=sizes, floating=True)
    check_tensor("mkpts1", mkpts1, ("K", 2), sizes=sizes, floating=True)
    check_tensor("disparity0", disparity0, (None, None), floating=True)
    if not threshold > 0:
        raise ValueError(f"threshold: expected > 0, got {threshold}")
    H, W = disparity0.shape
    p0 = mkpts0.detach().double().cpu()
    p1 = mkpts1.detach().double().cpu()
    xi, yi = p0[:, 0].round().long(), p0[:, 1].round().long()
    inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
    d = torch.full((p0.shape[0],), float("nan"), dtype=torch.float64)
    d[inside] = disparity0.detach().cpu().double()[yi[inside], xi[inside]]
    err = torch.maximum((p0[:, 0] - d - p1[:, 0]).abs(), (p0[:, 1] - p1[:, 1]).abs())
    ok = torch.isfinite(d)
    err = torch.where(ok, err, torch.full_like(err, float("nan")))
    evaluated = int(ok.sum())
    correct = int((ok & (err <= threshold)).sum())
    precision = correct / evaluated if evaluated else float("nan")
    return MatchPrecision(precision, correct, evaluated, int(p0.shape[0]), err)
