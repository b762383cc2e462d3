"""Every numeric config field is validated; checkpoints whose config and weights disagree fail."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin.checkpoint import load_head, save_head

DENOISERS = drp.DENOISERS.names()


def scalar_fields(name: str) -> list[tuple[str, str]]:
    cls = drp.DENOISERS.get(name).config_class
    out = []
    for f in dataclasses.fields(cls):
        base = f.type.removeprefix("Optional[").removesuffix("]")
        if base in ("int", "float", "bool", "str"):
            out.append((f.name, base))
    return out


BAD = {
    "int": [True, 1.5, "3", None],
    "float": [math.nan, math.inf, "0.5", True],
    "bool": [1, "yes"],
    "str": [3],
}


@pytest.mark.parametrize("name", DENOISERS)
def test_every_scalar_field_rejects_the_wrong_type(name):
    cls = drp.DENOISERS.get(name).config_class
    checked = 0
    for field, kind in scalar_fields(name):
        optional = "Optional" in next(f.type for f in dataclasses.fields(cls) if f.name == field)
        for value in BAD[kind]:
            if value is None and optional:
                continue
            with pytest.raises((ValueError, TypeError), match=field):
                drp.create_denoiser(name, **{field: value})
            checked += 1
    assert checked >= 20  # every head has that many scalar fields


@pytest.mark.parametrize("name", DENOISERS)
@pytest.mark.parametrize(
    "field, value",
    [("d_model", 0), ("n_heads", 0), ("n_heads", -4), ("n_layers", -1), ("sinkhorn_iters", 0),
     ("num_timesteps", 0), ("input_scale", 0.0), ("rigid_eta", -1.0), ("focal_gamma", -0.5),
     ("warm_start_t", -1)],
)  # fmt: skip
def test_counts_widths_and_scales_out_of_range(name, field, value):
    with pytest.raises(ValueError, match=field):
        drp.create_denoiser(name, **{field: value})


def test_named_bounds_of_the_heads():
    cases = [("generic", "feat_dim", 0), ("rigid3d", "voxel_size", 0.0),
             ("image2d", "flow_scale", -1.0), ("image2d", "agg_size", 0),
             ("cross2d3d", "n_freqs", 0), ("cross2d3d", "position_scale", 0.0)]  # fmt: skip
    for name, field, value in cases:
        with pytest.raises(ValueError, match=f"{field}: expected a value"):
            drp.create_denoiser(name, **{field: value})
    with pytest.raises(ValueError, match="divisible"):
        drp.create_denoiser("generic", d_model=30, n_heads=4)


def test_focal_gamma_nan_no_longer_gives_a_silent_nan_loss():
    with pytest.raises(ValueError, match="focal_gamma: expected a finite float"):
        drp.create_denoiser("generic", focal_gamma=float("nan"))


# ----- checkpoints -------------------------------------------------------------------------------
def small_head():
    torch.manual_seed(0)
    return drp.create_denoiser("generic", d_model=8, n_heads=2, n_layers=1, feat_dim=4)


@pytest.mark.parametrize("dtype", [torch.int8, torch.bool, torch.int64, "float16"])
def test_save_refuses_non_floating_dtypes(tmp_path, dtype):
    with pytest.raises(ValueError, match="dtype: expected a floating dtype"):
        save_head(small_head(), tmp_path / "h.pt", dtype=dtype)
    assert not (tmp_path / "h.pt").exists()


def _edit(path, change):
    payload = torch.load(path, weights_only=True)
    change(payload)
    torch.save(payload, path)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda p: p["modules"]["head"]["state_dict"].__setitem__(
            "out0.weight", torch.full_like(p["modules"]["head"]["state_dict"]["out0.weight"],
                                           float("nan"))), "hold NaN or Inf"),
        (lambda p: p.__setitem__("modules", ["head"]), "'modules' must be a non-empty dict"),
        (lambda p: p.__setitem__("metadata", "{not json"), "'metadata' is not JSON"),
        (lambda p: p["modules"]["head"].__setitem__(
            "config", json.dumps({**json.loads(p["modules"]["head"]["config"]), "n_heads": 0})),
         "n_heads: expected a value >= 1"),
        (lambda p: p["modules"]["head"].__setitem__("state_dict", [1, 2]),
         "'state_dict' must be a dict"),
        (lambda p: p["modules"]["head"]["state_dict"].__setitem__("out0.weight", [0.0]),
         "'out0.weight' is not a tensor"),
    ],
    ids=["nan-weights", "modules-type", "metadata-json", "bad-config", "state-dict-type",
         "not-a-tensor"],
)  # fmt: skip
def test_load_refuses_malformed_checkpoints(tmp_path, change, message):
    path = save_head(small_head(), tmp_path / "h.pt")
    _edit(path, change)
    with pytest.raises(ValueError, match="not a valid checkpoint") as info:
        load_head(path)
    assert message in str(info.value)


# ----- numerics (class 5): finite outputs for every finite input -------------------------------
@pytest.mark.parametrize("name", ["softmax", "dual_softmax", "sinkhorn"])
@pytest.mark.parametrize("case", ["const+", "const-", "mixed", "random"])
def test_projections_are_finite_for_extreme_finite_inputs(name, case):
    big = torch.finfo(torch.float32).max * 0.9
    g = torch.Generator().manual_seed(0)
    x = {
        "const+": torch.full((2, 4, 5), big),
        "const-": torch.full((2, 4, 5), -big),
        "mixed": torch.where(torch.rand(2, 4, 5, generator=g) < 0.5, big, -big),
        "random": (torch.rand(2, 4, 5, generator=g) * 2 - 1) * big,
    }[case]
    out = drp.PROJECTIONS.get(name)(x)
    assert out.dtype == torch.float32 and bool(torch.isfinite(out).all())
    assert bool((out >= 0).all()) and bool((out <= 1 + 1e-5).all())
    if name == "softmax":
        torch.testing.assert_close(out.sum(-1), torch.ones(2, 4))


# ----- API types (class 7) ---------------------------------------------------------------------
def test_api_entry_points_name_a_wrong_argument_type():
    head = small_head()
    cond = head.example_condition(2)
    x_t, t = torch.zeros(cond.shape), torch.zeros(2, dtype=torch.long)
    with pytest.raises(TypeError, match="generator: expected a torch.Generator, got int"):
        head.sample(cond, 2, generator=5)
    with pytest.raises(TypeError, match="generator: expected a torch.Generator, got str"):
        head.training_loss(cond, torch.zeros(cond.shape), generator="seed")
    for call in (lambda c: head.sample(c, 2), lambda c: head(x_t, t, c),
                 lambda c: head.training_loss(c, torch.zeros(cond.shape))):  # fmt: skip
        with pytest.raises(TypeError, match="cond: expected a MatchingCondition, got tuple"):
            call((cond.feats0, cond.feats1))
    meta = torch.zeros(1, 3, 4, device="meta")
    with pytest.raises(ValueError, match="feats0: is on the meta device"):
        drp.MatchingCondition(meta, meta)


@pytest.mark.parametrize(
    "returned, message",
    [(lambda c: ((c.feats0, c.feats1), None), "condition must be a MatchingCondition"),
     (lambda c: (c, [[1.0]]), "target must be a \\(B, M, N\\) tensor or None"),
     (lambda c: [c], "must return \\(cond, target\\), a TapData or None")],
)  # fmt: skip
def test_a_custom_extract_of_the_wrong_type(returned, message):
    head = small_head()
    cond = head.example_condition(1)

    class Host(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.matcher = torch.nn.Identity()

        def forward(self, x):
            return self.matcher(x)

    host = Host()
    drp.wrap(host, "generic", head, tap="matcher", extract=lambda m, a, k, o: returned(cond))
    with pytest.raises(TypeError, match=message):
        host.train()(torch.zeros(1))
    drp.unwrap(host)
