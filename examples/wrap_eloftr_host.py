"""Wrap the ELoFTR-style reference host with an ``image2d`` head on tiny images.

Each 64 x 64 image pair is a random smooth texture and its warp by a random homography
(kornia's ``warp_perspective``; the known ``H_0to1`` is the ground truth). Training follows
ELoFTR's order: ``spvs_coarse`` writes the coarse ground truth into the batch dict, the host
writes its results into it, and the loss module writes ``data['loss']``; the wrapped head's
diffusion loss is added there. In evaluation (``eval_mode="replace"``) the refined matrix
becomes ``data['conf_matrix']`` and the host re-derives its coarse matches from it. The host and
head are far too small and briefly trained to match well; the point is the wiring.

Run: ``.venv/bin/python examples/wrap_eloftr_host.py``
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.transform import get_perspective_transform, warp_perspective

import diffreg_plugin as drp
from diffreg_plugin.hosts.eloftr import ELoFTRHost, ELoFTRHostLoss, spvs_coarse

torch.set_num_threads(1)

SIZE = 64  # image side (a multiple of 32); the coarse grid is SIZE / 8 = 8 cells per side
TRAIN_STEPS = 20
# the smallest host configuration the test suite uses (tests/hosts/test_eloftr_host.py)
TINY_HOST = dict(
    backbone="tiny", d_model=32, n_heads=2, n_layers=2, fine_dim=16, fine_heads=2,
    fine_layers=2, fine_window=5, train_pad_num_gt_min=8,
)  # fmt: skip


def texture(generator: torch.Generator, side: int = 2 * SIZE) -> torch.Tensor:
    """A (side, side) gray texture in [0, 1]: fine noise plus smooth blobs."""
    fine = F.avg_pool2d(torch.rand(1, 1, side, side, generator=generator), 3, 1, 1)
    blobs = torch.rand(1, 1, side // 16, side // 16, generator=generator)
    blobs = F.interpolate(blobs, size=(side, side), mode="bicubic", align_corners=False)
    img = (0.5 * fine + 0.5 * blobs)[0, 0]
    return (img - img.min()) / (img.max() - img.min())


def make_batch(count: int, generator: torch.Generator) -> dict:
    """A batch dict with ``image0``, ``image1`` (B, 1, SIZE, SIZE) and ``H_0to1`` (B, 3, 3)."""
    image0 = torch.stack([texture(generator, SIZE)[None] for _ in range(count)])
    corners = torch.tensor([[0, 0], [SIZE - 1, 0], [SIZE - 1, SIZE - 1], [0, SIZE - 1]]).float()
    shift = (torch.rand(count, 4, 2, generator=generator) - 0.5) * 0.15 * SIZE
    H = get_perspective_transform(corners.expand(count, 4, 2), corners + shift)
    image1 = warp_perspective(image0, H, (SIZE, SIZE), align_corners=True)
    return {"image0": image0, "image1": image1, "H_0to1": H}


def keep_inputs(batch: dict) -> dict:
    """A fresh dict with only the inputs and ground truth (the host writes into its dict)."""
    return {k: batch[k] for k in ("image0", "image1", "H_0to1")}


def main() -> None:
    """Wrap, train a few steps, evaluate in replace mode, unwrap."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    test_batch = make_batch(1, gen)

    host = ELoFTRHost(**TINY_HOST)
    loss_fn = ELoFTRHostLoss(host.config)
    head = drp.create_denoiser(
        "image2d", feat_dim=host.config.d_model, d_model=16, n_layers=2, n_heads=2, agg_size=2
    )
    drp.wrap(host, "eloftr", head, loss_module=loss_fn, num_steps=2)
    optimizer = torch.optim.Adam(host.parameters(), lr=1e-3)  # after wrap: sees the head

    host.train()
    for step in range(TRAIN_STEPS):
        data = make_batch(2, gen)  # a fresh pair of pairs every step
        spvs_coarse(data, host.config)  # ground truth before the matcher, as ELoFTR does
        host(data)  # returns None; results go into data
        loss_fn(data)  # writes data["loss"] (host loss + diffusion loss)
        optimizer.zero_grad()
        data["loss"].backward()
        optimizer.step()
        scalars = {k: float(v) for k, v in data["loss_scalars"].items()}
        if step % 10 == 0 or step == TRAIN_STEPS - 1:
            print(
                f"step {step}: loss {scalars['loss']:.4f} (coarse {scalars['loss_c']:.4f}, "
                f"fine {scalars['loss_f']:.4f}, diffusion {scalars['loss_diffreg']:.4f})"
            )

    host.eval()
    data = keep_inputs(test_batch)
    spvs_coarse(data, host.config)  # only to score the matches below; the host ignores it
    with torch.no_grad():
        host(data)
    refined = drp.get_state(host).last_sample.matrix
    assert torch.equal(data["conf_matrix"], refined)  # "replace": the host used the head's
    b, i, j = data["b_ids"], data["i_ids"], data["j_ids"]
    correct = int(data["conf_matrix_gt"][b, i, j].sum())
    print(
        f"eval (replace, 2 sampling steps) on an unseen {SIZE}x{SIZE} pair: {len(b)} coarse "
        f"matches, {correct} on the ground-truth cell "
        f"(refined matrix max {float(refined.max()):.3f}, host threshold {host.config.thr}); "
        f"fine keypoints {tuple(data['mkpts1_f'].shape)}"
    )
    print("(a tiny host trained for seconds: expect few or no matches; this shows the wiring)")
    drp.unwrap(host)
    print(f"unwrapped: wrapped={drp.is_wrapped(host)}")


if __name__ == "__main__":
    main()
