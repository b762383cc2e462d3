"""Wrap the Lepard-style reference host with a ``rigid3d`` head, train a few steps, evaluate.

Two synthetic point cloud pairs are built from random clouds: each target is the source moved
by a known random rigid motion, shuffled and slightly noisy. ``make_lepard_batch`` turns them
into a Lepard batch dict with ground-truth superpoint matches. The host is wrapped with
``drp.wrap(host, "lepard", head, loss_module=loss_fn)``: in training the diffusion loss is
added to the host's own loss dict; in evaluation (``eval_mode="replace"``) the head's refined
matrix replaces the host's ``conf_matrix`` and the matches are re-derived by the host.
``drp.unwrap`` finally removes the head again. Sizes are tiny, so the numbers only show that
everything is connected, not that the head is good.

Run: ``.venv/bin/python examples/wrap_lepard_host.py``
"""

from __future__ import annotations

import torch
from diffreg_plugin.adapters.lepard import coarse_matches_to_matrix

import diffreg_plugin as drp
from diffreg_plugin.hosts.lepard import (
    LepardHost,
    LepardHostLoss,
    make_lepard_batch,
    random_transform,
)

torch.set_num_threads(1)

TRAIN_STEPS = 30


def make_pairs(count: int, n: int, generator: torch.Generator) -> dict:
    """A Lepard batch of ``count`` pairs with ``n`` points each and a known rigid motion."""
    srcs, tgts, transforms = [], [], []
    for _ in range(count):
        src = torch.rand(n, 3, generator=generator) - 0.5
        T = random_transform(30.0, 0.2, generator=generator)
        tgt = src @ T[:3, :3].T + T[:3, 3] + 0.003 * torch.randn(n, 3, generator=generator)
        srcs.append(src)
        tgts.append(tgt[torch.randperm(n, generator=generator)])
        transforms.append(T)
    return make_lepard_batch(
        srcs, tgts, torch.stack(transforms), num_superpoints=24, match_radius=0.08
    )


def main() -> None:
    """Wrap, train, evaluate in replace mode, unwrap; print what happened."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    batch = make_pairs(2, 96, gen)

    host = LepardHost(d_model=48, n_heads=4, n_layers=2, knn=8, voxel_size=0.1)
    loss_fn = LepardHostLoss()
    head = drp.create_denoiser(
        "rigid3d", feat_dim=48, d_model=48, n_layers=2, n_heads=4, sinkhorn_iters=5,
        voxel_size=0.1,
    )  # fmt: skip
    drp.wrap(host, "lepard", head, loss_module=loss_fn, num_steps=2)
    # build the optimizer after wrap(): host.parameters() now includes the head's
    optimizer = torch.optim.Adam(host.parameters(), lr=1e-3)

    host.train()
    for step in range(TRAIN_STEPS):
        info = loss_fn(host(dict(batch)))  # a shallow copy: the host writes into the dict
        optimizer.zero_grad()
        info["loss"].backward()
        optimizer.step()
        if step % 10 == 0 or step == TRAIN_STEPS - 1:
            total = float(info["loss"].detach())
            print(
                f"step {step}: total loss {total:.4f} = host focal "
                f"{float(info['focal_coarse']):.4f} + diffusion {float(info['loss_diffreg']):.4f}"
            )

    host.eval()
    with torch.no_grad():
        out = host(dict(batch))
    refined = drp.get_state(host).last_sample.matrix
    assert torch.equal(out["conf_matrix_pred"], refined)  # "replace": the host used the head's
    matches = out["coarse_match_pred"]  # (K, 3): [item, source index, target index]
    B, M, N = refined.shape
    gt = coarse_matches_to_matrix(batch["coarse_matches"], B, M, N)
    correct = int(gt[matches[:, 0], matches[:, 1], matches[:, 2]].sum())
    print(
        f"eval (replace, 2 sampling steps): {matches.shape[0]} coarse matches from the refined "
        f"matrix, {correct} of them in the ground truth ({int(gt.sum())} true pairs); "
        "same training batch, tiny model"
    )

    removed = drp.unwrap(host)
    print(f"unwrapped: head returned ({type(removed).__name__}), wrapped={drp.is_wrapped(host)}")


if __name__ == "__main__":
    main()
