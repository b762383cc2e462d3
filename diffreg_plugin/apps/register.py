"""``diffreg register SRC TGT``: read two point clouds, register them, print and write the result.

The work is :func:`diffreg_plugin.pipelines.registration.register_clouds`; this module reads
the files, writes ``.npz`` / ``.txt`` results and maps errors to exit codes.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Dict

import numpy as np
import torch

from diffreg_plugin._io import atomic_path, check_output_path, write_text
from diffreg_plugin.io.pointclouds import load_point_cloud
from diffreg_plugin.pipelines.registration import register_clouds

__all__ = ["main_register", "write_registration"]


def write_registration(result: Dict[str, Any], path: Path) -> Path:
    """Write a :func:`register_clouds` result as ``.npz`` or ``.txt``.

    ``.npz``: arrays ``valid`` (bool), ``src_corr`` (K, 3), ``tgt_corr`` (K, 3), ``score``
    (K,), ``seconds``, and ``transform`` (4, 4) + ``inlier`` (K,) + ``method`` +
    ``overlap_learned`` (+ ``overlap_fpfh``) (rigid) or ``flow`` (P, 3) (non-rigid).

    ``.txt``: ``#`` comment lines (the message; for rigid the 4 x 4 transform rows, prefixed
    ``# T``), then one line per row of data: rigid ``sx sy sz tx ty tz score inlier`` per
    correspondence; non-rigid ``fx fy fz`` per source point (in the input's order).
    """
    path = Path(path)
    if path.suffix.lower() not in (".npz", ".txt"):
        raise ValueError(f"out: expected a .npz or .txt file, got {path}")
    if path.suffix.lower() == ".npz":
        arrays = {
            k: np.asarray(v) for k, v in result.items() if k not in ("message", "note", "overlap")
        }
        arrays.update({f"overlap_{k}": np.asarray(v) for k, v in result.get("overlap", {}).items()})
        with atomic_path(path) as tmp:
            np.savez(tmp, **arrays)
        return path
    lines = [f"# {result['message']}", f"# valid {int(result['valid'])}"]
    if "transform" in result:
        lines += ["# T " + " ".join(f"{v:.9g}" for v in row) for row in result["transform"]]
        lines.append("# sx sy sz tx ty tz score inlier")
        for a, b, s, i in zip(result["src_corr"], result["tgt_corr"], result["score"],
                              result["inlier"]):  # fmt: skip
            lines.append(" ".join(f"{v:.9g}" for v in (*a, *b, s)) + f" {int(i)}")
    else:
        lines.append("# fx fy fz (flow of each source point)")
        lines += [" ".join(f"{v:.9g}" for v in row) for row in result["flow"]]
    return write_text(path, "\n".join(lines) + "\n")


def main_register(args: Any) -> int:
    """``diffreg register SRC TGT``: print the result; exit 1 when nothing was determined."""
    try:
        if args.out is not None:  # before any work: a bad path must not cost a run
            check_output_path(args.out, "--out", (".npz", ".txt"),
                              protect=(args.src, args.tgt, args.checkpoint))  # fmt: skip
        src = load_point_cloud(args.src)
        tgt = load_point_cloud(args.tgt)
        previous = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            result = register_clouds(
                src, tgt, nonrigid=args.nonrigid, checkpoint_path=args.checkpoint,
                steps=args.steps, warm=args.warm, samples=getattr(args, "samples", None),
                refine=not args.no_icp,
                fallback=getattr(args, "fallback", None), seed=args.seed,
            )  # fmt: skip
        finally:
            torch.set_num_threads(previous)
    except (ValueError, ImportError) as err:  # ImportError: open3d for FPFH (host or fallback)
        print(f"diffreg register: error: {err}", file=sys.stderr)
        return 2
    if result["note"]:
        print(f"warning: {result['note']}", file=sys.stderr)
    print(result["message"])
    if "transform" in result and result["valid"]:
        print("transform (tgt = R @ src + t), 4 x 4:")
        for row in result["transform"]:
            print("  " + " ".join(f"{v: .6f}" for v in row))
    if args.out is not None:
        print(f"wrote {write_registration(result, args.out)}")
    return 0 if result["valid"] else 1
