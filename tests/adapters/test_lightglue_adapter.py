"""The lightglue adapter against the real kornia.feature.LightGlue class (random init)."""

from __future__ import annotations

import pytest
import torch
from diffreg_plugin.adapters.lightglue import (
    LightGlueAdapter,
    gt_matches_from_homography,
    log_assignment_with_dustbin,
)
from kornia.feature import LightGlue
from kornia.feature.lightglue import filter_matches, normalize_keypoints

import diffreg_plugin as drp
from diffreg_plugin.adapter import HostCheckError
from diffreg_plugin.api import SampleOutput

B, M, N, D = 2, 20, 24, 32
SIZE = torch.tensor([100.0, 80.0])  # (w, h)


def make_host(seed: int = 0, **conf) -> LightGlue:
    torch.manual_seed(seed)
    options = dict(input_dim=D, descriptor_dim=D, n_layers=2, num_heads=2, flash=False,
                   depth_confidence=-1, width_confidence=-1)  # fmt: skip
    options.update(conf)
    return LightGlue(features=None, **options)


def make_data(seed: int = 0, m: int = M, n: int = N) -> dict:
    g = torch.Generator().manual_seed(seed)
    data = {
        f"image{k}": {
            "keypoints": torch.rand(B, length, 2, generator=g) * SIZE,
            "descriptors": torch.randn(B, length, D, generator=g),
            "image_size": SIZE.expand(B, 2).clone(),
        }
        for k, length in ((0, m), (1, n))
    }
    gt = torch.full((B, m), -1)
    gt[:, : min(10, m, n)] = torch.arange(min(10, m, n))
    data["gt_matches0"] = gt
    return data


def make_head(seed: int = 0):
    torch.manual_seed(seed)
    return drp.create_denoiser("generic", feat_dim=D, d_model=32, n_layers=2, dustbin=True,
                               embedding_options={"use_positions": True})  # fmt: skip


class FixedHead(torch.nn.Module):
    """A head whose sample is a given matrix (to test the write-back exactly)."""

    def __init__(self, head, matrix: torch.Tensor) -> None:
        super().__init__()
        self.inner, self.matrix = head, matrix

    def __getattr__(self, name):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self.inner, name)

    def sample(self, cond, num_steps=None, **kwargs):
        return SampleOutput(self.matrix.to(cond.feats0.dtype), [])


def test_check_host_requires_lightglue_without_early_stop_or_pruning():
    adapter = LightGlueAdapter()
    with pytest.raises(HostCheckError, match="depth_confidence=0.95.*width_confidence=-1"):
        adapter.check_host(make_host(depth_confidence=0.95))
    with pytest.raises(HostCheckError, match="width_confidence=0.99"):
        adapter.check_host(make_host(width_confidence=0.99))
    with pytest.raises(HostCheckError, match="no submodule 'log_assignment'"):
        adapter.check_host(torch.nn.Linear(2, 2))
    host = make_host()
    adapter.check_host(host)
    assert adapter.taps == ("log_assignment.1", "")
    with pytest.raises(TypeError, match="gt_key"):
        LightGlueAdapter(gt_key="")


def test_condition_is_the_last_layers_descriptors_and_lightglues_positions():
    host, data = make_host(), make_data()
    seen = {}
    handle = host.log_assignment[1].register_forward_hook(
        lambda m, args, out: seen.update(desc=args, scores=out[0])
    )
    with torch.no_grad():
        plain = host.eval()(data)
    handle.remove()
    head = make_head()
    drp.wrap(host, "lightglue", head, eval_mode="shadow", num_steps=1)
    with torch.no_grad():
        out = host(data)
    tap = drp.get_state(host).last_sample
    assert tap is not None
    for key in ("matches0", "matching_scores0", "log_assignment"):  # shadow: host untouched
        torch.testing.assert_close(out[key], plain[key])
    adapter = drp.get_state(host).adapter
    adapter.observe("", host, (data,), {})
    cond = adapter.extract(host.log_assignment[1], seen["desc"], {}, (seen["scores"], None)).cond
    torch.testing.assert_close(cond.feats0, seen["desc"][0])
    torch.testing.assert_close(cond.feats1, seen["desc"][1])
    k0 = normalize_keypoints(data["image0"]["keypoints"], data["image0"]["image_size"])
    torch.testing.assert_close(cond.pos0, k0)
    torch.testing.assert_close(cond.prior, plain["log_assignment"][:, :M, :N].exp())
    drp.unwrap(host)


def test_training_loss_reaches_head_and_host():
    host, head = make_host(), make_head()
    drp.wrap(host, "lightglue", head)
    host.train()
    host(make_data())
    loss = drp.pop_diffusion_loss(host)
    assert loss is not None and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in head.parameters())
    assert host.transformers[-1].cross_attn.to_out.weight.grad is not None  # through desc
    data = make_data()
    del data["gt_matches0"]
    host(data)
    assert drp.pop_diffusion_loss(host) is None  # no ground truth: no loss
    drp.unwrap(host)


def test_target_from_gt_matches0():
    host = make_host()
    adapter = LightGlueAdapter()
    adapter.check_host(host)
    data = make_data()
    adapter.observe("", host, (data,), {})
    target = adapter._target(B, M, N, torch.device("cpu"))
    assert target.shape == (B, M, N) and target.sum() == B * 10
    assert torch.equal(target[0, :10, :10], torch.eye(10))
    data["gt_matches0"] = torch.zeros(B, M + 1, dtype=torch.long)
    with pytest.raises(ValueError, match="gt_matches0.*expected \\(B, M\\)"):
        adapter._target(B, M, N, torch.device("cpu"))
    data["gt_matches0"] = torch.full((B, M), N)
    with pytest.raises(ValueError, match=">= N"):
        adapter._target(B, M, N, torch.device("cpu"))


def test_write_back_feeds_lightglues_own_filter():
    host, data = make_host(), make_data()
    matrix = torch.zeros(B, M, N)
    pairs = torch.tensor([[0, 3], [1, 7], [5, 5], [9, 0]])
    matrix[:, pairs[:, 0], pairs[:, 1]] = torch.tensor([0.9, 0.8, 0.05, 0.6])  # 0.05: below
    head = FixedHead(make_head(), matrix)
    drp.wrap(host, "lightglue", head, eval_mode="replace", num_steps=1)
    with torch.no_grad():
        out = host.eval()(data)
    expected = {0: 3, 1: 7, 9: 0}  # LightGlue's filter_threshold 0.1 drops (5, 5)
    for b in range(B):
        assert dict(out["matches"][b].tolist()) == expected
        torch.testing.assert_close(out["scores"][b], torch.tensor([0.9, 0.8, 0.6]))
        assert out["matches0"][b, 5] == -1 and out["matches1"][b, 7] == 1
    drp.unwrap(host)
    drp.wrap(host, "lightglue", head, eval_mode="shadow", num_steps=1)
    with torch.no_grad():
        shadow = host(data)
    torch.testing.assert_close(shadow["matches0_diffreg"], out["matches0"])
    torch.testing.assert_close(shadow["matching_scores1_diffreg"], out["matching_scores1"])
    drp.unwrap(host)


def test_log_assignment_with_dustbin_layout():
    matrix = torch.tensor([[[0.7, 0.0], [0.1, 0.2]]])
    full = log_assignment_with_dustbin(matrix)
    assert full.shape == (1, 3, 3) and torch.isfinite(full).all()
    torch.testing.assert_close(full[0, :2, 2].exp(), torch.tensor([0.3, 0.7]))
    torch.testing.assert_close(full[0, 2, :2].exp(), torch.tensor([0.2, 0.8]))
    m0, _, s0, _ = filter_matches(full, 0.1)
    assert m0.tolist() == [[0, 1]] and torch.allclose(s0, torch.tensor([[0.7, 0.2]]))


def test_gt_matches_from_homography():
    g = torch.Generator().manual_seed(0)
    k0 = torch.rand(1, 30, 2, generator=g) * 100
    H = torch.tensor([[1.0, 0.0, 5.0], [0.0, 1.0, -3.0], [0.0, 0.0, 1.0]])
    k1 = torch.cat([k0[:, :20] + torch.tensor([5.0, -3.0]), torch.rand(1, 5, 2, generator=g) + 500],
                   1)  # fmt: skip
    gt = gt_matches_from_homography(k0, k1, H, threshold=1.0)
    assert gt[0, :20].tolist() == list(range(20)) and (gt[0, 20:] == -1).all()
    empty = gt_matches_from_homography(k0, k1[:, :0], H)
    assert empty.shape == (1, 30) and (empty == -1).all()


def test_empty_keypoints_return_lightglues_empty_result():
    host, head = make_host(), make_head()
    drp.wrap(host, "lightglue", head, eval_mode="replace", num_steps=1)
    with torch.no_grad():
        out = host.eval()(make_data(m=0))
    assert out["matches0"].shape == (B, 0) and all(len(m) == 0 for m in out["matches"])
    drp.unwrap(host)
