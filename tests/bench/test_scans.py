"""Tests of the 3D bench's test-set specs, ``register --fallback fpfh`` and ``bench scans``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffreg_plugin import cli, metrics
from diffreg_plugin.bench.data import pairs3d as data3d
from diffreg_plugin.bench.runners import registration3d as r3d
from diffreg_plugin.hosts.zoo import weights_path
from diffreg_plugin.pipelines import registration as register_app

needs_rigid_weights = pytest.mark.skipif(
    not weights_path("rigid3d").is_file(), reason="shipped rigid3d.pt missing"
)
needs_bunny = pytest.mark.skipif(
    "pybullet/bunny" not in data3d.available_meshes(), reason="pybullet (bench3d) not installed"
)


def _t(a):
    return torch.from_numpy(np.asarray(a, dtype=np.float64))


def test_set_specs_name_each_set_by_overlap_and_rotation():
    cfg = r3d.make_config(
        test_sets=["partial@180", "3dmatch@60", "3dlomatch"], test_rotation_deg=30
    )
    assert r3d.set_specs("rigid3d", cfg) == [
        ("Partial-like SO(3)", "partial", 180.0),
        ("3DMatch-like <=60deg", "3dmatch", 60.0),
        ("3DLoMatch-like", "3dlomatch", 30.0),
    ]
    default = r3d.set_specs("rigid3d", r3d.make_config())
    assert [name for name, _, _ in default] == ["3DMatch-like", "3DLoMatch-like"]
    cases = {
        "unknown preset 'kitti'": ("kitti",),
        "degrees in \\[0, 180\\]": ("partial@200",),
        "degrees in \\[0, 180\\], got 'partial@x'": ("partial@x",),
        "rigid presets only": ("4dmatch@30",),
        "the same set": ("partial", "partial"),
        "tuple of str": "partial",
    }
    for message, sets in cases.items():
        with pytest.raises(ValueError, match=message):
            r3d.set_specs("rigid3d", r3d.Registration3DConfig(test_sets=sets))
    with pytest.raises(ValueError, match="not a nonrigid3d set"):
        r3d.set_specs("nonrigid3d", r3d.make_config(test_sets=["partial"]))


def test_test_sets_use_their_own_rotation_and_overlap():
    cfg = r3d.make_config(quick=True, test_pairs=4, test_sets=("partial@180", "partial@10"))
    sets = r3d.make_test_sets("rigid3d", cfg)
    assert list(sets) == ["Partial-like SO(3)", "Partial-like <=10deg"]
    small = [float(metrics.rotation_error_deg(_t(p.R), _t(np.eye(3)))) for p in sets[list(sets)[1]]]
    assert max(small) <= 10.0 + 1e-3
    low, high = data3d.OVERLAP_PRESETS["partial"]
    assert all(low - 0.05 <= p.overlap <= high + 0.05 for ps in sets.values() for p in ps)


@needs_bunny
def test_hold_out_scans_keeps_the_real_scan_out_of_training_only():
    train, test = r3d._meshes(0)
    held_train, held_test = r3d._meshes(0, hold_out_scans=True)
    assert "pybullet/bunny" in train and "pybullet/bunny" not in held_train
    assert held_test == test and set(held_train) == set(train) - data3d.REAL_SCANS


def test_cli_passes_the_3d_bench_set_options(monkeypatch):
    seen = {}
    monkeypatch.setattr(r3d, "run", lambda task, **kw: seen.update(kw, task=task))
    args = cli.build_parser().parse_args(
        ["bench", "rigid3d", "--test-sets", "partial@180", "3dmatch", "--train-rotation", "180",
         "--host-frame", "pca", "--hold-out-scans", "--host-features", "fpfh", "--icp"]
    )  # fmt: skip
    assert r3d.main(args) == 0
    assert seen["test_sets"] == ["partial@180", "3dmatch"] and seen["train_rotation_deg"] == 180
    assert seen["host_frame"] == "pca" and seen["hold_out_scans"] is True
    assert seen["host_features"] == "fpfh" and seen["icp"] is True
    assert r3d.make_config(test_sets=seen["test_sets"]).test_sets == ("partial@180", "3dmatch")


def test_cli_host_choices_are_the_hosts_own():
    # the CLI lists them without importing the host module; they must not drift apart
    from diffreg_plugin.hosts.lepard import INPUT_FEATURES, POSITION_FRAMES

    bench = next(a for a in cli.build_parser()._subparsers._group_actions[0].choices.values()
                 if any("--host-features" in o.option_strings for o in a._actions))  # fmt: skip
    choices = {o.dest: o.choices for o in bench._actions}
    assert set(choices["host_features"]) == set(INPUT_FEATURES)
    assert set(choices["host_frame"]) == set(POSITION_FRAMES)


def test_pose_overlap_counts_source_points_landing_on_the_target():
    pts = np.random.default_rng(0).random((200, 3))
    eye, zero = np.eye(3), np.zeros(3)
    assert register_app.pose_overlap(pts, pts, eye, zero, 1e-6) == 1.0
    assert register_app.pose_overlap(pts, pts, eye, zero + 5.0, 0.1) == 0.0
    half = register_app.pose_overlap(pts, pts[pts[:, 0] < 0.5], eye, zero, 1e-6)
    assert half == pytest.approx((pts[:, 0] < 0.5).mean())
    assert register_app.pose_overlap(np.zeros((0, 3)), pts, eye, zero, 0.1) == 0.0


@needs_rigid_weights
def test_register_fallback_keeps_the_pose_with_the_larger_overlap(tmp_path, capsys):
    pytest.importorskip("open3d")
    pair = data3d.make_rigid_pairs(["procedural/13"], 1, "partial", 1024, 180.0, seed=4)[0]
    alone = register_app.register_clouds(pair.src, pair.tgt)
    both = register_app.register_clouds(pair.src, pair.tgt, fallback="fpfh")
    assert alone["method"] == "learned" and set(alone["overlap"]) == {"learned"}
    assert set(both["overlap"]) == {"learned", "fpfh"} and both["valid"]
    kept = max(both["overlap"], key=lambda k: (both["overlap"][k], k == "learned"))
    assert both["method"] == kept and both["seconds"] > 0
    R = both["transform"][:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    # the kept pose's overlap, recomputed from the returned transform (clouds' own unit)
    T = both["transform"]
    again = register_app.pose_overlap(pair.src, pair.tgt, T[:3, :3], T[:3, 3], 0.03)
    assert abs(again - both["overlap"][kept]) < 0.15
    with pytest.raises(ValueError, match="fallback: expected None or 'fpfh'"):
        register_app.register_clouds(pair.src, pair.tgt, fallback="icp")
    with pytest.raises(ValueError, match="not available with nonrigid"):
        register_app.register_clouds(pair.src, pair.tgt, nonrigid=True, fallback="fpfh")
    src, tgt = tmp_path / "s.npy", tmp_path / "t.npy"
    np.save(src, pair.src)
    np.save(tgt, pair.tgt)
    out = tmp_path / "r.npz"
    code = cli.main(["register", str(src), str(tgt), "--fallback", "fpfh", "--out", str(out)])
    assert code == 0 and "kept" in capsys.readouterr().out
    saved = np.load(out)
    assert str(saved["method"]) in ("learned", "fpfh") and 0 <= float(saved["overlap_fpfh"]) <= 1


@needs_rigid_weights
@needs_bunny
def test_scans_bench_registers_every_row_and_compares_with_fpfh(tmp_path, capsys):
    pytest.importorskip("open3d")
    from diffreg_plugin.bench.runners import scans

    result = scans.run(1, out=tmp_path, progress=False, verbose=False)
    assert set(result["sets"]) == set(scans.SETS)
    for block in result["sets"].values():
        assert block["pairs"] == 1 and set(block["rows"]) == set(scans.ROWS)
        for key, row in block["rows"].items():
            assert row["success"] in (0.0, 1.0) and row["seconds_mean"] > 0
            assert (row["vs_fpfh"] is None) == (key == "fpfh")
        fallback = block["rows"]["fallback"]
        delta = fallback["success"] - block["rows"]["fpfh"]["success"]
        assert fallback["vs_fpfh"]["delta"] == pytest.approx(delta)
    assert (tmp_path / "scans.json").is_file()
    assert "register --fallback fpfh" in scans.format_table(result)
    with pytest.raises(ValueError, match="pairs: expected an int >= 1"):
        scans.run(0)
    assert cli.main(["bench", "scans", "--seeds", "0", "1"]) == 2
    assert "one seed" in capsys.readouterr().err


def test_versus_baseline_gives_each_learned_row_minus_the_baseline():
    limit = r3d.thresholds("rigid3d")["rr"]
    hit, miss = {"rmse": limit / 2}, {"rmse": limit * 2}
    rows = {
        "baseline": {"per_pair": [[hit] * 10]},  # one run
        "steps1": {"per_pair": [[miss] * 10, [miss] * 10]},  # two seeds
        "stepsk": {"per_pair": [[hit] * 10, [hit] * 5 + [miss] * 5]},
    }
    result = {"task": "rigid3d", "sets": {"A": {"rows": rows, "pairs": 10}}}
    out = r3d.versus_baseline(result)["A"]
    assert set(out) == {"steps1", "stepsk"}
    assert out["steps1"] == {"delta": -1.0, "lo": -1.0, "hi": -1.0}
    assert out["stepsk"]["delta"] == pytest.approx(-0.25) and out["stepsk"]["hi"] <= 0.0


@needs_rigid_weights
def test_register_reads_a_checkpoint_once_per_file_version(tmp_path):
    import shutil

    pair = data3d.make_rigid_pairs(["procedural/13"], 1, "3dmatch", 512, 30.0, seed=2)[0]
    path = tmp_path / "w.pt"
    shutil.copy(weights_path("rigid3d"), path)
    first = register_app.register_clouds(pair.src, pair.tgt, checkpoint_path=path)
    key = next(k for k in register_app._LOADED if k[1] == str(path.resolve()))
    loaded = register_app._LOADED[key]
    again = register_app.register_clouds(pair.src, pair.tgt, checkpoint_path=path)
    np.testing.assert_array_equal(first["transform"], again["transform"])
    assert register_app._LOADED[key] is loaded
    path.unlink()  # a missing file is an error again, not a stale cache hit
    with pytest.raises(ValueError, match="no such checkpoint file"):
        register_app.register_clouds(pair.src, pair.tgt, checkpoint_path=path)
