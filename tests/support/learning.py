"""A shared check that a head learns a small problem: held-out diffusion loss before and after."""

from __future__ import annotations

from typing import Callable

import torch

T_EVAL = torch.tensor([50, 150, 250, 350, 450, 550, 650, 750])


def loss_before_and_after(
    head: torch.nn.Module,
    make_batch: Callable[[torch.Generator], tuple],
    steps: int = 60,
    lr: float = 3e-3,
    seed: int = 0,
) -> tuple[float, float]:
    """Train ``head`` for ``steps`` Adam steps on fresh batches of ``make_batch(generator)``.

    Returns the mean diffusion loss of two held-out batches (fixed timesteps ``T_EVAL`` and a
    fixed noise seed, so both numbers see the same noise) before and after training.
    """
    g = torch.Generator().manual_seed(seed)
    held_out = [make_batch(g) for _ in range(2)]

    def evaluate() -> float:
        with torch.no_grad():
            gen = torch.Generator().manual_seed(123)
            losses = [head.training_loss(c, y, t=T_EVAL, generator=gen).loss for c, y in held_out]
            return sum(loss.item() for loss in losses) / len(losses)

    before = evaluate()
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    for _ in range(steps):
        cond, target = make_batch(g)
        loss = head.training_loss(cond, target, generator=g).loss
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
        opt.step()
    return before, evaluate()
