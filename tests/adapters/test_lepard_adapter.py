"""The ``lepard`` adapter on a stand-in with Lepard's exact interfaces, and the reference host."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from diffreg_plugin.adapters.lepard import (
    LEPARD_MATCHING_PARAMS,
    LepardAdapter,
    coarse_matches_to_matrix,
)
from lepard_standin import (  # tests/support is on sys.path (pyproject: pythonpath)
    Matching,
    build_standin,
    clone_batch,
    make_standin_batch,
    standin_config,
)
from torch import Tensor, nn

from diffreg_plugin.adapter import HostCheckError
from diffreg_plugin.api import create_denoiser
from diffreg_plugin.hosts.lepard import (
    LepardHost,
    LepardHostConfig,
    LepardHostLoss,
    farthest_point_sampling,
    make_lepard_batch,
    mutual_nn_matches,
    random_transform,
)
from diffreg_plugin.hypotheses import rigid_fitness_score
from diffreg_plugin.registry import ADAPTERS
from diffreg_plugin.wrap import get_state, is_wrapped, pop_diffusion_loss, unwrap, wrap

try:  # the 3D head is written in parallel; the generic head serves until it is there
    import diffreg_plugin.heads.points3d  # noqa: F401

    HEAD_NAME = "rigid3d"
except ImportError:  # pragma: no cover - depends on the tree's state
    HEAD_NAME = "generic"

FEAT = 48  # the stand-in's feature width
SEED = 5
STEPS = 2


def make_head(feat_dim: int = FEAT, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    if HEAD_NAME == "rigid3d":
        return create_denoiser(
            "rigid3d", feat_dim=feat_dim, d_model=48, n_layers=2, n_heads=4, sinkhorn_iters=5,
            voxel_size=0.25,
        )  # fmt: skip
    return create_denoiser("generic", feat_dim=feat_dim, d_model=16, n_layers=2, n_heads=2)


def wrapped_pair(**wrap_kwargs):
    """(plain model, its loss, an identical wrapped model, the loss hooked for it)."""
    plain, plain_loss = build_standin(**wrap_kwargs.pop("config", {}))
    model, loss = copy.deepcopy(plain), copy.deepcopy(plain_loss)
    kwargs = dict(loss_module=loss, num_steps=STEPS, seed=SEED)
    kwargs.update(wrap_kwargs)
    wrap(model, "lepard", make_head(), **kwargs)
    return plain, plain_loss, model, loss


def run(model: nn.Module, loss_fn, data: dict, seed: int = 123):
    """Lepard's ``inference_one_batch``: model(inputs) then loss(data); a global draw after."""
    torch.manual_seed(seed)
    out = model(clone_batch(data))
    loss_info = loss_fn(out) if model.training and "coarse_matches" in data else None
    return out, loss_info, torch.rand(4)


def assert_same(a, b, path: str = "") -> None:
    """Bitwise equality of nested dicts / lists / tensors."""
    if isinstance(a, Tensor):
        assert isinstance(b, Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


# ----- wrapping ----------------------------------------------------------------------------------
def test_wrap_in_one_call_registers_adapter_and_head():
    model, loss = build_standin()
    keys = list(model.state_dict())
    head = make_head()
    assert wrap(model, "lepard", head, loss_module=loss) is model
    assert model.diffreg_head is head and is_wrapped(model)
    assert ADAPTERS.get("lepard") is LepardAdapter
    state = get_state(model)
    assert isinstance(state.adapter, LepardAdapter)
    assert state.adapter.taps == ("coarse_matching",)
    assert state.adapter.expected_params["coarse_matching"] == LEPARD_MATCHING_PARAMS
    assert list(model.state_dict())[: len(keys)] == keys


# ----- training ----------------------------------------------------------------------------------
def test_training_step_adds_weighted_loss_keeps_host_bitwise_and_trains_both():
    plain, plain_loss, model, loss = wrapped_pair(loss_weight=0.5)
    plain.train()
    model.train()
    data = make_standin_batch()
    out_ref, info_ref, rand_ref = run(plain, plain_loss, data)
    out, info, rand = run(model, loss, data)
    assert_same(out, out_ref)  # shadow training: every output of the host is untouched
    assert torch.equal(rand, rand_ref)  # and the global random stream too
    diff = info["loss_diffreg"]
    assert not diff.requires_grad and float(diff) > 0
    torch.testing.assert_close(info["loss"], info_ref["loss"] + 0.5 * diff)
    for key in ("focal_coarse", "recall_coarse", "precision_coarse"):
        assert torch.equal(info[key], info_ref[key])
    assert get_state(model).pending_loss is None
    info["loss"].backward()  # what Lepard's trainer back-propagates
    head_grads = [p.grad for p in model.diffreg_head.parameters()]
    assert all(g is not None for g in head_grads)
    assert any(bool(g.abs().sum() > 0) for g in head_grads)
    info_ref["loss"].backward()
    # the diffusion loss changed the backbone's gradient: it trains the host's features
    assert not torch.allclose(model.backbone.mlp[0].weight.grad, plain.backbone.mlp[0].weight.grad)


def test_diffusion_loss_reaches_backbone_and_transformer():
    _, _, model, _ = wrapped_pair(loss_module=None)
    model.train()
    model(clone_batch(make_standin_batch()))
    loss = pop_diffusion_loss(model)
    assert loss is not None
    params = [model.backbone.mlp[0].weight, model.coarse_transformer.layers[0].q_proj.weight]
    grads = torch.autograd.grad(loss, params)
    assert all(bool(g.abs().sum() > 0) for g in grads)


def test_without_coarse_matches_no_loss_and_no_crash():
    plain, plain_loss, model, loss = wrapped_pair()
    model.train()
    plain.train()
    data = make_standin_batch(gt=False)
    out, _, _ = run(model, loss, data)
    out_ref, _, _ = run(plain, plain_loss, data)
    assert_same(out, out_ref)
    assert get_state(model).pending_loss is None and pop_diffusion_loss(model) is None


def test_entangled_codes_config_trains_and_replaces():
    _, _, model, loss = wrapped_pair(config={"entangled": True})
    model.train()
    info = loss(model(clone_batch(make_standin_batch())))
    assert "loss_diffreg" in info
    model.eval()
    out = model(clone_batch(make_standin_batch()))
    assert torch.equal(out["conf_matrix_pred"], get_state(model).last_sample.matrix)


# ----- evaluation --------------------------------------------------------------------------------
def test_eval_replace_uses_refined_matrix_and_the_hosts_get_match():
    plain, _, model, _ = wrapped_pair()
    plain.eval()
    model.eval()
    calls = []

    def spy(conf_matrix, thr, mutual=True):
        calls.append((conf_matrix, thr))
        return Matching.get_match(conf_matrix, thr, mutual=mutual)

    model.coarse_matching.get_match = spy  # instance attribute: both callers go through it
    data = make_standin_batch()
    with torch.no_grad():  # Lepard's trainer evaluates under no_grad
        out, _, _ = run(model, None, data)
        out_ref, _, _ = run(plain, None, data)
    sample = get_state(model).last_sample.matrix
    assert len(calls) == 2  # the host's own call, then the adapter's on the refined matrix
    assert (
        torch.equal(calls[1][0], sample)
        and calls[1][1] == model.coarse_matching.confidence_threshold
    )
    assert torch.equal(out["conf_matrix_pred"], sample)
    assert not torch.equal(out["conf_matrix_pred"], out_ref["conf_matrix_pred"])
    expected, _, _ = Matching.get_match(sample, model.coarse_matching.confidence_threshold)
    assert torch.equal(out["coarse_match_pred"], expected)
    # the later stage (Procrustes) read the refined matrix
    m = clone_batch(data)
    R, t, *_ = model.soft_procrustes(
        sample, out["s_pcd"], out["t_pcd"], m["src_mask"], m["tgt_mask"]
    )
    assert torch.equal(out["R_s2t_pred"], R) and torch.equal(out["t_s2t_pred"], t)
    # the Matching inside the transformer's positioning layer is not hooked
    assert_same(out["position_layers"], out_ref["position_layers"])
    mask = m["src_mask"][:, :, None] & m["tgt_mask"][:, None, :]
    assert bool((sample[~mask] == 0).all())


def test_eval_shadow_keeps_output_and_stores_refined_matrix():
    plain, _, model, _ = wrapped_pair(eval_mode="shadow")
    plain.eval()
    model.eval()
    data = make_standin_batch()
    out, _, _ = run(model, None, data)
    out_ref, _, _ = run(plain, None, data)
    sample = get_state(model).last_sample.matrix
    refined = out.pop("conf_matrix_diffreg")
    matches = out.pop("coarse_match_diffreg")
    assert_same(out, out_ref)
    assert torch.equal(refined, sample)
    expected, _, _ = Matching.get_match(sample, model.coarse_matching.confidence_threshold)
    assert torch.equal(matches, expected)


def test_threshold_and_mutual_options_reach_get_match():
    model, loss = build_standin()
    adapter = LepardAdapter(threshold=0.01, mutual=False)
    wrap(model, adapter, make_head(), loss_module=loss, num_steps=STEPS)
    model.eval()
    out = model(clone_batch(make_standin_batch(gt=False)))
    sample = get_state(model).last_sample.matrix
    assert torch.equal(out["coarse_match_pred"], Matching.get_match(sample, 0.01, mutual=False)[0])


def test_configurable_tap_name():
    class Outer(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = build_standin()[0]

        def forward(self, data):
            return self.model(data)

    host = Outer()
    wrap(host, "lepard", make_head(), tap="model.coarse_matching", num_steps=STEPS)
    host.eval()
    out = host(clone_batch(make_standin_batch()))
    assert torch.equal(out["conf_matrix_pred"], get_state(host).last_sample.matrix)


# ----- unwrap and checkpoints --------------------------------------------------------------------
def test_unwrap_restores_outputs_and_keys_bitwise():
    plain, plain_loss, model, loss = wrapped_pair()
    data = make_standin_batch()
    model.train()
    loss(model(clone_batch(data)))
    model.eval()
    model(clone_batch(data))
    unwrap(model)
    assert not is_wrapped(model) and list(model.state_dict()) == list(plain.state_dict())
    for mode in ("train", "eval"):
        getattr(model, mode)()
        getattr(plain, mode)()
        out, info, rand = run(model, loss, data)
        out_ref, info_ref, rand_ref = run(plain, plain_loss, data)
        assert_same(out, out_ref)
        assert_same(info, info_ref)
        assert torch.equal(rand, rand_ref)


def test_pre_wrap_checkpoint_loads_strictly():
    plain, _ = build_standin(seed=0)
    checkpoint = {"state_dict": plain.state_dict()}  # Lepard's snapshot layout
    model, loss = build_standin(seed=1)
    wrap(model, "lepard", make_head(), loss_module=loss, eval_mode="shadow", num_steps=STEPS)
    result = model.load_state_dict(checkpoint["state_dict"])  # Lepard loads with strict=True
    assert not result.missing_keys and not result.unexpected_keys
    plain.eval()
    model.eval()
    data = make_standin_batch()
    out, _, _ = run(model, None, data)
    out_ref, _, _ = run(plain, None, data)
    for key in ("conf_matrix_diffreg", "coarse_match_diffreg"):
        out.pop(key)
    assert_same(out, out_ref)
    # a wrapped checkpoint round-trips into another wrapped host
    other, other_loss = build_standin(seed=2)
    wrap(other, "lepard", make_head(seed=3), loss_module=other_loss)
    other.load_state_dict(model.state_dict(), strict=True)
    assert torch.equal(next(other.diffreg_head.parameters()), next(model.diffreg_head.parameters()))


# ----- host checks -------------------------------------------------------------------------------
class _NoGetMatch(nn.Module):
    confidence_threshold = 0.2

    def forward(
        self, src_feats, tgt_feats, src_pe, tgt_pe, src_mask, tgt_mask, data, pe_type="rotary"
    ):
        return src_feats @ tgt_feats.transpose(1, 2), None


class _WrongSignature(_NoGetMatch):
    get_match = staticmethod(Matching.get_match)

    def forward(self, src_feats, tgt_feats, data):  # no codes, no masks
        return src_feats @ tgt_feats.transpose(1, 2), None


class _WrongOrder(_WrongSignature):
    def forward(self, tgt_feats, src_feats, src_pe, tgt_pe, src_mask, tgt_mask, data):
        return src_feats @ tgt_feats.transpose(1, 2), None


class _NoThreshold(nn.Module):
    get_match = staticmethod(Matching.get_match)

    def forward(
        self, src_feats, tgt_feats, src_pe, tgt_pe, src_mask, tgt_mask, data, pe_type="rotary"
    ):
        return src_feats @ tgt_feats.transpose(1, 2), None


@pytest.mark.parametrize(
    "replace, match",
    [
        (None, "no submodule 'coarse_matching'"),
        (_WrongSignature, "does not accept parameter"),
        (_WrongOrder, "another order"),
        (_NoGetMatch, "has no get_match"),
        (_NoThreshold, "confidence_threshold"),
    ],
)
def test_check_host_fails_clearly_and_mutates_nothing(replace, match):
    model, _ = build_standin()
    if replace is None:
        model.coarse_matcher = model.coarse_matching  # renamed
        del model.coarse_matching
    else:
        model.coarse_matching = replace()
    keys = list(model.state_dict())
    with pytest.raises(HostCheckError, match=match):
        wrap(model, "lepard", make_head())
    assert not is_wrapped(model) and "diffreg_head" not in model._modules
    assert list(model.state_dict()) == keys
    if replace is _NoThreshold:  # an explicit threshold is enough
        wrap(model, "lepard", make_head(), threshold=0.2)


def test_adapter_option_errors():
    with pytest.raises(TypeError, match="tap"):
        LepardAdapter(tap=3)
    with pytest.raises(TypeError, match="threshold"):
        LepardAdapter(threshold="0.2")
    with pytest.raises(TypeError, match="mutual"):
        LepardAdapter(mutual=1)
    with pytest.raises(ValueError, match="loss_key"):
        LepardAdapter(loss_key="loss")


def test_bad_ground_truth_and_missing_superpoints_name_the_key():
    with pytest.raises(ValueError, match=r"data\['coarse_matches'\]: expected 2 entries"):
        coarse_matches_to_matrix([torch.zeros(2, 0, dtype=torch.long)], 2, 3, 3)
    with pytest.raises(ValueError, match=r"data\['coarse_matches'\]\[1\]: indices out of range"):
        coarse_matches_to_matrix(
            [torch.zeros(2, 1, dtype=torch.long), torch.tensor([[0], [3]])], 2, 3, 3
        )
    with pytest.raises(ValueError, match=r"\[0\]: expected shape \(2, K\)"):
        coarse_matches_to_matrix([torch.zeros(3, 1, dtype=torch.long)], 1, 3, 3)
    with pytest.raises(ValueError, match="integer"):
        coarse_matches_to_matrix([torch.zeros(2, 1)], 1, 3, 3)
    gt = coarse_matches_to_matrix(
        [torch.tensor([[0, 2], [1, 0]]), torch.zeros(2, 0, dtype=torch.long)], 2, 3, 2
    )
    assert gt.dtype == torch.bool and gt.shape == (2, 3, 2)
    assert gt.nonzero().tolist() == [[0, 0, 1], [0, 2, 0]]

    _, _, model, _ = wrapped_pair()
    model.train()
    data = make_standin_batch()
    data["coarse_matches"][0] = data["coarse_matches"][0] + 100
    with pytest.raises(ValueError, match=r"data\['coarse_matches'\]\[0\]"):
        model(clone_batch(data))
    feats, pe = torch.randn(1, 4, FEAT), torch.rand(1, 4, FEAT, 2)
    mask = torch.ones(1, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"data\['s_pcd'\] is missing"):
        model.coarse_matching(feats, feats, pe, pe, mask, mask, {})


# ----- the reference host ------------------------------------------------------------------------
def _shape(g: torch.Generator, n: int) -> Tensor:
    """A small structured shape: an ellipsoid surface plus a box surface, diameter about 1."""
    half = n // 2
    u = torch.randn(half, 3, generator=g)
    radii = 0.15 + 0.25 * torch.rand(3, generator=g)
    ellipsoid = u / u.norm(dim=1, keepdim=True) * radii
    box = torch.rand(n - half, 3, generator=g) - 0.5
    face = torch.randint(0, 3, (n - half,), generator=g)
    box[torch.arange(n - half), face] = torch.sign(box[torch.arange(n - half), face]) * 0.5
    box = box * (0.2 + 0.3 * torch.rand(3, generator=g)) + torch.tensor([0.35, 0.0, 0.0])
    return torch.cat([ellipsoid, box])


def rigid_pairs(count: int, n: int = 192, seed: int = 0, max_angle: float = 30.0):
    """(sources, targets, transforms): targets are moved, shuffled, noisy copies."""
    g = torch.Generator().manual_seed(seed)
    srcs, tgts, Ts = [], [], []
    for _ in range(count):
        src = _shape(g, n)
        T = random_transform(max_angle, 0.2, generator=g)
        tgt = src @ T[:3, :3].T + T[:3, 3] + 0.003 * torch.randn(n, 3, generator=g)
        srcs.append(src)
        tgts.append(tgt[torch.randperm(n, generator=g)])
        Ts.append(T)
    return srcs, tgts, Ts


def small_host(seed: int = 0, **overrides) -> LepardHost:
    torch.manual_seed(seed)
    options = dict(d_model=48, n_heads=4, n_layers=2, knn=8, voxel_size=0.1)
    options.update(overrides)
    return LepardHost(**options)


def test_farthest_point_sampling_and_mutual_nn():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 20, 3, generator=g)
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[1, 5:] = False
    idx, valid = farthest_point_sampling(pts, 8, mask)
    assert idx.shape == (2, 8) and valid[0].all() and valid[1].tolist() == [True] * 5 + [False] * 3
    assert len(set(idx[0].tolist())) == 8 and set(idx[1, :5].tolist()) == set(range(5))
    # order-independent and invariant to rigid motions
    perm = torch.randperm(20, generator=g)
    T = random_transform(90.0, 1.0, generator=g)
    moved = pts[:1, perm] @ T[:3, :3].T + T[:3, 3]
    idx2, _ = farthest_point_sampling(moved, 8)
    assert perm[idx2[0]].tolist() == idx[0].tolist()
    empty_idx, empty_valid = farthest_point_sampling(pts[:, :0], 4)
    assert empty_idx.shape == (2, 4) and not empty_valid.any()
    # mutual nearest neighbours within the radius, against a brute force
    a, b = torch.rand(15, 3, generator=g), torch.rand(12, 3, generator=g)
    found = mutual_nn_matches(a, b, 0.2)
    d = torch.cdist(a, b)
    brute = [
        [i, int(d[i].argmin())]
        for i in range(15)
        if int(d[:, d[i].argmin()].argmin()) == i and float(d[i].min()) < 0.2
    ]
    assert found.T.tolist() == brute
    assert mutual_nn_matches(a[:0], b, 0.2).shape == (2, 0)


def test_make_lepard_batch_keys_masks_and_ground_truth():
    srcs, tgts, Ts = rigid_pairs(2, n=64)
    srcs[1], tgts[1] = srcs[1][:10], tgts[1][:40]  # item 1: fewer points than superpoints
    data = make_lepard_batch(srcs, tgts, torch.stack(Ts), num_superpoints=16, match_radius=0.05)
    assert data["s_pcd"].shape == (2, 16, 3) and data["t_pcd"].shape == (2, 16, 3)
    assert data["src_mask"].sum(1).tolist() == [16, 10] and data["tgt_mask"].sum(1).tolist() == [
        16,
        16,
    ]
    assert bool((data["s_pcd"][1, 10:] == 0).all())
    assert data["batched_rot"].shape == (2, 3, 3) and data["batched_trn"].shape == (2, 3, 1)
    for b, corr in enumerate(data["coarse_matches"]):
        assert corr.dtype == torch.int64 and corr.shape[0] == 2
        m, n = int(data["src_mask"][b].sum()), int(data["tgt_mask"][b].sum())
        R, t = data["batched_rot"][b], data["batched_trn"][b, :, 0]
        warped = data["s_pcd"][b, :m] @ R.T + t
        assert torch.equal(corr, mutual_nn_matches(warped, data["t_pcd"][b, :n], 0.05))
    assert data["coarse_matches"][0].shape[1] >= 12  # FPS picks near-identical superpoints
    # flows: moved before the rigid motion, reported at the superpoints
    flows = [torch.full_like(s, 0.5) for s in srcs]
    shifted = [t + 0.5 * (T[:3, :3] @ torch.ones(3)) for t, T in zip(tgts, Ts)]
    flowed = make_lepard_batch(srcs, shifted, Ts, flows, num_superpoints=16, match_radius=0.05)
    assert [c.shape for c in flowed["coarse_flow"]] == [(16, 3), (10, 3)]
    assert flowed["coarse_matches"][0].shape[1] >= 12
    # no ground truth, empty clouds, bad input
    plain = make_lepard_batch(srcs, tgts, num_superpoints=8)
    assert "coarse_matches" not in plain and "batched_rot" not in plain
    empty = make_lepard_batch(
        [torch.zeros(0, 3)], [torch.rand(5, 3)], [torch.eye(4)], num_superpoints=4
    )
    assert empty["s_pcd"].shape == (1, 0, 3) and empty["coarse_matches"][0].shape == (2, 0)
    with pytest.raises(ValueError, match=r"src_points\[1\]"):
        make_lepard_batch([torch.rand(4, 3), torch.rand(4, 2)], [torch.rand(4, 3)] * 2)
    with pytest.raises(ValueError, match="tgt_points"):
        make_lepard_batch([torch.rand(4, 3)], [torch.rand(4, 3)] * 2)
    with pytest.raises(ValueError, match="match_radius"):
        make_lepard_batch([torch.rand(4, 3)], [torch.rand(4, 3)], match_radius=0.0)
    with pytest.raises(ValueError, match="gt_transform"):
        make_lepard_batch([torch.rand(4, 3)], [torch.rand(4, 3)], torch.eye(3)[None])


def test_reference_host_forward_backward_and_padding():
    srcs, tgts, Ts = rigid_pairs(2, n=96)
    host, loss_fn = small_host(), LepardHostLoss()
    data = make_lepard_batch(srcs, tgts, Ts, num_superpoints=24, match_radius=0.06)
    out = host(data)
    assert out is data
    conf = out["conf_matrix_pred"]
    assert conf.shape == (2, 24, 24) and out["coarse_match_pred"].shape[1] == 3
    assert out["R_s2t_pred"].shape == (2, 3, 3) and out["t_s2t_pred"].shape == (2, 3, 1)
    info = loss_fn(out)
    assert set(info) == {"loss", "focal_coarse", "recall_coarse", "precision_coarse"}
    info["loss"].backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in host.parameters())
    assert host.coarse_matching.log_temperature.grad is not None
    assert math.isclose(float(host.coarse_matching.temperature.detach()), 0.5, rel_tol=1e-6)
    # a padded item gives the item's result alone
    host.eval()
    small = [srcs[1][:50]], [tgts[1][:60]]
    alone = host(make_lepard_batch(*small, num_superpoints=24))["conf_matrix_pred"][0]
    both = make_lepard_batch([srcs[0], small[0][0]], [tgts[0], small[1][0]], num_superpoints=24)
    padded = host(both)["conf_matrix_pred"][1]
    m, n = alone.shape
    torch.testing.assert_close(padded[:m, :n], alone, rtol=1e-4, atol=1e-6)
    assert bool((padded[m:] == 0).all()) and bool((padded[:, n:] == 0).all())
    # xyz inputs and config errors
    small_host(input_features="xyz")(make_lepard_batch(srcs, tgts, num_superpoints=8))
    with pytest.raises(ValueError, match="multiple of 6"):
        LepardHost(d_model=64)
    with pytest.raises(ValueError, match="did you mean 'knn'"):
        LepardHostConfig().replace(knnn=4)
    with pytest.raises(ValueError, match="input_features"):
        LepardHost(input_features="normals")


def test_adapter_attaches_to_reference_host_as_to_lepard():
    srcs, tgts, Ts = rigid_pairs(2, n=96)
    data = make_lepard_batch(srcs, tgts, Ts, num_superpoints=24, match_radius=0.06)
    host, loss_fn = small_host(), LepardHostLoss()
    wrap(host, "lepard", make_head(feat_dim=48), loss_module=loss_fn, num_steps=STEPS, seed=SEED)
    host.train()
    info = loss_fn(host(dict(data)))
    assert float(info["loss_diffreg"]) > 0
    info["loss"].backward()
    assert host.backbone.mlp[0].weight.grad is not None
    assert all(p.grad is not None for p in host.diffreg_head.parameters())
    host.eval()
    with torch.no_grad():
        out = host(dict(data))
    sample = get_state(host).last_sample.matrix
    assert torch.equal(out["conf_matrix_pred"], sample)
    thr = host.coarse_matching.confidence_threshold
    assert torch.equal(out["coarse_match_pred"], host.coarse_matching.get_match(sample, thr)[0])
    R, t, *_ = host.soft_procrustes(
        sample, data["s_pcd"], data["t_pcd"], data["src_mask"], data["tgt_mask"]
    )
    assert torch.equal(out["R_s2t_pred"], R)


def test_adapter_passes_the_views_to_the_rigid_fitness_scorer():
    srcs, tgts, Ts = rigid_pairs(2, n=96)
    data = make_lepard_batch(srcs, tgts, Ts, num_superpoints=24, match_radius=0.06)
    seen = []

    def scorer(matrix, cond, *, threshold):
        seen.append(cond)
        return rigid_fitness_score(matrix, cond, threshold=threshold, hypotheses=20)

    host = small_host()
    wrap(host, "lepard", make_head(feat_dim=48), num_steps=STEPS, seed=SEED,
         sample_kwargs={"num_samples": 3, "scorer": scorer})  # fmt: skip
    with torch.no_grad():
        host.eval()(dict(data))
    views = seen[0].views
    assert seen[0].batch_size == 6 and [len(side) for side in views] == [6, 6]  # 2 items x 3
    for b in range(6):  # each item's chains share its views
        assert views[0][b] is srcs[b // 3] and views[1][b] is tgts[b // 3]
    assert "clouds" not in seen[0].extras
    sample = get_state(host).last_sample
    scores = sample.scores
    assert scores.shape == (2, 3) and bool(((scores >= 0) & (scores <= 1)).all())
    # the pose each item's chosen chain was judged by comes back with the sample
    assert sample.extras["R"].shape == (2, 3, 3) and sample.extras["inliers"].shape == (2, 24, 24)


def test_reference_host_smoke_training_reduces_loss():
    srcs, tgts, Ts = rigid_pairs(8, n=160, seed=1)
    batches = [
        make_lepard_batch(
            srcs[i : i + 4], tgts[i : i + 4], Ts[i : i + 4], num_superpoints=32, match_radius=0.08
        )
        for i in (0, 4)
    ]
    host, loss_fn = small_host(seed=1), LepardHostLoss()
    optimizer = torch.optim.Adam(host.parameters(), lr=2e-3)
    host.train()
    losses = []
    for step in range(40):
        optimizer.zero_grad()
        info = loss_fn(host(dict(batches[step % 2])))
        info["loss"].backward()
        torch.nn.utils.clip_grad_norm_(host.parameters(), 1.0)
        optimizer.step()
        losses.append(float(info["loss"].detach()))
    first, last = sum(losses[:6]) / 6, sum(losses[-6:]) / 6
    assert last < 0.8 * first, (first, last)


def test_standin_config_shape_matches_lepard_yaml():
    cfg = standin_config()
    assert cfg.coarse_matching.match_type == "dual_softmax"
    assert cfg.coarse_transformer.layer_types == ["self", "cross", "positioning", "self", "cross"]
    assert set(cfg.train_loss) >= {"focal_alpha", "focal_gamma", "motion_weight", "match_weight"}
