"""The reverse chain: hard / soft estimates, fresh / DDIM re-noising, multi-hypothesis
sampling, its scorers and what they hand back."""

from __future__ import annotations

import dataclasses
import math
import re

import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin.api import MatchingCondition, Views, create_denoiser
from diffreg_plugin.diffusion import DDIMSampler, NoiseSchedule, q_sample
from diffreg_plugin.heads.points3d import Deformable3DConfig
from diffreg_plugin.hypotheses import (
    flow_fitness_score,
    isometry_score,
    rigid_fitness_score,
    rigid_inlier_score,
)


def small_head(name="generic", **overrides):
    torch.manual_seed(0)
    options = dict(d_model=12 if "3d" in name else 16, n_layers=2, n_heads=2)
    options["feat_dim"] = 8
    options.update(overrides)
    return create_denoiser(name, **options).eval()


def make_cond(B=2, M=6, N=5, C=8, seed=0, positions=False, **kwargs):
    g = torch.Generator().manual_seed(seed)
    if positions:
        kwargs.update(
            pos0=torch.randn(B, M, 3, generator=g), pos1=torch.randn(B, N, 3, generator=g)
        )
    return MatchingCondition(
        torch.randn(B, M, C, generator=g), torch.randn(B, N, C, generator=g), **kwargs
    )


def permutation(B, M, N, seed=0):
    g = torch.Generator().manual_seed(seed)
    gt = torch.zeros(B, M, N)
    for b in range(B):
        cols = torch.randperm(N, generator=g)[: min(M, N)]
        gt[b, torch.arange(min(M, N)), cols] = 1.0
    return gt


class Recorder:
    """Wraps a head's forward: records every x_t it is given, returns a chosen estimate."""

    def __init__(self, head, estimate):
        self.inputs, self.head, self.estimate = [], head, estimate
        self._forward = head.forward

    def __enter__(self):
        def forward(x_t, t, cond):
            self.inputs.append((x_t.clone(), t.clone()))
            out = self._forward(x_t, t, cond)
            return out._replace(matrix=self.estimate(out.matrix, cond))

        self.head.forward = forward
        return self

    def __exit__(self, *exc):
        del self.head.forward


# ----- config ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"x0_update": "round"}, "x0_update"),
        ({"renoise": "ancestral"}, "renoise"),
        ({"x0_threshold": 1.0}, "x0_threshold"),
        ({"x0_threshold": -0.1}, "x0_threshold"),
        ({"self_condition": 0.0}, "'self_condition' was removed"),
        ({"wrong_match_share": 0.5}, "'wrong_match_share' was removed"),
        ({"wrong_match_ratio": 0.9}, "'wrong_match_ratio' was removed"),
        ({"timestep_embedding": True}, "'timestep_embedding' was removed"),
    ],
)
def test_chain_options_are_validated(overrides, match):
    with pytest.raises(ValueError, match=match):
        small_head(**overrides)


def test_unknown_scorer_fails_at_construction():
    with pytest.raises(ValueError, match="scorer"):
        small_head(scorer="no_such_scorer")


def test_defaults_of_the_heads():
    for name in ("generic", "rigid3d", "image2d", "cross2d3d"):
        cfg = drp.DENOISERS.get(name).config_class()
        assert (cfg.x0_update, cfg.renoise) == ("hard", "fresh"), name
    cfg = drp.DENOISERS.get("deformable3d").config_class()  # measured: soft DDIM is better there
    assert (cfg.x0_update, cfg.renoise) == ("soft", "ddim")
    assert drp.DENOISERS.get("rigid3d").config_class().scorer == "rigid_inliers"
    assert drp.DENOISERS.get("deformable3d").config_class().scorer == "isometry"
    assert small_head("rigid3d").warp.mass0 is None  # no mass channel by default
    assert small_head("rigid3d", mass_channel=True).warp.mass0 is not None


# ----- the chain ---------------------------------------------------------------------------------
@pytest.mark.parametrize("chain", [("hard", "fresh"), ("soft", "ddim"), ("hard", "ddim")])
@pytest.mark.parametrize("warm", [False, True])
def test_an_oracle_ends_exactly_at_the_ground_truth(chain, warm):
    head = small_head(x0_update=chain[0], renoise=chain[1])
    cond = make_cond(mask0=torch.tensor([[True] * 6, [True] * 4 + [False] * 2]))
    gt = permutation(2, 6, 5).masked_fill(~cond.pair_mask, 0.0)
    init = torch.rand(2, 6, 5) if warm else None
    with Recorder(head, lambda m, c: gt.clone()):
        out = head.sample(cond, 3, init=init, generator=torch.Generator().manual_seed(1))
    assert torch.equal(out.matrix, gt)


def test_hard_fresh_steps_see_noised_hard_matches_of_the_estimate():
    """Every step after the first gets q_sample(hard(estimate), t_prev) with fresh noise."""
    head = small_head()
    cond = make_cond()
    gt = permutation(2, 6, 5)
    soft = 0.5 * gt + 0.1  # mutual maxima = gt, values far from 0/1
    schedule = NoiseSchedule("cosine", 1000)
    with Recorder(head, lambda m, c: soft.clone()) as rec:
        out = head.sample(cond, 3, generator=torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(4)
    noise = drp.sample_noise((2, 6, 5), generator=g)
    assert torch.equal(rec.inputs[0][0], noise)
    for (x, t), prev in zip(rec.inputs[1:], out.timesteps[1:]):
        assert int(t[0]) == int(prev)
        expected = q_sample(gt, t, schedule=schedule, generator=g).x_t
        assert torch.equal(x, expected)


def test_soft_ddim_chain_is_the_plain_ddim_update():
    head = small_head(x0_update="soft", renoise="ddim")
    cond = make_cond()
    soft = 0.5 * permutation(2, 6, 5) + 0.1
    with Recorder(head, lambda m, c: soft.clone()) as rec:
        head.sample(cond, 2, generator=torch.Generator().manual_seed(4))
    sampler = DDIMSampler(head.schedule)
    sampler.set_timesteps(2)
    expected = sampler.step(soft, 0, rec.inputs[0][0]).prev_sample
    assert torch.equal(rec.inputs[1][0], expected)


def test_warm_start_is_hardened_with_hard_updates():
    head = small_head()
    cond = make_cond()
    gt = permutation(2, 6, 5)
    init = 0.3 * gt + 0.05
    with Recorder(head, lambda m, c: m) as rec:
        head.sample(cond, 1, init=init, start_t=200, generator=torch.Generator().manual_seed(2))
    t = torch.full((2,), 200)
    expected = q_sample(gt, t, schedule=head.schedule, generator=torch.Generator().manual_seed(2))
    assert torch.equal(rec.inputs[0][0], expected.x_t)


def test_eta_needs_ddim_renoising():
    head = small_head()
    with pytest.raises(ValueError, match="eta"):
        head.sample(make_cond(), 2, eta=1.0)
    out = head.sample(make_cond(), 2, eta=1.0, renoise="ddim")
    assert torch.isfinite(out.matrix).all()
    with pytest.raises(ValueError, match="renoise"):
        head.sample(make_cond(), 2, renoise="sometimes")
    with pytest.raises(TypeError, match="generator"):
        head.sample(make_cond(), 2, generator=7)


def test_ddpm_steps_draw_the_configured_noise_model():
    """With eta > 0 the variance noise comes from the head's noise model (rigid: |z| < eta)."""
    sampler = DDIMSampler(NoiseSchedule("cosine", 1000))
    sampler.set_timesteps(4)
    x, x0 = torch.zeros(1, 200, 200), torch.zeros(1, 200, 200)
    sigma = sampler.coefficients(0, 1.0)[2]
    g = torch.Generator().manual_seed(0)
    rigid = sampler.step(x0, 0, x, eta=1.0, generator=g, noise_model="rigid", rigid_eta=1.5)
    gauss = sampler.step(x0, 0, x, eta=1.0, generator=g)
    assert rigid.prev_sample.abs().max() < 1.5 * sigma
    assert gauss.prev_sample.abs().max() > 1.5 * sigma


# ----- multi-hypothesis sampling -----------------------------------------------------------------
def test_best_of_k_returns_the_top_scored_chain_and_the_agreement():
    head = small_head()
    cond = make_cond(mask1=torch.tensor([[True] * 5, [True] * 3 + [False] * 2]))
    K = 4

    def last_chain(matrix, c, *, threshold):
        return torch.arange(matrix.shape[0], dtype=matrix.dtype) % K  # picks chain K - 1

    g = torch.Generator().manual_seed(5)
    out = head.sample(
        cond, 2, num_samples=K, scorer=last_chain, generator=g, return_trajectory=True
    )
    chains = head.sample(cond.repeat_items(K), 2, generator=torch.Generator().manual_seed(5))
    assert torch.equal(out.matrix, chains.matrix[K - 1 :: K])
    assert torch.equal(out.trajectory[-1], out.matrix)
    assert out.scores.shape == (2, K) and torch.equal(out.scores[0], torch.arange(K).float())
    hard = drp.mutual_max_mask(chains.matrix, cond.repeat_items(K).mask0,
                               cond.repeat_items(K).mask1, head.config.x0_threshold)  # fmt: skip
    assert torch.equal(out.agreement, hard.float().view(2, K, 6, 5).mean(1))
    assert (out.agreement[1, :, 3:] == 0).all()  # masked columns
    assert not torch.equal(chains.matrix[0], chains.matrix[1])  # independent noise


def test_best_of_k_with_the_registered_scorer_and_bad_scorers():
    head = small_head()
    cond = make_cond()
    out = head.sample(cond, 2, num_samples=3)
    best = out.scores.argmax(1)
    assert out.matrix.shape == (2, 6, 5) and best.shape == (2,)
    assert out.scores.max() <= 6 and (out.agreement >= 0).all() and (out.agreement <= 1).all()
    assert head.sample(cond, 2).agreement is None
    with pytest.raises(ValueError, match="scorer"):
        head.sample(cond, 2, num_samples=2, scorer=lambda m, c, threshold: torch.zeros(3))
    with pytest.raises(TypeError, match="scorer"):
        head.sample(cond, 2, num_samples=2, scorer=3)
    with pytest.raises(ValueError, match="num_samples"):
        head.sample(cond, 2, num_samples=0)


def test_best_of_k_hands_back_the_chosen_chains_extras():
    head = small_head()
    cond = make_cond()
    K = 3

    def with_extras(matrix, c, *, threshold, rows=False):
        chain = torch.arange(matrix.shape[0])
        scores = (chain % K == 1).to(matrix.dtype)  # picks chain 1 of each item
        if rows:
            scores = scores[:, None].expand(-1, matrix.shape[1])
        return scores, {"chain": chain, "sum": matrix.sum((1, 2))[:, None]}

    out = head.sample(cond, 2, num_samples=K, scorer=with_extras)
    assert out.extras["chain"].tolist() == [1, 4]  # item b's chain b K + 1
    chains = head.sample(cond.repeat_items(K), 2)
    torch.testing.assert_close(out.extras["sum"][:, 0], chains.matrix[1::K].sum((1, 2)))
    assert head.sample(cond, 2, num_samples=K, scorer=with_extras, combine="rows").extras is None
    assert head.sample(cond, 2, num_samples=K, combine="mean").extras is None
    assert head.sample(cond, 2, num_samples=K).extras is None  # a scorer without extras
    assert head.sample(cond, 2).extras is None  # one chain: no scorer runs

    def bad(matrix, c, *, threshold):
        return matrix.sum((1, 2)), {"pose": torch.zeros(2, 3)}  # not one entry per chain

    with pytest.raises(ValueError, match=re.escape("scorer: extras['pose']: expected a tensor")):
        head.sample(cond, 2, num_samples=K, scorer=bad)


def test_best_of_k_returns_the_pose_rigid_fitness_judged_for_the_chosen_chain():
    head = small_head("rigid3d", voxel_size=0.3)
    g = torch.Generator().manual_seed(3)
    pos0 = torch.rand(2, 6, 3, generator=g)
    src = [torch.rand(50, 3, generator=g) for _ in range(2)]
    cond = make_cond(M=6, N=6, pos0=pos0, pos1=pos0 + 0.1, views=Views(src, [s + 0.1 for s in src]))
    with Recorder(head, lambda m, c: 0.5 * torch.eye(6) + 0.4 * m):  # true matches, per chain
        out = head.sample(cond, 2, num_samples=4, scorer="rigid_fitness")
    assert set(out.extras) == {"R", "t", "inliers"}
    assert out.extras["R"].shape == (2, 3, 3) and out.extras["inliers"].shape == (2, 6, 6)
    assert out.extras["inliers"].any(-1).all()  # a pose from every row's match
    torch.testing.assert_close(out.extras["t"], torch.full((2, 3), 0.1, dtype=torch.float64))
    # the scorer is deterministic (seeded triplets): the chosen chains score again to their
    # own score and the very pose and inliers that came back
    again, pose = rigid_fitness_score(out.matrix, cond, threshold=head.config.x0_threshold)
    assert torch.equal(again.to(out.scores.dtype), out.scores.max(1).values)
    for key in ("R", "t", "inliers"):
        assert torch.equal(pose[key], out.extras[key])


def test_views_are_a_validated_field_repeated_with_the_items():
    src = [torch.rand(7, 3), torch.rand(4, 3, dtype=torch.float64)]
    tgt = [torch.rand(5, 3), torch.rand(6, 3)]
    cond = make_cond(views=Views(src, tgt))
    assert isinstance(cond.views, Views) and cond.views.source[1] is src[1]
    big = cond.repeat_items(3)
    assert [len(side) for side in big.views] == [6, 6]
    assert big.views[0][2] is src[0] and big.views[0][3] is src[1] and big.views[1][5] is tgt[1]
    assert dataclasses.replace(cond, views=None).repeat_items(2).views is None
    for views, match in [
        ((src, tgt), re.escape("views: expected Views(source=..., target=...)") + ".*a tuple"),
        (Views(src, tgt[:1]), re.escape("views.target: expected") + ".*got 1 cloud"),
        (Views(src, [tgt[0], tgt[1][:, :2]]), re.escape("views.target[1]: expected shape (*, 3)")),
        (Views(src, [tgt[0], tgt[1].long()]), re.escape("views.target[1]: expected a floating")),
        (Views(torch.rand(2, 7, 3), tgt), re.escape("views.source: expected")),
    ]:
        with pytest.raises(ValueError, match=match):
            make_cond(views=views)
    with pytest.raises(ValueError, match=re.escape("extras['clouds']") + ".*views="):
        make_cond(extras={"clouds": tuple(zip(src, tgt))})


def test_best_of_k_on_empty_sides():
    head = small_head()
    cond = make_cond(M=0)
    out = head.sample(cond, 2, num_samples=3)
    assert out.matrix.shape == (2, 0, 5) and out.agreement.shape == (2, 0, 5)
    assert out.scores.shape == (2, 3)


def test_agreement_as_extract_matches_confidence():
    matrix = torch.tensor([[[0.9, 0.0], [0.0, 0.8]]])
    agreement = torch.tensor([[[0.25, 0.0], [0.0, 1.0]]])
    m = drp.extract_matches(matrix, threshold=0.1, confidence=agreement)
    assert m.i.tolist() == [1, 0] and m.score.tolist() == [1.0, 0.25]
    with pytest.raises(ValueError, match="confidence"):
        drp.extract_matches(matrix, confidence=torch.zeros(1, 3, 2))


def test_repeat_items_repeats_per_item_extras_only():
    cond = make_cond(B=2, extras={"depth1": torch.arange(10.0).view(2, 5), "hw": (2, 3)})
    big = cond.repeat_items(3)
    assert big.shape == (6, 6, 5) and big.extras["hw"] == (2, 3)
    assert torch.equal(big.extras["depth1"][3:], cond.extras["depth1"][1:].expand(3, 5))
    assert torch.equal(big.feats0[2], cond.feats0[0])


def test_cross2d3d_repeats_a_shared_intrinsics_matrix():
    head = small_head("cross2d3d", d_model=16, feat_dim1=8)
    K = torch.tensor([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    cond = make_cond(B=3, M=4, N=3, extras={"K": K, "depth1": torch.ones(3, 3)})
    big = head.repeat_condition(cond, 2)
    assert big.extras["K"].shape == (6, 3, 3) and torch.equal(big.extras["K"][5], K)


# ----- scorers -----------------------------------------------------------------------------------
def rigid_pair(M=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, M, 3, generator=g)
    angle = 0.7
    R = torch.tensor([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0],
                      [0, 0, 1.0]])  # fmt: skip
    y = x @ R.T + torch.tensor([0.5, -0.2, 1.0])
    return MatchingCondition(torch.zeros(1, M, 4), torch.zeros(1, M, 4), pos0=x, pos1=y)


@pytest.mark.parametrize("scorer", [rigid_inlier_score, isometry_score])
def test_geometric_scorers_prefer_consistent_matches(scorer):
    cond = rigid_pair()
    right = torch.eye(20)[None]
    wrong = right.clone()
    wrong[0, :10] = right[0, torch.randperm(10, generator=torch.Generator().manual_seed(1))]
    both = torch.cat([right, wrong])
    pair = cond.repeat_items(2)
    scores = scorer(both, pair, threshold=0.1, radius=0.05)
    assert scores[0] == 20 and scores[1] < 15
    assert scorer(torch.zeros(2, 20, 20), pair, threshold=0.1).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="pos0"):
        scorer(
            right, MatchingCondition(torch.zeros(1, 20, 4), torch.zeros(1, 20, 4)), threshold=0.1
        )
    with pytest.raises(ValueError, match="radius"):
        scorer(right, cond, threshold=0.1, radius=0)


def test_rigid_fitness_prefers_the_chain_whose_pose_fits_the_views():
    g = torch.Generator().manual_seed(0)
    cloud = torch.rand(300, 3, generator=g, dtype=torch.float64)
    R = torch.linalg.matrix_exp(torch.tensor([[0, -0.5, 0.2], [0.5, 0, -0.1], [-0.2, 0.1, 0.0]]))
    R_drift = torch.linalg.matrix_exp(
        torch.tensor([[0, -0.6, 0.2], [0.6, 0, -0.2], [-0.2, 0.2, 0.0]])
    )
    R, R_drift = R.double(), R_drift.double()
    x = torch.rand(40, 3, generator=g, dtype=torch.float64)
    y = torch.cat([x @ R.T + 0.1, x @ R_drift.T + 0.25])  # true and drifted partners
    views = Views((cloud,), (cloud @ R.T + 0.1,))
    cond = MatchingCondition(torch.zeros(1, 40, 4), torch.zeros(1, 80, 4), pos0=x[None],
                             pos1=y[None], views=views)  # fmt: skip
    true, drift = torch.zeros(1, 40, 80), torch.zeros(1, 40, 80)
    true[0, torch.arange(10), torch.arange(10)] = 1  # 10 matches under the true pose
    drift[0, torch.arange(30), 40 + torch.arange(30)] = 1  # 30 under a drifted one
    chains = torch.cat([true, drift, torch.zeros(1, 40, 80)])
    pair = cond.repeat_items(3)
    options = dict(threshold=0.5, radius=0.02, hypotheses=200)
    inliers = rigid_inlier_score(chains, pair, threshold=0.5, radius=0.02)
    fitness, pose = rigid_fitness_score(
        chains, pair, fitness_radius=0.01, matchability=False, **options
    )
    assert inliers[1] > inliers[0] and fitness[0] > 0.99 > 0.5 > fitness[1]
    assert fitness[2] == 0 and fitness.dtype == torch.float64  # no match, no pose
    # the pose each chain was judged by: the true one for the true chain, none for no match
    assert pose["R"].shape == (3, 3, 3) and pose["t"].shape == (3, 3)
    torch.testing.assert_close(pose["R"][0], R, atol=1e-6, rtol=0)
    torch.testing.assert_close(pose["t"][0], torch.full((3,), 0.1, dtype=torch.float64))
    assert torch.equal(pose["inliers"][0], true.bool()[0])  # its 10 matches, all inliers
    assert not pose["inliers"][2].any() and torch.equal(pose["R"][2], torch.eye(3).double())
    assert pose["inliers"].shape == (3, 40, 80) and pose["inliers"][1].sum() >= 3
    # weighted, the true chain's 10 matched rows leave most of the fully overlapping views
    # predicted unmatched: contact there counts against it, and it scores below 0
    weighted, _ = rigid_fitness_score(chains, pair, fitness_radius=0.01, **options)
    assert weighted[0] < 0 < fitness[0] and weighted[2] == 0
    with pytest.raises(ValueError, match="matchability"):
        rigid_fitness_score(chains, pair, matchability=1, **options)
    with pytest.raises(ValueError, match="needs cond.views"):
        rigid_fitness_score(chains, rigid_pair().repeat_items(3), **options)
    with pytest.raises(ValueError, match="cond.views holds 1 items, the matrix 3"):
        rigid_fitness_score(chains, cond, **options)


def test_flow_fitness_prefers_the_chain_whose_flow_lays_the_views_on_each_other():
    g = torch.Generator().manual_seed(0)
    flat = torch.rand(400, 2, generator=g, dtype=torch.float64)
    cloud = torch.cat([flat, torch.zeros(400, 1, dtype=torch.float64)], 1)  # a surface patch

    def bend(p):  # a smooth non-rigid motion
        return p + 0.1 * torch.stack([0 * p[:, 0], 0 * p[:, 1], torch.sin(3 * p[:, 0])], 1)

    x = cloud[::10]  # 40 superpoints of the source view
    y = torch.cat([bend(x), bend(x).flip(0)])  # true partners, then a reversed copy
    views = Views((cloud,), (bend(cloud),))
    cond = MatchingCondition(torch.zeros(1, 40, 4), torch.zeros(1, 80, 4), pos0=x[None],
                             pos1=y[None], views=views)  # fmt: skip
    true, wrong = torch.zeros(1, 40, 80), torch.zeros(1, 40, 80)
    true[0, torch.arange(40), torch.arange(40)] = 1
    wrong[0, torch.arange(40), torch.arange(40)] = 1
    wrong[0, :10, :10] = 0
    wrong[0, torch.arange(10), 40 + torch.arange(10)] = 1  # 10 anchors to far-away partners
    chains = torch.cat([true, wrong, torch.zeros(1, 40, 80)])
    scores = flow_fitness_score(chains, cond.repeat_items(3), threshold=0.5, radius=0.05)
    assert scores.dtype == torch.float64 and scores[0] > 0.8 and scores[0] > scores[1] + 0.1
    assert scores[2] == 0  # no match, no flow
    # a translation seen through one anchor lays every point exactly on the target
    shift = MatchingCondition(torch.zeros(1, 1, 4), torch.zeros(1, 1, 4), pos0=x[None, :1],
                              pos1=x[None, :1] + 0.3,
                              views=Views((cloud,), (cloud + 0.3,)))  # fmt: skip
    one = flow_fitness_score(torch.ones(1, 1, 1), shift, threshold=0.5, points=7)
    assert torch.allclose(one, torch.ones(1, dtype=torch.float64))
    with pytest.raises(ValueError, match="needs cond.views"):
        flow_fitness_score(chains, dataclasses.replace(cond, views=None).repeat_items(3))
    with pytest.raises(ValueError, match="points"):
        flow_fitness_score(chains, cond.repeat_items(3), points=0)


def test_flow_fitness_rows_score_each_rows_neighbourhood():
    g = torch.Generator().manual_seed(1)
    flat = torch.rand(600, 2, generator=g, dtype=torch.float64)
    cloud = torch.cat([flat, torch.zeros(600, 1, dtype=torch.float64)], 1)
    x = cloud[::10]  # 60 superpoints
    left = x[:, 0] < 0.3
    far = x + torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    y = torch.cat([x, far])
    mask0 = torch.ones(1, 60, dtype=torch.bool)
    mask0[0, -1] = False  # a padded row scores 0
    views = Views((cloud,), (cloud,))
    cond = MatchingCondition(torch.zeros(1, 60, 4), torch.zeros(1, 120, 4), mask0=mask0,
                             pos0=x[None], pos1=y[None], views=views)  # fmt: skip
    good, bad = torch.zeros(1, 60, 120), torch.zeros(1, 60, 120)
    good[0, torch.arange(60), torch.arange(60)] = 1
    bad[0, torch.arange(60), torch.where(left, 60 + torch.arange(60), torch.arange(60))] = 1
    chains = torch.cat([good, bad])
    rows = flow_fitness_score(chains, cond.repeat_items(2), threshold=0.5, rows=True, neighbours=4)
    assert rows.shape == (2, 60) and rows[:, -1].eq(0).all()
    assert (rows[0, :-1] > 0.99).all()  # identity flow onto the same cloud
    assert (rows[1, left] < 0.5).all() and (rows[1, ~left & (x[:, 0] > 0.6)][:-1] > 0.99).all()


def test_rows_combine_takes_each_row_from_the_chain_its_score_prefers():
    head = small_head()
    cond = make_cond(M=6, N=5)
    seen = {}

    def by_row(matrix, cond, *, threshold, rows=False):
        seen["chains"] = matrix.clone()
        # chain k of an item scores row i highest when k == i % 3
        k = torch.arange(matrix.shape[0])[:, None] % 3
        return (k == torch.arange(matrix.shape[1])[None] % 3).to(matrix.dtype)

    out = head.sample(cond, 2, num_samples=3, scorer=by_row, combine="rows",
                      return_trajectory=True)  # fmt: skip
    chains = seen["chains"].reshape(2, 3, 6, 5)
    for i in range(6):
        torch.testing.assert_close(out.matrix[:, i], chains[:, i % 3, i])
    torch.testing.assert_close(out.trajectory[-1], out.matrix)
    assert out.scores.shape == (2, 3) and out.agreement.shape == (2, 6, 5)
    torch.testing.assert_close(out.scores, torch.full((2, 3), 2 / 6))
    with pytest.raises(ValueError, match="'rows' keyword.*'confidence'"):
        head.sample(cond, 1, num_samples=2, scorer="confidence", combine="rows")
    with pytest.raises(ValueError, match=r"expected a \(4, 6\) tensor"):
        head.sample(cond, 1, num_samples=2, combine="rows",
                    scorer=lambda m, c, *, threshold, rows: m.sum((1, 2)))  # fmt: skip


def test_rigid3d_best_of_k_uses_the_voxel_size_radius():
    head = small_head("rigid3d", voxel_size=0.3)
    assert head.scorer_defaults() == {"radius": 0.3}
    cond = make_cond(M=6, N=5, positions=True)
    out = head.sample(cond, 2, num_samples=4)
    assert out.scores.shape == (2, 4) and (out.scores <= 5).all()


# ----- the measured property (slow: trains a head) -----------------------------------------------
@pytest.mark.slow
def test_more_steps_help_on_the_permutation_problem():
    """The generic head on the synthetic permutation problem: with the default chain (hard
    estimates, fresh noise) 4 and 10 steps beat 1 step; with soft DDIM updates they do not
    (measured 0.770 / 0.786 / 0.789 against 0.770 / 0.761 / 0.758 over two seeds)."""
    from diffreg_plugin.bench.data import permutation as P

    torch.manual_seed(0)
    problem = P.PermutationProblem()
    head = create_denoiser("generic", feat_dim=problem.feat_dim, d_model=64, n_layers=4)
    P.train(head, problem, steps=600, batch=16, generator=torch.Generator().manual_seed(0))
    cond, target = P.make_batch(problem, 512, torch.Generator().manual_seed(100))
    head.eval()

    def accuracy(steps, **chain):
        out = head.sample(cond, steps, generator=torch.Generator().manual_seed(7), **chain)
        return P.row_accuracy(out.matrix, target)

    one, four, ten = accuracy(1), accuracy(4), accuracy(10)
    assert four > one + 0.005 and ten > one + 0.005
    soft = dict(x0_update="soft", renoise="ddim")
    assert accuracy(4, **soft) < four and accuracy(10, **soft) < ten


def test_spacing_is_checked_with_the_config_and_defaults_per_head():
    with pytest.raises(ValueError, match="spacing: expected one of"):
        small_head(spacing="leading")
    assert small_head().config.spacing == "trailing"
    # the deformable head's per-point warp reads its input only at low t (see its config)
    assert Deformable3DConfig().spacing == "quadratic"
    head = small_head(spacing="quadratic")
    out = head.sample(make_cond(), 4, return_trajectory=True)
    assert out.timesteps.tolist() == [999, 561, 249, 61] and len(out.trajectory) == 4


def test_mean_of_chains_is_the_average_of_the_k_estimates():
    torch.manual_seed(0)
    head = drp.create_denoiser("generic", feat_dim=8, d_model=16, n_layers=2, n_heads=2).eval()
    cond = head.example_condition(2)
    picked = head.sample(cond, 2, num_samples=3, generator=torch.Generator().manual_seed(4),
                         return_trajectory=True)  # fmt: skip
    mean = head.sample(cond, 2, num_samples=3, generator=torch.Generator().manual_seed(4),
                       combine="mean", return_trajectory=True)  # fmt: skip
    chains = head.repeat_condition(cond, 3)
    single = head.sample(chains, 2, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(mean.matrix, single.matrix.reshape(2, 3, 6, 5).mean(1))
    assert torch.equal(mean.agreement, picked.agreement) and mean.scores is None
    torch.testing.assert_close(mean.trajectory[-1], mean.matrix)
    with pytest.raises(ValueError, match="combine"):
        head.sample(cond, 1, num_samples=2, combine="median")
