"""The Lepard-style host made invariant to rotations of either cloud (frames, FPFH inputs)."""

from __future__ import annotations

import pytest
import torch

from diffreg_plugin.hosts.lepard import (
    LepardHost,
    LepardHostConfig,
    canonical_frame,
    make_lepard_batch,
    random_transform,
)


def clouds(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    src = (
        torch.randn(300, 3, generator=g) * torch.tensor([1.0, 0.6, 0.3])
        + 0.2 * torch.rand(300, 3, generator=g) ** 2
    )  # anisotropic and skewed: the principal axes and their signs are determined
    tgt = src[:250] + 0.01 * torch.randn(250, 3, generator=g)
    return src, tgt


def moved(points: torch.Tensor, seed: int) -> torch.Tensor:
    T = random_transform(180.0, 2.0, generator=torch.Generator().manual_seed(seed))
    return points @ T[:3, :3].T + T[:3, 3]


def test_canonical_frame_is_rotation_invariant():
    src, _ = clouds()
    mask = torch.ones(1, len(src), dtype=torch.bool)
    base = canonical_frame(src[None].double(), mask)
    for seed in range(5):
        other = canonical_frame(moved(src, seed)[None].double(), mask)
        torch.testing.assert_close(other, base, atol=1e-5, rtol=0)  # float32 inputs
    axes_det = torch.linalg.det(torch.linalg.lstsq(src[None].double() - src.double().mean(0),
                                                   base).solution)  # fmt: skip
    assert torch.allclose(axes_det, torch.ones(1, dtype=torch.float64))  # a rotation, no flip


@pytest.mark.parametrize("frame, invariant", [("pca", True), ("local", True), ("raw", False)])
def test_host_output_under_rotations_of_either_cloud(frame, invariant):
    torch.manual_seed(0)
    host = LepardHost(LepardHostConfig(d_model=48, n_heads=4, n_layers=2, position_frame=frame))
    host.eval()
    src, tgt = clouds()
    with torch.no_grad():
        base = host(make_lepard_batch([src], [tgt], num_superpoints=32))["conf_matrix_pred"]
        out = host(make_lepard_batch([moved(src, 1)], [moved(tgt, 2)], num_superpoints=32))
    diff = float((out["conf_matrix_pred"] - base).abs().max())
    if invariant:
        assert diff < 1e-4
    else:
        assert diff > 1e-3  # the raw frame's rotary codes see the rotation


def test_position_frame_is_validated():
    with pytest.raises(ValueError, match="position_frame"):
        LepardHostConfig(position_frame="obb")


def test_local_frame_leaves_the_cross_layers_without_codes():
    from diffreg_plugin.attention import InterleavedTransformer

    torch.manual_seed(0)
    net = InterleavedTransformer(12, 2, 2, cross_positions=False)
    tok0, tok1 = torch.randn(1, 5, 12), torch.randn(1, 7, 12)
    pe0, pe1 = torch.randn(1, 5, 12, 2), torch.randn(1, 7, 12, 2)
    # with the self layer removed, the codes cannot change the output
    net.kinds, net.layers = net.kinds[1:], net.layers[1:]
    a = net(tok0, tok1, None, None, pe0, pe1)
    b = net(tok0, tok1, None, None, torch.randn_like(pe0), torch.randn_like(pe1))
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    net.cross_positions = True
    c = net(tok0, tok1, None, None, pe0, pe1)
    assert not torch.allclose(a[0], c[0])


def test_fpfh_inputs_are_nearly_rotation_invariant_and_precomputable():
    pytest.importorskip("open3d")
    from diffreg_plugin.bench.data import pairs3d
    from diffreg_plugin.hosts.lepard import FPFH_BINS, add_fpfh, fpfh_descriptors

    pair = pairs3d.make_rigid_pairs(["procedural/13"], 1, "3dmatch", 400, 30.0, seed=1,
                                    noise=0.0, outlier_ratio=0.0)[0]  # fmt: skip
    src = torch.from_numpy(pair.src)
    mask = torch.ones(1, len(src), dtype=torch.bool)
    fpfh = fpfh_descriptors(src[None], mask)
    assert fpfh.shape == (1, len(src), FPFH_BINS)
    sums = fpfh.reshape(1, -1, 3, 11).sum(-1)  # 1 per histogram (0 for an isolated point)
    assert ((sums - 1).abs() < 1e-5).all()
    # Normals toward the centroid turn with the cloud; what changes is where the estimated
    # normals or neighbour sets are not determined (sharp edges, ties): a few bins of a few points
    diff = (fpfh_descriptors(moved(src, 1)[None], mask) - fpfh).abs().amax(-1)
    assert float(diff.median()) < 0.06, float(diff.median())
    torch.manual_seed(0)
    cfg = LepardHostConfig(d_model=48, n_heads=4, n_layers=2, position_frame="local",
                           input_features="fpfh")  # fmt: skip
    host = LepardHost(cfg).eval()
    batch = make_lepard_batch([src], [src[:300]], num_superpoints=32)
    with torch.no_grad():
        base = host(batch)["conf_matrix_pred"]
        cached = add_fpfh(batch)
        assert "src_fpfh" not in batch  # a copy: the caller's dict is left alone
        torch.testing.assert_close(host(cached)["conf_matrix_pred"], base)
    wrong = dict(cached, src_fpfh=cached["src_fpfh"][..., :10])
    with pytest.raises(ValueError, match="fpfh"):
        host(wrong)
