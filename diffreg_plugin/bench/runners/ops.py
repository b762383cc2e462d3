"""`diffreg bench-ops`: operator timings measured side by side in one process.

Rows: our ``sinkhorn`` against POT's torch-backend ``sinkhorn_log`` on the same problem with the
same iteration count; a plain tensor copy of the same size (the memory-bandwidth bound: one Sinkhorn
iteration reads the matrix twice); one denoise step of a generic head, forward and forward+backward.
Medians over repeats, after one warm-up call. For stable CPU timings run it with
MALLOC_MMAP_THRESHOLD_=4294967296 MALLOC_TRIM_THRESHOLD_=4294967296 (``make bench-ops`` does).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Callable

import torch

from diffreg_plugin._io import write_json
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import create_denoiser
from diffreg_plugin.projections import sinkhorn


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn`` in milliseconds over ``repeats`` calls after one warm-up."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def bench_sinkhorn(size: int, iters: int, repeats: int) -> dict:
    """Ours vs POT (torch backend) on one (size x size) problem, plus the copy bound."""
    import ot  # the reference; a dev dependency, imported only here

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, size, size, generator=g)
    a = torch.full((size,), 1.0 / size)
    cost = -logits[0]
    ours = median_ms(lambda: sinkhorn(logits, iters=iters), repeats)
    pot = median_ms(
        lambda: ot.bregman.sinkhorn_log(a, a, cost, reg=1.0, numItermax=iters, stopThr=0.0),
        repeats,
    )
    dst = torch.empty_like(logits)
    copy = median_ms(lambda: dst.copy_(logits), repeats)
    bytes_matrix = logits.numel() * logits.element_size()
    return {
        "size": size,
        "iters": iters,
        "ours_ms": ours,
        "pot_ms": pot,
        "speedup_vs_pot": pot / ours,
        "copy_ms": copy,
        # A copy reads and writes the matrix once; an iteration reads it twice.
        "copy_GBps": 2 * bytes_matrix / copy / 1e6,
        "ours_GBps": 2 * iters * bytes_matrix / ours / 1e6,
    }


def bench_step(tokens: int, d_model: int, n_layers: int, repeats: int) -> dict:
    """One denoise step of the generic head on a (1, tokens, tokens) problem."""
    torch_state = torch.random.get_rng_state()
    torch.manual_seed(0)
    head = create_denoiser("generic", feat_dim=d_model, d_model=d_model, n_layers=n_layers)
    torch.random.set_rng_state(torch_state)
    g = torch.Generator().manual_seed(0)
    cond = MatchingCondition(
        torch.randn(1, tokens, d_model, generator=g), torch.randn(1, tokens, d_model, generator=g)
    )
    x_t = torch.randn(1, tokens, tokens, generator=g)
    t = torch.tensor([500])

    def forward() -> None:
        with torch.no_grad():
            head(x_t, t, cond)

    def forward_backward() -> None:
        head.zero_grad(set_to_none=True)
        head(x_t, t, cond).matrix.sum().backward()

    return {
        "tokens_per_side": tokens,
        "d_model": d_model,
        "n_layers": n_layers,
        "sinkhorn_iters": head.config.sinkhorn_iters,
        "forward_ms": median_ms(forward, repeats),
        "forward_backward_ms": median_ms(forward_backward, repeats),
    }


def run(quick: bool = False, repeats: int = 5) -> dict:
    sizes = (256, 512) if quick else (1024, 4096)
    tokens = 256 if quick else 1024
    repeats = min(repeats, 2) if quick else repeats
    return {
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "sinkhorn": [bench_sinkhorn(s, 20, repeats) for s in sizes],
        "denoise_step": bench_step(tokens, d_model=128, n_layers=6, repeats=repeats),
    }


def format_report(result: dict) -> str:
    lines = [
        f"torch {result['torch']}, {result['threads']} threads; medians",
        "",
        "| size | iters | ours ms | POT ms | speed-up | ours GB/s | copy GB/s | of bound |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["sinkhorn"]:
        lines.append(
            f"| {r['size']}x{r['size']} | {r['iters']} | {r['ours_ms']:.1f} | {r['pot_ms']:.1f} | "
            f"{r['speedup_vs_pot']:.2f} | {r['ours_GBps']:.1f} | {r['copy_GBps']:.1f} | "
            f"{r['ours_GBps'] / r['copy_GBps']:.2f} |"
        )
    s = result["denoise_step"]
    lines += [
        "",
        f"denoise step, generic head d={s['d_model']} layers={s['n_layers']} "
        f"sinkhorn_iters={s['sinkhorn_iters']}, {s['tokens_per_side']} tokens per side:",
        f"  forward {s['forward_ms']:.1f} ms, forward+backward {s['forward_backward_ms']:.1f} ms",
    ]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    result = run(quick=args.quick, repeats=args.repeats)
    print(format_report(result))
    out = Path(args.out)
    write_json(out, result)
    print(f"wrote {out}")
    return 0
