"""The 2D image matching benchmark (``diffreg bench image2d``): helpers and the quick run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin import metrics
from diffreg_plugin.bench.reporting import summarize_seeds
from diffreg_plugin.bench.runners import matching2d as M

pytest.importorskip("skimage")
pytest.importorskip("kornia")


# ----- helpers ------------------------------------------------------------------------------------
def test_auc_rows_equals_the_metrics_auc():
    g = np.random.default_rng(0)
    errors = g.uniform(0, 14, size=(6, 9))
    errors[0, 2] = np.inf
    errors[1, :] = np.inf  # every pair failed
    errors[2, 3] = np.nan  # NaN is a failure too
    errors[3, :] = 0.0  # perfect
    for tau in (3.0, 5.0, 10.0):
        got = M.auc_rows(errors, tau)
        want = [metrics.homography_auc(torch.from_numpy(e), [tau])[0] for e in errors]
        np.testing.assert_allclose(got, want, atol=1e-12)
    assert M.auc_rows(errors, 5.0)[1] == 0.0 and M.auc_rows(errors, 5.0)[3] == 1.0
    assert M.auc_rows(np.zeros((2, 0)), 3.0).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="errors"):
        M.auc_rows(np.zeros(3), 3.0)


def test_paired_bootstrap_point_estimate_interval_and_seed():
    g = np.random.default_rng(1)
    b = g.uniform(0, 1, size=(2, 40))
    mean = M._statistic("precision")
    same = M.paired_bootstrap(b, b, mean, 500, seed=0)
    assert same == {"delta": 0.0, "lo": 0.0, "hi": 0.0, "p_le_0": 1.0}
    shifted = M.paired_bootstrap(b + 0.1, b, mean, 500, seed=0)
    assert shifted["delta"] == pytest.approx(0.1)  # a constant shift: every resample agrees
    assert shifted["lo"] == pytest.approx(0.1) and shifted["hi"] == pytest.approx(0.1)
    noisy = b + 0.05 + g.normal(0, 0.2, size=b.shape)
    ci = M.paired_bootstrap(noisy, b, mean, 1000, seed=3)
    assert ci["lo"] < ci["delta"] < ci["hi"]
    assert ci["delta"] == pytest.approx(float((noisy - b).mean()))
    assert M.paired_bootstrap(noisy, b, mean, 1000, seed=3) == ci  # fixed seed: reproducible
    assert M.paired_bootstrap(noisy, b, mean, 1000, seed=4) != ci
    # AUC statistic on corner errors: a row that halves every error is better
    err = g.uniform(0, 12, size=(1, 30))
    auc = M.paired_bootstrap(err / 2, err, M._statistic("AUC@5"), 500)
    assert auc["delta"] > 0 and auc["lo"] <= auc["delta"] <= auc["hi"]
    with pytest.raises(ValueError, match="same"):
        M.paired_bootstrap(b, b[:, :3], mean)


def test_config_checks_and_quick_overrides():
    cfg = M.make_config(quick=True)
    assert cfg.size == 64 and cfg.iterations == M.QUICK["iterations"]
    assert M.make_config().iterations > cfg.iterations
    with pytest.raises(ValueError, match="multiple of 32"):
        M.make_config(size=100)
    with pytest.raises(ValueError, match="remedy_prob"):
        M.make_config(remedy_prob=1.5)
    with pytest.raises(ValueError, match="threshold"):
        M.make_config(threshold=1.5)
    assert M.make_config(threshold=0.05).threshold == 0.05
    with pytest.raises(ValueError, match="did you mean"):
        M.make_config(iteration=3)


def _remedy_inputs(B: int = 2, h: int = 4, w: int = 4, C: int = 16):
    g = torch.Generator().manual_seed(0)
    L = h * w
    feats0, feats1 = torch.randn(B, L, C, generator=g), torch.randn(B, L, C, generator=g)
    mask = torch.ones(B, L, dtype=torch.bool)
    target = torch.zeros(B, L, L)
    target[:, torch.arange(L), torch.arange(L)] = 1.0
    prior = torch.softmax(torch.randn(B, L, L, generator=g), -1)
    extras = {"hw0_c": (h, w), "hw1_c": (h, w)}
    cond = drp.MatchingCondition(feats0, feats1, mask, mask, prior=prior, extras=extras)
    return cond, target


def test_remedy_head_loss_uses_the_host_matrix_and_copies_to_a_plain_head():
    cond, target = _remedy_inputs()
    options = dict(feat_dim=16, d_model=16, n_layers=2, n_heads=2, agg_size=1)
    torch.manual_seed(0)
    remedy = M.HostPredictionImage2D(prior_prob=1.0, prior_max_t=300, **options)
    plain = remedy.as_plain()
    assert type(plain) is type(drp.create_denoiser("image2d", **options))
    t = torch.tensor([100, 250])
    # prior_prob=1: the clean input is cond.prior (the noise drawn after the branch draw)
    g1 = torch.Generator().manual_seed(5)
    out = remedy.training_loss(cond, target, t=t, generator=g1)
    g2 = torch.Generator().manual_seed(5)
    torch.rand(2, generator=g2)  # the branch draw
    x_t = drp.q_sample(cond.prior, t, generator=g2, schedule=plain.schedule).x_t
    want = plain._loss_fn(plain(x_t, t, cond).matrix, target, cond.mask0, cond.mask1,
                          **plain._loss_kwargs())  # fmt: skip
    torch.testing.assert_close(out.loss, want)
    assert out.t.tolist() == [100, 250]
    # drawn timesteps of prior items stay within [0, prior_max_t]
    for k in range(5):
        drawn = remedy.training_loss(cond, target, generator=torch.Generator().manual_seed(k)).t
        assert int(drawn.max()) <= 300
    # without a prior (or prior_prob 0) it is the plain loss, bitwise
    bare = drp.MatchingCondition(cond.feats0, cond.feats1, cond.mask0, cond.mask1,
                                 extras=cond.extras)  # fmt: skip
    a = remedy.training_loss(bare, target, generator=torch.Generator().manual_seed(2)).loss
    b = plain.training_loss(bare, target, generator=torch.Generator().manual_seed(2)).loss
    assert torch.equal(a, b)
    out.loss.backward()
    assert all(p.grad is not None for p in remedy.parameters() if p.requires_grad)
    with pytest.raises(ValueError, match="prior_prob"):
        M.HostPredictionImage2D(prior_prob=2.0, **options)


def test_table_formatting_of_a_synthetic_result():
    cfg = M.make_config(quick=True)
    per_pair = [[{"corner_error": e, "precision": p, "matches": 5, "seconds": 0.01}
                 for e, p in ((1.0, 0.9), (math.inf, 0.2), (4.0, 0.5))]]  # fmt: skip
    stereo = {"precision": 0.5, "matches": 7, "rot_err": 1.0, "t_err": math.inf}
    rows = {}
    for r in M.ROWS:
        agg = M._aggregate(per_pair[0])
        rows[r] = {
            "label": M.row_labels(cfg)[r],
            "per_seed": [agg],
            **summarize_seeds([agg], M.HOMOGRAPHY_COLUMNS),
            "per_pair": per_pair,
            "stereo": [stereo],
            "stereo_summary": summarize_seeds([stereo], M.STEREO_COLUMNS),
        }
    result = {"quick": True, "seeds": [0], "config": cfg.to_dict(), "rows": rows,
              "thresholds": M.thresholds(cfg), "labels": M.row_labels(cfg),
              "data": {"test_pairs": 3, "stereo": "motorcycle"}, "wall_clock_s": 1.0}  # fmt: skip
    result["ci"] = M.confidence_intervals(rows, cfg)
    text = M.format_table(result)
    for r in M.ROWS:
        assert M.row_labels(cfg)[r] in text
    assert "uses GT" in text and "fail" in text  # the diagnostic's label; a failed pose
    assert "+0.000 [+0.000, +0.000]" in text  # identical rows: a zero difference
    assert rows["host"]["mean"]["AUC@3"] == pytest.approx(metrics.homography_auc([1, 4, 1e9])[0])
    assert set(result["ci"]) == set(M.ROWS) - {"host"}
    assert result["ci"]["backbone"]["against"] == "host"
    assert result["ci"]["sift"]["against"] == "backbone"


# ----- the quick run ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("image2d")
    state = torch.random.get_rng_state()
    threads = torch.get_num_threads()
    result = M.run(quick=True, out=out, progress=False, verbose=False)
    assert torch.equal(torch.random.get_rng_state(), state)  # no global RNG change leaks
    assert torch.get_num_threads() == threads
    return result, out


def test_quick_run_rows_metrics_and_intervals(quick):
    result, _ = quick
    rows = result["rows"]
    assert tuple(rows) == M.ROWS
    n = result["data"]["test_pairs"]
    assert n == M.QUICK["test_pairs"]
    for r in M.ROWS:
        mean = rows[r]["mean"]
        for c in ("AUC@3", "AUC@5", "AUC@10", "precision"):
            assert 0.0 <= mean[c] <= 1.0, (r, c, mean[c])
        assert mean["AUC@3"] <= mean["AUC@5"] <= mean["AUC@10"]
        assert math.isfinite(mean["matches"]) and mean["ms_per_pair"] > 0
        assert len(rows[r]["per_pair"]) == 1 and len(rows[r]["per_pair"][0]) == n
        st = rows[r]["stereo"][0]
        assert st["matches"] >= 0
        assert math.isnan(st["precision"]) or 0.0 <= st["precision"] <= 1.0
    # SIFT finds matches on the real stereo pair, and its pose error is a finite angle
    assert rows["sift"]["stereo"][0]["matches"] > 10
    assert 0 <= rows["sift"]["stereo"][0]["rot_err"] <= 180
    for r, ci in result["ci"].items():
        for m in M.CI_METRICS:
            c = ci[m]
            assert c["lo"] - 1e-9 <= c["delta"] <= c["hi"] + 1e-9, (r, m, c)
            assert -1.0 <= c["lo"] <= c["hi"] <= 1.0
        # the point estimate is the difference of the table's means (one seed)
        ref = ci["against"]
        assert ci["precision"]["delta"] == pytest.approx(
            rows[r]["mean"]["precision"] - rows[ref]["mean"]["precision"]
        )
    assert result["training"][0]["joint"]["loss_diffreg_last"] is not None
    assert result["training"][0]["host_alone"]["loss_diffreg_last"] is None


def test_quick_run_outputs(quick):
    result, out = quick
    data = json.loads((out / "matching2d_quick.json").read_text())
    assert data["task"] == "image2d" and list(data["rows"]) == list(M.ROWS)
    assert data["config"]["size"] == 64
    pytest.importorskip("matplotlib")
    assert (out / "matching2d_quick.png").stat().st_size > 1000


def test_quick_run_is_reproducible(quick):
    result, _ = quick
    again = M.run(quick=True, out=None, progress=False, verbose=False, figure=False)
    for r in M.ROWS:
        for a, b in zip(result["rows"][r]["per_pair"][0], again["rows"][r]["per_pair"][0]):
            assert {k: v for k, v in a.items() if k != "seconds"} == {
                k: v for k, v in b.items() if k != "seconds"
            }, r
        a, b = result["rows"][r]["stereo"][0], again["rows"][r]["stereo"][0]
        assert a.keys() == b.keys() and all(
            a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a
        ), r
    for variant in ("host_alone", "joint", "remedy"):
        assert (
            result["training"][0][variant]["loss_last"]
            == again["training"][0][variant]["loss_last"]
        )


def test_cli_dispatches_image2d():
    from diffreg_plugin.cli import _cmd_bench, build_parser

    args = build_parser().parse_args(["bench", "image2d", "--quick", "--seeds", "3"])
    assert args.task == "image2d" and args.quick and args.seeds == [3]
    assert args.handler is _cmd_bench
