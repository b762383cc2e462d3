"""Tests of the 3D benchmark runner, the demo and ``diffreg register`` (bench.registration3d)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from diffreg_plugin import cli, geometry
from diffreg_plugin.api import MatchingCondition, SampleOutput, Views
from diffreg_plugin.apps.register import write_registration
from diffreg_plugin.bench.data import pairs3d as data3d
from diffreg_plugin.bench.runners import registration3d as r3d
from diffreg_plugin.hosts.lepard import make_lepard_batch
from diffreg_plugin.hosts.zoo import weights_path
from diffreg_plugin.hypotheses import flow_fitness_score, rigid_fitness_score
from diffreg_plugin.pipelines import registration as register_app

# The tiniest benchmark: seconds per task.
NO_MATCHES = ("IR", "hits", "FMR", "matches")  # FPFH + RANSAC reports no correspondences
TINY = dict(
    points=96, superpoints=12, train_pairs=6, test_pairs=2, iterations=3, batch_size=2,
    warmup=1, d_model=24, host_layers=2, head_layers=2, knn=6, steps=2, warm_steps=2,
    ransac_iterations=40, cpd_max_points=24, cpd_iterations=3,
)  # fmt: skip


def _numbers(result):
    """(set, row, metric) -> value of every summary number, timings left out."""
    out = {}
    for name, block in result["sets"].items():
        for row, values in block["rows"].items():
            for key, value in values["mean"].items():
                if key != "ms_per_pair":
                    out[(name, row, key)] = value
    return out


@pytest.mark.parametrize("task", ["rigid3d", "nonrigid3d"])
def test_quick_run_has_every_row_finite_numbers_files_and_is_reproducible(task, tmp_path, capsys):
    rng_state = torch.random.get_rng_state()
    threads = torch.get_num_threads()
    result = r3d.run(task, quick=True, seeds=(0,), out=tmp_path, progress=False, **TINY)
    assert torch.equal(torch.random.get_rng_state(), rng_state)  # global RNG untouched
    assert torch.get_num_threads() == threads  # restored
    table = capsys.readouterr().out
    assert set(result["sets"]) == {name for name, _ in r3d.TASKS[task]}
    labels = r3d.row_labels(task, r3d.make_config(True, **TINY))
    for name, block in result["sets"].items():
        assert name in table
        assert set(block["rows"]) == set(r3d.ROWS)
        for row, values in block["rows"].items():
            assert labels[row] in table
            for key, value in values["mean"].items():
                if row == "baseline" and task == "rigid3d" and key in NO_MATCHES:
                    assert value is None  # FPFH+RANSAC returns no correspondences
                    continue
                assert value is not None and math.isfinite(value), (name, row, key, value)
    assert result["thresholds"]["unit"].startswith("object diameter = 1")
    training = result["training"][0]
    assert training["host_alone"]["seconds"] > 0 and training["joint"]["seconds"] > 0
    assert len(training["joint"]["diffusion_losses"]) == TINY["iterations"]
    stem = f"registration3d_{task}_quick"
    saved = json.loads((tmp_path / f"{stem}.json").read_text())
    assert saved["config"]["iterations"] == TINY["iterations"] and saved["seeds"] == [0]
    assert (tmp_path / f"{stem}.png").stat().st_size > 0
    again = r3d.run(task, quick=True, seeds=(0,), progress=False, verbose=False, **TINY)
    assert _numbers(again) == _numbers(result)
    for order in result["ordering"].values():
        for key in ("steps", "hits_steps"):
            pairs = [(s["from"], s["to"]) for s in order[key]]
            assert pairs == list(zip(r3d.ORDERING, r3d.ORDERING[1:]))
            assert all(s["lo"] <= s["delta"] <= s["hi"] for s in order[key])
    assert "paired bootstrap" in table and "order on GT hits" in table


def test_ordering_on_gt_hits_sees_a_gain_below_the_rr_floor():
    def pairs(hits):
        return [[{"rmse": 1.0, "hits": h} for h in hits]]  # never registered

    few, more = [2] * 20, [5] * 20
    table = {
        r: {"per_pair": pairs(few if r in ("host", "backbone") else more)} for r in r3d.ORDERING
    }
    steps = r3d.ordering({"task": "rigid3d", "sets": {"s": {"pairs": 20, "rows": table}}})["s"]
    assert all(s["delta"] == 0 for s in steps["steps"])  # RR cannot tell
    gain = steps["hits_steps"][1]
    assert (gain["from"], gain["to"]) == ("backbone", "steps1")
    assert gain["resolved"] and gain["delta"] == 3.0
    assert all(s["delta"] == 0 for s in steps["hits_steps"][2:])
    del table["best8"]["per_pair"][0][0]["hits"]  # a row without hits: no hits ordering
    assert (
        "hits_steps"
        not in r3d.ordering({"task": "rigid3d", "sets": {"s": {"pairs": 20, "rows": table}}})["s"]
    )


def test_ordering_resolves_a_clear_gain_and_a_clear_loss():
    def rows(values):
        return {r: {"per_pair": [[{"rmse": v} for v in values[r]]]} for r in values}

    good, bad = [0.0] * 30, [1.0] * 30  # registered on every pair / on none
    table = rows({"host": bad, "backbone": good, "steps1": good, "stepsk": bad, "best4": bad})
    result = {"task": "rigid3d", "sets": {"s": {"pairs": 30, "rows": table}}}
    steps = r3d.ordering(result)["s"]["steps"]
    assert [s["to"] for s in steps] == ["backbone", "steps1", "stepsk", "best4"]
    assert steps[0]["resolved"] and steps[0]["delta"] == 1.0
    assert not steps[1]["resolved"] and not steps[1]["falls"] and steps[1]["holds"]
    assert steps[2]["falls"] and not steps[2]["holds"]


def test_cli_passes_budget_options(monkeypatch):
    seen = {}
    monkeypatch.setattr(r3d, "run", lambda task, **kw: seen.update(kw, task=task))
    args = cli.build_parser().parse_args(
        ["bench", "rigid3d", "--iterations", "7", "--test-pairs", "12", "--seeds", "3", "4"]
    )
    assert r3d.main(args) == 0
    assert seen["iterations"] == 7 and seen["test_pairs"] == 12 and seen["seeds"] == [3, 4]
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["bench", "rigid3d", "--test-pairs", "0"])
    with pytest.raises(SystemExit):  # a switched-off experiment, removed
        cli.build_parser().parse_args(["bench", "rigid3d", "--head-wrong-matches", "0.5"])
    args = cli.build_parser().parse_args(["bench", "rigid3d", "--fitness-candidates", "1"])
    assert r3d.main(args) == 0 and seen["fitness_candidates"] == 1
    assert "fitness_matchability" not in seen
    args = cli.build_parser().parse_args(["bench", "rigid3d", "--fitness-unweighted"])
    assert r3d.main(args) == 0 and seen["fitness_matchability"] is False
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["bench", "rigid3d", "--fitness-candidates", "0"])
    with pytest.raises(ValueError, match="fitness_radius"):
        r3d.make_config(fitness_radius=0.0)
    args = cli.build_parser().parse_args(["bench", "nonrigid3d", "--flow-fitness-radius", "0"])
    assert r3d.main(args) == 0 and seen["flow_fitness_radius"] == 0.0
    with pytest.raises(ValueError, match="flow_fitness_radius"):
        r3d.make_config(flow_fitness_radius=-0.1)
    args = cli.build_parser().parse_args(["bench", "nonrigid3d", "--nonrigid-combine", "best"])
    assert r3d.main(args) == 0 and seen["nonrigid_combine"] == "best"
    with pytest.raises(ValueError, match="nonrigid_combine"):
        r3d.make_config(nonrigid_combine="mean")


def test_chain_scorer_reads_the_views():
    cfg = r3d.make_config()
    rigid, nonrigid = r3d.chain_scorer("rigid3d", cfg), r3d.chain_scorer("nonrigid3d", cfg)
    assert rigid["scorer"].func is rigid_fitness_score
    assert rigid["scorer"].keywords["matchability"] is True
    assert rigid["scorer"].keywords["seed"] == 0
    assert r3d.chain_scorer("rigid3d", cfg, 7)["scorer"].keywords["seed"] == 7
    plain = r3d.chain_scorer("rigid3d", cfg.replace(fitness_matchability=False))
    assert plain["scorer"].keywords["matchability"] is False
    assert nonrigid["scorer"].func is flow_fitness_score
    assert nonrigid["scorer"].keywords == {"radius": cfg.flow_fitness_radius}
    assert nonrigid["combine"] == "rows" and "combine" not in rigid
    one = r3d.chain_scorer("nonrigid3d", cfg.replace(nonrigid_combine="best"))
    assert one["combine"] == "best"
    assert r3d.row_labels("nonrigid3d", cfg)["best4"] == "Diff-Reg(rows of 4, 4 steps)"
    assert r3d.row_labels("rigid3d", cfg)["best4"] == "Diff-Reg(best of 4, 4 steps)"
    assert r3d.chain_scorer("nonrigid3d", cfg.replace(flow_fitness_radius=0.0)) == {}
    assert r3d.chain_scorer("rigid3d", cfg.replace(fitness_candidates=1)) == {}


@pytest.mark.parametrize("matchability", [True, False])
def test_best_of_k_returns_the_pose_its_scorer_judged(matchability):
    """The best-of-K scorer hands back the pose it judged, and the bench and ``register`` take
    it as it is (:func:`judged_pose`): its fitness on the views is the chain's score, its
    inliers are the read-out's correspondences within tau; another seed judges another pose."""
    g = torch.Generator().manual_seed(2)
    cloud = torch.rand(300, 3, generator=g)
    R, t = _rotation(25.0).float(), torch.tensor([0.2, -0.1, 0.1])
    views = (cloud, cloud @ R.T + t)
    pos0 = cloud[::10]
    pos1 = pos0 @ R.T + t + 0.03 * torch.randn(30, 3, generator=g)  # noisy true partners
    partner = torch.cat([torch.arange(8), 8 + torch.randperm(22, generator=g)])
    matrix = torch.zeros(1, 30, 30)
    # distinct values: the read-out orders its matches by value, not by row
    matrix[0, torch.arange(30), partner] = 0.2 + 0.8 * torch.rand(30, generator=g)
    ok = torch.ones(1, 30, dtype=torch.bool)
    data = {"src_mask": ok, "tgt_mask": ok, "s_pcd": pos0[None], "t_pcd": pos1[None],
            "src_pcd_list": [views[0]], "tgt_pcd_list": [views[1]],
            "conf_matrix_pred": matrix}  # fmt: skip
    cond = MatchingCondition(torch.zeros(1, 30, 4), torch.zeros(1, 30, 4), pos0=pos0[None],
                             pos1=pos1[None], views=Views((views[0],), (views[1],)))  # fmt: skip
    cfg = r3d.make_config(fitness_matchability=matchability)
    src_c, tgt_c, index = r3d.read_matches(matrix, data, cfg.threshold)
    check = r3d.pose_check(cfg, data)
    assert (check["weights"] is not None) == matchability
    assert r3d.pose_check(cfg, data, head_estimate=False)["weights"] is None  # a host's confidences
    poses = []
    for seed in (0, 5):
        score, extras = r3d.chain_scorer("rigid3d", cfg, seed)["scorer"](matrix, cond)
        sample = SampleOutput(matrix, torch.zeros(1, dtype=torch.int64), extras=extras)
        R_j, t_j, inlier = r3d.judged_pose(sample, src_c, tgt_c, index, tau=cfg.ransac_tau)
        assert torch.equal(R_j, extras["R"][0]) and torch.equal(t_j, extras["t"][0])
        fitness = geometry.pose_fitness(*views, R_j[None], t_j[None], cfg.fitness_radius,
                                        check["weights"])[0]  # fmt: skip
        assert fitness == score[0] and 0.1 < fitness < 1
        close = (src_c.double() @ R_j.T + t_j - tgt_c.double()).norm(dim=-1) < cfg.ransac_tau
        assert torch.equal(inlier, close) and int(inlier.sum()) >= 3
        other = r3d.judged_pose(sample, src_c, tgt_c, index, tau=cfg.ransac_tau,
                                same_matches=False)  # fmt: skip
        assert torch.equal(other[2], close)  # a read-out of other matches: inliers of the pose
        poses.append(R_j)
    assert not torch.equal(poses[0], poses[1])  # the draws differ: the test can fail
    one_chain = SampleOutput(matrix, torch.zeros(1, dtype=torch.int64))
    assert r3d.judged_pose(one_chain, src_c, tgt_c, index, tau=cfg.ransac_tau) is None
    assert r3d.judged_pose(None, src_c, tgt_c, index, tau=cfg.ransac_tau) is None


def test_config_and_task_errors():
    with pytest.raises(ValueError, match="task"):
        r3d.run("rigid2d", progress=False)
    with pytest.raises(ValueError, match="did you mean 'iterations'"):
        r3d.make_config(iteration=3)
    with pytest.raises(ValueError, match="superpoints"):
        r3d.make_config(points=8, superpoints=16)
    with pytest.raises(ValueError, match="seeds"):
        r3d.run("rigid3d", seeds=(0, 0), progress=False)


def _rotation(angle_deg: float, axis=(0.3, -0.5, 0.8)) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    th = math.radians(angle_deg)
    return torch.eye(3, dtype=torch.float64) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def test_ransac_procrustes_recovers_pose_among_outliers():
    g = torch.Generator().manual_seed(0)
    src = torch.rand(60, 3, generator=g, dtype=torch.float64)
    R, t = _rotation(40.0), torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64)
    tgt = src @ R.T + t
    tgt[30:] = torch.rand(30, 3, generator=g, dtype=torch.float64)  # half outliers
    R_est, t_est, inliers = geometry.ransac_procrustes(
        src, tgt, iterations=300, tau=0.02, generator=g
    )
    torch.testing.assert_close(R_est, R, atol=1e-6, rtol=0)
    torch.testing.assert_close(t_est, t, atol=1e-6, rtol=0)
    assert bool(inliers[:30].all()) and int(inliers[30:].sum()) <= 2
    for k in (0, 2):
        R0, t0, none = geometry.ransac_procrustes(src[:k], tgt[:k])
        assert torch.equal(R0, torch.eye(3, dtype=torch.float64)) and not none.any()
        assert bool(torch.isfinite(t0).all())
    # identical points: every triplet is degenerate, no pose
    same = torch.zeros(5, 3, dtype=torch.float64)
    R1, _, none = geometry.ransac_procrustes(same, same + 1)
    assert torch.equal(R1, torch.eye(3, dtype=torch.float64)) and not none.any()


def _drifted_matches(seed: int = 0):
    """Clouds under a true pose, and matches of which a few follow it and more a drifted pose."""
    g = torch.Generator().manual_seed(seed)
    cloud = torch.rand(400, 3, generator=g, dtype=torch.float64)
    R, t = _rotation(30.0), torch.tensor([0.1, 0.2, -0.1], dtype=torch.float64)
    R_drift, t_drift = _rotation(36.0, axis=(0.8, 0.1, 0.3)), t + 0.15
    src = torch.rand(40, 3, generator=g, dtype=torch.float64)
    tgt = torch.cat([src[:8] @ R.T + t, src[8:24] @ R_drift.T + t_drift,
                     torch.rand(16, 3, generator=g, dtype=torch.float64)])  # fmt: skip
    return (cloud, cloud @ R.T + t), src, tgt, R, t


def test_ransac_procrustes_lets_the_clouds_pick_among_the_most_supported_poses():
    clouds, src, tgt, R, t = _drifted_matches()
    kw = dict(iterations=400, tau=0.02)
    # by inlier count alone the drifted pose (16 matches) beats the true one (8)
    R0, _, inl0 = geometry.ransac_procrustes(
        src, tgt, generator=torch.Generator().manual_seed(1), **kw
    )
    assert (R0 - R).abs().max() > 0.05 and int(inl0[8:24].sum()) == 16
    R1, t1, inl1 = geometry.ransac_procrustes(
        src, tgt, generator=torch.Generator().manual_seed(1), clouds=clouds, **kw
    )
    torch.testing.assert_close(R1, R, atol=1e-6, rtol=0)
    torch.testing.assert_close(t1, t, atol=1e-6, rtol=0)
    assert bool(inl1[:8].all()) and int(inl1[8:].sum()) <= 2
    # a shortlist of one is the count's winner again; without clouds the shortlist is unused
    R2, _, _ = geometry.ransac_procrustes(
        src, tgt, generator=torch.Generator().manual_seed(1), clouds=clouds, candidates=1, **kw
    )
    R3, _, _ = geometry.ransac_procrustes(
        src, tgt, generator=torch.Generator().manual_seed(1), candidates=7, **kw
    )
    assert torch.equal(R2, R0) and torch.equal(R3, R0)
    with pytest.raises(ValueError, match="clouds"):
        geometry.ransac_procrustes(src, tgt, clouds=clouds[0])
    with pytest.raises(ValueError, match=r"clouds\[1\]"):
        geometry.ransac_procrustes(src, tgt, clouds=(clouds[0], clouds[1][:, :2]))
    for name, bad in (("fitness_radius", 0.0), ("candidates", 0), ("tau", -1.0), ("refine", -1)):
        with pytest.raises(ValueError, match=name):
            geometry.ransac_procrustes(src, tgt, clouds=clouds, **{name: bad})
    with pytest.raises(ValueError, match="tgt"):
        geometry.ransac_procrustes(src, tgt[:5])


def test_ransac_procrustes_returns_the_checked_hypothesis_as_drawn():
    """Near-miss matches within tau of the true pose agree on a drifted pose; checked on the
    views and returned as drawn, the hypothesis of three true matches is the true pose exactly
    (no refit on its inliers pulls it towards the drifted consensus)."""
    g = torch.Generator().manual_seed(2)
    cloud = torch.rand(400, 3, generator=g, dtype=torch.float64)
    R, t = _rotation(30.0), torch.tensor([0.1, 0.2, -0.1], dtype=torch.float64)
    R_drift, t_drift = _rotation(32.0), t + 0.01  # within tau = 0.06 of the true pose
    src = torch.rand(40, 3, generator=g, dtype=torch.float64)
    tgt = torch.cat([src[:8] @ R.T + t, src[8:24] @ R_drift.T + t_drift,
                     torch.rand(16, 3, generator=g, dtype=torch.float64)])  # fmt: skip
    clouds = (cloud, cloud @ R.T + t)
    kw = dict(iterations=1000, tau=0.06, clouds=clouds, fitness_radius=0.005)
    raw = geometry.ransac_procrustes(src, tgt, generator=torch.Generator().manual_seed(3), **kw)
    torch.testing.assert_close(raw[0], R, atol=1e-6, rtol=0)
    torch.testing.assert_close(raw[1], t, atol=1e-6, rtol=0)
    full = geometry.ransac_procrustes(
        src, tgt, generator=torch.Generator().manual_seed(3), coarse_points=0, **kw
    )
    assert torch.equal(full[0], raw[0])  # the first pass keeps the winner of the full check
    for name, bad in (("coarse_points", -1), ("finalists", 0)):
        with pytest.raises(ValueError, match=name):
            geometry.ransac_procrustes(src, tgt, **{**kw, name: bad})


def _strip(x0: float, x1: float, step: float = 0.05) -> torch.Tensor:
    """A flat grid of points, x in [x0, x1), y in [0, 1), z = 0."""
    xs, ys = torch.arange(x0, x1 - 1e-9, step), torch.arange(0.0, 1.0 - 1e-9, step)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return torch.cat([grid, torch.zeros(len(grid), 1)], 1).double()


def test_weighted_check_rejects_a_pose_that_joins_regions_predicted_not_to_overlap():
    """Two crops of one plane overlap by 20 % (x in [1.6, 2)); a consensus of wrong matches
    shifts the source by 1, which lays 70 % of it on the target, in the wrong regions. The plain
    check takes the shift; weighted by where the matches say the views overlap, the true pose
    (the identity) wins."""
    src, tgt = _strip(0.0, 2.0), _strip(1.6, 3.6)
    g = torch.Generator().manual_seed(0)
    flat = torch.tensor([1.0, 1, 0], dtype=torch.float64)
    true = torch.rand(6, 3, generator=g, dtype=torch.float64) * flat * 0.4 + torch.tensor(
        [1.6, 0, 0], dtype=torch.float64
    )  # 6 exact matches in the overlap
    shifted = torch.rand(20, 3, generator=g, dtype=torch.float64) * flat
    x = torch.cat([true, shifted])
    y = torch.cat([true, shifted + torch.tensor([1.0, 0, 0], dtype=torch.float64)])
    weights = ((src[:, 0] >= 1.6).double(), (tgt[:, 0] < 2.0).double())
    kw = dict(iterations=500, tau=0.05, clouds=(src, tgt), fitness_radius=0.01)
    plain = geometry.ransac_procrustes(x, y, generator=torch.Generator().manual_seed(1), **kw)
    torch.testing.assert_close(plain[1], torch.tensor([1.0, 0, 0], dtype=torch.float64))
    weighted = geometry.ransac_procrustes(
        x, y, generator=torch.Generator().manual_seed(1), weights=weights, **kw
    )
    torch.testing.assert_close(weighted[0], torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(weighted[1], torch.zeros(3, dtype=torch.float64))
    poses = torch.stack([weighted[0], plain[0]]), torch.stack([weighted[1], plain[1]])
    share = geometry.pose_fitness(src, tgt, *poses, 0.01)
    torch.testing.assert_close(share, torch.tensor([0.2, 0.7], dtype=torch.float64))
    scored = geometry.pose_fitness(src, tgt, *poses, 0.01, weights)
    torch.testing.assert_close(scored, torch.tensor([0.2, -0.3], dtype=torch.float64))
    with pytest.raises(ValueError, match="weights"):
        geometry.ransac_procrustes(x, y, weights=weights)  # no clouds
    with pytest.raises(ValueError, match=r"weights\[1\]"):
        geometry.pose_fitness(src, tgt, *poses, 0.01, (weights[0], weights[1][:5]))


def test_view_matchability_reads_row_and_column_mass_onto_the_nearest_view_points():
    matrix = torch.tensor([[0.8, 0.0], [0.0, 0.4], [0.0, 0.0]])
    pos0 = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    pos1 = torch.tensor([[0.0, 0, 0], [5.0, 0, 0]])
    view0 = torch.tensor([[0.1, 0, 0], [0.9, 0, 0], [2.2, 0, 0], [1.2, 0, 0]])
    view1 = torch.tensor([[4.0, 0, 0], [0.3, 0, 0]])
    w0, w1 = geometry.view_matchability(matrix, pos0, pos1, (view0, view1))
    torch.testing.assert_close(w0, torch.tensor([1.0, 0.5, 0.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(w1, torch.tensor([0.5, 1.0], dtype=torch.float64))
    mask0 = torch.tensor([True, False, True])  # row 1 invalid: its view points go to rows 0, 2
    w0, _ = geometry.view_matchability(matrix, pos0, pos1, (view0, view1), mask0=mask0)
    torch.testing.assert_close(w0, torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64))
    empty, _ = geometry.view_matchability(matrix * 0, pos0, pos1, (view0, view1))
    assert torch.equal(empty, torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="pos1"):
        geometry.view_matchability(matrix, pos0, pos1[:1], (view0, view1))
    with pytest.raises(ValueError, match=r"clouds\[1\]"):
        geometry.view_matchability(matrix, pos0, pos1, (view0, view1[:, :2]))


def test_pose_fitness():
    clouds, _, _, R, t = _drifted_matches()
    poses = (
        torch.stack([R, torch.eye(3, dtype=torch.float64)]),
        torch.stack([t, torch.zeros(3, dtype=torch.float64)]),
    )
    share = geometry.pose_fitness(*clouds, *poses, radius=1e-6)
    assert share[0] == 1.0 and share[1] < 0.05 and share.dtype == torch.float64
    # chunked over poses: many poses give the same shares as one at a time
    many = geometry.pose_fitness(
        clouds[0], clouds[1], poses[0].repeat(20, 1, 1), poses[1].repeat(20, 1), 0.05
    )
    assert torch.equal(many, geometry.pose_fitness(*clouds, *poses, radius=0.05).repeat(20))
    empty = torch.zeros(0, 3, dtype=torch.float64)
    assert torch.equal(
        geometry.pose_fitness(empty, clouds[1], *poses, radius=0.1),
        torch.zeros(2, dtype=torch.float64),
    )
    assert geometry.pose_fitness(*clouds, poses[0][:0], poses[1][:0], radius=0.1).shape == (0,)
    with pytest.raises(ValueError, match="radius"):
        geometry.pose_fitness(*clouds, *poses, radius=float("nan"))
    with pytest.raises(ValueError, match="t"):
        geometry.pose_fitness(*clouds, poses[0], poses[1][:1], radius=0.1)


def test_interpolate_flow():
    g = torch.Generator().manual_seed(1)
    anchors = torch.rand(10, 3, generator=g, dtype=torch.float64)
    shift = torch.tensor([0.1, 0.0, -0.2], dtype=torch.float64)
    query = torch.rand(7, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(geometry.interpolate_flow(anchors, anchors + shift, query),
                               shift.expand(7, 3))  # fmt: skip
    # a query on an anchor takes that anchor's flow
    moved = anchors + torch.rand(10, 3, generator=g, dtype=torch.float64)
    flow = geometry.interpolate_flow(anchors, moved, anchors[:3])
    torch.testing.assert_close(flow, (moved - anchors)[:3], atol=1e-8, rtol=0)
    assert torch.equal(geometry.interpolate_flow(anchors[:0], anchors[:0], query), torch.zeros(7, 3,
                       dtype=torch.float64))  # fmt: skip


def test_collate_equals_one_batch_of_all_pairs():
    cfg = r3d.make_config(True, **TINY)
    pairs = data3d.make_rigid_pairs(["procedural/00", "procedural/01"], 3, points=64, seed=4)
    items = [r3d.lepard_batch(p, cfg) for p in pairs]
    items[1] = make_lepard_batch(  # a pair with fewer superpoints than the others
        [torch.from_numpy(pairs[1].src[:9])], [torch.from_numpy(pairs[1].tgt)],
        torch.from_numpy(pairs[1].transform)[None], num_superpoints=cfg.superpoints,
        match_radius=cfg.match_radius,
    )  # fmt: skip
    joined = r3d.collate(items)
    srcs = [torch.from_numpy(p.src) for p in pairs]
    srcs[1] = srcs[1][:9]
    direct = make_lepard_batch(
        srcs, [torch.from_numpy(p.tgt) for p in pairs],
        torch.stack([torch.from_numpy(p.transform) for p in pairs]),
        num_superpoints=cfg.superpoints, match_radius=cfg.match_radius,
    )  # fmt: skip
    assert set(joined) == set(direct)
    for key, value in direct.items():
        if isinstance(value, list):
            assert all(torch.equal(a, b) for a, b in zip(joined[key], value)), key
        else:
            assert torch.equal(joined[key], value), key


# ----- the demo and `diffreg register` (shipped weights) ---------------------------------------
needs_weights = pytest.mark.skipif(
    not all(weights_path(t).is_file() for t in r3d.TASKS),
    reason="shipped weights missing (python -m diffreg_plugin.bench.runners.train_demo_weights)",
)


@needs_weights
def test_demo_runs_with_shipped_weights(tmp_path, capsys):
    assert cli.main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for label in ("host alone", "Diff-Reg(backbone)", "Diff-Reg(steps=1)", "3DMatch-like",
                  "4DLoMatch-like", "sampling trajectory"):  # fmt: skip
        assert label in out
    report = json.loads((tmp_path / "demo_3d.json").read_text())
    assert set(report["tasks"]) == {"rigid3d", "nonrigid3d"}
    rigid = report["tasks"]["rigid3d"]
    assert any("SO(3)" in name for name in rigid["sets"])  # the shipped weights' test sets
    mean = rigid["trajectory_mean"]
    assert [s["step"] for s in mean] == [s["step"] for s in rigid["trajectory"]]
    assert all(0 <= s["gt_share"] <= 1 and 0 <= s["inlier_ratio"] <= 1 for s in mean)
    assert "mean over the" in out
    for name in ("demo_correspondences.png", "demo_trajectory_rigid3d.png",
                 "demo_trajectory_nonrigid3d.png"):  # fmt: skip
        assert (tmp_path / name).stat().st_size > 0


def _example_pair(kind: str = "rigid"):
    if kind == "rigid":
        return data3d.make_rigid_pairs(
            ["procedural/13"], 1, "3dmatch", points=1024, seed=3, max_rotation_deg=30.0
        )[0]
    return data3d.make_nonrigid_pairs(["procedural/13"], 1, "4dmatch", points=1024, seed=3)[0]


def _write(path, points):
    if path.suffix == ".npy":
        np.save(path, np.asarray(points))
    else:
        np.savetxt(path, np.asarray(points))
    return str(path)


@needs_weights
def test_register_two_files_writes_npz_and_txt(tmp_path, capsys):
    pair = _example_pair()
    src, tgt = _write(tmp_path / "s.xyz", pair.src * 3.0), _write(tmp_path / "t.npy", pair.tgt * 3)
    code = cli.main(["register", src, tgt, "--out", str(tmp_path / "r.npz")])
    out = capsys.readouterr().out
    assert code in (0, 1) and "correspondences" in out
    saved = np.load(tmp_path / "r.npz")
    assert saved["transform"].shape == (4, 4) and np.isfinite(saved["transform"]).all()
    R = saved["transform"][:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert saved["src_corr"].shape == saved["tgt_corr"].shape and saved["src_corr"].shape[1] == 3
    # the same pose as the library call on the clouds in their own unit (x3 scales t only)
    ref = register_app.register_clouds(pair.src, pair.tgt)["transform"]
    np.testing.assert_allclose(saved["transform"][:3, :3], ref[:3, :3], atol=1e-4)
    np.testing.assert_allclose(saved["transform"][:3, 3], 3 * ref[:3, 3], atol=1e-3)
    assert cli.main(["register", src, tgt, "--out", str(tmp_path / "r.txt")]) in (0, 1)
    text = (tmp_path / "r.txt").read_text().splitlines()
    assert sum(line.startswith("# T ") for line in text) == 4
    rows = [line for line in text if not line.startswith("#")]
    assert all(len(line.split()) == 8 for line in rows)
    # non-rigid: a flow for every source point
    nr = _example_pair("nonrigid")
    src, tgt = _write(tmp_path / "a.xyz", nr.src), _write(tmp_path / "b.xyz", nr.tgt)
    code = cli.main(["register", src, tgt, "--nonrigid", "--out", str(tmp_path / "f.txt")])
    assert code in (0, 1)
    flow = np.loadtxt(tmp_path / "f.txt")
    assert flow.shape == (len(nr.src), 3) and np.isfinite(flow).all()


@needs_weights
def test_register_bad_inputs_give_clear_errors_or_documented_results(tmp_path, capsys):
    pair = _example_pair()
    good = _write(tmp_path / "good.xyz", pair.tgt)
    cases = {
        "few": (np.random.default_rng(0).random((10, 3)), "10 distinct point"),
        "same": (np.ones((50, 3)), "all 50 points are identical"),
    }
    for name, (points, message) in cases.items():
        bad = _write(tmp_path / f"{name}.xyz", points)
        assert cli.main(["register", bad, good]) == 2, name
        assert message in capsys.readouterr().err, name
    nan = pair.src.copy()
    nan[5, 1] = np.nan
    assert cli.main(["register", _write(tmp_path / "nan.npy", nan), good]) == 2
    assert "NaN" in capsys.readouterr().err
    assert cli.main(["register", str(tmp_path / "missing.xyz"), good]) == 2
    assert "no such file" in capsys.readouterr().err
    # duplicated points: a result, finite
    dup = _write(tmp_path / "dup.xyz", np.concatenate([pair.src, pair.src]))
    assert cli.main(["register", dup, good, "--out", str(tmp_path / "dup.npz")]) in (0, 1)
    assert np.isfinite(np.load(tmp_path / "dup.npz")["transform"]).all()
    # very different sizes: a warning, a finite result
    big = _write(tmp_path / "big.xyz", pair.src * 50.0)
    assert cli.main(["register", big, good, "--out", str(tmp_path / "big.npz")]) in (0, 1)
    assert "sizes differ" in capsys.readouterr().err
    assert np.isfinite(np.load(tmp_path / "big.npz")["transform"]).all()
    # no overlap at all: a documented result (valid flag), never NaN
    far = data3d.make_rigid_pairs(["procedural/22"], 1, "3dmatch", points=600, seed=1)[0].src
    lone = _write(tmp_path / "lone.xyz", far[far[:, 0] > np.median(far[:, 0])])
    code = cli.main(["register", lone, good, "--out", str(tmp_path / "lone.npz")])
    saved = np.load(tmp_path / "lone.npz")
    assert code == (0 if bool(saved["valid"]) else 1)
    assert np.isfinite(saved["transform"]).all() and np.isfinite(saved["score"]).all()
    # the library call names the argument
    with pytest.raises(ValueError, match="src: expected points of shape"):
        register_app.register_clouds(np.zeros((5, 2)), pair.tgt)
    with pytest.raises(ValueError, match="out: expected a .npz or .txt"):
        write_registration({"message": "", "valid": False}, tmp_path / "x.csv")


def test_cli_bench_dispatch_and_options(monkeypatch, tmp_path, capsys):
    parser = cli.build_parser()
    args = parser.parse_args(["bench", "rigid3d"])
    assert (args.task, args.quick, args.seeds, args.save_models) == ("rigid3d", False, None, None)
    args = parser.parse_args(["bench", "nonrigid3d", "--quick", "--seeds", "3", "4"])
    assert args.seeds == [3, 4] and args.quick
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "rigid2d"])
    seen = {}

    def fake_run(task, **kwargs):
        seen.update(task=task, **kwargs)
        return {}

    monkeypatch.setattr(r3d, "run", fake_run)
    assert cli.main(["bench", "nonrigid3d", "--quick", "--out", str(tmp_path)]) == 0
    assert seen["task"] == "nonrigid3d" and seen["quick"] and seen["seeds"] is None
    from diffreg_plugin.bench.data import permutation

    fake = {"losses": [1.0, 0.5], "train_seconds": 0.1, "train_steps": 2,
            "rows": {"chance": {"accuracy": 0.1, "ms_per_item": 0.0}}}  # fmt: skip
    monkeypatch.setattr(permutation, "run", lambda quick, seed: dict(fake, seed_seen=seed))
    assert cli.main(["bench", "permutation", "--seeds", "5", "--out", str(tmp_path)]) == 0
    assert "Permutation recovery" in capsys.readouterr().out
    assert json.loads((tmp_path / "bench_permutation.json").read_text())["seed_seen"] == 5
    args = parser.parse_args(["register", "a.xyz", "b.ply", "--nonrigid", "--steps", "3"])
    assert args.nonrigid and args.steps == 3 and args.checkpoint is None and not args.warm


def test_jsonable_gives_strict_json_for_every_runner():
    import json

    import numpy as np

    from diffreg_plugin.bench.reporting import jsonable

    value = {1: (np.float32(0.5), float("nan"), float("inf"), -float("inf"), np.int64(3))}
    text = json.dumps(jsonable(value), allow_nan=False)  # raises on NaN / inf left in
    assert json.loads(text) == {"1": [0.5, None, "inf", "-inf", 3]}
