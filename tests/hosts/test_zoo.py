"""The shipped weights by name (hosts/zoo.py): every name loads, with the modules it promises."""

from __future__ import annotations

import pytest
import torch

from diffreg_plugin import create_denoiser
from diffreg_plugin.checkpoint import save_modules
from diffreg_plugin.hosts import zoo


@pytest.mark.parametrize("name", sorted(zoo.PRETRAINED))
def test_every_shipped_model_loads_with_its_modules(name):
    modules, metadata = zoo.load_pretrained(name)
    assert set(zoo.PRETRAINED[name]) <= set(modules)
    assert isinstance(metadata, dict)
    head = zoo.load_head(name)
    assert type(head) is type(modules["head"])
    for a, b in zip(head.state_dict().values(), modules["head"].state_dict().values()):
        assert torch.equal(a, b)  # the same file, read again


def test_load_host_names_the_models_without_one():
    assert type(zoo.load_host("image2d")).__name__ == "ELoFTRHost"
    assert type(zoo.load_host("rigid3d")).__name__ == "LepardHost"
    with pytest.raises(ValueError, match="'lightglue_disk' ships no host"):
        zoo.load_host("lightglue_disk")


def test_unknown_name_and_missing_modules_are_refused(tmp_path):
    with pytest.raises(ValueError, match="name: expected one of"):
        zoo.weights_path("rigid")
    head = create_denoiser("generic", feat_dim=8, d_model=16, n_layers=1)
    path = save_modules({"head": head}, tmp_path / "head_only.pt")
    with pytest.raises(ValueError, match="needs modules 'host' and 'head'"):
        zoo.load_pretrained("image2d", path)
    assert type(zoo.load_head("lightglue_disk", path)) is type(head)
