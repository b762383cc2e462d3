"""A small Lepard-style reference host for the 3D benchmarks (trains on 2 CPU cores in minutes).

It has Lepard's interfaces (rabbityl/lepard), so the ``lepard`` adapter attaches to it exactly as
to Lepard itself::

    data = make_lepard_batch(src_list, tgt_list, gt_transform, num_superpoints=128,
                             match_radius=0.06)
    host, loss_fn = LepardHost(d_model=96), LepardHostLoss()
    drp.wrap(host, "lepard", head, loss_module=loss_fn)    # before building the optimizer
    data = host(data)                                      # data['conf_matrix_pred'], ...
    loss_info = loss_fn(data)                              # {'loss', 'focal_coarse', ...}
    loss_info["loss"].backward()

Pipeline (``LepardHost.forward(data, timers=None) -> data``, the order of Lepard's Pipeline):

1. ``backbone`` (:class:`PointEncoder`): for each superpoint, its k nearest raw points; per
   neighbour rotation-invariant PPF-like inputs (distance, angles to the local normal and to the
   principal axis, distance to the local centroid, the neighbourhood's eigenvalue shape),
   standardised per item; a shared MLP and a max-pool over the neighbours (PointNet-style); the
   output normalised across the item's superpoints (a feasibility run on this machine learned
   nothing without both normalisations).
2. ``coarse_transformer`` (:class:`CoarseTransformer`): interleaved self/cross attention with
   Lepard's rotary volumetric codes (:func:`~diffreg_plugin.positional.rotary_3d`) on queries
   and keys, each cloud centred on its own centroid (there is no pose prior).
3. ``coarse_matching`` (:class:`Matching`, Lepard's interface): dual-softmax of
   ``<W f0, W f1> / sqrt(d) / temperature`` with a learnable temperature that starts at 0.5,
   then ``get_match(conf_matrix, thr, mutual=True)``; returns ``(conf_matrix, coarse_match)``.
4. ``soft_procrustes`` (:class:`SoftProcrustes`): a weighted rigid fit from the matrix, written
   to ``data['R_s2t_pred']`` (B, 3, 3) / ``data['t_s2t_pred']`` (B, 3, 1).

The loss module (:class:`LepardHostLoss`, Lepard's ``MatchMotionLoss`` interface) returns
``{'loss', 'focal_coarse', 'recall_coarse', 'precision_coarse'}``: the focal loss of
``data['conf_matrix_pred']`` against the ground truth built from ``data['coarse_matches']``.

Like Lepard, the host writes its results into the batch dict it is given (no tensor of the
caller is modified). All distances are in the data's units.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from diffreg_plugin._checks import check_mask, check_positive, check_tensor
from diffreg_plugin.adapters.lepard import coarse_matches_to_matrix
from diffreg_plugin.attention import InterleavedTransformer
from diffreg_plugin.config import Config
from diffreg_plugin.geometry import weighted_procrustes
from diffreg_plugin.losses import focal_loss
from diffreg_plugin.positional import rotary_3d
from diffreg_plugin.projections import dual_softmax

__all__ = [
    "CoarseTransformer",
    "add_fpfh",
    "canonical_frame",
    "fpfh_descriptors",
    "LepardHost",
    "LepardHostConfig",
    "LepardHostLoss",
    "Matching",
    "PointEncoder",
    "SoftProcrustes",
    "farthest_point_sampling",
    "make_lepard_batch",
    "mutual_nn_matches",
    "random_transform",
]

INPUT_FEATURES = ("ppf", "xyz", "fpfh")
POSITION_FRAMES = ("raw", "pca", "local")


# ----- data ---------------------------------------------------------------------------------------
def farthest_point_sampling(
    points: Tensor, k: int, mask: Optional[Tensor] = None
) -> tuple[Tensor, Tensor]:
    """Batched farthest point sampling with padding masks.

    Starts at the valid point farthest from the item's centroid (so the result does not depend on
    the order of the points, up to ties, nor on a rigid motion of the cloud), then repeatedly
    takes the valid point farthest from those already taken.

    Args:
        points: (B, P, 3) points (padded), floating.
        k: number of samples per item, >= 0.
        mask: (B, P) bool, True = valid point; None = all valid.

    Returns:
        index (B, k) int64 into the P points, and valid (B, k) bool. The valid samples form a
        prefix of each row (an item with fewer than k distinct valid points gets fewer); index
        is 0 where not valid.
    """
    check_tensor("points", points, (None, None, 3), floating=True, finite=True)
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0:
        raise ValueError(f"k: expected an int >= 0, got {k!r}")
    B, P, _ = points.shape
    mask = check_mask("mask", mask, B, P, points.device)
    index = torch.zeros(B, k, dtype=torch.int64, device=points.device)
    valid = torch.zeros(B, k, dtype=torch.bool, device=points.device)
    if k == 0 or P == 0:
        return index, valid
    with torch.no_grad():
        x = points.detach()
        w = mask[..., None].to(x.dtype)
        centroid = (x * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1.0)
        far = ((x - centroid) ** 2).sum(-1).masked_fill(~mask, -1.0)
        best, current = far.max(1)
        ok = mask.any(1)  # the first sample is valid wherever the item has a point
        dist = torch.full((B, P), float("inf"), dtype=x.dtype, device=x.device)
        rows = torch.arange(B, device=x.device)
        for step in range(k):
            index[:, step] = current
            valid[:, step] = ok
            d = ((x - x[rows, current][:, None, :]) ** 2).sum(-1)
            dist = torch.minimum(dist, d).masked_fill(~mask, -1.0)
            best, current = dist.max(1)
            ok = ok & (best > 0)  # nothing new left: every valid point is taken (or a copy)
    return index.masked_fill(~valid, 0), valid


def mutual_nn_matches(src: Tensor, tgt: Tensor, radius: float) -> Tensor:
    """Mutual nearest neighbours closer than ``radius`` (Lepard's ground-truth rule).

    Args:
        src: (M, 3) source points, already warped into the target frame.
        tgt: (N, 3) target points.
        radius: distance threshold in the points' units (strict: ``dist < radius``).

    Returns:
        (2, K) int64: row 0 source indices, row 1 target indices, sorted by source index.
    """
    check_tensor("src", src, (None, 3), floating=True, finite=True)
    check_tensor("tgt", tgt, (None, 3), floating=True, finite=True)
    radius = check_positive("radius", radius)
    if src.shape[0] == 0 or tgt.shape[0] == 0:
        return torch.zeros(2, 0, dtype=torch.int64, device=src.device)
    dtype = torch.promote_types(src.dtype, tgt.dtype)
    d2 = ((src.to(dtype)[:, None, :] - tgt.to(dtype)[None, :, :]) ** 2).sum(-1)
    s2t = d2.argmin(1)
    t2s = d2.argmin(0)
    i = torch.arange(src.shape[0], device=src.device)
    keep = (t2s[s2t] == i) & (d2[i, s2t] < radius * radius)
    return torch.stack([i[keep], s2t[keep]])


def random_transform(
    max_angle_deg: float = 60.0,
    max_translation: float = 0.5,
    *,
    generator: Optional[torch.Generator] = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """A random rigid motion: uniform axis, angle in [0, max_angle_deg], translation in a cube.

    Args:
        max_angle_deg: largest rotation angle, degrees, >= 0.
        max_translation: each translation component is uniform in [-max_translation,
            max_translation].
        generator: random generator (CPU).
        dtype: dtype of the result.

    Returns:
        (4, 4) homogeneous transform ``[[R, t], [0, 1]]``.
    """
    if not max_angle_deg >= 0 or not max_translation >= 0:
        raise ValueError("max_angle_deg and max_translation must be >= 0")
    axis = torch.randn(3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm().clamp_min(1e-12)
    angle = math.radians(max_angle_deg) * float(
        torch.rand((), generator=generator, dtype=torch.float64)
    )
    K = torch.zeros(3, 3, dtype=torch.float64)
    K[0, 1], K[0, 2], K[1, 2] = -axis[2], axis[1], -axis[0]
    K = K - K.T
    R = torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
    t = (torch.rand(3, generator=generator, dtype=torch.float64) * 2 - 1) * max_translation
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, t
    return T.to(dtype)


def make_lepard_batch(
    src_points: Sequence[Tensor],
    tgt_points: Sequence[Tensor],
    gt_transform: Union[Tensor, Sequence[Tensor], None] = None,
    gt_flow: Optional[Sequence[Tensor]] = None,
    *,
    num_superpoints: int = 128,
    match_radius: float = 0.06,
) -> dict[str, Any]:
    """Build a Lepard-style batch dict from point clouds (superpoints, masks, ground truth).

    Superpoints are chosen by farthest point sampling in each cloud. Ground truth follows Lepard:
    the source superpoints are moved by the flow (if any) and then by the rigid transform, and a
    pair is a match when the two points are mutual nearest neighbours closer than
    ``match_radius`` (Lepard: 0.024 m on 4DMatch, 0.06 m on 3DMatch).

    Args:
        src_points: B source clouds, each (P_b, 3).
        tgt_points: B target clouds, each (Q_b, 3).
        gt_transform: source-to-target rigid motions, (B, 4, 4) or B tensors (4, 4); None = no
            rigid ground truth (identity when ``gt_flow`` is given).
        gt_flow: B per-point source flows (P_b, 3), applied before the transform (Lepard's
            4DMatch convention: ``R (s + flow) + t``); None = rigid only.
        num_superpoints: at most this many superpoints per cloud.
        match_radius: ground-truth radius, in the points' units.

    Returns:
        A dict with Lepard's keys ``src_pcd_list``, ``tgt_pcd_list`` (the inputs), ``s_pcd``
        (B, M, 3), ``t_pcd`` (B, N, 3) (0 at padding), ``src_mask`` (B, M), ``tgt_mask``
        (B, N) bool; when ground truth is given also ``coarse_matches`` (B tensors (2, K_b)),
        ``batched_rot`` (B, 3, 3), ``batched_trn`` (B, 3, 1), and with a flow ``coarse_flow``
        (B tensors (M_b, 3), at the source superpoints) and ``sflow_list``. The encoder's inputs:
        ``src_points`` (B, P, 3), ``tgt_points`` (B, Q, 3), ``src_points_mask``,
        ``tgt_points_mask``, and ``src_superpoint_index`` (B, M) / ``tgt_superpoint_index``
        (B, N) into them. M and N are the largest superpoint counts of the batch.
    """
    B = _check_cloud_list("src_points", src_points)
    if _check_cloud_list("tgt_points", tgt_points) != B:
        raise ValueError(f"tgt_points: expected {B} clouds (as src_points), got {len(tgt_points)}")
    if isinstance(num_superpoints, bool) or not isinstance(num_superpoints, numbers.Integral):
        raise TypeError(f"num_superpoints: expected an int >= 1, got {num_superpoints!r}")
    if num_superpoints < 1:
        raise ValueError(f"num_superpoints: expected an int >= 1, got {num_superpoints}")
    match_radius = check_positive("match_radius", match_radius)
    dtype = src_points[0].dtype if B else torch.float32
    device = src_points[0].device if B else torch.device("cpu")
    transforms = _check_transforms(gt_transform, B, dtype, device)
    if gt_flow is not None:
        if len(gt_flow) != B:
            raise ValueError(
                f"gt_flow: expected {B} flows (one per source cloud), got {len(gt_flow)}"
            )
        for b, (flow, pts) in enumerate(zip(gt_flow, src_points)):
            check_tensor(f"gt_flow[{b}]", flow, (pts.shape[0], 3), floating=True, finite=True)
        if transforms is None:
            transforms = torch.eye(4, dtype=dtype, device=device).expand(B, 4, 4).clone()

    src_pad, src_pmask = _pad(src_points, dtype, device)
    tgt_pad, tgt_pmask = _pad(tgt_points, dtype, device)
    s_idx, s_valid = farthest_point_sampling(src_pad, num_superpoints, src_pmask)
    t_idx, t_valid = farthest_point_sampling(tgt_pad, num_superpoints, tgt_pmask)
    M, N = int(s_valid.sum(1).max()) if B else 0, int(t_valid.sum(1).max()) if B else 0
    s_idx, s_valid, t_idx, t_valid = s_idx[:, :M], s_valid[:, :M], t_idx[:, :N], t_valid[:, :N]
    s_pcd = _gather(src_pad, s_idx).masked_fill(~s_valid[..., None], 0.0)
    t_pcd = _gather(tgt_pad, t_idx).masked_fill(~t_valid[..., None], 0.0)
    data: dict[str, Any] = {
        "src_pcd_list": list(src_points),
        "tgt_pcd_list": list(tgt_points),
        "src_points": src_pad,
        "tgt_points": tgt_pad,
        "src_points_mask": src_pmask,
        "tgt_points_mask": tgt_pmask,
        "src_superpoint_index": s_idx,
        "tgt_superpoint_index": t_idx,
        "s_pcd": s_pcd,
        "t_pcd": t_pcd,
        "src_mask": s_valid,
        "tgt_mask": t_valid,
    }
    if transforms is None:
        return data
    R, t = transforms[:, :3, :3], transforms[:, :3, 3:]
    matches, coarse_flow = [], []
    for b in range(B):
        m, n = int(s_valid[b].sum()), int(t_valid[b].sum())
        moved = s_pcd[b, :m]
        if gt_flow is not None:
            flow = gt_flow[b].to(dtype)[s_idx[b, :m]]
            coarse_flow.append(flow)
            moved = moved + flow
        warped = moved @ R[b].T + t[b, :, 0]
        matches.append(mutual_nn_matches(warped, t_pcd[b, :n], match_radius))
    data.update(coarse_matches=matches, batched_rot=R.contiguous(), batched_trn=t.contiguous())
    if gt_flow is not None:
        data.update(coarse_flow=coarse_flow, sflow_list=list(gt_flow))
    return data


# ----- the host -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LepardHostConfig(Config):
    """Options of :class:`LepardHost`.

    d_model: feature width (divisible by 6 for the 3D rotary codes; d_model / n_heads even).
    n_heads, n_layers: the coarse transformer (alternating self and cross layers).
    knn: raw neighbours per superpoint in the encoder.
    input_features: "ppf" (rotation-invariant, default), "fpfh" (the "ppf" inputs plus each
        neighbour's FPFH descriptor, :func:`fpfh_descriptors`: rotation-invariant with a much
        wider context; needs open3d) or "xyz" (the neighbours' offsets scaled
        by the item's neighbourhood size: orientation-dependent).
    voxel_size: rotary voxel size in the data's units (about the superpoint spacing).
    position_frame: where the transformer's rotary codes are computed: "raw" (the data's own
        axes, as Lepard; codes change when a cloud rotates) or "pca" (each cloud in its own
        principal-axis frame, :func:`canonical_frame`: with the rotation-invariant "ppf"
        inputs the whole host is then invariant to a rotation of either cloud) or "local"
        (the "pca" codes in the self-attention layers only; the cross-attention layers compare
        features alone: two partial views have different principal axes, so codes that
        compare a position in one view's frame with a position in the other's pair up
        mirrored or misaligned points; also invariant).
    confidence_threshold: threshold of ``Matching.get_match`` (Lepard: 0.2).
    temperature: initial dual-softmax temperature; learn_temperature: make it a parameter.
    """

    d_model: int = 96
    n_heads: int = 4
    n_layers: int = 4
    knn: int = 16
    input_features: str = "ppf"
    voxel_size: float = 0.08
    position_frame: str = "raw"
    confidence_threshold: float = 0.2
    temperature: float = 0.5
    learn_temperature: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.d_model < 6 or self.d_model % 6:
            raise ValueError(f"d_model={self.d_model} must be a positive multiple of 6")
        if self.n_heads < 1 or self.d_model % self.n_heads or (self.d_model // self.n_heads) % 2:
            raise ValueError(
                f"d_model={self.d_model} must split into n_heads={self.n_heads} heads of even width"
            )
        if self.n_layers < 0 or self.knn < 1:
            raise ValueError("n_layers must be >= 0 and knn >= 1")
        if self.input_features not in INPUT_FEATURES:
            raise ValueError(
                f"input_features: expected one of {INPUT_FEATURES}, got {self.input_features!r}"
            )
        if self.position_frame not in POSITION_FRAMES:
            raise ValueError(
                f"position_frame: expected one of {POSITION_FRAMES}, got {self.position_frame!r}"
            )
        check_positive("voxel_size", self.voxel_size)
        check_positive("temperature", self.temperature)


class PointEncoder(nn.Module):
    """PointNet-style superpoint encoder over kNN neighbourhoods (the host's backbone).

    Args:
        d_model: output width.
        knn: neighbours per superpoint.
        input_features: "ppf" or "xyz" (see :class:`LepardHostConfig`).
    """

    def __init__(self, d_model: int, knn: int = 16, input_features: str = "ppf") -> None:
        super().__init__()
        if input_features not in INPUT_FEATURES:
            raise ValueError(
                f"input_features: expected one of {INPUT_FEATURES}, got {input_features!r}"
            )
        self.knn = knn
        self.input_features = input_features
        n_in = {"ppf": 7, "xyz": 4, "fpfh": 7 + FPFH_BINS}[input_features]
        self.mlp = nn.Sequential(
            nn.Linear(n_in, d_model), nn.ReLU(), nn.Linear(d_model, d_model), nn.ReLU(),
            nn.Linear(d_model, d_model),
        )  # fmt: skip
        self.out = nn.Linear(d_model, d_model)

    def forward(self, data: dict, phase: str = "coarse") -> tuple[Tensor, Tensor]:
        """Superpoint features of both clouds (Lepard's ``backbone(data, phase="coarse")``).

        Reads ``src_points``/``tgt_points`` (B, P, 3) with their masks and the superpoints
        ``s_pcd``/``t_pcd`` with ``src_mask``/``tgt_mask`` (see :func:`make_lepard_batch`).

        Returns:
            src_feats (B, M, d), tgt_feats (B, N, d); 0 at padded superpoints.
        """
        if phase != "coarse":
            raise ValueError(f"phase: this backbone has only the 'coarse' phase, got {phase!r}")
        f0 = self.encode(
            data["src_points"], data["src_points_mask"], data["s_pcd"], data["src_mask"],
            data.get("src_fpfh"),
        )  # fmt: skip
        f1 = self.encode(
            data["tgt_points"], data["tgt_points_mask"], data["t_pcd"], data["tgt_mask"],
            data.get("tgt_fpfh"),
        )  # fmt: skip
        return f0, f1

    def encode(
        self,
        points: Tensor,
        points_mask: Tensor,
        centres: Tensor,
        mask: Tensor,
        fpfh: Optional[Tensor] = None,
    ) -> Tensor:
        """(B, M, d) features of the superpoints ``centres`` (B, M, 3) in ``points`` (B, P, 3).

        ``fpfh``: (B, P, 33) precomputed :func:`fpfh_descriptors` of ``points`` (the batch
        keys ``src_fpfh`` / ``tgt_fpfh``, see :func:`add_fpfh`); None = computed here.
        """
        B, M, _ = centres.shape
        d = self.out.out_features
        if M == 0 or points.shape[1] == 0:
            return centres.new_zeros(B, M, d) + 0.0 * self.out.weight.sum()
        with torch.no_grad():
            inputs, valid = self.local_inputs(points, points_mask, centres, mask, fpfh)
        h = self.mlp(inputs.to(self.out.weight.dtype))
        h = h.masked_fill(~valid[..., None], float("-inf")).amax(2)  # max-pool the neighbours
        h = torch.where(mask[..., None], h, torch.zeros_like(h))
        h = _masked_standardise(h, mask[..., None], dim=1)  # across the item's superpoints
        return self.out(h) * mask[..., None].to(h.dtype)

    def local_inputs(
        self,
        points: Tensor,
        points_mask: Tensor,
        centres: Tensor,
        mask: Tensor,
        fpfh: Optional[Tensor] = None,
    ) -> tuple[Tensor, Tensor]:
        """Per-neighbour inputs (B, M, k, F) and their validity (B, M, k), standardised per item."""
        k = min(self.knn, points.shape[1])
        d2 = ((centres[:, :, None, :] - points[:, None, :, :]) ** 2).sum(-1)
        d2 = d2.masked_fill(~points_mask[:, None, :], float("inf"))
        near, idx = d2.topk(k, dim=2, largest=False)
        valid = torch.isfinite(near) & mask[..., None]
        nb = _gather(points, idx.reshape(idx.shape[0], -1)).reshape(*idx.shape, 3)
        off = (nb - centres[:, :, None, :]) * valid[..., None]
        w = valid[..., None].to(off.dtype)
        r = off.norm(dim=-1, keepdim=True)  # (B, M, k, 1)
        if self.input_features == "xyz":
            # one scale for the three axes keeps the offsets' geometry
            scale = _masked_mean(r * r, w, dims=(1, 2)).sqrt().clamp_min(1e-12)[:, None, None]
            return torch.cat([off, r], -1) / scale, valid
        count = w.sum(2, keepdim=True).clamp_min(1.0)
        mu = (off * w).sum(2, keepdim=True) / count  # (B, M, 1, 3)
        dev = (off - mu) * w
        cov = dev.transpose(2, 3) @ dev / count  # (B, M, 3, 3)
        eps = 1e-9 * (cov.diagonal(dim1=-2, dim2=-1).sum(-1) + 1e-12)
        evals, evecs = torch.linalg.eigh(
            cov + eps[..., None, None] * torch.eye(3, dtype=cov.dtype, device=cov.device)
        )
        normal, axis = evecs[..., 0], evecs[..., 2]  # smallest / largest spread
        u = off / r.clamp_min(1e-12)
        cos_n = (
            (u * normal[:, :, None, :]).sum(-1, keepdim=True).abs()
        )  # |.|: the sign is arbitrary
        cos_a = (u * axis[:, :, None, :]).sum(-1, keepdim=True).abs()
        spread = (off - mu).norm(dim=-1, keepdim=True)
        shape = evals.clamp_min(0) / evals.clamp_min(0).sum(-1, keepdim=True).clamp_min(1e-12)
        shape = shape[:, :, None, :].expand(-1, -1, k, -1)
        feats = torch.cat([r, cos_n, cos_a, spread, shape], -1) * w
        feats = _masked_standardise(feats, w.bool(), dim=(1, 2)) * w
        if self.input_features == "fpfh":
            if fpfh is None:
                fpfh = fpfh_descriptors(points, points_mask)  # (B, P, 33)
            check_tensor("fpfh", fpfh, (points.shape[0], points.shape[1], FPFH_BINS))
            nb_fpfh = _gather(fpfh, idx.reshape(idx.shape[0], -1)).reshape(*idx.shape, -1)
            feats = torch.cat([feats, nb_fpfh.to(feats.dtype) * w], -1)
        return feats, valid


class CoarseTransformer(nn.Module):
    """Interleaved self/cross attention with rotary volumetric codes (Lepard's interface).

    Args:
        d_model, n_heads, n_layers: the transformer.
        voxel_size: rotary voxel size in the data's units.
    """

    def __init__(
        self, d_model: int, n_heads: int, n_layers: int, voxel_size: float, frame: str = "raw"
    ) -> None:
        super().__init__()
        if frame not in POSITION_FRAMES:
            raise ValueError(f"frame: expected one of {POSITION_FRAMES}, got {frame!r}")
        self.d_model = d_model
        self.voxel_size = check_positive("voxel_size", voxel_size)
        self.frame = frame
        self.layers = InterleavedTransformer(
            d_model, n_heads, n_layers, cross_positions=frame != "local"
        )

    def forward(
        self,
        src_feat: Tensor,
        tgt_feat: Tensor,
        s_pcd: Tensor,
        t_pcd: Tensor,
        src_mask: Tensor,
        tgt_mask: Tensor,
        data: dict,
        T: Optional[tuple[Tensor, Tensor]] = None,
        timers: Any = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Lepard's ``RepositioningTransformer.forward``.

        Args:
            src_feat: (B, M, d); tgt_feat: (B, N, d).
            s_pcd: (B, M, 3); t_pcd: (B, N, 3) superpoints.
            src_mask: (B, M) bool; tgt_mask: (B, N) bool.
            data: the batch dict (unused; kept for the signature).
            T: optional (R (B, 3, 3), t (B, 3, 1)): the source is first moved by it and both
                codes share the target centroid as origin; without it each cloud is centred on
                its own centroid.
            timers: unused (Lepard's profiling hook).

        Returns:
            (src_feat (B, M, d), tgt_feat (B, N, d), src_pe (B, M, d, 2), tgt_pe (B, N, d, 2)).
        """
        src_pos = s_pcd
        if T is not None:
            R, t = T
            src_pos = s_pcd @ R.transpose(1, 2) + t.transpose(1, 2)
        elif self.frame in ("pca", "local"):  # each cloud in its own principal-axis frame
            src_pos, t_pcd = canonical_frame(s_pcd, src_mask), canonical_frame(t_pcd, tgt_mask)
        origin1 = _masked_centroid(t_pcd, tgt_mask)
        origin0 = origin1 if T is not None else _masked_centroid(src_pos, src_mask)
        src_pe = rotary_3d(src_pos, self.d_model, self.voxel_size, origin0).to(src_feat.dtype)
        tgt_pe = rotary_3d(t_pcd, self.d_model, self.voxel_size, origin1).to(tgt_feat.dtype)
        src_feat, tgt_feat = self.layers(src_feat, tgt_feat, src_mask, tgt_mask, src_pe, tgt_pe)
        return src_feat, tgt_feat, src_pe, tgt_pe


class Matching(nn.Module):
    """Dual-softmax coarse matcher with Lepard's ``Matching`` interface.

    Args:
        d_model: feature width.
        confidence_threshold: threshold of :meth:`get_match` in ``forward`` (Lepard: 0.2).
        temperature: initial dual-softmax temperature (0.5: a feasibility run learned nothing
            from 0.1).
        learn_temperature: learn the (log) temperature.
    """

    def __init__(
        self,
        d_model: int,
        confidence_threshold: float = 0.2,
        temperature: float = 0.5,
        learn_temperature: bool = True,
    ) -> None:
        super().__init__()
        self.match_type = "dual_softmax"
        self.confidence_threshold = float(confidence_threshold)
        # one projection for both sides: the two clouds play the same role (siamese)
        self.proj = nn.Linear(d_model, d_model, bias=False)
        log_t = torch.tensor(math.log(check_positive("temperature", temperature)))
        if learn_temperature:
            self.log_temperature = nn.Parameter(log_t)
        else:
            self.register_buffer("log_temperature", log_t)

    @property
    def temperature(self) -> Tensor:
        return self.log_temperature.exp()

    @staticmethod
    @torch.no_grad()
    def get_match(conf_matrix: Tensor, thr: float, mutual: bool = True):
        """Matches above ``thr`` (mutual row and column maxima with ``mutual``).

        Args:
            conf_matrix: (B, M, N).
            thr: keep entries strictly above it.
            mutual: keep only mutual nearest neighbours.

        Returns:
            (index (K, 3) int64 ``[b, src, tgt]``, mconf (K,), mask (B, M, N) bool), as Lepard.
        """
        mask = conf_matrix > thr
        if mutual and conf_matrix.numel():
            mask = mask & (conf_matrix == conf_matrix.amax(2, keepdim=True))
            mask = mask & (conf_matrix == conf_matrix.amax(1, keepdim=True))
        index = mask.nonzero()
        mconf = conf_matrix[index[:, 0], index[:, 1], index[:, 2]]
        return index, mconf, mask

    def forward(
        self,
        src_feats: Tensor,
        tgt_feats: Tensor,
        src_pe: Optional[Tensor],
        tgt_pe: Optional[Tensor],
        src_mask: Optional[Tensor],
        tgt_mask: Optional[Tensor],
        data: dict,
        pe_type: str = "rotary",
    ) -> tuple[Tensor, Tensor]:
        """Lepard's ``Matching.forward``.

        Args:
            src_feats: (B, M, d); tgt_feats: (B, N, d).
            src_pe, tgt_pe: rotary codes (B, L, d, 2); not used here (the transformer used them:
                Lepard's "entangled" setting).
            src_mask: (B, M) bool; tgt_mask: (B, N) bool; None = all valid.
            data: the batch dict (unused).
            pe_type: Lepard's positional-code type (accepted for the signature).

        Returns:
            conf_matrix (B, M, N) (0 at invalid entries), coarse_match (K, 3) int64.
        """
        f0, f1 = self.proj(src_feats), self.proj(tgt_feats)
        logits = f0 @ f1.transpose(1, 2) / (math.sqrt(f0.shape[-1]) * self.temperature)
        conf_matrix = dual_softmax(logits, src_mask, tgt_mask, temperature=1.0)
        coarse_match, _, _ = self.get_match(conf_matrix, self.confidence_threshold)
        return conf_matrix, coarse_match


class SoftProcrustes(nn.Module):
    """Weighted rigid fit from a matching matrix (Lepard's ``SoftProcrustesLayer`` interface).

    Each valid source superpoint i is paired with its soft partner ``sum_j p_ij y_j / m_i`` with
    weight ``m_i = sum_j p_ij``.
    """

    def forward(
        self, conf_matrix: Tensor, src_pcd: Tensor, tgt_pcd: Tensor, src_mask: Tensor,
        tgt_mask: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
        """Returns (R (B, 3, 3), t (B, 3, 1), R, t, degenerate (B,) bool, solution_mask (B,)).

        Lepard returns the condition number in the fifth slot; here it is the degeneracy flag of
        :func:`~diffreg_plugin.geometry.weighted_procrustes` and ``solution_mask = ~degenerate``.
        """
        p = conf_matrix.masked_fill(~(src_mask[:, :, None] & tgt_mask[:, None, :]), 0.0)
        mass = p.sum(2)
        partner = (p @ tgt_pcd.to(p.dtype)) / mass.clamp_min(1e-12)[..., None]
        R, t, degenerate = weighted_procrustes(src_pcd.to(p.dtype), partner, mass, src_mask)
        t = t[..., None]
        return R, t, R, t, degenerate, ~degenerate


class LepardHost(nn.Module):
    """The reference Lepard-style pipeline (see the module docstring).

    Args:
        config: a :class:`LepardHostConfig` (default: its defaults).
        **overrides: options of the config, e.g. ``LepardHost(d_model=48, n_layers=2)``.
    """

    def __init__(self, config: Optional[LepardHostConfig] = None, **overrides: Any) -> None:
        super().__init__()
        config = config if config is not None else LepardHostConfig()
        if not isinstance(config, LepardHostConfig):
            raise TypeError(f"config: expected LepardHostConfig, got {type(config).__name__}")
        self.config = config.replace(**overrides) if overrides else config
        cfg = self.config
        self.pe_type = "rotary"
        self.backbone = PointEncoder(cfg.d_model, cfg.knn, cfg.input_features)
        self.coarse_transformer = CoarseTransformer(
            cfg.d_model, cfg.n_heads, cfg.n_layers, cfg.voxel_size, cfg.position_frame
        )
        self.coarse_matching = Matching(
            cfg.d_model, cfg.confidence_threshold, cfg.temperature, cfg.learn_temperature
        )
        self.soft_procrustes = SoftProcrustes()

    def forward(self, data: dict, timers: Any = None) -> dict:
        """Lepard's ``Pipeline.forward``: writes the results into ``data`` and returns it.

        Args:
            data: a batch from :func:`make_lepard_batch`.
            timers: unused (Lepard's profiling hook).

        Returns:
            ``data`` with ``conf_matrix_pred`` (B, M, N), ``coarse_match_pred`` (K, 3),
            ``R_s2t_pred`` (B, 3, 3), ``t_s2t_pred`` (B, 3, 1).
        """
        for key in ("s_pcd", "t_pcd", "src_mask", "tgt_mask", "src_points", "tgt_points"):
            if key not in data:
                raise KeyError(f"data[{key!r}] is missing; build the batch with make_lepard_batch")
        src_feats, tgt_feats = self.backbone(data, phase="coarse")
        s_pcd, t_pcd = data["s_pcd"], data["t_pcd"]
        src_mask, tgt_mask = data["src_mask"], data["tgt_mask"]
        data.update({"s_pcd": s_pcd, "t_pcd": t_pcd})
        src_feats, tgt_feats, src_pe, tgt_pe = self.coarse_transformer(
            src_feats, tgt_feats, s_pcd, t_pcd, src_mask, tgt_mask, data, timers=timers
        )
        conf_matrix_pred, coarse_match_pred = self.coarse_matching(
            src_feats, tgt_feats, src_pe, tgt_pe, src_mask, tgt_mask, data, pe_type=self.pe_type
        )
        data.update({"conf_matrix_pred": conf_matrix_pred, "coarse_match_pred": coarse_match_pred})
        R, t, _, _, _, _ = self.soft_procrustes(conf_matrix_pred, s_pcd, t_pcd, src_mask, tgt_mask)
        data.update({"R_s2t_pred": R, "t_s2t_pred": t})
        return data


class LepardHostLoss(nn.Module):
    """Lepard's ``MatchMotionLoss`` interface: ``forward(data) -> {'loss': ..., ...}``.

    The focal loss (:func:`~diffreg_plugin.losses.focal_loss`, mean over true matches plus mean
    over the other valid pairs) of ``data['conf_matrix_pred']`` against ``data['coarse_matches']``,
    plus, with ``motion_weight > 0``, Lepard's L1 loss of the predicted rigid flow of the matched
    source superpoints (needs ``batched_rot`` / ``batched_trn``), applied once the match recall
    exceeds 1 %, as in Lepard.

    Args:
        focal_alpha, focal_gamma: the focal loss's constants (Lepard: 0.25, 2).
        match_weight: weight of the focal term.
        motion_weight: weight of the motion term (0 = off).
    """

    def __init__(
        self,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        match_weight: float = 1.0,
        motion_weight: float = 0.0,
    ) -> None:
        super().__init__()
        self.focal_alpha = float(focal_alpha)
        self.focal_gamma = float(focal_gamma)
        self.mat_w = float(match_weight)
        self.mot_w = float(motion_weight)

    def forward(self, data: dict) -> dict:
        """Returns ``{'focal_coarse', 'recall_coarse', 'precision_coarse', 'loss'}`` (scalars)."""
        loss_info: dict = {}
        loss = self.coarse_loss(data, loss_info)
        loss_info["loss"] = loss
        return loss_info

    def coarse_loss(self, data: dict, loss_info: dict) -> Tensor:
        """The total loss; fills ``loss_info`` with the detached terms."""
        if "coarse_matches" not in data:
            raise KeyError("data['coarse_matches'] is missing: the loss needs the ground truth")
        conf = data["conf_matrix_pred"]
        src_mask, tgt_mask = data["src_mask"], data["tgt_mask"]
        B, M, N = conf.shape
        gt = coarse_matches_to_matrix(data["coarse_matches"], B, M, N, conf.device)
        data["conf_matrix_gt"] = gt
        focal = focal_loss(
            conf, gt, src_mask, tgt_mask, alpha=self.focal_alpha, gamma=self.focal_gamma
        )
        recall, precision = self.match_recall(gt, data["coarse_match_pred"])
        loss_info.update(
            focal_coarse=focal.detach(), recall_coarse=recall, precision_coarse=precision
        )
        loss = self.mat_w * focal
        if self.mot_w > 0 and bool(recall > 0.01) and "batched_rot" in data:
            s = data["s_pcd"]
            matched = gt.any(2) & src_mask  # source superpoints in the overlap
            flow_pred = s @ data["R_s2t_pred"].transpose(1, 2) + data["t_s2t_pred"].transpose(1, 2)
            flow_gt = s @ data["batched_rot"].transpose(1, 2) + data["batched_trn"].transpose(1, 2)
            err = (flow_pred - flow_gt).abs().sum(-1)[matched]
            if err.numel():
                loss = loss + self.mot_w * err.mean()
        return loss

    @staticmethod
    def match_recall(conf_matrix_gt: Tensor, match_pred: Tensor) -> tuple[Tensor, Tensor]:
        """Recall and precision (0-dim tensors) of the predicted matches (K, 3) against the GT."""
        hit = conf_matrix_gt[match_pred[:, 0], match_pred[:, 1], match_pred[:, 2]]
        n_gt = conf_matrix_gt.sum()
        tp = hit.sum().to(torch.float32)
        recall = tp / n_gt.clamp_min(1).to(torch.float32)
        precision = tp / max(len(match_pred), 1)
        return recall, precision


# ----- helpers ------------------------------------------------------------------------------------
def _check_cloud_list(name: str, clouds: object) -> int:
    if isinstance(clouds, Tensor) or not isinstance(clouds, Sequence):
        raise TypeError(f"{name}: expected a list of (P, 3) tensors, got {type(clouds).__name__}")
    for b, pts in enumerate(clouds):
        check_tensor(f"{name}[{b}]", pts, (None, 3), floating=True, finite=True)
    return len(clouds)


def _check_transforms(
    gt_transform: object, B: int, dtype: torch.dtype, device: torch.device
) -> Optional[Tensor]:
    if gt_transform is None:
        return None
    if isinstance(gt_transform, Tensor):
        T = gt_transform
    elif isinstance(gt_transform, Sequence) and len(gt_transform) == B:
        for b, item in enumerate(gt_transform):
            check_tensor(f"gt_transform[{b}]", item, (4, 4), floating=True, finite=True)
        T = torch.stack(list(gt_transform)) if B else torch.zeros(0, 4, 4)
    else:
        raise TypeError(f"gt_transform: expected a (B, 4, 4) tensor or {B} tensors (4, 4)")
    check_tensor("gt_transform", T, (B, 4, 4), floating=True, finite=True)
    return T.to(dtype=dtype, device=device)


def _pad(
    clouds: Sequence[Tensor], dtype: torch.dtype, device: torch.device
) -> tuple[Tensor, Tensor]:
    B = len(clouds)
    P = max((c.shape[0] for c in clouds), default=0)
    out = torch.zeros(B, P, 3, dtype=dtype, device=device)
    mask = torch.zeros(B, P, dtype=torch.bool, device=device)
    for b, c in enumerate(clouds):
        out[b, : c.shape[0]] = c.to(dtype=dtype, device=device)
        mask[b, : c.shape[0]] = True
    return out, mask


def _gather(points: Tensor, index: Tensor) -> Tensor:
    """points (B, P, C), index (B, K) -> (B, K, C)."""
    return points.gather(1, index[..., None].expand(-1, -1, points.shape[-1]))


def _masked_mean(x: Tensor, w: Tensor, dims: Any) -> Tensor:
    return (x * w).sum(dims) / w.expand_as(x).sum(dims).clamp_min(1.0)


def _masked_standardise(x: Tensor, valid: Tensor, dim: Any, eps: float = 1e-5) -> Tensor:
    """Zero mean, unit variance per channel over the valid entries along ``dim`` (per item)."""
    w = valid.to(x.dtype)
    count = w.expand_as(x).sum(dim, keepdim=True).clamp_min(1.0)
    mean = (x * w).sum(dim, keepdim=True) / count
    var = (((x - mean) * w) ** 2).sum(dim, keepdim=True) / count
    return (x - mean) * torch.rsqrt(var + eps)


#: Bins of an FPFH descriptor (3 angle histograms of 11 bins).
FPFH_BINS = 33


def fpfh_descriptors(
    points: Tensor, mask: Tensor, normal_radius: float = 0.06, feature_radius: float = 0.15
) -> Tensor:
    """Open3D's FPFH descriptor of every valid point (rotation-invariant local geometry).

    Normals within ``normal_radius`` (up to 30 neighbours), FPFH within ``feature_radius`` (up
    to 100 neighbours), the radii in the points' units (the defaults are Open3D's recipe, 2 and 5
    voxels, at the benchmark's FPFH voxel of 0.03 object diameters). The normals point toward
    the cloud's centroid, so a rotation of the cloud leaves the descriptors unchanged (up to
    Open3D's float rounding). Each 11-bin histogram is scaled to sum to 1 (0 for a point with
    no neighbour). Computed on the CPU without gradient.

    Args:
        points: (B, P, 3). mask: (B, P) bool, True = valid.

    Returns:
        (B, P, 33) float32 on ``points``' device; 0 at invalid points.

    Raises:
        ImportError: when open3d is missing (says what to install).
    """
    try:
        import open3d as o3d
    except ImportError as err:
        raise ImportError(
            "input_features='fpfh' needs open3d: install the 'bench3d' extra or open3d-cpu "
            f"(on Debian open3d also needs the system library libusb-1.0-0) ({err})"
        ) from err
    B, P, _ = points.shape
    out = torch.zeros(B, P, FPFH_BINS)
    normal = o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30)
    feature = o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius, max_nn=100)
    for b in range(B):
        keep = mask[b].cpu()
        if int(keep.sum()) < 3:
            continue
        xyz = points[b].detach().cpu().double()[keep].numpy()
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        cloud.estimate_normals(normal)
        # Toward the centroid: a sign that turns with the cloud (Open3D's default sign does not,
        # and FPFH changes with the normals' signs).
        cloud.orient_normals_towards_camera_location(xyz.mean(0))
        hist = torch.from_numpy(
            np.array(o3d.pipelines.registration.compute_fpfh_feature(cloud, feature).data).T
        ).float()  # (P_b, 33)
        hist = hist.reshape(-1, 3, 11)
        hist = hist / hist.sum(-1, keepdim=True).clamp_min(1e-12)
        out[b, keep] = hist.reshape(-1, FPFH_BINS)
    return out.to(points.device)


def add_fpfh(data: dict) -> dict:
    """A copy of a :func:`make_lepard_batch` dict with ``src_fpfh`` / ``tgt_fpfh`` (B, P, 33):
    the "fpfh" host then reads them instead of recomputing them at every forward pass."""
    out = dict(data)
    out["src_fpfh"] = fpfh_descriptors(data["src_points"], data["src_points_mask"])
    out["tgt_fpfh"] = fpfh_descriptors(data["tgt_points"], data["tgt_points_mask"])
    return out


def canonical_frame(points: Tensor, mask: Tensor) -> Tensor:
    """Each item's points in its own principal-axis frame: a rotation-invariant layout.

    The valid points are centred on their centroid and expressed in the eigenvectors of their
    covariance (largest variance first); each axis is signed so that the third moment along it
    is positive, and the last axis completes a right-handed frame. A rotation (and translation)
    of an item leaves the result unchanged, except where two variances tie or a third moment
    vanishes (symmetric shapes), where the axes are not determined.

    Args:
        points: (B, L, 3). mask: (B, L) bool, True = valid.

    Returns:
        (B, L, 3) in the points' dtype; invalid points are mapped like the valid ones.
    """
    dtype = points.dtype
    x = points.double()
    w = mask[..., None].double()
    centred = x - (x * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1.0)
    cov = (centred * w).transpose(1, 2) @ centred / w.sum(1)[..., None].clamp_min(1.0)
    _, vectors = torch.linalg.eigh(cov)  # ascending eigenvalues
    axes = vectors.flip(-1)  # (B, 3, 3): columns = axes, largest variance first
    local = centred @ axes
    skew = ((local**3) * w).sum(1)  # (B, 3)
    sign = torch.where(skew < 0, -1.0, 1.0).to(axes.dtype)
    axes = axes * sign[:, None, :]
    axes[..., 2] = torch.linalg.cross(axes[..., 0], axes[..., 1])  # right-handed
    return (centred @ axes).to(dtype)


def _masked_centroid(points: Tensor, mask: Tensor) -> Tensor:
    """(B, 3) mean of the valid points (0 for an item without any)."""
    w = mask[..., None].to(points.dtype)
    return (points * w).sum(1) / w.sum(1).clamp_min(1.0)
