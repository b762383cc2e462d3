"""Save and load a head, then ``torch.export`` one denoise step and an unrolled sampler.

1. ``save_head`` writes the head's registry name, config and weights to a file in a temporary
   folder; ``load_head`` rebuilds it (in eval mode) and the two heads give bitwise equal
   outputs.
2. ``export_denoise_step`` traces one denoise step with dynamic B, M, N; the program is run at
   another size and compared to the eager head.
3. ``UnrolledSampler`` is ``head.sample`` with fixed timesteps and the noise as an input
   (``noise_inputs`` draws exactly what ``head.sample`` draws from a generator); it is checked
   against ``head.sample`` eagerly and then exported with ``export_sampler``.

Run: ``.venv/bin/python examples/checkpoint_and_export.py``
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

import diffreg_plugin as drp
from diffreg_plugin.checkpoint import load_head, save_head
from diffreg_plugin.export import UnrolledSampler, export_denoise_step, export_sampler

torch.set_num_threads(1)

C = 16  # feature width
STEPS = 2  # sampling steps of the unrolled sampler


def tensors(B: int, M: int, N: int, seed: int) -> dict:
    """Random features and all-valid masks of one batch (the condition's tensors)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "feats0": torch.randn(B, M, C, generator=g),
        "feats1": torch.randn(B, N, C, generator=g),
        "mask0": torch.ones(B, M, dtype=torch.bool),
        "mask1": torch.ones(B, N, dtype=torch.bool),
    }


def main() -> None:
    """Round-trip a checkpoint, export a step and a sampler, compare everything to eager."""
    torch.manual_seed(0)
    head = drp.create_denoiser(
        "generic", feat_dim=C, d_model=16, n_layers=2, n_heads=2, sinkhorn_iters=5
    ).eval()
    cond_tensors = tensors(2, 6, 5, seed=1)
    cond = drp.MatchingCondition(**cond_tensors)
    x_t = torch.randn(2, 6, 5, generator=torch.Generator().manual_seed(2))
    t = torch.tensor([10, 700])

    # 1. checkpoint round trip, in a temporary folder that is removed afterwards
    with tempfile.TemporaryDirectory() as folder:
        path = save_head(head, Path(folder) / "head.pt", metadata={"note": "example"})
        loaded = load_head(path)
        size = path.stat().st_size
    with torch.no_grad():
        same = torch.equal(head(x_t, t, cond).matrix, loaded(x_t, t, cond).matrix)
    print(
        f"save_head/load_head ({size} bytes, {type(loaded).__name__}): "
        f"outputs bitwise equal: {same}"
    )

    # 2. one denoise step, exported with dynamic sizes, run at a size it was not traced with
    step_inputs = {"x_t": x_t, "t": t, **cond_tensors}
    program = export_denoise_step(head, step_inputs)
    other = {
        "x_t": torch.randn(3, 4, 7, generator=torch.Generator().manual_seed(3)),
        "t": torch.tensor([0, 400, 999]),
        **tensors(3, 4, 7, seed=4),
    }
    with torch.no_grad():
        got = program.module()(**other)
        other_cond = drp.MatchingCondition(**tensors(3, 4, 7, seed=4))
        want = head(other["x_t"], other["t"], other_cond).matrix
    step_diff = float((got - want).abs().max())
    print(f"exported denoise step at (3, 4, 7): max |exported - eager| = {step_diff:.2e}")

    # 3. the unrolled sampler: eager equals head.sample, then exported
    sampler = UnrolledSampler(head, STEPS)
    noise = sampler.noise_inputs((2, 6, 5), generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        unrolled = sampler(**noise, **cond_tensors)
        reference = head.sample(cond, STEPS, generator=torch.Generator().manual_seed(5)).matrix
    print(
        f"UnrolledSampler({STEPS} steps, timesteps {sampler.timesteps}) equals head.sample: "
        f"{torch.equal(unrolled, reference)}"
    )
    exported = export_sampler(head, STEPS, {**noise, **cond_tensors})
    with torch.no_grad():
        out = exported.module()(**noise, **cond_tensors)
    sampler_diff = float((out - reference).abs().max())
    print(f"exported sampler: max |exported - head.sample| = {sampler_diff:.2e}")
    ok = same and step_diff < 1e-4 and sampler_diff < 1e-4
    print(f"all checks passed: {ok}")
    if not ok:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
