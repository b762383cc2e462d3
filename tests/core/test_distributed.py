"""Distributed training: a wrapped host under DDP (gloo, 2 CPU processes) equals one process.

The recipe tested here (docs/SCALING.md): every rank wraps with ``seed=BASE_SEED + rank``, so each
rank draws its own diffusion noise; the single-process reference reproduces DDP exactly by
running the two half-batches with the two ranks' generators (``get_state(host).generator``) and
averaging their losses, which is what DDP's gradient averaging computes. DDP runs with the
default ``find_unused_parameters=False``: every parameter, the head's included, must get a
gradient on every rank in every step, also when a rank's batch has no ground truth for the head.

The workers are this file run as a script (``python test_distributed.py --worker ...``), so a
hang or a crash ends in a timeout or a non-zero exit code instead of blocking the test run.
"""

from __future__ import annotations

import datetime
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

import diffreg_plugin as drp
from diffreg_plugin.hosts.lepard import (
    LepardHost,
    LepardHostLoss,
    make_lepard_batch,
    random_transform,
)
from diffreg_plugin.wrap import HEAD_NAME

WORLD = 2
STEPS = 3
BASE_SEED = 100  # rank r wraps with seed BASE_SEED + r
LR = 0.05
TIMEOUT_S = 120  # a hung collective fails the test instead of blocking CI
SCENARIOS = ("gt", "partial_gt")
HEAD_GT_KEY = "head_gt"  # "partial_gt": the head's ground truth, present on some batches only


# ----- the model and the data (shared by the workers and the reference) -------------------------
def build(rank: int, scenario: str) -> tuple[nn.Module, nn.Module, torch.optim.Optimizer]:
    """The tiny Lepard-style host with a rigid3d head, wrapped; the same weights on every rank."""
    torch.manual_seed(0)
    host = LepardHost(d_model=12, n_heads=2, n_layers=2, knn=4, voxel_size=0.2)
    head = drp.create_denoiser(
        "rigid3d", feat_dim=12, d_model=12, n_heads=2, n_layers=2, sinkhorn_iters=3,
        voxel_size=0.2,
    )  # fmt: skip
    loss_fn = LepardHostLoss()
    options = {"gt_key": HEAD_GT_KEY} if scenario == "partial_gt" else {}
    drp.wrap(host, "lepard", head, loss_module=loss_fn, seed=BASE_SEED + rank, **options)
    host.train()
    optimizer = torch.optim.SGD(host.parameters(), lr=LR)  # after wrap: it sees the head
    return host, loss_fn, optimizer


def batch(step: int, rank: int, scenario: str) -> dict:
    """Rank ``rank``'s half of step ``step``'s batch: 2 pairs of 40-point clouds, 10 superpoints."""
    g = torch.Generator().manual_seed(1000 * step + rank)
    srcs, tgts, Ts = [], [], []
    for _ in range(2):
        src = torch.rand(40, 3, generator=g)
        T = random_transform(30.0, 0.2, generator=g)
        tgt = src @ T[:3, :3].T + T[:3, 3] + 0.002 * torch.randn(40, 3, generator=g)
        srcs.append(src)
        tgts.append(tgt[torch.randperm(40, generator=g)])
        Ts.append(T)
    data = make_lepard_batch(srcs, tgts, Ts, num_superpoints=10, match_radius=0.15)
    if scenario == "partial_gt" and not (rank == 1 and step == 1):
        data[HEAD_GT_KEY] = data["coarse_matches"]  # rank 1 has none in step 1
    return data


def train_step(host: nn.Module, loss_fn: nn.Module, data: dict, scale: float = 1.0) -> None:
    info = loss_fn(host(data))  # the hook adds the diffusion loss to info["loss"]
    (info["loss"] * scale).backward()


def snapshot(host: nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in host.state_dict().items()}


def reference(scenario: str) -> dict:
    """One process, the two halves of every step with the ranks' generators, losses averaged."""
    host, loss_fn, optimizer = build(0, scenario)
    state = drp.get_state(host)
    generators = [torch.Generator().manual_seed(BASE_SEED + r) for r in range(WORLD)]
    for step in range(STEPS):
        optimizer.zero_grad(set_to_none=True)
        for rank in range(WORLD):
            state.generator = generators[rank]  # rank r's private noise stream
            train_step(host, loss_fn, batch(step, rank, scenario), scale=1.0 / WORLD)
        optimizer.step()
    return snapshot(host)


# ----- the worker (this file run as a script) ---------------------------------------------------
def worker(rank: int, init_file: str, out_dir: str) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD,
        timeout=datetime.timedelta(seconds=TIMEOUT_S // 2),
    )  # fmt: skip
    try:
        for scenario in SCENARIOS:
            host, loss_fn, optimizer = build(rank, scenario)
            ddp = DistributedDataParallel(host)  # find_unused_parameters=False (the default)
            missing = []
            for step in range(STEPS):
                optimizer.zero_grad(set_to_none=True)
                train_step(ddp, loss_fn, batch(step, rank, scenario))
                missing += [
                    f"step {step}: {n}" for n, p in host.named_parameters() if p.grad is None
                ]
                optimizer.step()
            result = {"state": snapshot(host), "missing_grads": missing}
            torch.save(result, Path(out_dir) / f"{scenario}_rank{rank}.pt")
            dist.barrier()
    finally:
        dist.destroy_process_group()


def launch(tmp_path: Path) -> dict:
    """Run the WORLD workers; returns {(scenario, rank): result}. Fails on a timeout or crash."""
    init_file = tmp_path / "rendezvous"  # a file store: no port to pick, no collision
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if sys.platform.startswith("linux"):  # loopback only: the test never leaves the machine
        env.setdefault("GLOO_SOCKET_IFNAME", "lo")
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--worker", str(rank), str(init_file), str(tmp_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=env,
            text=True,
        )  # fmt: skip
        for rank in range(WORLD)
    ]
    logs = []
    try:
        for proc in procs:
            out, _ = proc.communicate(timeout=TIMEOUT_S)
            logs.append(out)
    except subprocess.TimeoutExpired:
        pytest.fail(f"DDP workers did not finish within {TIMEOUT_S} s (a hung collective?)")
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for rank, (proc, log) in enumerate(zip(procs, logs)):
        assert proc.returncode == 0, f"rank {rank} failed:\n{log[-4000:]}"
    return {
        (s, r): torch.load(tmp_path / f"{s}_rank{r}.pt", weights_only=True)
        for s in SCENARIOS
        for r in range(WORLD)
    }


# Builds of torch without distributed support (some macOS/Windows wheels) cannot run these.
needs_gloo = pytest.mark.skipif(
    not (torch.distributed.is_available() and torch.distributed.is_gloo_available()),
    reason="torch.distributed with the gloo backend is not available",
)


@pytest.fixture(scope="module")
def ddp_results(tmp_path_factory) -> dict:
    return launch(tmp_path_factory.mktemp("ddp"))


# ----- the tests --------------------------------------------------------------------------------
@needs_gloo
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_ddp_ranks_agree_and_equal_the_single_process_reference(ddp_results, scenario):
    results = [ddp_results[(scenario, r)] for r in range(WORLD)]
    for result in results:
        assert result["missing_grads"] == []  # every parameter got a gradient in every step
    states = [result["state"] for result in results]
    assert states[0].keys() == states[1].keys()
    head_keys = [k for k in states[0] if k.startswith(HEAD_NAME + ".")]
    assert head_keys
    for key in states[0]:
        assert torch.equal(states[0][key], states[1][key]), f"ranks differ at {key}"
    ref = reference(scenario)
    initial = snapshot(build(0, scenario)[0])
    moved = [k for k in head_keys if not torch.equal(ref[k], initial[k])]
    assert len(moved) > len(head_keys) // 2  # the head did train
    for key, value in ref.items():
        # fp32 all-reduce vs. a sum of two backward passes: rounding only
        torch.testing.assert_close(states[0][key], value, rtol=1e-4, atol=1e-6, msg=key)


def test_reference_noise_differs_per_rank():
    """The two ranks' diffusion losses differ on the same data: their noise streams differ."""
    losses = []
    for rank in range(WORLD):
        host, loss_fn, _ = build(rank, "gt")
        host(batch(0, 0, "gt"))
        losses.append(drp.pop_diffusion_loss(host).detach())
    assert not torch.equal(losses[0], losses[1])
    host, _, _ = build(0, "gt")
    host(batch(0, 0, "gt"))
    assert torch.equal(drp.pop_diffusion_loss(host).detach(), losses[0])  # reproducible


@needs_gloo
def test_batch_without_ground_truth_under_a_process_group(tmp_path):
    """In a (1-process) group a batch without ground truth leaves a connected zero pending."""
    import torch.distributed as dist

    host, loss_fn, _ = build(0, "partial_gt")
    data = batch(1, 1, "partial_gt")  # has no HEAD_GT_KEY
    host(dict(data))
    assert drp.pop_diffusion_loss(host) is None  # a single process: nothing pending
    assert not dist.is_initialized()
    dist.init_process_group(
        "gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1,
        timeout=datetime.timedelta(seconds=30),
    )  # fmt: skip
    try:
        host(dict(data))
        zero = drp.pop_diffusion_loss(host)
        assert zero is not None and float(zero.detach()) == 0.0
        head = host.diffreg_head
        grads = torch.autograd.grad(zero, list(head.parameters()))
        assert all(bool((g == 0).all()) for g in grads)  # reaches every head parameter
        info = loss_fn(host(dict(data)))  # and the loss hook adds it: DDP sees every param
        info["loss"].backward()
        assert all(p.grad is not None for p in head.parameters())
        assert float(info["loss_diffreg"]) == 0.0
    finally:
        dist.destroy_process_group()


# ----- PyTorch Lightning (optional; slow: spawns processes that import lightning) -------------
def _define_lit_host() -> type:
    import lightning as L

    class LitHost(L.LightningModule):
        """The recipe: build the host in __init__ or setup(), wrap in setup() with the rank's
        seed (setup runs in each process after the process group exists, before DDP)."""

        def __init__(self, scenario: str, out_dir: str) -> None:
            super().__init__()
            self.scenario = scenario
            self.out_dir = out_dir

        def setup(self, stage: str) -> None:
            self.host, self.loss_fn, _ = build(self.global_rank, self.scenario)

        def training_step(self, item, index):
            data = batch(self.global_step, self.global_rank, self.scenario)
            return self.loss_fn(self.host(data))["loss"]

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=LR)

        def on_train_end(self) -> None:
            path = Path(self.out_dir) / f"lightning_rank{self.global_rank}.pt"
            torch.save(snapshot(self.host), path)

    LitHost.__qualname__ = "LitHost"  # picklable by reference (ddp_spawn) via __getattr__
    return LitHost


def __getattr__(name: str):
    # lightning is imported only when the (slow) Lightning test asks for the class
    if name == "LitHost":
        globals()[name] = cls = _define_lit_host()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@pytest.mark.slow
@pytest.mark.parametrize("devices", [1, 2])
def test_lightning_ddp_matches_the_reference(tmp_path, devices):
    L = pytest.importorskip("lightning")
    module = sys.modules[__name__].LitHost("gt", str(tmp_path))
    strategy = "auto"
    if devices > 1:  # find_unused_parameters=False, as in the plain DDP test; a hang times out
        strategy = L.pytorch.strategies.DDPStrategy(
            start_method="spawn", find_unused_parameters=False,
            timeout=datetime.timedelta(seconds=TIMEOUT_S // 2),
        )  # fmt: skip
    trainer = L.Trainer(
        accelerator="cpu", devices=devices, max_steps=STEPS, max_epochs=1,
        strategy=strategy, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        use_distributed_sampler=False,
    )  # fmt: skip
    loader = torch.utils.data.DataLoader(list(range(STEPS)), batch_size=1)
    trainer.fit(module, loader)
    paths = [tmp_path / f"lightning_rank{r}.pt" for r in range(devices)]
    states = [torch.load(path, weights_only=True) for path in paths]
    if devices == 1:  # one process: plain SGD on rank 0's halves
        host, loss_fn, optimizer = build(0, "gt")
        for step in range(STEPS):
            optimizer.zero_grad(set_to_none=True)
            train_step(host, loss_fn, batch(step, 0, "gt"))
            optimizer.step()
        ref = snapshot(host)
    else:
        ref = reference("gt")
    for state in states:
        assert state.keys() == ref.keys()
        for key, value in ref.items():
            torch.testing.assert_close(state[key], value, rtol=1e-4, atol=1e-6, msg=key)


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "--worker":
    worker(int(sys.argv[2]), sys.argv[3], sys.argv[4])
