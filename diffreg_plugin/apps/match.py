"""``diffreg match IMG0 IMG1``: match two image files with the shipped 2D weights, draw the matches.

The work is :mod:`diffreg_plugin.pipelines.matching`; this module writes the figure and the
matches file and maps errors to exit codes. The default pipeline is the reference
ELoFTR-style host (:mod:`diffreg_plugin.hosts.eloftr`)
wrapped with the ``image2d`` Diff-Reg head through the ``eloftr`` adapter
(``wrap(host, "eloftr", head, eval_mode="replace", num_steps=K)``): the host's coarse matrix is
replaced by the head's reverse-diffusion sample (from noise, or ``--warm``: from the host's own
matrix noised to ``warm_start_t``), the host re-derives its coarse matches from it and refines
them to sub-pixel positions with its fine stage. ``--no-head`` runs the host alone.

Weights: ``diffreg_plugin/weights/image2d.pt`` (``python -m
diffreg_plugin.bench.runners.train_demo_weights --tasks image2d``: the host and the head trained
jointly
on homographies of scikit-image's training photos, 160 x 160 crops), or ``--checkpoint PATH``, a
local file with the modules ``host`` (an ``ELoFTRHost``) and ``head`` (an ``image2d`` head)
written by :func:`diffreg_plugin.checkpoint.save_modules`. Nothing is downloaded.

Images: PNG, JPEG or anything else Pillow reads; colour (RGB, RGBA, palette) is converted to
grayscale (ITU-R 601 luma, Pillow's ``"L"``), 16-bit images are scaled to [0, 1]. With
``--resize N`` (default :data:`DEFAULT_RESIZE`) an image whose long side exceeds N is resized
(antialiased) so that its long side is N, keeping the aspect ratio; ``--resize 0`` keeps the
size. Any size of at least :data:`MIN_SIDE` pixels per side works (the host pads to multiples of
32 and never matches in the padding). Keypoints are reported in the pixels of the original
files (``x`` = column, ``y`` = row, pixel centres at integers).

Outputs: the number of matches on stdout; ``--out FILE.png`` (default ``results/matches.png``):
both images side by side, one line per match coloured by its confidence (viridis, colour bar);
``--matches FILE``: ``.txt`` (a header line, then ``x0 y0 x1 y1 score`` per match) or ``.npz``
(arrays ``kpts0`` (K, 2), ``kpts1`` (K, 2), ``score`` (K,), float64, and ``image0_hw``,
``image1_hw``). Exit status 0 with at least one match, 1 when no match passed the threshold
(the files are still written), 2 on bad input (a one-line error naming the argument).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Dict, Union

import numpy as np

from diffreg_plugin._io import atomic_path, check_output_path
from diffreg_plugin.pipelines.matching import (
    DEFAULT_RESIZE,
    lightglue_available,
    match_files,
    match_files_lightglue,
)

__all__ = ["MATCH_COLUMNS", "draw_matches", "main", "write_matches"]

MATCH_COLUMNS = ("x0", "y0", "x1", "y1", "score")
"""Columns of the ``.txt`` matches file."""

_HINT = (
    "the match figure needs matplotlib: pip install 'diffreg-plugin[bench3d]' "
    "(or pip install matplotlib)"
)


def write_matches(result: Dict[str, Any], path: Union[str, Path]) -> Path:
    """Write the matches as ``.txt`` (``x0 y0 x1 y1 score`` rows) or ``.npz`` (see the module doc).

    Raises:
        ValueError: naming ``--matches`` when the suffix is neither ``.txt`` nor ``.npz``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".txt", ".npz"):
        raise ValueError(f"--matches: expected a .txt or .npz file, got {str(path)!r}")
    kpts0 = np.asarray(result["kpts0"], dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(result["kpts1"], dtype=np.float64).reshape(-1, 2)
    score = np.asarray(result["score"], dtype=np.float64).reshape(-1)
    with atomic_path(path) as tmp:
        if suffix == ".npz":
            np.savez(
                tmp, kpts0=kpts0, kpts1=kpts1, score=score,
                image0_hw=np.asarray(result["hw0"]), image1_hw=np.asarray(result["hw1"]),
            )  # fmt: skip
        else:
            rows = np.concatenate([kpts0, kpts1, score[:, None]], axis=1)
            np.savetxt(tmp, rows, fmt="%.3f %.3f %.3f %.3f %.6f", header=" ".join(MATCH_COLUMNS))
    return path


def draw_matches(result: Dict[str, Any], path: Union[str, Path], title: str = "") -> Path:
    """Both images side by side, the matches as lines coloured by confidence (a PNG).

    Args:
        result: :func:`match_files`'s dict (``image0``, ``image1`` (H, W), ``draw0``,
            ``draw1`` (K, 2) in those images' pixels, ``score`` (K,) in [0, 1]).
        path: the PNG to write (folders are created).
        title: the figure's title.

    Returns:
        ``path``.

    Raises:
        ImportError: matplotlib is missing (with the install hint).
        ValueError: naming ``--out`` when the suffix is not ``.png``.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"--out: expected a .png file, got {str(path)!r}")
    try:
        from matplotlib import colormaps
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.cm import ScalarMappable
        from matplotlib.collections import LineCollection
        from matplotlib.colors import Normalize
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(f"{_HINT} ({err})") from err
    img0, img1 = np.asarray(result["image0"]), np.asarray(result["image1"])
    (h0, w0), (h1, w1) = img0.shape, img1.shape
    gap = max(8, (w0 + w1) // 100)
    canvas = np.ones((max(h0, h1), w0 + gap + w1), dtype=np.float64)
    canvas[:h0, :w0] = img0
    canvas[:h1, w0 + gap :] = img1
    height = 4.0
    width = height * canvas.shape[1] / canvas.shape[0] + 1.0
    fig = Figure(figsize=(min(width, 16.0), height), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(canvas, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
    a = np.asarray(result["draw0"], dtype=np.float64).reshape(-1, 2)
    b = np.asarray(result["draw1"], dtype=np.float64).reshape(-1, 2) + np.array([w0 + gap, 0.0])
    score = np.asarray(result["score"], dtype=np.float64).reshape(-1)
    norm = Normalize(vmin=0.0, vmax=1.0)
    cmap = colormaps["viridis"]
    if len(score):
        order = np.argsort(score)  # the most confident lines on top
        lines = LineCollection(
            np.stack([a[order], b[order]], 1), colors=cmap(norm(score[order])), linewidths=0.7,
            alpha=0.8,
        )  # fmt: skip
        ax.add_collection(lines)
        ax.scatter(a[:, 0], a[:, 1], s=2, c=cmap(norm(score)), linewidths=0)
        ax.scatter(b[:, 0], b[:, 1], s=2, c=cmap(norm(score)), linewidths=0)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, fraction=0.025, pad=0.01,
                 label="confidence")  # fmt: skip
    ax.set_xlim(-0.5, canvas.shape[1] - 0.5)
    ax.set_ylim(canvas.shape[0] - 0.5, -0.5)
    ax.axis("off")
    ax.set_title(title or f"{len(score)} matches", fontsize=9)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    return path


def main(args: argparse.Namespace) -> int:
    """``diffreg match IMG0 IMG1``: print the number of matches and where the outputs went.

    Returns:
        0 with at least one match, 1 with none (outputs still written), 2 on bad input or a
        missing optional part (one line on stderr naming the argument).
    """
    inputs = (args.img0, args.img1, args.checkpoint)
    try:  # before any work: a bad path must not cost a run
        out = check_output_path(args.out, "--out", (".png",), protect=inputs)
        if args.matches is not None:
            check_output_path(args.matches, "--matches", (".txt", ".npz"), protect=(*inputs, out))
    except ValueError as err:
        return _fail(str(err))
    matcher = getattr(args, "matcher", "reference")
    if matcher == "auto":
        matcher = "disk-lightglue" if lightglue_available() else "reference"
    try:
        if getattr(args, "refine", False) and matcher != "disk-lightglue":
            raise ValueError(
                "--refine: only with --matcher disk-lightglue (the reference "
                "matcher refines by default; --no-head turns it off)"
            )
        if args.resize is not None and (isinstance(args.resize, bool) or args.resize < 0):
            raise ValueError(f"--resize: expected an int >= 0, got {args.resize!r}")
        if matcher == "disk-lightglue":
            if args.threshold is not None:
                raise ValueError("--threshold: LightGlue applies its own filter threshold (0.1)")
            if args.no_head and (args.refine or args.checkpoint is not None):
                raise ValueError("--no-head: contradicts --refine / --checkpoint")
            result = match_files_lightglue(
                args.img0, args.img1, checkpoint_path=args.checkpoint, steps=args.steps,
                warm=args.warm, refine=args.refine, seed=args.seed,
                resize=640 if args.resize is None else args.resize,
            )  # fmt: skip
        else:
            result = match_files(
                args.img0, args.img1, checkpoint_path=args.checkpoint, steps=args.steps,
                warm=args.warm, no_head=args.no_head, threshold=args.threshold, seed=args.seed,
                resize=DEFAULT_RESIZE if args.resize is None else args.resize,
            )  # fmt: skip
    except (ValueError, ImportError, FileNotFoundError) as err:
        return _fail(str(err))
    count = len(result["score"])
    print(
        f"{count} matches between {args.img0} and {args.img1} ({result['mode']}; "
        f"{result['seconds']:.1f} s)"
    )
    written = []
    if args.matches is not None:
        written.append(write_matches(result, args.matches))
    title = f"{count} matches ({result['mode']}); colour = confidence"
    try:
        written.append(draw_matches(result, out, title=title))
    except ImportError as err:
        return _fail(str(err))
    print("wrote " + ", ".join(str(p) for p in written))
    if count == 0:
        print("no match passed the threshold", file=sys.stderr)
        return 1
    return 0


def _fail(message: str) -> int:
    print(f"diffreg match: error: {' '.join(message.split())}", file=sys.stderr)
    return 2
