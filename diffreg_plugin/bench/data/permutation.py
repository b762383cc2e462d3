"""A synthetic permutation-recovery problem that proves the denoiser API end to end.

Each item has N tokens on side 0 with random features; side 1 holds the same tokens in a random
order with heavy feature noise, so matching the features alone is unreliable. The ground truth E0
is the permutation matrix. A "prior" is the ground truth with a fraction of its rows shuffled
(what a mediocre host might produce). The head is trained with the diffusion loss, then sampled
from pure noise and warm-started from the prior.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import MatchingMatrixDenoiser, create_denoiser
from diffreg_plugin.projections import dual_softmax


@dataclass(frozen=True)
class PermutationProblem:
    """Sizes and difficulty of the synthetic problem."""

    num_tokens: int = 16
    feat_dim: int = 16
    feat_noise: float = 1.5
    prior_corruption: float = 0.5


def make_batch(
    problem: PermutationProblem, batch: int, generator: torch.Generator
) -> tuple[MatchingCondition, Tensor]:
    """Return a condition (feats (B, N, C)) and the target permutation matrices (B, N, N)."""
    n, c = problem.num_tokens, problem.feat_dim
    feats0 = torch.randn(batch, n, c, generator=generator)
    perm = torch.stack([torch.randperm(n, generator=generator) for _ in range(batch)])
    noise = torch.randn(batch, n, c, generator=generator) * problem.feat_noise
    feats1 = torch.gather(feats0, 1, perm[..., None].expand(-1, -1, c)) + noise
    # feats1[j] = feats0[perm[j]]: row perm[j] of E0 matches column j.
    target = torch.zeros(batch, n, n)
    target.scatter_(1, perm[:, None, :], 1.0)
    return MatchingCondition(feats0, feats1), target


def corrupt(target: Tensor, fraction: float, generator: torch.Generator) -> Tensor:
    """Shuffle the columns of a random ``fraction`` of each item's rows among themselves."""
    prior = target.clone()
    b, n, _ = target.shape
    k = int(round(fraction * n))
    for item in range(b):
        rows = torch.randperm(n, generator=generator)[:k]
        prior[item, rows] = target[item, rows[torch.randperm(k, generator=generator)]]
    return prior


def row_accuracy(matrix: Tensor, target: Tensor) -> float:
    """Fraction of rows whose argmax is the ground-truth column."""
    return (matrix.argmax(-1) == target.argmax(-1)).float().mean().item()


def train(
    head: MatchingMatrixDenoiser,
    problem: PermutationProblem,
    steps: int,
    batch: int,
    generator: torch.Generator,
    lr: float = 2e-3,
) -> list[float]:
    """Train ``head`` with its diffusion loss on fresh batches; return the loss per step."""
    optimizer = torch.optim.AdamW(head.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=lr, total_steps=steps)
    head.train()
    losses = []
    for _ in range(steps):
        cond, target = make_batch(problem, batch, generator)
        loss = head.training_loss(cond, target, generator=generator).loss
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
    return losses


def evaluate(
    head: MatchingMatrixDenoiser,
    problem: PermutationProblem,
    batch: int,
    generator: torch.Generator,
    steps: tuple[int, ...] = (1, 4),
) -> dict[str, dict[str, float]]:
    """Row accuracy and time per item of each row of the table, on one held-out batch."""
    head.eval()
    cond, target = make_batch(problem, batch, generator)
    prior = corrupt(target, problem.prior_corruption, generator)
    features = torch.nn.functional.normalize
    host = dual_softmax(
        features(cond.feats0, dim=-1) @ features(cond.feats1, dim=-1).transpose(1, 2)
    )
    rows: dict[str, dict[str, float]] = {
        "chance": {"accuracy": 1.0 / problem.num_tokens, "ms_per_item": 0.0},
        "corrupted prior (the un-denoised input)": {
            "accuracy": row_accuracy(prior, target),
            "ms_per_item": 0.0,
        },  # fmt: skip
        "feature matching alone (dual-softmax of cosine)": {
            "accuracy": row_accuracy(host, target),
            "ms_per_item": 0.0,
        },  # fmt: skip
    }
    sample_gen = torch.Generator().manual_seed(int(torch.randint(2**31, (1,), generator=generator)))
    for k in steps:
        for label, init in ((f"head from noise, {k} steps", None),
                            (f"head warm start from prior, {k} steps", prior)):  # fmt: skip
            start = time.perf_counter()
            out = head.sample(cond, num_steps=k, init=init, generator=sample_gen)
            elapsed = (time.perf_counter() - start) * 1000 / batch
            rows[label] = {"accuracy": row_accuracy(out.matrix, target), "ms_per_item": elapsed}
    return rows


def run(quick: bool = False, seed: int = 0, head: Optional[MatchingMatrixDenoiser] = None) -> dict:
    """Train a small generic head and evaluate it; returns losses and the table rows."""
    problem = PermutationProblem()
    generator = torch.Generator().manual_seed(seed)
    torch_state = torch.random.get_rng_state()
    if head is None:
        torch.manual_seed(seed)  # parameter init only; the global state is restored below
        head = create_denoiser(
            "generic", feat_dim=problem.feat_dim, d_model=32, n_layers=2, n_heads=4
        )
        torch.random.set_rng_state(torch_state)
    steps = 150 if quick else 600
    start = time.perf_counter()
    losses = train(head, problem, steps=steps, batch=16, generator=generator)
    train_s = time.perf_counter() - start
    rows = evaluate(head, problem, batch=64, generator=generator)
    return {"losses": losses, "train_seconds": train_s, "train_steps": steps, "rows": rows}
