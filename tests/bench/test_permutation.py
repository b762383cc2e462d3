"""End to end: the generic head learns to recover permutations and sampling beats its input."""

from __future__ import annotations

import torch

from diffreg_plugin.bench.data import permutation


def test_generic_head_learns_and_sampling_beats_the_undenoised_input():
    state = torch.random.get_rng_state()
    result = permutation.run(quick=True, seed=0)
    assert torch.equal(torch.random.get_rng_state(), state)  # the run leaves global RNG alone
    losses = result["losses"]
    first, last = sum(losses[:15]) / 15, sum(losses[-15:]) / 15
    assert last < 0.6 * first, (first, last)
    rows = result["rows"]
    prior = rows["corrupted prior (the un-denoised input)"]["accuracy"]
    chance = rows["chance"]["accuracy"]
    assert rows["head from noise, 4 steps"]["accuracy"] > 3 * chance
    # Denoising the corrupted prior must recover matches the prior got wrong.
    assert rows["head warm start from prior, 4 steps"]["accuracy"] > prior + 0.1
