"""The ``generic`` head on your own features: train it briefly, sample, read off matches.

The matching problem is synthetic: side 1 is a random permutation of side 0's feature vectors
plus a little noise, so the true match of every row is known. A tiny ``generic`` head is trained
for a few dozen steps on fresh problems, then sampled on a new problem; the script prints the
precision of the extracted matches against the known permutation.

Run: ``.venv/bin/python examples/generic_head.py``
"""

from __future__ import annotations

import torch

import diffreg_plugin as drp

torch.set_num_threads(1)

B, M, C = 4, 12, 16  # pairs per batch, points per side, feature width
TRAIN_STEPS = 40


def make_problem(generator: torch.Generator) -> tuple[drp.MatchingCondition, torch.Tensor]:
    """A batch of permutation problems: the condition and the (B, M, M) 0/1 ground truth."""
    feats0 = torch.randn(B, M, C, generator=generator)
    perms = torch.stack([torch.randperm(M, generator=generator) for _ in range(B)])
    # column j of side 1 is row perms[b, j] of side 0, slightly perturbed
    feats1 = torch.gather(feats0, 1, perms[..., None].expand(B, M, C))
    feats1 = feats1 + 0.1 * torch.randn(B, M, C, generator=generator)
    gt = torch.zeros(B, M, M)
    gt[torch.arange(B)[:, None], perms, torch.arange(M)[None, :]] = 1.0
    return drp.MatchingCondition(feats0, feats1), gt


def main() -> None:
    """Train, sample, extract matches and print their precision."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    head = drp.create_denoiser("generic", feat_dim=C, d_model=32, n_layers=2, n_heads=4)
    optimizer = torch.optim.Adam(head.parameters(), lr=3e-3)

    head.train()
    losses = []
    for _ in range(TRAIN_STEPS):
        cond, gt = make_problem(gen)
        loss = head.training_loss(cond, gt, generator=gen).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    print(f"trained {TRAIN_STEPS} steps: loss {losses[0]:.4f} -> {losses[-1]:.4f}")

    head.eval()
    cond, gt = make_problem(gen)  # a problem the head has not seen
    out = head.sample(cond, num_steps=4, generator=torch.Generator().manual_seed(1))
    matches = drp.extract_matches(out.matrix, cond.mask0, cond.mask1, threshold=0.2)
    found = len(matches.b)
    correct = int(gt[matches.b, matches.i, matches.j].sum())
    precision = correct / found if found else 0.0
    print(f"sampled with 4 steps on a new problem: {found} matches of {B * M} true pairs")
    print(f"match precision: {precision:.3f} ({correct}/{found} correct)")


if __name__ == "__main__":
    main()
