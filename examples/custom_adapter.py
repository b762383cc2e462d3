"""A custom ``Adapter`` for a toy host the library does not know, used with ``drp.wrap``.

The toy host encodes two point sets with a small MLP, and its ``matcher`` submodule returns a
dual-softmax score matrix; the host then reads matches off that matrix and a separate loss
module scores it. The adapter (about twenty lines) tells ``wrap`` where the condition and the
ground truth are in the matcher's call and how to hand the refined matrix back. It is
registered under a name with ``drp.ADAPTERS.register``; an instance ``ToyAdapter()`` or the
class itself can be passed to ``wrap`` as well.

Run: ``.venv/bin/python examples/custom_adapter.py``
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from diffreg_plugin.adapters import Adapter, TapData, bind_arguments
from torch import Tensor, nn

import diffreg_plugin as drp

torch.set_num_threads(1)

B, M, D = 4, 10, 8  # pairs, points per side, point dimension
FEAT = 32
TRAIN_STEPS = 40


class ToyMatcher(nn.Module):
    """Scores every pair of points: the dual softmax of feature dot products."""

    def forward(self, feats0: Tensor, feats1: Tensor, batch: dict) -> Tensor:
        sim = feats0 @ feats1.transpose(1, 2) / feats0.shape[-1] ** 0.5
        return sim.softmax(dim=1) * sim.softmax(dim=2)


class ToyHost(nn.Module):
    """encoder -> matcher -> matches (row argmax above 0.2); results in a dict."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(D, FEAT), nn.ReLU(), nn.Linear(FEAT, FEAT))
        self.matcher = ToyMatcher()

    def forward(self, batch: dict) -> dict:
        feats0, feats1 = self.encoder(batch["points0"]), self.encoder(batch["points1"])
        scores = self.matcher(feats0, feats1, batch)  # the tap: the head may replace this
        best, index = scores.max(dim=2)
        return {"scores": scores, "match": torch.where(best > 0.2, index, -1)}


class ToyLoss(nn.Module):
    """The host's own loss: binary cross-entropy of the scores against the 0/1 ground truth."""

    def forward(self, scores: Tensor, gt: Tensor) -> Tensor:
        return nn.functional.binary_cross_entropy(scores.clamp(1e-6, 1 - 1e-6), gt)


class ToyAdapter(Adapter):
    """Reads the condition at ``matcher``; writes the refined matrix back as its output."""

    name = "toy"
    taps = ("matcher",)
    expected_params = {"matcher": ("feats0", "feats1", "batch")}  # checked by wrap()

    def extract(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> TapData:
        """The matcher's features (not detached) and, in training, ``batch['gt']``."""
        a = bind_arguments(module, args, kwargs)
        cond = drp.MatchingCondition(a["feats0"], a["feats1"], prior=output.detach())
        target: Optional[Tensor] = a["batch"].get("gt") if module.training else None
        return TapData(cond, target)

    def write_back(self, sample, tap, module, args, kwargs, output, mode) -> Optional[Tensor]:
        """ "replace": the matcher returns the refined matrix; "shadow": its own output."""
        if mode == "shadow":
            return None
        return sample.matrix.to(output.dtype)


def make_batch(generator: torch.Generator) -> dict:
    """Side 1 is a noisy permutation of side 0; ``gt`` (B, M, M) marks the true pairs."""
    points0 = torch.randn(B, M, D, generator=generator)
    perms = torch.stack([torch.randperm(M, generator=generator) for _ in range(B)])
    points1 = torch.gather(points0, 1, perms[..., None].expand(B, M, D))
    points1 = points1 + 0.1 * torch.randn(B, M, D, generator=generator)
    gt = torch.zeros(B, M, M)
    gt[torch.arange(B)[:, None], perms, torch.arange(M)[None, :]] = 1.0
    return {"points0": points0, "points1": points1, "gt": gt}


def precision(match: Tensor, gt: Tensor) -> tuple[int, int]:
    """(correct, found) of the host's matches, ``match`` (B, M) with -1 = none."""
    found = match >= 0
    hit = gt.gather(2, match.clamp(min=0)[..., None])[..., 0].bool() & found
    return int(hit.sum()), int(found.sum())


def main() -> None:
    """Register the adapter, wrap, train, evaluate (replace, then shadow), unwrap."""
    drp.ADAPTERS.register("toy", ToyAdapter, provider="my-project")
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    host, loss_fn = ToyHost(), ToyLoss()
    head = drp.create_denoiser("generic", feat_dim=FEAT, d_model=32, n_layers=2, n_heads=4)
    drp.wrap(host, "toy", head, loss_module=loss_fn, num_steps=4)
    print(f"wrapped with {drp.get_state(host).adapter!r}")
    optimizer = torch.optim.Adam(host.parameters(), lr=3e-3)  # after wrap: sees the head

    host.train()
    for step in range(TRAIN_STEPS):
        batch = make_batch(gen)
        out = host(batch)
        loss = loss_fn(out["scores"], batch["gt"])  # the hook adds the diffusion loss here
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 20 == 0 or step == TRAIN_STEPS - 1:
            diffusion = float(drp.get_state(host).last_loss)
            print(f"step {step}: loss {float(loss.detach()):.4f} (diffusion part {diffusion:.4f})")

    host.eval()
    test = make_batch(gen)
    gt = test.pop("gt")  # evaluation without ground truth
    with torch.no_grad():
        out = host(test)
    same = torch.equal(out["scores"], drp.get_state(host).last_sample.matrix)
    correct, found = precision(out["match"], gt)
    print(
        f"eval replace: host scores are the head's matrix: {same}; "
        f"{found} matches, {correct} correct"
    )

    head = drp.unwrap(host)  # the host alone again: its own matrix, its own matches
    with torch.no_grad():
        correct, found = precision(host(test)["match"], gt)
    print(f"host alone after unwrap: {found} matches, {correct} correct")

    # an adapter instance works too (options then go to its constructor, not to wrap)
    drp.wrap(host, ToyAdapter(), head, eval_mode="shadow", num_steps=4)
    with torch.no_grad():
        out = host(test)
    sample = drp.get_state(host).last_sample.matrix
    kept = not torch.equal(out["scores"], sample)
    hits = drp.extract_matches(sample, threshold=0.2)
    print(
        f"eval shadow (instance adapter): host output kept: {kept}; the head's matrix is in "
        f"get_state(host).last_sample ({len(hits.b)} mutual matches above 0.2)"
    )
    drp.unwrap(host)
    print(f"unwrapped: wrapped={drp.is_wrapped(host)}")


if __name__ == "__main__":
    main()
