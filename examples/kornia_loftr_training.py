"""``kornia.feature.LoFTR`` (random weights, nothing downloaded) with a head, in a training loop.

The image pair is synthetic: image 1 is image 0 rolled right by one coarse cell (8 px), so the
coarse ground truth is known exactly and is handed over as ``data['conf_matrix_gt']``
(B, L0, L1). kornia's LoFTR has no loss module: the wrapped head leaves its diffusion loss
pending after each forward and ``drp.add_diffusion_loss(matcher, my_loss)`` adds it to your own
loss (here a keypoint error against the known shift). ``set_train_mode`` trains everything but
kornia's two matching modules, whose training branches need a private dict. Then evaluation,
where the head refines the coarse matches that kornia's fine stage reads.

Run: ``.venv/bin/python examples/kornia_loftr_training.py``
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from diffreg_plugin.adapters.kornia_loftr import set_train_mode
from kornia.feature import LoFTR
from kornia.feature.loftr.loftr import default_cfg

import diffreg_plugin as drp

torch.set_num_threads(1)

SIZE = 64  # pixels; the coarse grid is 8 x 8 cells
GRID = SIZE // 8
SHIFT = 8  # image 1 = image 0 rolled right by this many pixels (one coarse cell)
TRAIN_STEPS = 2


def make_batch(batch: int, generator: torch.Generator) -> dict:
    """Images (B, 1, SIZE, SIZE) and the exact coarse ground truth (B, L, L), L = GRID**2."""
    base = torch.rand(batch, 1, SIZE // 4, SIZE // 4, generator=generator)
    image0 = F.interpolate(base, size=(SIZE, SIZE), mode="bilinear", align_corners=False)
    image1 = torch.roll(image0, shifts=SHIFT, dims=-1)
    cells = torch.arange(GRID * GRID)
    partner = (cells // GRID) * GRID + (cells % GRID + SHIFT // 8) % GRID  # same row, x + 1
    gt = torch.zeros(GRID * GRID, GRID * GRID)
    gt[cells, partner] = 1.0
    return {"image0": image0, "image1": image1, "conf_matrix_gt": gt.expand(batch, -1, -1)}


def keypoint_loss(out: dict) -> torch.Tensor:
    """Mean pixel error of the returned matches against the known shift (0 with no match)."""
    kp0, kp1 = out["keypoints0"], out["keypoints1"]
    if kp0.shape[0] == 0:
        return out["confidence"].sum() * 0.0
    expected = kp0.clone()
    expected[:, 0] = (kp0[:, 0] + SHIFT) % SIZE
    return (kp1 - expected).norm(dim=-1).mean()


def main() -> None:
    """Wrap kornia's LoFTR, train a couple of steps, evaluate, print the losses."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    config = copy.deepcopy(default_cfg)
    config["match_coarse"]["border_rm"] = 0  # tiny images: keep the border cells
    matcher = LoFTR(pretrained=None, config=config)  # random weights, no download
    head = drp.create_denoiser("generic", feat_dim=256, d_model=16, n_layers=2, n_heads=2)
    drp.wrap(matcher, "kornia_loftr", head, num_steps=2, loss_weight=1.0)
    optimizer = torch.optim.AdamW(matcher.parameters(), lr=1e-4)  # after wrap: sees the head

    set_train_mode(matcher)
    for step in range(TRAIN_STEPS):
        data = make_batch(2, gen)
        out = matcher(data)
        diffusion = drp.get_state(matcher).pending_loss.detach()
        my_loss = keypoint_loss(out)
        loss = drp.add_diffusion_loss(matcher, my_loss)  # my_loss + loss_weight * diffusion
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        print(
            f"step {step}: total {float(loss.detach()):.4f} = keypoint loss "
            f"{float(my_loss.detach()):.4f} ({out['keypoints0'].shape[0]} matches) "
            f"+ diffusion {float(diffusion):.4f}"
        )

    matcher.eval()
    test = make_batch(1, gen)
    with torch.no_grad():
        out = matcher({"image0": test["image0"], "image1": test["image1"]})
    refined = drp.get_state(matcher).last_sample.matrix
    print(
        f"eval (replace, 2 sampling steps): {out['keypoints0'].shape[0]} matches from the refined "
        f"{tuple(refined.shape)} matrix, all finite: "
        f"{bool(torch.isfinite(out['keypoints1']).all())}"
    )
    print("(random LoFTR weights and two steps: this shows the wiring, not a trained matcher)")


if __name__ == "__main__":
    main()
