"""Tests of diffreg_plugin.metrics: hand-computed cases, batching, dtypes, empty inputs, checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diffreg_plugin.metrics import (
    deformation_metrics,
    feature_match_recall,
    homography_auc,
    homography_corner_error,
    inlier_ratio,
    inlier_ratio_flow,
    nfmr,
    pose_auc,
    registration_recall,
    registration_rmse,
    relative_pose_error,
    rotation_error_deg,
    translation_error,
)

DTYPES = [torch.float16, torch.float32, torch.float64]
FLOAT_DTYPES = [torch.float32, torch.float64]


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rot_z(deg: float, dtype=torch.float64) -> torch.Tensor:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def _random_rotations(B: int, seed: int = 0) -> torch.Tensor:
    Q, _ = torch.linalg.qr(torch.randn(B, 3, 3, generator=_gen(seed), dtype=torch.float64))
    Q[:, :, 0] *= torch.linalg.det(Q).sign()[:, None]
    return Q


# ----- IR / FMR -----------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
def test_inlier_ratio_three_of_four(dtype):
    R, t = _rot_z(90.0), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    src = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [2.0, 0, 0]], dtype=torch.float64)
    tgt = src @ R.T + t
    tgt[3] += torch.tensor([0.0, 0.0, 0.2], dtype=torch.float64)  # 0.2 off: an outlier at 0.1
    tgt[1] += torch.tensor([0.05, 0.0, 0.0], dtype=torch.float64)  # 0.05 off: still an inlier
    ir = inlier_ratio(src.to(dtype), tgt.to(dtype), R.to(dtype), t.to(dtype), threshold=0.1)
    assert isinstance(ir, float) and ir == 0.75


def test_inlier_ratio_strict_threshold_and_empty():
    src = torch.zeros(2, 3, dtype=torch.float64)
    tgt = torch.tensor([[0.5, 0, 0], [0.25, 0, 0]], dtype=torch.float64)
    eye, zero = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    assert inlier_ratio(src, tgt, eye, zero, threshold=0.5) == 0.5  # distance == thr: outlier
    empty = torch.zeros(0, 3)
    assert inlier_ratio(empty, empty, torch.eye(3), torch.zeros(3), 0.1) == 0.0


def test_inlier_ratio_flow():
    src = torch.zeros(4, 3)
    gt_tgt = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 1.0]])
    tgt = gt_tgt.clone()
    tgt[0, 0] += 0.03  # inlier at 0.04
    tgt[2, 2] += 0.05  # outlier
    assert inlier_ratio_flow(src, tgt, gt_tgt, threshold=0.04) == 0.75
    e = torch.zeros(0, 3)
    assert inlier_ratio_flow(e, e, e, 0.04) == 0.0


def test_feature_match_recall():
    irs = torch.tensor([0.0, 0.05, 0.06, 0.5])
    assert feature_match_recall(irs) == 0.5  # 0.05 is not > 0.05
    assert feature_match_recall(irs, 0.05, inclusive=True) == 0.75  # 2D3D-MATR's >=
    assert feature_match_recall([0.2, 0.05], threshold=0.1) == 0.5  # plain sequences work
    assert feature_match_recall([float("nan"), 1.0]) == 0.5  # NaN counts as a failure
    assert feature_match_recall(torch.zeros(0)) == 0.0
    assert feature_match_recall([]) == 0.0


# ----- RMSE / RR / rotation / translation ---------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
def test_registration_rmse(dtype):
    pts = torch.randn(50, 3, generator=_gen(1), dtype=torch.float64).to(dtype)
    R, t = _rot_z(30.0, dtype), torch.tensor([0.5, -1.0, 2.0], dtype=dtype)
    assert registration_rmse(pts, R, t, R, t) == 0.0
    # A pure translation error (0.3, 0.4, 0) moves every point by exactly 0.5.
    rmse = registration_rmse(pts, R, t + torch.tensor([0.3, 0.4, 0.0], dtype=dtype), R, t)
    assert rmse == pytest.approx(0.5, rel=1e-2 if dtype == torch.float16 else 1e-6)


def test_registration_rmse_by_hand_and_empty():
    # 90 degrees about z: (1,0,0) -> (0,1,0) is sqrt(2) off, the origin is not moved.
    pts = torch.tensor([[1.0, 0, 0], [0, 0, 0]], dtype=torch.float64)
    z = torch.zeros(3, dtype=torch.float64)
    rmse = registration_rmse(pts, _rot_z(90.0), z, torch.eye(3, dtype=torch.float64), z)
    assert rmse == pytest.approx(1.0)  # sqrt((2 + 0) / 2)
    assert (
        registration_rmse(
            torch.zeros(0, 3), torch.eye(3), torch.zeros(3), torch.eye(3), torch.zeros(3)
        )
        == math.inf
    )


def test_registration_recall():
    assert registration_recall(torch.tensor([0.1, 0.2, 0.3, float("inf")]), 0.2) == 0.25
    assert registration_recall([0.05, float("nan")], 0.1) == 0.5
    assert registration_recall([], 0.2) == 0.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotation_error_90_deg(dtype):
    err = rotation_error_deg(_rot_z(90.0, dtype), torch.eye(3, dtype=dtype))
    assert err.shape == () and err.dtype == torch.promote_types(dtype, torch.float32)
    tol = 0.1 if dtype == torch.float16 else 1e-4
    assert float(err) == pytest.approx(90.0, abs=tol)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_rotation_error_batched_matches_clamped_acos(dtype):
    Ra, Rb = _random_rotations(64, seed=2), _random_rotations(64, seed=3)
    err = rotation_error_deg(Ra.to(dtype), Rb.to(dtype))
    assert err.shape == (64,)
    tr = (Ra.transpose(1, 2) @ Rb).diagonal(dim1=1, dim2=2).sum(-1)
    ref = torch.rad2deg(torch.acos(((tr - 1) / 2).clamp(-1, 1)))
    torch.testing.assert_close(
        err.double(), ref, atol=1e-3 if dtype == torch.float32 else 1e-7, rtol=0
    )
    assert torch.all((err >= 0) & (err <= 180))


def test_rotation_error_accurate_at_0_and_180():
    R = _random_rotations(8, seed=4).float()
    assert float(rotation_error_deg(R, R).abs().max()) < 1e-4  # no acos noise floor
    err = rotation_error_deg(_rot_z(180.0), torch.eye(3, dtype=torch.float64))
    assert float(err) == pytest.approx(180.0, abs=1e-9)
    small = rotation_error_deg(_rot_z(1e-3, torch.float32), torch.eye(3))
    assert float(small) == pytest.approx(1e-3, rel=1e-2)
    assert rotation_error_deg(torch.zeros(0, 3, 3), torch.zeros(0, 3, 3)).shape == (0,)


def test_translation_error():
    assert float(translation_error(torch.tensor([3.0, 4.0, 0.0]), torch.zeros(3))) == 5.0
    err = translation_error(torch.tensor([[1.0, 0, 0], [0, 0, 2.0]]), torch.zeros(2, 3))
    assert err.tolist() == [1.0, 2.0]


# ----- non-rigid ----------------------------------------------------------------------------------
def _nonrigid_scene(G: int = 200, seed: int = 5):
    """A smooth deformation sampled at GT points; anchors are GT points themselves."""
    x = torch.rand(G, 3, generator=_gen(seed), dtype=torch.float64) * 0.5
    flow = torch.stack([0.1 * torch.sin(3 * x[:, 1]), 0.05 * x[:, 0], 0.02 + 0 * x[:, 2]], 1)
    return x, x + flow


def test_nfmr_exact_anchors_and_constant_offset():
    x, y = _nonrigid_scene()
    assert nfmr(x, y, x, y) == 1.0  # each GT point has an anchor at distance 0
    assert nfmr(x, y + torch.tensor([0.05, 0.0, 0.0], dtype=torch.float64), x, y) == 0.0
    assert nfmr(x, y + torch.tensor([0.03, 0.0, 0.0], dtype=torch.float64), x, y) == 1.0


def test_nfmr_idw_by_hand():
    # Two anchors on the x axis at distances 0.01 and 0.03 from the GT point at the origin, with
    # flows (0.04, 0, 0) and (0, 0, 0): weights 100 and 33.3 -> flow 0.75 * 0.04 = 0.03.
    src_a = torch.tensor([[0.01, 0.0, 0.0], [-0.03, 0.0, 0.0]], dtype=torch.float64)
    tgt_a = src_a + torch.tensor([[0.04, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    src_g = torch.zeros(1, 3, dtype=torch.float64)
    assert (
        nfmr(
            src_a,
            tgt_a,
            src_g,
            src_g + torch.tensor([[0.03, 0, 0]], dtype=torch.float64),
            threshold=1e-9,
        )
        == 1.0
    )
    assert (
        nfmr(
            src_a,
            tgt_a,
            src_g,
            src_g + torch.tensor([[0.031, 0, 0]], dtype=torch.float64),
            threshold=0.0009,
        )
        == 0.0
    )
    # knn=1 uses only the nearest anchor: flow 0.04.
    assert (
        nfmr(
            src_a,
            tgt_a,
            src_g,
            src_g + torch.tensor([[0.04, 0, 0]], dtype=torch.float64),
            knn=1,
            threshold=1e-9,
        )
        == 1.0
    )
    # radius 0.02 drops the far anchor: flow 0.04 too.
    assert (
        nfmr(
            src_a,
            tgt_a,
            src_g,
            src_g + torch.tensor([[0.04, 0, 0]], dtype=torch.float64),
            radius=0.02,
            threshold=1e-9,
        )
        == 1.0
    )


def test_nfmr_no_anchor_in_radius_is_not_recovered():
    src_a = torch.tensor([[1.0, 0.0, 0.0]])
    src_g = torch.zeros(2, 3)
    src_g[1, 0] = 0.95  # within 0.1 of the anchor
    # Zero flow everywhere, so only the radius decides: the first point has no anchor in reach.
    assert nfmr(src_a, src_a.clone(), src_g, src_g.clone()) == 0.5
    assert nfmr(src_a, src_a.clone(), src_g, src_g.clone(), radius=float("inf")) == 1.0


def test_nfmr_empty_and_chunked(monkeypatch):
    e = torch.zeros(0, 3)
    x, y = _nonrigid_scene(G=50)
    assert nfmr(e, e, x, y) == 0.0
    assert nfmr(x, y, e, e) == 0.0
    import diffreg_plugin.metrics as m

    full = nfmr(x[::2], y[::2], x, y)
    monkeypatch.setattr(m, "_CHUNK_ENTRIES", 7)  # forces several chunks
    assert nfmr(x[::2], y[::2], x, y) == full


@pytest.mark.parametrize("dtype", DTYPES)
def test_nfmr_dtypes(dtype):
    x, y = _nonrigid_scene(G=40)
    assert nfmr(x.to(dtype), y.to(dtype), x.to(dtype), y.to(dtype)) == 1.0


def test_deformation_metrics_by_hand():
    gt = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [0.1, 0, 0], [0.0, 0, 0]], dtype=torch.float64)
    err = torch.tensor([0.02, 0.04, 0.003, 0.5], dtype=torch.float64)
    pred = gt + torch.stack([err, 0 * err, 0 * err], 1)
    # rel errors: 0.02, 0.04, 0.03, 0.5 / 1e-4.
    out = deformation_metrics(pred, gt)
    assert out["num_points"] == 4
    assert out["EPE"] == pytest.approx(float(err.mean()))
    assert out["AccS"] == pytest.approx(0.5)  # points 0 (abs) and 2 (abs 0.003 < 0.025)
    assert out["AccR"] == pytest.approx(0.75)  # points 0, 1, 2
    assert out["Outlier"] == pytest.approx(0.25)  # point 3 (abs and rel)
    # Relative criteria alone (absolute thresholds 0): AccS keeps point 0 (2 % < 2.5 %).
    rel = deformation_metrics(pred, gt, acc_strict=0.0, acc_relax=0.0, rel_outlier=10.0)
    assert rel["AccS"] == pytest.approx(0.25) and rel["AccR"] == pytest.approx(0.75)
    assert rel["Outlier"] == pytest.approx(0.25)  # 0.5 > 0.3 absolute


def test_deformation_metrics_scale():
    gt = torch.tensor([[100.0, 0, 0], [100.0, 0, 0]])
    pred = gt + torch.tensor([[20.0, 0, 0], [40.0, 0, 0]])  # millimetres; rel 20 %, 40 %
    assert deformation_metrics(pred, gt)["AccS"] == 0.0
    assert deformation_metrics(pred, gt, scale=1000.0)["AccS"] == 0.5  # 20 mm < 25 mm
    src = torch.tensor([[0.0, 0.0, 0.0], [300.0, 400.0, 0.0]])  # bbox diagonal 500
    out = deformation_metrics(pred, gt, src, scale="bbox", acc_strict=0.05)  # 25 mm
    assert out["AccS"] == 0.5
    with pytest.raises(ValueError, match="src_points"):
        deformation_metrics(pred, gt, scale="bbox")
    with pytest.raises(ValueError, match="scale"):
        deformation_metrics(pred, gt, scale="box")


def test_deformation_metrics_empty_and_zero_flow():
    e = torch.zeros(0, 3)
    out = deformation_metrics(e, e)
    assert out == {"EPE": 0.0, "AccS": 0.0, "AccR": 0.0, "Outlier": 0.0, "num_points": 0}
    z = torch.zeros(3, 3)
    out = deformation_metrics(z, z)  # zero GT flow: no 0/0
    assert out["EPE"] == 0.0 and out["AccS"] == 1.0 and out["Outlier"] == 0.0
    assert all(math.isfinite(v) for v in out.values())


# ----- image matching -----------------------------------------------------------------------------
def _reference_auc(errors, thresholds):
    """The documented definition, written independently with numpy's sorted search."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    recall = np.arange(1, len(e) + 1) / len(e)
    out = []
    for tau in thresholds:
        n = int(np.searchsorted(e, tau, side="left"))
        x = np.concatenate([[0.0], e[:n], [tau]])
        y = np.concatenate([[0.0], recall[:n], [n / len(e)]])
        out.append(float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / tau))
    return out


def test_pose_auc_by_hand():
    aucs = pose_auc(torch.tensor([0.0, 5.0, 10.0]))
    # @10: trapezoids (0,0)-(0,1/3)-(5,2/3)-(10,2/3): (0 + 2.5 + 10/3) / 10 = 7/12.
    assert aucs == pytest.approx([1 / 3, 7 / 12, 5 / 6])
    assert pose_auc([0.0, 5.0, 10.0], thresholds=[10]) == pytest.approx([7 / 12])


def test_pose_auc_matches_reference_and_edge_values():
    e = torch.rand(100, generator=_gen(6), dtype=torch.float64) * 30
    e[::7] = float("inf")  # failed estimations
    assert pose_auc(e) == pytest.approx(_reference_auc(e.numpy(), (5, 10, 20)), abs=1e-12)
    assert pose_auc(torch.zeros(5)) == [1.0, 1.0, 1.0]
    assert pose_auc([float("nan"), float("inf")]) == [0.0, 0.0, 0.0]
    assert pose_auc(torch.zeros(0)) == [0.0, 0.0, 0.0]
    assert pose_auc(torch.tensor([2.0], dtype=torch.float16), thresholds=(4,)) == [0.75]
    with pytest.raises(ValueError, match="errors_deg"):
        pose_auc(torch.tensor([-1.0, 2.0]))
    with pytest.raises(ValueError, match="thresholds"):
        pose_auc([1.0], thresholds=(0,))


def test_relative_pose_error():
    R, t = _rot_z(10.0), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    rot, terr = relative_pose_error(R, t, torch.eye(3, dtype=torch.float64), t)
    assert float(rot) == pytest.approx(10.0) and float(terr) == pytest.approx(0.0, abs=1e-9)
    # Opposite direction: 180 -> 0 under the sign ambiguity; 180 without it.
    _, terr = relative_pose_error(R, -t, R, 2 * t)
    assert float(terr) == pytest.approx(0.0, abs=1e-9)
    _, terr = relative_pose_error(R, -t, R, t, symmetric=False)
    assert float(terr) == pytest.approx(180.0)
    # 120 degrees folds to 60.
    t120 = torch.tensor(
        [math.cos(math.radians(120)), math.sin(math.radians(120)), 0.0], dtype=torch.float64
    )
    _, terr = relative_pose_error(R, t120, R, t)
    assert float(terr) == pytest.approx(60.0)


def test_relative_pose_error_batched_and_degenerate():
    R = _random_rotations(4, seed=7).float()
    t = torch.tensor([[1.0, 0, 0], [0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    t_gt = torch.tensor([[1.0, 1.0, 0], [1.0, 0, 0], [0, 0, 0], [0, 0, 0.001]])
    rot, terr = relative_pose_error(R, t, R, t_gt)
    assert rot.shape == terr.shape == (4,)
    assert float(rot.abs().max()) < 1e-4
    assert terr.tolist() == pytest.approx([45.0, 90.0, 90.0, 0.0], abs=1e-4)
    _, terr = relative_pose_error(R, t, R, t_gt, ignore_gt_t_thr=0.01)
    assert terr.tolist() == pytest.approx([45.0, 90.0, 0.0, 0.0], abs=1e-4)
    assert not torch.isnan(terr).any()


def test_homography_corner_error():
    eye = torch.eye(3, dtype=torch.float64)
    H = eye.clone()
    H[0, 2], H[1, 2] = 3.0, 4.0
    assert homography_corner_error(H, eye, 640, 480) == pytest.approx(5.0)
    assert homography_corner_error(H.float(), eye.float(), 640, 480) == pytest.approx(5.0)
    # Scaling by 2 about the origin: corner offsets are the corner positions themselves.
    S = torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64))
    w, h = 5, 4
    want = (0 + 4 + 5 + 3) / 4  # |(0,0)|, |(4,0)|, |(4,3)|, |(0,3)|
    assert homography_corner_error(S, eye, w, h) == pytest.approx(want)
    # Failures: None, NaN, a corner at infinity.
    assert homography_corner_error(None, eye, w, h) == math.inf
    assert homography_corner_error(torch.full((3, 3), float("nan")), eye, w, h) == math.inf
    P = eye.clone()
    P[2] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)  # z = x: corner (0, 0) -> infinity
    assert homography_corner_error(P, eye, w, h) == math.inf


def test_homography_auc():
    assert homography_auc([0.0, 5.0, 10.0], thresholds=(10,)) == pytest.approx([7 / 12])
    e = torch.tensor([1.0, 2.0, 4.0, float("inf")])
    assert homography_auc(e) == pytest.approx(_reference_auc(e.numpy(), (3, 5, 10)))
    assert homography_auc([]) == [0.0, 0.0, 0.0]


# ----- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "call, name",
    [
        (
            lambda: inlier_ratio(
                torch.zeros(4, 3), torch.zeros(5, 3), torch.eye(3), torch.zeros(3), 0.1
            ),
            "tgt_corr",
        ),
        (
            lambda: inlier_ratio(
                torch.zeros(4, 3), torch.zeros(4, 3), torch.eye(2), torch.zeros(3), 0.1
            ),
            "R",
        ),
        (
            lambda: inlier_ratio(
                torch.zeros(4, 3), torch.zeros(4, 3), torch.eye(3), torch.zeros(3), -1.0
            ),
            "threshold",
        ),
        (
            lambda: inlier_ratio_flow(torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(4), 0.1),
            "gt_tgt",
        ),
        (
            lambda: registration_rmse(
                torch.zeros(4, 3), torch.eye(3), torch.zeros(3), torch.eye(3), torch.zeros(1, 3)
            ),
            "t_gt",
        ),
        (lambda: rotation_error_deg(torch.eye(3)[None], torch.eye(3)), "R_gt"),
        (lambda: rotation_error_deg(torch.eye(4), torch.eye(4)), "R_est"),
        (lambda: translation_error(torch.zeros(3), torch.zeros(2)), "t_gt"),
        (
            lambda: nfmr(
                torch.zeros(4, 3), torch.zeros(3, 3), torch.zeros(2, 3), torch.zeros(2, 3)
            ),
            "tgt_anchor",
        ),
        (
            lambda: nfmr(
                torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(2, 3), torch.zeros(2, 2)
            ),
            "tgt_gt",
        ),
        (
            lambda: nfmr(
                torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(2, 3), torch.zeros(2, 3), knn=0
            ),
            "knn",
        ),
        (lambda: deformation_metrics(torch.zeros(4, 3), torch.zeros(3, 3)), "gt_flow"),
        (
            lambda: deformation_metrics(torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(2, 3)),
            "src_points",
        ),
        (
            lambda: relative_pose_error(torch.eye(3), torch.zeros(2), torch.eye(3), torch.zeros(3)),
            "t_est",
        ),
        (lambda: pose_auc(torch.zeros(2, 2)), "errors_deg"),
        (lambda: feature_match_recall([[0.1]]), "inlier_ratios"),
        (lambda: homography_corner_error(torch.eye(2), torch.eye(3), 4, 4), "H_est"),
        (lambda: homography_corner_error(torch.eye(3), torch.eye(3), 0, 4), "width"),
    ],
)
def test_bad_arguments_name_the_argument(call, name):
    with pytest.raises(ValueError, match=rf"^{name}:"):
        call()


def test_integer_inputs_are_rejected():
    with pytest.raises(ValueError, match="src_corr"):
        inlier_ratio(
            torch.zeros(2, 3, dtype=torch.int64),
            torch.zeros(2, 3),
            torch.eye(3),
            torch.zeros(3),
            0.1,
        )
    with pytest.raises(TypeError, match="threshold"):
        registration_recall([0.1], threshold="0.2")


def test_inputs_not_modified_and_no_grad_kept():
    src = torch.randn(10, 3, generator=_gen(8), requires_grad=True)
    before = src.detach().clone()
    ir = inlier_ratio(src, src * 1.0, torch.eye(3), torch.zeros(3), 0.1)
    err = rotation_error_deg(torch.eye(3, requires_grad=True), torch.eye(3))
    assert ir == 1.0 and not err.requires_grad
    assert torch.equal(src.detach(), before)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_device_agnostic(device):
    x, y = _nonrigid_scene(G=30)
    x, y = x.float().to(device), y.float().to(device)
    eye, zero = torch.eye(3, device=device), torch.zeros(3, device=device)
    assert inlier_ratio(x, y, eye, zero, 0.2) == inlier_ratio(
        x.cpu(), y.cpu(), eye.cpu(), zero.cpu(), 0.2
    )
    assert nfmr(x, y, x, y) == 1.0
    assert registration_rmse(x, eye, zero, eye, zero) == 0.0
    out = deformation_metrics(y - x, y - x, x, scale="bbox")
    assert out["AccS"] == 1.0
    rot, terr = relative_pose_error(eye, zero + 1, eye, zero + 1)
    assert rot.device.type == terr.device.type == torch.device(device).type
    assert pose_auc(rot.reshape(1)) == [1.0, 1.0, 1.0]
    H = torch.eye(3, device=device)
    assert homography_corner_error(H, H, 8, 8) == 0.0


def test_registration_rmse_nan_estimate_is_inf():
    R = torch.full((3, 3), float("nan"))
    assert (
        registration_rmse(torch.ones(2, 3), R, torch.zeros(3), torch.eye(3), torch.zeros(3))
        == math.inf
    )
