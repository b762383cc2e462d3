"""The ``eloftr`` adapter against a stand-in Efficient LoFTR with the real calling conventions."""

from __future__ import annotations

import copy
import importlib.util

import eloftr_standin as S  # tests/support is on sys.path (pyproject: pythonpath)
import pytest
import torch
from diffreg_plugin.adapters import HostCheckError
from diffreg_plugin.adapters.eloftr import (
    LOGIT_FALLBACK_THRESHOLD,
    ELoFTRAdapter,
    coarse_grid_positions,
    normalise_prior,
)
from torch import Tensor, nn

import diffreg_plugin as drp

C = S.DEFAULT_CONFIG["coarse_dim"]
MATCH_KEYS = ("b_ids", "i_ids", "j_ids", "m_bids", "mkpts0_c", "mkpts1_c", "mconf")
LOSS_KEYS = ("loss", "loss_scalars")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # the 2 shared cores: one intra-op thread is several times faster than two under load
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_head(seed: int = 0, **overrides) -> nn.Module:
    torch.manual_seed(seed)
    return drp.create_denoiser(
        "generic", feat_dim=C, d_model=16, n_layers=2, n_heads=2, **overrides
    )


def make_host(config: dict | None = None, seed: int = 0) -> tuple[S.LoFTR, S.LoFTRLoss, dict]:
    config = config or S.make_config()
    torch.manual_seed(seed)
    return S.LoFTR(config), S.LoFTRLoss(config), config


def wrapped_pair(config: dict | None = None, **wrap_kwargs):
    """(plain matcher, identical wrapped matcher, the wrapped one's loss module, config)."""
    plain, _, config = make_host(config)
    matcher = copy.deepcopy(plain)
    loss = S.LoFTRLoss(config)
    kwargs = dict(loss_module=loss, num_steps=2, seed=3)
    kwargs.update(wrap_kwargs)
    drp.wrap(matcher, "eloftr", make_head(), **kwargs)
    return plain, matcher, loss, config


def train_step(matcher, loss, data, config, seed: int = 11):
    torch.manual_seed(seed)  # the host's own draws (ground-truth padding) start equal
    return S.training_step(matcher, loss, data, config)


def eval_forward(matcher, data) -> dict:
    matcher.eval()
    with torch.no_grad():
        matcher(data)
    return data


def assert_same_data(a: dict, b: dict, skip: tuple = ()) -> None:
    assert set(a) == set(b), set(a) ^ set(b)
    for key in a:
        if key in skip:
            continue
        if isinstance(a[key], Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def capture_call(matcher: nn.Module, data: dict):
    """(module, args, kwargs) of the coarse_matching call of one forward."""
    seen = {}

    def hook(module, args, kwargs, output):
        seen.update(module=module, args=args, kwargs=kwargs)

    handle = matcher.coarse_matching.register_forward_hook(hook, with_kwargs=True)
    try:
        matcher(data)
    finally:
        handle.remove()
    return seen["module"], seen["args"], seen["kwargs"]


# ----- wrapping --------------------------------------------------------------------------------
def test_wrap_in_one_call():
    matcher, loss, _ = make_host()
    head = make_head()
    keys = list(matcher.state_dict())
    assert drp.wrap(matcher, "eloftr", head, loss_module=loss) is matcher
    assert matcher.diffreg_head is head and drp.is_wrapped(matcher)
    state = drp.get_state(matcher)
    assert isinstance(state.adapter, ELoFTRAdapter) and state.adapter.taps == ("coarse_matching",)
    assert drp.ADAPTERS.get("eloftr") is ELoFTRAdapter
    assert list(matcher.state_dict())[: len(keys)] == keys


# ----- training --------------------------------------------------------------------------------
def test_training_adds_weighted_loss_and_keeps_host_outputs_bitwise():
    plain, matcher, loss, config = wrapped_pair(loss_weight=0.5)
    plain.train()
    matcher.train()
    ref, data = S.make_pair(2, pad=True), S.make_pair(2, pad=True)
    total_ref = train_step(plain, S.LoFTRLoss(config), ref, config)
    rng_ref = torch.rand(3)
    total = train_step(matcher, loss, data, config)
    rng = torch.rand(3)
    assert torch.equal(rng, rng_ref)  # the host's random stream is untouched
    assert_same_data(data, ref, skip=LOSS_KEYS)  # every coarse/fine output bitwise equal
    scalars = data["loss_scalars"]
    diff = scalars["loss_diffreg"]
    assert diff.device.type == "cpu" and not diff.requires_grad and torch.isfinite(diff)
    assert diff > 0
    torch.testing.assert_close(total, total_ref + 0.5 * diff)
    assert torch.equal(scalars["loss"], total.detach())
    for key in ("loss_c", "loss_f"):
        assert torch.equal(scalars[key], ref["loss_scalars"][key])
    assert drp.get_state(matcher).pending_loss is None
    total.backward()
    head_grads = [p.grad for p in matcher.diffreg_head.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in head_grads)
    assert any(bool(g.abs().sum() > 0) for g in head_grads)


def test_diffusion_loss_reaches_backbone_and_coarse_transformer():
    _, matcher, _, config = wrapped_pair(loss_module=None)
    matcher.train()
    data = S.make_pair(1)
    S.compute_supervision_coarse(data, config)
    matcher(data)
    loss = drp.pop_diffusion_loss(matcher)
    assert loss is not None and torch.isfinite(loss)
    weights = [matcher.backbone.layer3.weight, matcher.loftr_coarse.cross_attn.q.weight]
    for grad in torch.autograd.grad(loss, weights):
        assert bool(grad.abs().sum() > 0)  # features were not detached


def test_every_head_parameter_gets_a_gradient_in_every_step():
    _, matcher, loss, config = wrapped_pair()
    matcher.train()
    optimizer = torch.optim.SGD(matcher.parameters(), lr=1e-2)  # built after wrap
    for step in range(3):
        optimizer.zero_grad(set_to_none=True)
        data = S.make_pair(2, seed=step, pad=step == 1)
        train_step(matcher, loss, data, config, seed=step).backward()
        missing = [n for n, p in matcher.diffreg_head.named_parameters() if p.grad is None]
        assert missing == [], f"step {step}: no gradient for {missing}"
        optimizer.step()


def test_missing_ground_truth_adds_no_loss():
    plain, matcher, loss, config = wrapped_pair()
    plain.train()
    matcher.train()
    batches = []
    for host, loss_module in ((plain, S.LoFTRLoss(config)), (matcher, loss)):
        data = S.make_pair(1)
        S.compute_supervision_coarse(data, config)
        gt = data.pop("conf_matrix_gt")  # a batch without the coarse ground truth matrix
        torch.manual_seed(5)
        host(data)
        if host is matcher:
            assert drp.get_state(matcher).pending_loss is None
        S.compute_supervision_fine(data, config)
        data["conf_matrix_gt"] = gt  # the host's own loss still needs it
        loss_module(data)
        batches.append(data)
    ref, data = batches
    assert "loss_diffreg" not in data["loss_scalars"]
    assert_same_data(data, ref)


# ----- evaluation ------------------------------------------------------------------------------
def test_eval_replace_rederives_matches_with_get_coarse_match():
    plain, matcher, _, _ = wrapped_pair(S.make_config(border_rm=0), threshold=0.0)
    ref = eval_forward(plain, S.make_pair(2))
    data = eval_forward(matcher, S.make_pair(2))
    sample = drp.get_state(matcher).last_sample.matrix
    assert torch.equal(data["conf_matrix"], sample)
    assert not torch.equal(data["conf_matrix"], ref["conf_matrix"])
    # the matches are those of the host's own method on the refined matrix (threshold 0.0)
    probe = {k: ref[k] for k in ("hw0_i", "hw1_i", "hw0_c", "hw1_c")}
    module = matcher.coarse_matching
    saved, module.thr = module.thr, 0.0
    expected = module.get_coarse_match(sample, probe)
    module.thr = saved
    assert matcher.coarse_matching.thr == 0.2  # restored after the write-back
    for key in MATCH_KEYS:
        assert torch.equal(data[key], expected[key]), key
    assert data["b_ids"].numel() > 0
    assert data["mkpts0_c"].shape != ref["mkpts0_c"].shape or not torch.equal(
        data["mkpts0_c"], ref["mkpts0_c"]
    )
    # the fine stage ran on the refined matches
    assert torch.equal(data["mkpts0_f"], data["mkpts0_c"])
    assert data["mkpts1_f"].shape == data["mkpts1_c"].shape


def test_eval_replace_uses_the_hosts_threshold_by_default():
    _, matcher, _, _ = wrapped_pair()
    data = eval_forward(matcher, S.make_pair(1))
    sample = drp.get_state(matcher).last_sample.matrix
    expected = matcher.coarse_matching.get_coarse_match(sample, dict(data))
    for key in MATCH_KEYS:
        assert torch.equal(data[key], expected[key]), key
    assert bool((data["mconf"] > 0.2).all())


def test_eval_shadow_keeps_outputs_and_stores_refined_matrix():
    plain, matcher, _, _ = wrapped_pair(eval_mode="shadow")
    ref = eval_forward(plain, S.make_pair(2, pad=True))
    data = eval_forward(matcher, S.make_pair(2, pad=True))
    refined = data.pop("conf_matrix_diffreg")
    assert_same_data(data, ref)
    assert torch.equal(refined, drp.get_state(matcher).last_sample.matrix)
    mask0 = ref["mask0"].reshape(2, -1)
    assert bool((refined[~mask0] == 0).all())  # padded cells stay empty


def test_optimized_config_with_raw_logits():
    config = S.make_config(skip_softmax=True, thr=25.0)
    plain, matcher, _, _ = wrapped_pair(config)
    plain.eval()
    with torch.no_grad():
        module, args, kwargs = capture_call(plain, S.make_pair(1))
    data = args[2]
    assert float(data["conf_matrix"].max()) > 1.0  # raw logits, as the optimized ELoFTR keeps
    tap = ELoFTRAdapter().extract(module, args, kwargs, None)
    prior = tap.cond.prior
    assert float(prior.min()) >= 0.0 and float(prior.max()) <= 1.0
    expected = data["conf_matrix"].softmax(1) * data["conf_matrix"].softmax(2)
    torch.testing.assert_close(prior, expected)
    assert tap.context.logits_prior
    # replace mode: the host's 25 is meaningless for a probability; 0.2 is used, 25 restored
    data = eval_forward(matcher, S.make_pair(1))
    sample = drp.get_state(matcher).last_sample.matrix
    probe = {k: data[k] for k in ("hw0_i", "hw1_i", "hw0_c", "hw1_c")}
    matcher.coarse_matching.thr = LOGIT_FALLBACK_THRESHOLD
    expected = matcher.coarse_matching.get_coarse_match(sample, probe)
    matcher.coarse_matching.thr = 25.0
    for key in MATCH_KEYS:
        assert torch.equal(data[key], expected[key]), key


# ----- what the adapter reads --------------------------------------------------------------------
def test_condition_features_masks_prior_and_target():
    matcher, _, config = make_host()
    matcher.train()
    data = S.make_pair(2, pad=True)
    S.compute_supervision_coarse(data, config)
    module, args, kwargs = capture_call(matcher, data)
    tap = ELoFTRAdapter().extract(module, args, kwargs, None)
    cond = tap.cond
    assert cond.feats0 is args[0] and cond.feats1 is args[1] and cond.feats0.requires_grad
    assert torch.equal(cond.mask0, kwargs["mask_c0"].bool())
    host = data["conf_matrix"].detach().masked_fill(~cond.pair_mask, 0.0)  # 0 where padded
    assert not cond.prior.requires_grad and torch.equal(cond.prior, host)
    assert tap.target is data["conf_matrix_gt"] and tap.context.data is data
    assert cond.extras["hw0_c"] == (8, 8) and cond.extras["stride"] == 8.0


def test_positions_follow_the_hosts_pixel_convention():
    matcher, _, _ = make_host(S.make_config(thr=0.0, border_rm=0))
    matcher.eval()
    data = S.make_pair(2, size=64)
    data["image1"] = data["image1"][..., :32, :]  # a 4 x 8 grid for image 1
    data["scale0"] = torch.tensor([[1.0, 1.0], [1.5, 2.0]])
    data["scale1"] = torch.tensor([[2.0, 2.0], [1.0, 0.5]])
    with torch.no_grad():
        module, args, kwargs = capture_call(matcher, data)
    cond = ELoFTRAdapter().extract(module, args, kwargs, None).cond
    h, w = data["hw1_c"]
    assert (h, w) == (4, 8) and cond.extras["hw1_c"] == (4, 8)
    cells = torch.arange(h * w)
    grid = torch.stack([cells % w, cells // w], -1).float() * 8.0  # no half-cell offset
    pix1 = cond.pos1 * cond.extras["pixel_scale1"][:, None, None]
    torch.testing.assert_close(pix1, grid[None] * data["scale1"][:, None, :])
    assert float(cond.pos0.max()) < 1.0 and float(cond.pos0.min()) >= 0.0
    # the host's own coarse keypoints sit exactly at these positions
    pix0 = cond.pos0 * cond.extras["pixel_scale0"][:, None, None]
    b, i, j = data["b_ids"], data["i_ids"], data["j_ids"]
    assert b.numel() > 0
    torch.testing.assert_close(pix0[b, i], data["mkpts0_c"].float())
    torch.testing.assert_close(pix1[b, j], data["mkpts1_c"].float())
    # unnormalised: pixels directly
    raw = ELoFTRAdapter(normalize_positions=False).extract(module, args, kwargs, None).cond
    torch.testing.assert_close(raw.pos1, pix1)


def test_coarse_grid_positions_and_prior_edge_cases():
    pos, scale = coarse_grid_positions((2, 3), 8, 2)
    assert pos.shape == (2, 6, 2) and torch.equal(scale, torch.full((2,), 24.0))
    torch.testing.assert_close(pos[0, 4] * 24.0, torch.tensor([8.0, 8.0]))
    empty, _ = coarse_grid_positions((0, 5), 8, 2)
    assert empty.shape == (2, 0, 2)
    with pytest.raises(ValueError, match="stride"):
        coarse_grid_positions((2, 2), 0, 1)
    with pytest.raises(ValueError, match="scale"):
        coarse_grid_positions((2, 2), 8, 2, scale=torch.ones(2, 3))
    prior, logits = normalise_prior(
        torch.zeros(1, 0, 4), torch.ones(1, 0, dtype=torch.bool), torch.ones(1, 4, dtype=torch.bool)
    )
    assert prior.shape == (1, 0, 4) and not logits
    with pytest.raises(ValueError, match="prior"):
        normalise_prior(torch.zeros(1, 2, 2), torch.ones(1, 2, dtype=torch.bool),
                        torch.ones(1, 2, dtype=torch.bool), kind="softmax")  # fmt: skip


def test_bad_options_and_bad_ground_truth_name_the_argument():
    with pytest.raises(ValueError, match="threshold"):
        ELoFTRAdapter(threshold="high")
    with pytest.raises(ValueError, match="prior"):
        ELoFTRAdapter(prior="softmax")
    with pytest.raises(ValueError, match="stride"):
        ELoFTRAdapter(stride=-8)
    with pytest.raises(TypeError, match="adapter 'eloftr': bad options"):
        drp.wrap(make_host()[0], "eloftr", make_head(), thresold=0.1)
    _, matcher, _, config = wrapped_pair()
    matcher.train()
    data = S.make_pair(1)
    S.compute_supervision_coarse(data, config)
    data["conf_matrix_gt"] = data["conf_matrix_gt"][:, :5]
    with pytest.raises(ValueError, match=r"data\['conf_matrix_gt'\]: expected"):
        matcher(data)


# ----- the host is restored ----------------------------------------------------------------------
def test_unwrap_restores_outputs_bitwise():
    plain, matcher, loss, config = wrapped_pair(threshold=0.0)
    eval_forward(matcher, S.make_pair(1))  # replaced outputs while wrapped
    head = drp.unwrap(matcher)
    assert head is not None and not drp.is_wrapped(matcher)
    assert list(matcher.state_dict()) == list(plain.state_dict())
    assert_same_data(eval_forward(matcher, S.make_pair(1)), eval_forward(plain, S.make_pair(1)))
    plain.train()
    matcher.train()
    ref, data = S.make_pair(1), S.make_pair(1)
    train_step(plain, S.LoFTRLoss(config), ref, config)
    train_step(matcher, loss, data, config)
    assert_same_data(data, ref, skip=("loss_scalars",))
    assert "loss_diffreg" not in data["loss_scalars"]


def test_pre_wrap_checkpoint_loads_strictly():
    plain, matcher, loss, _ = wrapped_pair()  # keep the external loss module alive (deepcopy)
    checkpoint = {k: v.clone() + 0.5 for k, v in plain.state_dict().items()}
    result = matcher.load_state_dict(checkpoint, strict=True)
    assert result.missing_keys == [] and result.unexpected_keys == []
    assert torch.equal(matcher.backbone.layer0.weight, checkpoint["backbone.layer0.weight"])
    twin = copy.deepcopy(matcher)  # a wrapped checkpoint round-trips too
    twin.load_state_dict(matcher.state_dict(), strict=True)


def test_check_host_names_the_problem():
    class Renamed(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.coarse_matcher = S.CoarseMatching(S.DEFAULT_CONFIG["match_coarse"])

    with pytest.raises(HostCheckError, match=r"no submodule 'coarse_matching'.*coarse_matcher"):
        drp.wrap(Renamed(), "eloftr", make_head())

    class WrongSignature(nn.Module):
        def forward(self, feats0, feats1, data):
            return None

        def get_coarse_match(self, conf, data):
            return {}

    host, _, _ = make_host()
    host.coarse_matching = WrongSignature()
    with pytest.raises(HostCheckError, match=r"does not accept parameter\(s\) 'feat_c0'"):
        drp.wrap(host, "eloftr", make_head())

    class NoReadOut(nn.Module):
        def forward(self, feat_c0, feat_c1, data, mask_c0=None, mask_c1=None):
            return None

    host.coarse_matching = NoReadOut()
    with pytest.raises(HostCheckError, match="get_coarse_match"):
        drp.wrap(host, "eloftr", make_head())
    assert not drp.is_wrapped(host) and not hasattr(host, "diffreg_head")


def test_lightning_style_container_and_in_place_loss_errors():
    class Lit(nn.Module):  # ELoFTR's PL_LoFTR keeps matcher and loss side by side
        def __init__(self) -> None:
            super().__init__()
            self.matcher, self.loss, self.config = make_host()

    lit = Lit()
    drp.wrap(lit, "eloftr", make_head(), tap="matcher.coarse_matching", loss_module="loss")
    lit.train()
    data = S.make_pair(1)
    S.training_step(lit.matcher, lit.loss, data, lit.config)
    assert "loss_diffreg" in data["loss_scalars"]
    adapter = drp.get_state(lit).adapter
    with pytest.raises(TypeError, match="no tensor 'loss'"):
        adapter.inject_loss(None, torch.tensor(1.0), 1.0, ({},), {})
    out = adapter.inject_loss(torch.tensor(2.0), torch.tensor(1.0), 0.5, (), {})
    assert float(out) == 2.5  # a loss module that returns a tensor


@pytest.mark.skipif(
    importlib.util.find_spec("diffreg_plugin.heads.image2d") is None,
    reason="the image2d head is not available",
)
def test_image2d_head_trains_and_refines():
    import diffreg_plugin.heads.image2d  # noqa: F401 (registers "image2d")

    matcher, loss, config = make_host()
    torch.manual_seed(0)
    head = drp.create_denoiser("image2d", feat_dim=C, d_model=16, n_layers=2, n_heads=2, agg_size=2)
    drp.wrap(matcher, "eloftr", head, loss_module=loss, num_steps=2)
    matcher.train()
    data = S.make_pair(1)
    train_step(matcher, loss, data, config).backward()
    assert torch.isfinite(data["loss_scalars"]["loss_diffreg"])
    missing = [n for n, p in head.named_parameters() if p.grad is None]
    assert missing == []
    data = eval_forward(matcher, S.make_pair(1))
    assert torch.equal(data["conf_matrix"], drp.get_state(matcher).last_sample.matrix)
