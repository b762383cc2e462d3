"""Use a third-party projection and embedding by name, found through their entry points.

The names come from ``examples/plugin_package`` (distribution ``diffreg-examples-plugin``):
``examples_slot_softmax`` (``diffreg_plugin.projections``) and ``examples_partner_mean``
(``diffreg_plugin.embeddings``). Install it first (``.venv/bin/pip install
examples/plugin_package``) or put an unpacked copy with its ``.dist-info`` on ``PYTHONPATH``, as
``tests/project/test_examples.py`` does. The head is then trained briefly on a synthetic permutation
problem and sampled, to show that the plug-ins really run.

Run: ``.venv/bin/python examples/use_plugin.py``
"""

from __future__ import annotations

import sys

import torch

import diffreg_plugin as drp

torch.set_num_threads(1)

PROJECTION = "examples_slot_softmax"
EMBEDDING = "examples_partner_mean"
B, M, C = 4, 10, 16
TRAIN_STEPS = 30


def make_problem(generator: torch.Generator) -> tuple[drp.MatchingCondition, torch.Tensor]:
    """Side 1 = a noisy permutation of side 0; returns the condition and the 0/1 truth."""
    feats0 = torch.randn(B, M, C, generator=generator)
    perms = torch.stack([torch.randperm(M, generator=generator) for _ in range(B)])
    feats1 = torch.gather(feats0, 1, perms[..., None].expand(B, M, C))
    feats1 = feats1 + 0.1 * torch.randn(B, M, C, generator=generator)
    gt = torch.zeros(B, M, M)
    gt[torch.arange(B)[:, None], perms, torch.arange(M)[None, :]] = 1.0
    return drp.MatchingCondition(feats0, feats1), gt


def main() -> int:
    """Build a head from the plug-in names, train, sample; 1 when the plug-in is missing."""
    missing = [
        name
        for name, registry in ((PROJECTION, drp.PROJECTIONS), (EMBEDDING, drp.EMBEDDINGS))
        if name not in registry
    ]
    if missing:
        print(
            f"plug-in names not found: {', '.join(missing)}; install the example plug-in with "
            "`.venv/bin/pip install examples/plugin_package`",
            file=sys.stderr,
        )
        return 1
    print(
        f"found {PROJECTION!r} from {drp.PROJECTIONS.providers()[PROJECTION]!r} and "
        f"{EMBEDDING!r} from {drp.EMBEDDINGS.providers()[EMBEDDING]!r}"
    )

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    head = drp.create_denoiser(
        "generic", feat_dim=C, d_model=32, n_layers=2, n_heads=4,
        projection=PROJECTION, projection_options={"slot_score": 0.0},
        embedding=EMBEDDING, embedding_options={"scale": 1.0},
    )  # fmt: skip
    print(f"head embedding module: {type(head.warp).__module__}.{type(head.warp).__name__}")
    optimizer = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(TRAIN_STEPS):
        cond, gt = make_problem(gen)
        loss = head.training_loss(cond, gt, generator=gen).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    print(f"trained {TRAIN_STEPS} steps, last loss {float(loss.detach()):.4f}")

    head.eval()
    cond, gt = make_problem(gen)
    matrix = head.sample(cond, num_steps=4, generator=torch.Generator().manual_seed(1)).matrix
    matches = drp.extract_matches(matrix, threshold=0.2)
    correct = int(gt[matches.b, matches.i, matches.j].sum())
    row_mass = float(matrix.sum(dim=2).max())
    print(
        f"sampled: {len(matches.b)} matches, {correct} correct of {B * M} true pairs; "
        f"largest row mass {row_mass:.3f} (<= 1: the slot keeps the rest)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
