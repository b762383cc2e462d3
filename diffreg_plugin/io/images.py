"""Readers of users' image files: grayscale float tensors, resized, with the scale back to the file.

Pillow (a dependency of torchvision) decodes; the size is checked from the header before decoding.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Tuple, Union

import numpy as np
import torch
from torch import Tensor

__all__ = ["MAX_PIXELS", "MIN_SIDE", "load_image"]

MIN_SIDE = 16
"""Smallest accepted image side (pixels): two coarse cells of 8 pixels."""
#: The largest image ``load_image`` decodes (pixels); checked from the header, before decoding.
MAX_PIXELS = 100_000_000


def load_image(
    path: Union[str, Path], name: str = "image", resize: int = 0
) -> Tuple[Tensor, Tuple[float, float]]:
    """Read an image file as a grayscale tensor in [0, 1], resized so its long side is <= resize.

    Args:
        path: a local image file (PNG, JPEG, ... anything Pillow opens).
        name: the argument's name for error messages (``IMG0``, ``IMG1``).
        resize: the longest side after resizing (0 = keep the size); an image already within
            the limit is not enlarged.

    Returns:
        ``(image (1, H, W) float32 in [0, 1], (sx, sy))``: original pixels per pixel of the
        returned image along x and y ((1.0, 1.0) when not resized); a point ``(x, y)`` of the
        returned image is ``((x + 0.5) * sx - 0.5, (y + 0.5) * sy - 0.5)`` in the file.

    Raises:
        ValueError: naming ``name``: no such file, not an image, an image side below
            :data:`MIN_SIDE` (before or after resizing), or a negative ``resize``.
        ImportError: Pillow is missing.
    """
    if isinstance(resize, bool) or not isinstance(resize, int) or resize < 0:
        raise ValueError(f"resize: expected an int >= 0, got {resize!r}")
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError as err:  # pragma: no cover - Pillow comes with matplotlib / torchvision
        raise ImportError(
            f"{name}: reading images needs Pillow (pip install pillow) ({err})"
        ) from err
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{name}: no such file: {path}")
    try:
        with Image.open(path) as img:  # reads the header only
            w, h = img.size
            if w * h > MAX_PIXELS:  # before decoding: a bomb or a huge scan never fills memory
                raise ValueError(
                    f"{name}: {path} is {w} x {h} = {w * h / 1e6:.0f} megapixels; images above "
                    f"{MAX_PIXELS / 1e6:.0f} megapixels are refused (downscale it first)"
                )
            img.load()
            array = _gray_array(img)
    except (UnidentifiedImageError, OSError, SyntaxError, Image.DecompressionBombError) as err:
        raise ValueError(f"{name}: {path} is not a readable image ({err})") from None
    except ValueError as err:  # e.g. NaN pixels in a float image
        raise ValueError(f"{name}: {path}: {err}") from None
    H, W = array.shape
    if min(H, W) < MIN_SIDE:
        raise ValueError(
            f"{name}: the image is {W} x {H} pixels; both sides must be at least {MIN_SIDE}"
        )
    image = torch.from_numpy(array).float()[None]
    scale = (1.0, 1.0)
    if resize and max(H, W) > resize:
        factor = max(H, W) / resize
        size = (max(1, round(H / factor)), max(1, round(W / factor)))
        if min(size) < MIN_SIDE:
            raise ValueError(
                f"{name}: resizing {W} x {H} to a long side of {resize} gives {size[1]} x "
                f"{size[0]}; both sides must be at least {MIN_SIDE} (use a larger resize)"
            )
        image = torch.nn.functional.interpolate(
            image[None], size=size, mode="bilinear", antialias=True, align_corners=False
        )[0].clamp(0.0, 1.0)
        scale = (W / size[1], H / size[0])
    return image.contiguous(), scale


def _gray_array(img: Any) -> np.ndarray:
    """A PIL image -> (H, W) float64 in [0, 1] (palette / RGB(A) / LA to luma; 16-bit scaled)."""
    if img.mode.startswith("I;16"):
        return np.asarray(img, dtype=np.float64) / 65535.0
    if img.mode == "I":  # 32-bit signed: 16-bit files open as "I" too
        array = np.asarray(img, dtype=np.float64)
        lo, hi = float(array.min()), float(array.max())
        if lo >= 0 and hi <= 65535:
            return array / (65535.0 if hi > 255 else 255.0)
        return (array - lo) / (hi - lo)  # beyond 16 bits or negative: the values' own range
    if img.mode == "F":
        array = np.asarray(img, dtype=np.float64)
        finite = np.isfinite(array)
        if not finite.all():
            raise ValueError("the image holds NaN or Inf pixel values")
        lo, hi = float(array.min()), float(array.max())
        return (array - lo) / (hi - lo) if hi > lo else np.zeros_like(array)
    if img.mode != "L":
        img = img.convert("L")
    return np.asarray(img, dtype=np.float64) / 255.0
