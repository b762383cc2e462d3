"""Output files never destroy data, paths are checked before any work, CLI messages are clean."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin import cli
from diffreg_plugin._io import atomic_path, check_output_dir, check_output_path, write_json
from diffreg_plugin.apps import match as match_app
from diffreg_plugin.apps import register as register_app
from diffreg_plugin.checkpoint import save_head

ROOT = Path(__file__).resolve().parents[2]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


# ----- atomic writes --------------------------------------------------------------------------
def test_atomic_path_replaces_only_on_success(tmp_path):
    target = tmp_path / "r.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert target.read_text() == "old" and leftovers(tmp_path) == []
    write_json(target, {"a": 1})
    assert target.read_text().strip().startswith("{") and leftovers(tmp_path) == []


def _fail_midway(*args, **kwargs):
    path = next(Path(a) for a in args if isinstance(a, (str, Path)))  # torch.save: 2nd argument
    path.write_bytes(b"partial")
    raise OSError(28, "No space left on device")


@pytest.mark.parametrize(
    "writer, patch",
    [
        (lambda p: register_app.write_registration(
            {"message": "m", "valid": True, "src_corr": np.zeros((1, 3)),
             "tgt_corr": np.zeros((1, 3)), "score": np.zeros(1), "flow": np.zeros((2, 3))},
            p / "out.npz"), ("numpy", "savez")),
        (lambda p: match_app.write_matches(
            {"kpts0": np.zeros((1, 2)), "kpts1": np.zeros((1, 2)), "score": np.ones(1),
             "hw0": (4, 4), "hw1": (4, 4)}, p / "out.txt"), ("numpy", "savetxt")),
        (lambda p: save_head(drp.create_denoiser("generic", d_model=8, n_heads=2, n_layers=1,
                                                 feat_dim=4), p / "out.pt"), ("torch", "save")),
    ],
    ids=["register-npz", "match-txt", "save_head"],
)  # fmt: skip
def test_a_failed_write_keeps_the_previous_file(tmp_path, monkeypatch, writer, patch):
    module, attr = patch
    previous = {"out.npz": b"old npz", "out.txt": b"old txt", "out.pt": b"old pt"}
    for name, content in previous.items():
        (tmp_path / name).write_bytes(content)
    monkeypatch.setattr(sys.modules[module], attr, _fail_midway)
    with pytest.raises(OSError, match="No space"):
        writer(tmp_path)
    for name, content in previous.items():
        assert (tmp_path / name).read_bytes() == content
    assert leftovers(tmp_path) == []


# ----- output paths checked before work -------------------------------------------------------
def test_check_output_path(tmp_path):
    upper = check_output_path(tmp_path / "R.NPZ", "--out", (".npz", ".txt"))
    assert upper.name == "R.NPZ"  # case-insensitive, and the name keeps its case
    with pytest.raises(ValueError, match="--out: expected a .npz or .txt file"):
        check_output_path(tmp_path / "r.csv", "--out", (".npz", ".txt"))
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(ValueError, match="is a directory"):
        check_output_path(tmp_path / "d.npz", "--out", (".npz",))
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="cannot create the folder"):
        check_output_path(tmp_path / "file" / "sub" / "r.npz", "--out", (".npz",))
    src = tmp_path / "a.txt"
    src.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="is also an input"):
        check_output_path(tmp_path / "." / "a.txt", "--out", (".txt",), protect=(None, src))
    with pytest.raises(ValueError, match="is a file, expected a folder"):
        check_output_dir(tmp_path / "file", "--out")
    assert check_output_dir(tmp_path / "new" / "deeper", "--out") == tmp_path / "new" / "deeper"


@pytest.fixture
def clouds(tmp_path):
    g = np.random.default_rng(0)
    for name in ("a.txt", "b.txt"):
        np.savetxt(tmp_path / name, g.random((64, 3)))
    return tmp_path


@pytest.mark.parametrize("target", ["a.txt", "b.txt"])
def test_register_refuses_to_overwrite_an_input(clouds, capsys, target):
    before = (clouds / target).read_bytes()
    code = cli.main(["register", str(clouds / "a.txt"), str(clouds / "b.txt"),
                     "--out", str(clouds / target)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "is also an input" in err and len(err.strip().splitlines()) == 1
    assert (clouds / target).read_bytes() == before


def _png(path: Path) -> Path:
    from PIL import Image

    Image.fromarray((np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)).save(path)
    return path


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--out", "{a}"], "--out: .* is also an input"),
        (["--checkpoint", "{dir}/c.npz", "--matches", "{dir}/c.npz"], "--matches: .* is also an"),
        (["--out", "{dir}/m.png", "--matches", "{b}"], "--matches: expected a .txt or .npz"),
        (["--out", "{dir}/m.png", "--matches", "{dir}/m.png"], "--matches: expected a .txt"),
        (["--out", "{dir}/m.jpg"], "--out: expected a .png file"),
        (["--out", "{dir}/a.png/x.png"], "cannot create the folder"),
    ],
)
def test_match_checks_its_outputs_before_any_work(tmp_path, capsys, extra, message):
    a, b = _png(tmp_path / "a.png"), _png(tmp_path / "b.png")
    before = a.read_bytes()
    args = [x.format(a=a, b=b, dir=tmp_path) for x in extra]
    assert cli.main(["match", str(a), str(b), *args]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1

    assert re.search(message, err), err
    assert a.read_bytes() == before


@pytest.mark.parametrize(
    "argv, message",
    [
        (["bench", "permutation", "--quick", "--out", "{file}"], "--out: .* is a file"),
        (["bench-ops", "--quick", "--out", "{dir}/ops.txt"], "--out: expected a .json file"),
        (["demo", "--quick", "--out", "{file}/sub"], "--out: cannot create"),
    ],
)
def test_bench_outputs_checked_first(tmp_path, capsys, argv, message):
    (tmp_path / "f").write_text("x")
    args = [x.format(file=tmp_path / "f", dir=tmp_path) for x in argv]
    assert cli.main(args) == 2

    assert re.search(message, capsys.readouterr().err)


@pytest.mark.parametrize("command", ["register", "match", "demo"])
def test_seed_is_range_checked(command, capsys):
    extra = {"register": ["a", "b"], "match": ["a", "b"], "demo": []}[command]
    assert cli.main([command, *extra, "--seed", "-1"]) == 2
    assert "seed in [0, 2**63)" in capsys.readouterr().err
    assert cli.main(["bench", "permutation", "--seeds", str(2**63)]) == 2


def test_closed_stdout_ends_quietly():
    proc = subprocess.Popen(
        [sys.executable, "-c", "from diffreg_plugin import cli; raise SystemExit(cli.main(["
         "'plugins']))"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
    )  # fmt: skip
    proc.stdout.close()  # the reader goes away before anything is written
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert b"Traceback" not in err and b"BrokenPipe" not in err


def test_one_line_for_errors_raised_inside_a_command(tmp_path, capsys):
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    assert cli.main(["register", str(bad), str(bad)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert torch.get_num_threads() >= 1


def test_an_upper_case_suffix_is_kept(tmp_path):
    result = {
        "message": "m", "valid": True, "src_corr": np.zeros((1, 3)), "tgt_corr": np.zeros((1, 3)),
        "score": np.zeros(1), "flow": np.zeros((2, 3)),
    }  # fmt: skip
    path = register_app.write_registration(result, tmp_path / "R.NPZ")
    assert path.name == "R.NPZ" and sorted(p.name for p in tmp_path.iterdir()) == ["R.NPZ"]
    assert np.load(path)["flow"].shape == (2, 3)


def test_written_files_get_the_usual_permissions(tmp_path):
    import os
    import stat

    umask = os.umask(0)
    os.umask(umask)
    fresh = write_json(tmp_path / "new.json", {})
    assert stat.S_IMODE(fresh.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0o600
    kept = tmp_path / "kept.json"
    kept.write_text("{}")
    kept.chmod(0o640)
    write_json(kept, {"a": 1})
    assert stat.S_IMODE(kept.stat().st_mode) == 0o640
