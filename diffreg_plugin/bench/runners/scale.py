"""`diffreg bench-scale`: speed, memory and scale of the head at Efficient-LoFTR scale.

The paper's anchor: Diff-Reg took 164.2 ms per ScanNet pair against Efficient LoFTR's 25.6 ms,
6.4 times its host. This benchmark measures, side by side in one process (medians of repeats,
the repeats interleaved so that load from other processes hits every row alike):

1. ``overhead``: the ELoFTR-style reference host (:mod:`diffreg_plugin.hosts.eloftr`,
   configured as ELoFTR at 640 x 480: resnet18 to stride 8, d = 256, 8 heads, 4 aggregated
   attention layers with s = 4, so 60 x 80 = 4800 coarse cells per image; a stand-in of that
   cost when the module is missing) alone, and wrapped with a head in ``eval_mode="shadow"``
   (the host's forward plus ``head.sample``, nothing of the host skipped), for the ``image2d``
   head and the ``generic`` head (d = 64, 2 layers), 1, 2 and 4 steps, from noise and warm
   started from the host's matrix. Ratio = wrapped / host, per repeat, median.
2. ``stages``: one denoise step of each head split into its stages (noisy read, embedding,
   transformer, logits, projection, sampler step): where the time goes.
3. ``sinkhorn``: ``sinkhorn(impl="exp")`` (the default at these sizes), ``impl="log"`` and
   POT's torch-backend ``sinkhorn_log`` with the same iterations, and a plain copy of the matrix:
   achieved bandwidth, counting two reads of the matrix per iteration, against the copy's
   (read + write). Forward + backward of both implementations at the smallest size.
4. ``memory``: peak resident memory growth of ``head.sample`` per size and steps, in units of
   one float32 (M, N) matrix, and its time (one run after a warm-up). Method: a subprocess per
   head runs every size; glibc is told to serve every allocation above 64 KiB with mmap
   (``MALLOC_MMAP_THRESHOLD_=65536``, fixed, so freed matrices go back to the system at once);
   before each measured call ``/proc/self/clear_refs`` resets the peak (``VmHWM``), after it the
   peak minus the resident size before the call is the call's peak growth. (tracemalloc does not
   see torch's CPU allocations.)
5. ``accuracy``: the fast paths against the reference ones on the measured inputs.

For stable CPU timings run it with MALLOC_MMAP_THRESHOLD_=4294967296
MALLOC_TRIM_THRESHOLD_=4294967296 (no page faults from fresh mmaps in the timed loops).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin._io import write_json
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import MatchingMatrixDenoiser, create_denoiser
from diffreg_plugin.projections import _masked_softmax, dual_softmax, sinkhorn

__all__ = ["main", "run", "format_report"]

STEPS = (1, 2, 4)
GOAL_RATIO = 1.5  # (host + head with 4 steps) / host on this CPU
GOAL_SINKHORN = 1.5  # speed-up over POT's sinkhorn_log
GOAL_MATRICES = 4.0  # peak memory of sample() at 4800 x 4800, in float32 matrices


# ----- settings ---------------------------------------------------------------------------------
def _settings(quick: bool) -> dict:
    if quick:
        return {
            "image_hw": (64, 64),  # 8 x 8 coarse cells
            "host": {
                "backbone": "tiny",
                "d_model": 32,
                "n_heads": 4,
                "n_layers": 2,
                "agg_size": 1,
                "border_rm": 1,
            },
            "generic": {"d_model": 32, "n_layers": 2},
            "sinkhorn_sizes": (64, 128),
            "memory_sizes": ((8, 8), (16, 16)),
            "memory_steps": (1, 2),
        }
    return {
        "image_hw": (480, 640),  # ELoFTR's ScanNet/MegaDepth-like 640 x 480: 60 x 80 cells
        "host": {
            "backbone": "resnet18",
            "d_model": 256,
            "n_heads": 8,
            "n_layers": 4,
            "agg_size": 4,
            "border_rm": 2,
        },
        "generic": {"d_model": 64, "n_layers": 2},
        "sinkhorn_sizes": (1024, 4096),
        "memory_sizes": ((32, 32), (32, 64), (60, 80)),  # 1024, 2048, 4800 cells per side
        "memory_steps": STEPS,
    }


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Parameter initialisation from ``seed`` without touching the caller's global RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def _ms(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1000


def interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Wall times (ms) of every function, ``repeats`` rounds, one call of each per round.

    Each function is called once first (warm-up, not timed). Interleaving puts the load of
    other processes on all rows alike, so ratios of medians (or medians of per-round ratios)
    stay meaningful on a shared machine.
    """
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name].append(_ms(fn))
    return times


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


# ----- hosts and heads --------------------------------------------------------------------------
class _StandInCoarseMatching(nn.Module):
    """ELoFTR's ``coarse_matching`` interface: dual softmax, mutual nearest matches."""

    def __init__(self, thr: float = 0.2) -> None:
        super().__init__()
        self.thr = thr

    def forward(self, feat_c0, feat_c1, data, mask_c0=None, mask_c1=None) -> None:
        sim = feat_c0 @ feat_c1.transpose(1, 2) / feat_c0.shape[-1]
        conf = dual_softmax(sim, mask_c0, mask_c1, temperature=0.1)
        data["conf_matrix"] = conf
        data.update(self.get_coarse_match(conf, data))

    @torch.no_grad()
    def get_coarse_match(self, conf_matrix: Tensor, data: dict) -> dict:
        mutual = (conf_matrix == conf_matrix.amax(2, keepdim=True)) & (
            conf_matrix == conf_matrix.amax(1, keepdim=True)
        )
        b, i, j = torch.nonzero(mutual & (conf_matrix > self.thr), as_tuple=True)
        return {"b_ids": b, "i_ids": i, "j_ids": j, "mconf": conf_matrix[b, i, j]}


class StandInHost(nn.Module):
    """The cost of ELoFTR's coarse stage where the reference host is missing.

    A strided conv backbone to 1/8 (widths 64, 128, 256), 4 aggregated attention layers
    (self/cross, s = 4) over the two coarse grids, then ``coarse_matching`` (the adapter's tap).
    No fine stage.
    """

    def __init__(
        self, d_model: int = 256, n_heads: int = 8, n_layers: int = 4, agg_size: int = 4, **_: Any
    ) -> None:
        super().__init__()
        from diffreg_plugin.aggregated_attention import AggregatedTransformer

        widths = (64, 128, d_model)
        layers, c_in = [], 1
        for width in widths:
            layers += [nn.Conv2d(c_in, width, 3, 2, 1), nn.BatchNorm2d(width), nn.ReLU()]
            layers += [nn.Conv2d(width, width, 3, 1, 1), nn.BatchNorm2d(width), nn.ReLU()]
            c_in = width
        self.backbone = nn.Sequential(*layers)
        self.loftr_coarse = AggregatedTransformer(d_model, n_heads, n_layers, agg_size=agg_size)
        self.coarse_matching = _StandInCoarseMatching()

    def forward(self, data: dict) -> None:
        image0, image1 = data["image0"], data["image1"]
        B = image0.shape[0]
        feats = self.backbone(torch.cat([image0, image1]))
        hw = tuple(feats.shape[2:])
        data.update(
            {"hw0_i": image0.shape[2:], "hw1_i": image1.shape[2:], "hw0_c": hw, "hw1_c": hw}
        )
        f0, f1 = feats.flatten(2).transpose(1, 2).split(B)
        f0, f1 = self.loftr_coarse(f0, f1, hw, hw)
        self.coarse_matching(f0, f1, data)


def build_host(settings: dict, host: str = "auto") -> tuple[nn.Module, str]:
    """The ELoFTR-scale host in eval mode and a line saying which one it is.

    Args:
        settings: from :func:`_settings`.
        host: "auto" (the reference host when its module exists, else the stand-in),
            "reference" or "standin".
    """
    options = dict(settings["host"])
    if host in ("auto", "reference"):
        try:
            from diffreg_plugin.hosts.eloftr import ELoFTRHost
        except ImportError:
            if host == "reference":
                raise
        else:
            with _seeded(0):
                model = ELoFTRHost(**options).eval()
            return model, "reference ELoFTR-style host (diffreg_plugin.hosts.eloftr), " + (
                ", ".join(f"{k}={v}" for k, v in options.items())
            )
    with _seeded(0):
        model = StandInHost(**options).eval()
    return model, (
        "stand-in of ELoFTR's coarse stage (conv backbone to 1/8 + "
        f"{options['n_layers']} aggregated attention layers, d={options['d_model']}); "
        "no fine stage"
    )


def build_head(kind: str, feat_dim: int, settings: dict) -> MatchingMatrixDenoiser:
    """The ``image2d`` head (defaults) or the ``generic`` head, parameters seeded, eval mode."""
    with _seeded(1):
        if kind == "image2d":
            return create_denoiser("image2d", feat_dim=feat_dim).eval()
        return create_denoiser("generic", feat_dim=feat_dim, **settings["generic"]).eval()


def make_images(settings: dict) -> tuple[Tensor, Tensor]:
    """A deterministic textured pair (B = 1) of ``settings['image_hw']``; the second is shifted."""
    h, w = settings["image_hw"]
    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 1, h // 4 + 2, w // 4 + 2, generator=g)
    image = nn.functional.interpolate(base, size=(h + 16, w + 16), mode="bilinear")
    return image[..., :h, :w].contiguous(), image[..., 16:, 16:].contiguous()


def capture_condition(host: nn.Module, images: tuple[Tensor, Tensor]) -> MatchingCondition:
    """The condition the ``eloftr`` adapter builds at the host's coarse matching."""
    from diffreg_plugin.registry import ADAPTERS

    adapter = ADAPTERS.get("eloftr")()
    captured: dict = {}

    def hook(module, args, kwargs, output):
        captured["cond"] = adapter.extract(module, args, kwargs, output).cond

    handle = host.coarse_matching.register_forward_hook(hook, with_kwargs=True)
    try:
        with torch.no_grad():
            host({"image0": images[0], "image1": images[1]})
    finally:
        handle.remove()
    return captured["cond"]


# ----- 1. overhead ------------------------------------------------------------------------------
def bench_overhead(
    host: nn.Module, heads: dict[str, MatchingMatrixDenoiser], images, repeats: int
) -> dict:
    """Host alone against host + head (wrapped, shadow), interleaved; ratios per round."""
    from diffreg_plugin.wrap import unwrap, wrap

    def plain() -> None:
        with torch.no_grad():
            host({"image0": images[0], "image1": images[1]})

    def wrapped(head: MatchingMatrixDenoiser, steps: int, warm: bool) -> Callable[[], None]:
        def call() -> None:
            kwargs = {"init": "prior"} if warm else {}
            wrap(host, "eloftr", head, eval_mode="shadow", num_steps=steps, sample_kwargs=kwargs)
            try:
                plain()
            finally:
                unwrap(host)

        return call

    fns: dict[str, Callable[[], None]] = {"host": plain}
    for name, head in heads.items():
        for warm in (False, True):
            for steps in STEPS:
                fns[f"{name}|{'warm' if warm else 'noise'}|{steps}"] = wrapped(head, steps, warm)
    times = interleaved(fns, repeats)
    host_ms = times["host"]
    rows = []
    for key, values in times.items():
        if key == "host":
            continue
        name, start, steps = key.split("|")
        ratios = [w / h for w, h in zip(values, host_ms)]
        rows.append(
            {
                # robust to bursts of load from other processes: the best round of each
                "ratio_of_minima": min(values) / min(host_ms),
                "head": name,
                "start": start,
                "steps": int(steps),
                "wrapped_ms": _median(values),
                "head_ms": _median([w - h for w, h in zip(values, host_ms)]),
                "ratio": _median(ratios),
                "ratio_min": min(ratios),
                "ratio_max": max(ratios),
            }
        )
    return {"host_ms": _median(host_ms), "host_ms_all": host_ms, "rows": rows}


# ----- 2. stages --------------------------------------------------------------------------------
def bench_stages(
    head: MatchingMatrixDenoiser,
    cond: MatchingCondition,
    repeats: int,
    host: Optional[Callable[[], object]] = None,
) -> dict:
    """Median time of each stage of one denoise step at t = 500 (and of the whole step).

    ``host``: the host's forward, timed in the same rounds (key "host forward"), so that the
    floor of :func:`floor_ms` compares with a host time measured under the same load.
    """
    from diffreg_plugin.diffusion import DDIMSampler, sample_noise

    B, M, N = cond.shape
    x = sample_noise((B, M, N), head.config.noise, generator=torch.Generator().manual_seed(0))
    t = torch.full((B,), 500, dtype=torch.int64)
    sampler = DDIMSampler(head.schedule)
    sampler.set_timesteps(4, spacing=head.config.spacing, start_t=500)
    state: dict = {}

    def read() -> None:
        state["p"] = head.project_noisy(x, cond, t)

    def embed() -> None:
        state["tokens"] = head.embed(state["p"], t, cond)

    def transformer() -> None:
        state["out"] = head.transformer(state["tokens"], cond)

    def logits() -> None:
        state["logits"] = head.logits(state["out"], cond)

    def project() -> None:
        state["matrix"] = head.project(state["logits"], cond)

    work = x.clone()

    def step() -> None:
        sampler.step(state["matrix"], 0, work, in_place=True)

    def forward() -> None:
        head(x, t, cond)

    def noise() -> None:
        sample_noise((B, M, N), head.config.noise, generator=torch.Generator().manual_seed(1))

    def cacheable() -> None:
        # the part of the embedding that depends on the condition only (the same every step)
        if hasattr(head, "input"):  # image2d: standardise + one shared input projection
            from diffreg_plugin.heads.image2d import standardize

            f0, f1 = cond.feats0, cond.feats1
            if head.config.standardize:
                f0, f1 = standardize(f0, cond.mask0), standardize(f1, cond.mask1)
            head.input(f0), head.input(f1)
        elif hasattr(head, "input0"):  # generic
            head.input0(cond.feats0), head.input1(cond.feats1)

    stages = {
        "noisy read": read,
        "embedding": embed,
        "  of which condition-only (cacheable)": cacheable,
        "transformer": transformer,
        "logits": logits,
        "projection": project,
        "sampler step": step,
        "initial noise (once per sample)": noise,
    }
    if host is not None:
        stages["host forward"] = host
    with torch.no_grad():
        times = {name: [] for name in [*stages, "whole step (forward)"]}
        for _ in range(repeats + 1):  # the first round is the warm-up
            for name, fn in stages.items():
                times[name].append(_ms(fn))
            times["whole step (forward)"].append(_ms(forward))
    return {name: _median(values[1:]) for name, values in times.items()}


# ----- 3. sinkhorn ------------------------------------------------------------------------------
def bench_sinkhorn(size: int, iters: int, repeats: int, backward: bool = False) -> dict:
    """exp vs log vs POT (torch backend) on one (size x size) problem, and the copy bound."""
    import ot  # the reference; a dev dependency, imported only here

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, size, size, generator=g)
    a = torch.full((size,), 1.0 / size)
    dst = torch.empty_like(logits)

    def pot() -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "did not converge" with stopThr=0
            ot.bregman.sinkhorn_log(a, a, -logits[0], reg=1.0, numItermax=iters, stopThr=0.0)

    with torch.no_grad():
        times = interleaved(
            {
                "exp": lambda: sinkhorn(logits, iters=iters, impl="exp"),
                "log": lambda: sinkhorn(logits, iters=iters, impl="log"),
                "pot": pot,
                "copy": lambda: dst.copy_(logits),
            },
            repeats,
        )
        exp_out = sinkhorn(logits, iters=iters, impl="exp")
        log_out = sinkhorn(logits, iters=iters, impl="log")
    med = {k: _median(v) for k, v in times.items()}
    nbytes = logits.numel() * logits.element_size()
    row = {
        "size": size,
        "iters": iters,
        "exp_ms": med["exp"],
        "log_ms": med["log"],
        "pot_ms": med["pot"],
        "copy_ms": med["copy"],
        "speedup_vs_pot": _median([p / e for p, e in zip(times["pot"], times["exp"])]),
        "speedup_vs_log": _median([lg / e for lg, e in zip(times["log"], times["exp"])]),
        # a copy reads and writes the matrix once; an iteration reads it twice
        "copy_GBps": 2 * nbytes / med["copy"] / 1e6,
        "exp_GBps": 2 * iters * nbytes / med["exp"] / 1e6,
        "max_abs_diff_exp_log": float((exp_out - log_out).abs().max()),
    }
    if backward:
        weights = torch.randn(logits.shape, generator=g)

        def fwd_bwd(impl: str) -> Callable[[], None]:
            def call() -> None:
                x = logits.clone().requires_grad_()
                (sinkhorn(x, iters=iters, impl=impl) * weights).sum().backward()

            return call

        times = interleaved({"exp": fwd_bwd("exp"), "log": fwd_bwd("log")}, repeats)
        row["fwd_bwd_exp_ms"] = _median(times["exp"])
        row["fwd_bwd_log_ms"] = _median(times["log"])
    return row


# ----- 4. memory --------------------------------------------------------------------------------
def _vm_kib() -> dict[str, int]:
    values = {}
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(("VmRSS:", "VmHWM:")):
                key, value = line.split(":")
                values[key] = int(value.split()[0])
    return values


def _memory_worker(spec: dict) -> list[dict]:
    """In a fresh process: peak RSS growth and time of ``sample`` per (grid, steps)."""
    torch.set_num_threads(spec["threads"])
    rows = []
    for h, w in spec["grids"]:
        L = h * w
        head = build_head(spec["head"], spec["feat_dim"], {"generic": spec["generic"]})
        g = torch.Generator().manual_seed(0)
        cond = MatchingCondition(
            torch.randn(1, L, spec["feat_dim"], generator=g),
            torch.randn(1, L, spec["feat_dim"], generator=g),
            extras={"hw0_c": (h, w), "hw1_c": (h, w)},
        )
        matrix_kib = L * L * 4 / 1024
        head.sample(cond, num_steps=1, generator=torch.Generator().manual_seed(0))  # warm-up
        for steps, trajectory in [(s, False) for s in spec["steps"]] + [(spec["steps"][-1], True)]:
            gen = torch.Generator().manual_seed(0)
            before = _vm_kib()["VmRSS"]
            with open("/proc/self/clear_refs", "w") as refs:
                refs.write("5")  # reset VmHWM to the current RSS
            start = time.perf_counter()
            out = head.sample(cond, num_steps=steps, generator=gen, return_trajectory=trajectory)
            elapsed = (time.perf_counter() - start) * 1000
            peak = _vm_kib()["VmHWM"]
            del out
            rows.append(
                {
                    "head": spec["head"],
                    "cells": L,
                    "grid": [h, w],
                    "steps": steps,
                    "trajectory": trajectory,
                    "peak_MiB": (peak - before) / 1024,
                    "matrices": (peak - before) / matrix_kib,
                    "ms": elapsed,
                }
            )
    return rows


def bench_memory(head: str, feat_dim: int, settings: dict, threads: int) -> list[dict]:
    """Run :func:`_memory_worker` in a subprocess (see the module docstring for the method)."""
    spec = {
        "head": head,
        "feat_dim": feat_dim,
        "generic": settings["generic"],
        "grids": settings["memory_sizes"],
        "steps": settings["memory_steps"],
        "threads": threads,
    }
    env = dict(os.environ)
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    env["MALLOC_MMAP_THRESHOLD_"] = "65536"  # fixed: every matrix is its own mmap
    code = (
        "import json, sys; from diffreg_plugin.bench.runners.scale import _memory_worker; "
        "print(json.dumps(_memory_worker(json.loads(sys.argv[1]))))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, json.dumps(spec)], env=env, capture_output=True, text=True
    )
    if done.returncode != 0:
        raise RuntimeError(f"memory worker failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# ----- 5. accuracy ------------------------------------------------------------------------------
def check_accuracy(cond: MatchingCondition) -> dict:
    """Fast paths against reference paths on the host's own coarse prior (and scaled noise)."""
    prior = cond.prior if cond.prior is not None else torch.rand(cond.shape)
    logits = torch.log(prior.clamp_min(1e-12))
    valid = cond.pair_mask
    with torch.no_grad():
        ref_dual = _masked_softmax(logits, valid, 1) * _masked_softmax(logits, valid, 2)
        noisy = 10.0 * torch.randn(cond.shape, generator=torch.Generator().manual_seed(0))
        return {
            "sinkhorn_exp_vs_log_host_logits": float(
                (sinkhorn(logits, impl="exp") - sinkhorn(logits, impl="log")).abs().max()
            ),
            "sinkhorn_exp_vs_log_noisy_read": float(
                (sinkhorn(noisy, impl="exp") - sinkhorn(noisy, impl="log")).abs().max()
            ),
            "dual_softmax_vs_reference": float(
                (dual_softmax(logits, temperature=1.0) - ref_dual).abs().max()
            ),
        }


# ----- the run ----------------------------------------------------------------------------------
def run(
    quick: bool = False,
    repeats: Optional[int] = None,
    host: str = "auto",
    parts: tuple[str, ...] = ("overhead", "stages", "sinkhorn", "memory", "accuracy"),
    progress: bool = True,
) -> dict:
    """Run the benchmark; returns the result dict (see :func:`format_report`)."""
    settings = _settings(quick)
    repeats = (2 if quick else 3) if repeats is None else repeats

    def note(message: str) -> None:
        if progress:
            print(f"[bench-scale] {message}", file=sys.stderr, flush=True)

    result: dict[str, Any] = {
        "quick": quick,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "repeats": repeats,
        "image_hw": list(settings["image_hw"]),
        "malloc_env": {
            k: os.environ.get(k) for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
        },
    }
    model, description = build_host(settings, host)
    result["host"] = description
    images = make_images(settings)
    cond = capture_condition(model, images)
    result["cells"] = [cond.shape[1], cond.shape[2]]
    feat_dim = cond.feats0.shape[-1]
    heads = {kind: build_head(kind, feat_dim, settings) for kind in ("image2d", "generic")}
    result["heads"] = {
        "image2d": "image2d defaults (d=64, 4 aggregated layers s=4, dual softmax)",
        "generic": "generic d={d_model}, {n_layers} layers (full SDPA), sinkhorn 20 iters".format(
            **settings["generic"]
        ),
    }
    if "overhead" in parts:
        note(f"overhead: host vs host + head, {repeats} interleaved rounds")
        result["overhead"] = bench_overhead(model, heads, images, repeats)
    if "stages" in parts:
        note("stages of one denoise step")

        def host_forward() -> None:
            with torch.no_grad():
                model({"image0": images[0], "image1": images[1]})

        result["stages"] = {
            k: bench_stages(h, cond, repeats, host_forward) for k, h in heads.items()
        }
    if "sinkhorn" in parts:
        note("sinkhorn: exp vs log vs POT")
        sizes = settings["sinkhorn_sizes"]
        # more rounds than the slow parts: cheap, and the small size is the most sensitive to
        # other processes (many short kernels)
        result["sinkhorn"] = [
            bench_sinkhorn(s, 20, max(repeats, 5) * (4 if i == 0 else 1), backward=i == 0)
            for i, s in enumerate(sizes)
        ]
    if "memory" in parts:
        note("memory: one subprocess per head")
        threads = torch.get_num_threads()
        result["memory"] = [
            row
            for kind in ("generic", "image2d")
            for row in bench_memory(kind, feat_dim, settings, threads)
        ]
    if "accuracy" in parts:
        result["accuracy"] = check_accuracy(cond)
    result["goals"] = evaluate_goals(result)
    return result


def evaluate_goals(result: dict) -> dict:
    """Which goals the measured numbers meet (None where the part did not run)."""
    goals: dict[str, Any] = {}
    if "overhead" in result:
        for row in result["overhead"]["rows"]:
            if row["steps"] == 4 and row["start"] == "noise":
                goals[f"overhead_{row['head']}_4_steps<={GOAL_RATIO}"] = row["ratio"] <= GOAL_RATIO
    if "sinkhorn" in result:
        goals[f"sinkhorn_vs_pot>={GOAL_SINKHORN}"] = all(
            r["speedup_vs_pot"] >= GOAL_SINKHORN for r in result["sinkhorn"]
        )
    if "memory" in result:
        largest = max(r["cells"] for r in result["memory"])
        for r in result["memory"]:
            if (
                r["cells"] == largest
                and not r["trajectory"]
                and r["steps"] == max(x["steps"] for x in result["memory"])
            ):
                goals[f"memory_{r['head']}_{largest}<={GOAL_MATRICES}_matrices"] = (
                    r["matrices"] <= GOAL_MATRICES
                )
    return goals


def floor_ms(stages: dict, steps: int) -> float:
    """A lower bound of ``steps`` sampling steps: the noise draw and the token-sized work
    (transformer and the logits product) only, as if every other pass over the (M, N) matrix
    (read, warp, projection, update) were free."""
    work = stages["transformer"] + stages["logits"]
    return stages["initial noise (once per sample)"] + steps * work


def format_report(result: dict) -> str:
    """Markdown tables of a result dict."""
    lines = [
        f"torch {result['torch']}, {result['threads']} threads, {result['repeats']} interleaved "
        f"rounds, medians; malloc env {result['malloc_env']}",
        f"host: {result['host']}",
        f"pair {result['image_hw'][1]}x{result['image_hw'][0]} -> {result['cells'][0]} x "
        f"{result['cells'][1]} coarse cells",
    ]
    if "overhead" in result:
        o = result["overhead"]
        lines += [
            "",
            f"overhead (host forward alone: {o['host_ms']:.0f} ms; wrapped = host + sample, "
            "eval_mode shadow)",
            "",
            "| head | start | steps | host+head ms | head ms | ratio (median) | ratio range | "
            "ratio of minima |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in o["rows"]:
            lines.append(
                f"| {r['head']} | {r['start']} | {r['steps']} | {r['wrapped_ms']:.0f} | "
                f"{r['head_ms']:.0f} | {r['ratio']:.2f} | {r['ratio_min']:.2f}-"
                f"{r['ratio_max']:.2f} | {r['ratio_of_minima']:.2f} |"
            )
    if "stages" in result:
        names = list(next(iter(result["stages"].values())))
        lines += [
            "",
            "one denoise step, by stage (ms)",
            "",
            "| stage | " + " | ".join(result["stages"]) + " |",
            "|---|" + "---|" * len(result["stages"]),
        ]
        for name in names:
            lines.append(
                f"| {name} | "
                + " | ".join(f"{s[name]:.0f}" for s in result["stages"].values())
                + " |"
            )
        lines += ["", "floor of 4 steps: noise + 4 x (transformer + logits), no other pass:"]
        for head, st in result["stages"].items():
            floor = floor_ms(st, 4)
            host_ms = st["host forward"]
            lines.append(
                f"  {head}: {floor:.0f} ms against a host forward of {host_ms:.0f} ms in the same "
                f"rounds: ratio >= {1 + floor / host_ms:.2f}"
            )
    if "sinkhorn" in result:
        lines += [
            "",
            "sinkhorn, 20 iterations (exp = the default at these sizes)",
            "",
            "| size | exp ms | log ms | POT ms | vs POT | vs log | exp GB/s | copy GB/s | "
            "of copy | max abs diff |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in result["sinkhorn"]:
            lines.append(
                f"| {r['size']}x{r['size']} | {r['exp_ms']:.1f} | {r['log_ms']:.1f} | "
                f"{r['pot_ms']:.1f} | {r['speedup_vs_pot']:.1f}x | {r['speedup_vs_log']:.1f}x | "
                f"{r['exp_GBps']:.1f} | {r['copy_GBps']:.1f} | "
                f"{r['exp_GBps'] / r['copy_GBps']:.2f} | {r['max_abs_diff_exp_log']:.1e} |"
            )
        for r in result["sinkhorn"]:
            if "fwd_bwd_exp_ms" in r:
                lines.append(
                    f"forward+backward at {r['size']}x{r['size']}: exp {r['fwd_bwd_exp_ms']:.1f} "
                    f"ms, log {r['fwd_bwd_log_ms']:.1f} ms"
                )
    if "memory" in result:
        lines += [
            "",
            "memory of sample(): peak RSS growth (subprocess, MALLOC_MMAP_THRESHOLD_=65536, "
            "clear_refs), in float32 (M, N) matrices; time of that single run",
            "",
            "| head | cells per side | steps | trajectory | peak MiB | matrices | ms |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in result["memory"]:
            trajectory = "yes" if r["trajectory"] else "no"
            lines.append(
                f"| {r['head']} | {r['cells']} | {r['steps']} | {trajectory} | "
                f"{r['peak_MiB']:.0f} | {r['matrices']:.2f} | {r['ms']:.0f} |"
            )
    if "accuracy" in result:
        lines += ["", "accuracy (max abs difference, fast vs reference path):"]
        lines += [f"  {k}: {v:.2e}" for k, v in result["accuracy"].items()]
    if result.get("goals"):
        lines += ["", "goals:"]
        lines += [f"  {k}: {'met' if v else 'NOT met'}" for k, v in result["goals"].items()]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """The ``diffreg bench-scale`` command: run, print the tables, write the JSON."""
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    parts = tuple(args.parts) if getattr(args, "parts", None) else None
    result = run(
        quick=args.quick,
        repeats=args.repeats,
        host=getattr(args, "host", "auto"),
        **({"parts": parts} if parts else {}),
    )
    print(format_report(result))
    out = Path(args.out)
    write_json(out, result)
    print(f"wrote {out}")
    return 0
