"""Tests of diffreg_plugin.checkpoint: round trips, strict loads, clear errors, local files only."""

from __future__ import annotations

import json

import pytest
import torch

from diffreg_plugin import checkpoint, create_denoiser, unwrap, wrap
from diffreg_plugin.api import MatchingCondition
from diffreg_plugin.hosts.lepard import LepardHost, LepardHostLoss, make_lepard_batch


def _head(name: str = "rigid3d", seed: int = 0, **overrides):
    options = dict(feat_dim=12, d_model=12, n_heads=2, n_layers=2, voxel_size=0.1)
    options.update(overrides)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return create_denoiser(name, **options)


def _cond(seed: int = 0) -> MatchingCondition:
    g = torch.Generator().manual_seed(seed)
    return MatchingCondition(
        torch.randn(1, 9, 12, generator=g), torch.randn(1, 7, 12, generator=g),
        pos0=torch.rand(1, 9, 3, generator=g), pos1=torch.rand(1, 7, 3, generator=g),
    )  # fmt: skip


def _sample(head, cond):
    return head.sample(cond, num_steps=2, generator=torch.Generator().manual_seed(1)).matrix


@pytest.mark.parametrize("name", ["rigid3d", "deformable3d", "generic"])
def test_head_round_trip_gives_identical_outputs(tmp_path, name):
    options = dict(feat_dim=12, d_model=12, n_heads=2, n_layers=2)
    if name != "generic":
        options["voxel_size"] = 0.1
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(3)
        head = create_denoiser(name, **options).eval()
    path = checkpoint.save_head(head, tmp_path / "head.pt", metadata={"note": "x"})
    loaded = checkpoint.load_head(path)
    assert type(loaded) is type(head) and loaded.config == head.config
    assert not loaded.training
    cond = _cond()
    assert torch.equal(_sample(head, cond), _sample(loaded, cond))
    for key, value in head.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key])
    _, metadata = checkpoint.load_modules(path)
    assert metadata == {"note": "x"}


def test_half_storage_is_smaller_and_close(tmp_path):
    head = _head(feat_dim=48, d_model=48).eval()  # big enough for the tensors to dominate
    full = checkpoint.save_head(head, tmp_path / "full.pt")
    half = checkpoint.save_head(head, tmp_path / "half.pt", dtype=torch.float16)
    assert half.stat().st_size < 0.7 * full.stat().st_size
    loaded = checkpoint.load_head(half)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    for key, value in head.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, atol=1e-2, rtol=1e-3)


def test_host_and_head_round_trip(tmp_path):
    torch.manual_seed(0)
    host = LepardHost(d_model=12, n_heads=2, n_layers=2, knn=4, voxel_size=0.1)
    head = _head()
    g = torch.Generator().manual_seed(0)
    src, tgt = torch.rand(40, 3, generator=g), torch.rand(40, 3, generator=g)
    data = make_lepard_batch([src], [tgt], num_superpoints=9)
    wrap(host, "lepard", head, loss_module=LepardHostLoss(), num_steps=2)
    with pytest.raises(ValueError, match="wrapped"):
        checkpoint.save_host_and_head(host, head, tmp_path / "bad.pt")
    host.eval()
    with torch.no_grad():
        before = host(dict(data))["conf_matrix_pred"]
    unwrap(host)
    path = checkpoint.save_host_and_head(host, head, tmp_path / "pair.pt", metadata={"a": 1})
    host2, head2, metadata = checkpoint.load_host_and_head(path)
    assert metadata == {"a": 1} and host2.config == host.config
    wrap(host2, "lepard", head2, loss_module=LepardHostLoss(), num_steps=2)
    with torch.no_grad():
        after = host2(dict(data))["conf_matrix_pred"]
    assert torch.equal(before, after)


def _rewrite(path, change):
    payload = torch.load(path, weights_only=True)
    change(payload)
    torch.save(payload, path)


def test_unknown_name_config_mismatch_and_state_mismatch_raise(tmp_path):
    path = checkpoint.save_head(_head(), tmp_path / "h.pt")

    def rename(p):
        p["modules"]["head"]["name"] = "rigid3dd"

    _rewrite(path, rename)
    with pytest.raises(ValueError, match=r"unknown denoiser 'rigid3dd'.*Did you mean 'rigid3d'"):
        checkpoint.load_head(path)

    path = checkpoint.save_head(_head(), tmp_path / "c.pt")

    def add_key(p):
        config = json.loads(p["modules"]["head"]["config"])
        config["d_modell"] = 3
        p["modules"]["head"]["config"] = json.dumps(config)

    _rewrite(path, add_key)
    with pytest.raises(ValueError, match=r"Rigid3DConfig does not fit.*'d_modell'"):
        checkpoint.load_head(path)

    path = checkpoint.save_head(_head(), tmp_path / "s.pt")

    def drop_param(p):
        p["modules"]["head"]["state_dict"].pop(next(iter(p["modules"]["head"]["state_dict"])))

    _rewrite(path, drop_param)
    with pytest.raises(ValueError, match="parameters do not match"):
        checkpoint.load_head(path)

    path = checkpoint.save_head(_head(), tmp_path / "v.pt")
    _rewrite(path, lambda p: p.update(version=99))
    with pytest.raises(ValueError, match="version 99"):
        checkpoint.load_head(path)


RETIRED_OFF = {"timestep_embedding": False, "self_condition": 0.0, "wrong_match_share": 0.0,
               "wrong_match_ratio": 0.9}  # fmt: skip
RETIRED_ON = {"timestep_embedding": True, "self_condition": 0.5, "wrong_match_share": 0.3,
              "wrong_match_ratio": 0.5}  # fmt: skip


def _with_config(values):
    def change(p):
        config = json.loads(p["modules"]["head"]["config"])
        config.update(values)
        p["modules"]["head"]["config"] = json.dumps(config)

    return change


def test_retired_options_load_when_off_and_refuse_otherwise(tmp_path):
    """Checkpoints saved with the removed training experiments (the shipped weights hold them
    off) still load; one that ran an experiment names the option it relied on."""
    head, cond = _head(), _cond()
    path = checkpoint.save_head(head, tmp_path / "off.pt")
    _rewrite(path, _with_config(RETIRED_OFF))
    loaded = checkpoint.load_head(path)
    assert torch.equal(_sample(loaded, cond), _sample(head, cond))
    assert not set(RETIRED_OFF) & set(loaded.config.to_dict())
    for key, value in RETIRED_ON.items():
        path = checkpoint.save_head(head, tmp_path / f"{key}.pt")
        _rewrite(path, _with_config({key: value}))
        with pytest.raises(ValueError, match=f"option '{key}' was removed.*got {value!r}"):
            checkpoint.load_head(path)
    with pytest.raises(ValueError, match="option 'self_condition' was removed.*drop it"):
        create_denoiser("generic", feat_dim=8, self_condition=0.0)


def test_only_local_files_are_read(tmp_path):
    with pytest.raises(ValueError, match="local file"):
        checkpoint.load_head("https://example.com/head.pt")
    with pytest.raises(ValueError, match="no such checkpoint"):
        checkpoint.load_head(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(ValueError, match="not a diffreg_plugin checkpoint"):
        checkpoint.load_head(other)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable"):
        checkpoint.load_head(junk)
    with pytest.raises(TypeError, match="local file path"):
        checkpoint.load_head(3)


def test_unregistered_classes_are_refused(tmp_path):
    with pytest.raises(ValueError, match="not a known host"):
        checkpoint.save_modules({"m": torch.nn.Linear(2, 2)}, tmp_path / "x.pt")
    with pytest.raises(TypeError, match="MatchingMatrixDenoiser"):
        checkpoint.save_head(torch.nn.Linear(2, 2), tmp_path / "y.pt")
