"""A small stand-in for Efficient LoFTR (zju3dv/EfficientLoFTR) with the real calling conventions.

The module names, forward signatures, the order of the stages and the keys of the batch dict are
those of the real code; the layers are tiny (written for these tests, not copied):

- :class:`LoFTR` ``forward(data)``: backbone -> ``loftr_coarse(feat_c0, feat_c1, mask_c0,
  mask_c1)`` on (N, C, h, w) maps -> flatten -> ``coarse_matching(feat_c0, feat_c1, data,
  mask_c0=, mask_c1=)`` -> features / sqrt(C) -> ``fine_preprocess(feat_c0, feat_c1, data)`` ->
  ``fine_matching(feat_f0_unfold, feat_f1_unfold, data)``. Returns None; everything is in ``data``.
- :class:`CoarseMatching` with ``get_coarse_match(conf_matrix, data)`` (threshold, border
  removal, mutual nearest neighbour, training padding with ground-truth matches).
- :func:`spvs_coarse` / :func:`compute_supervision_coarse` (warps the coarse grid with a
  homography ``data['H_0to1']`` or the identity, keeps mutual nearest cells) and
  :func:`spvs_fine` / :func:`compute_supervision_fine`.
- :class:`LoFTRLoss` ``forward(data)``: writes ``data['loss']`` and ``data['loss_scalars']``.
- :func:`make_pair` (a textured image and a shifted crop of it) and :func:`training_step`
  (the order of ELoFTR's Lightning ``training_step``).
"""

from __future__ import annotations

import copy
import math
from typing import Any, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

INF = 1e9

DEFAULT_CONFIG: dict[str, Any] = {
    "resolution": (8, 2),  # coarse and fine strides
    "coarse_dim": 32,
    "fine_dim": 8,
    "match_coarse": {
        "thr": 0.2,
        "border_rm": 2,
        "dsmax_temperature": 0.1,
        "skip_softmax": False,
        "fp16matmul": False,
        "train_coarse_percent": 0.2,
        "train_pad_num_gt_min": 4,
    },
    "loss": {"coarse_weight": 1.0, "fine_weight": 1.0, "focal_alpha": 0.25, "focal_gamma": 2.0},
}


def make_config(**match_coarse: Any) -> dict:
    """A copy of DEFAULT_CONFIG with some ``match_coarse`` options changed."""
    config = copy.deepcopy(DEFAULT_CONFIG)
    config["match_coarse"].update(match_coarse)
    return config


# ----- the stages ------------------------------------------------------------------------------
class Backbone(nn.Module):
    """Image (N, 1, H, W) -> {'feats_c' (1/8), 'feats_x2' (1/2), 'feats_x1' (1/1)}."""

    def __init__(self, config: dict) -> None:
        super().__init__()
        fine, coarse = config["fine_dim"], config["coarse_dim"]
        self.layer0 = nn.Conv2d(1, 4, 3, padding=1)
        self.layer1 = nn.Conv2d(4, fine, 3, stride=2, padding=1)
        self.layer2 = nn.Conv2d(fine, 16, 3, stride=2, padding=1)
        self.layer3 = nn.Conv2d(16, coarse, 3, stride=2, padding=1)

    def forward(self, x: Tensor) -> dict:
        x1 = F.relu(self.layer0(x))
        x2 = F.relu(self.layer1(x1))
        c = self.layer3(F.relu(self.layer2(x2)))
        c = F.instance_norm(c)  # standardised per channel: distinct cells, peaked scores
        return {"feats_c": c, "feats_x2": x2, "feats_x1": x1}


class _Attention(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, source: Tensor, source_mask: Optional[Tensor]) -> Tensor:
        scores = self.q(x) @ self.k(source).transpose(1, 2) / math.sqrt(x.shape[-1])
        if source_mask is not None:
            scores = scores.masked_fill(~source_mask[:, None, :], -INF)
        return x + self.norm(scores.softmax(-1) @ self.v(source))


class LocalFeatureTransformer(nn.Module):
    """One self and one cross layer on coarse maps (N, C, h, w); masks (N, h, w)."""

    def __init__(self, config: dict) -> None:
        super().__init__()
        dim = config["coarse_dim"]
        self.self_attn = _Attention(dim)
        self.cross_attn = _Attention(dim)

    def forward(self, feat0, feat1, mask0=None, mask1=None, data=None):
        n, c, h0, w0 = feat0.shape
        h1, w1 = feat1.shape[2:]
        x0, x1 = feat0.flatten(2).transpose(1, 2), feat1.flatten(2).transpose(1, 2)
        m0 = mask0.reshape(n, -1).bool() if mask0 is not None else None
        m1 = mask1.reshape(n, -1).bool() if mask1 is not None else None
        x0, x1 = self.self_attn(x0, x0, m0), self.self_attn(x1, x1, m1)
        x0, x1 = self.cross_attn(x0, x1, m1), self.cross_attn(x1, x0, m0)
        return (x0.transpose(1, 2).reshape(n, c, h0, w0), x1.transpose(1, 2).reshape(n, c, h1, w1))


def _off_border(
    n: int, hw: tuple, border: int, mask: Optional[Tensor], device: torch.device
) -> Tensor:
    """(n, h * w) bool: cells at least ``border`` cells inside the (valid part of the) grid."""
    h, w = int(hw[0]), int(hw[1])
    rows = torch.arange(h, device=device).view(1, h, 1)
    cols = torch.arange(w, device=device).view(1, 1, w)
    if mask is None:
        h_end = torch.full((n, 1, 1), h, device=device)
        w_end = torch.full((n, 1, 1), w, device=device)
    else:  # valid region = top-left rectangle of the padding mask
        m = mask.reshape(n, h, w).bool()
        h_end = m.sum(1).amax(-1).view(n, 1, 1)
        w_end = m.sum(2).amax(-1).view(n, 1, 1)
    if border <= 0:
        keep = torch.ones(n, h, w, dtype=torch.bool, device=device)
    else:
        keep = (rows >= border) & (cols >= border) & (rows < h_end - border)
        keep = keep & (cols < w_end - border)
    return keep.expand(n, h, w).reshape(n, h * w)


class CoarseMatching(nn.Module):
    """ELoFTR's coarse matching: dual-softmax (or raw logits with ``skip_softmax``)."""

    def __init__(self, config: dict) -> None:
        super().__init__()
        self.config = config
        self.thr = config["thr"]
        self.border_rm = config["border_rm"]
        self.temperature = config["dsmax_temperature"]
        self.skip_softmax = config["skip_softmax"]
        self.fp16matmul = config["fp16matmul"]
        self.train_coarse_percent = config["train_coarse_percent"]
        self.train_pad_num_gt_min = config["train_pad_num_gt_min"]

    def forward(self, feat_c0, feat_c1, data, mask_c0=None, mask_c1=None):
        """Writes ``data['conf_matrix']`` (N, L, S) and the coarse matches; returns None.

        Args:
            feat_c0: (N, L, C). feat_c1: (N, S, C).
            data: the batch dict.
            mask_c0: (N, L), optional. mask_c1: (N, S), optional.
        """
        feat_c0 = feat_c0 / feat_c0.shape[-1] ** 0.5
        feat_c1 = feat_c1 / feat_c1.shape[-1] ** 0.5
        sim = torch.einsum("nlc,nsc->nls", feat_c0, feat_c1) / self.temperature
        if mask_c0 is not None:
            valid = mask_c0[..., None].bool() & mask_c1[:, None].bool()
            sim = sim.masked_fill(~valid, -INF)
        conf = sim if self.skip_softmax else F.softmax(sim, 1) * F.softmax(sim, 2)
        data.update({"conf_matrix": conf})
        data.update(**self.get_coarse_match(conf, data))

    @torch.no_grad()
    def get_coarse_match(self, conf_matrix: Tensor, data: dict) -> dict:
        """Mutual nearest neighbours above ``thr``, off the border; coarse keypoints in pixels.

        Args:
            conf_matrix: (N, L, S).
            data: with 'hw0_i', 'hw0_c', 'hw1_c' (and 'mask0'/'mask1', 'scale0'/'scale1',
                'spv_*_ids' in training).

        Returns:
            dict with b_ids, i_ids, j_ids (M'), m_bids, mkpts0_c, mkpts1_c (M, 2), mconf (M,).
        """
        device = conf_matrix.device
        n = conf_matrix.shape[0]
        pad0, pad1 = (data["mask0"], data["mask1"]) if "mask0" in data else (None, None)
        keep0 = _off_border(n, data["hw0_c"], self.border_rm, pad0, device)
        keep1 = _off_border(n, data["hw1_c"], self.border_rm, pad1, device)
        mask = (conf_matrix > self.thr) & keep0[:, :, None] & keep1[:, None, :]
        mask = mask & (conf_matrix == conf_matrix.amax(2, keepdim=True))
        mask = mask & (conf_matrix == conf_matrix.amax(1, keepdim=True))
        mask_v, all_j_ids = mask.max(dim=2)
        b_ids, i_ids = torch.where(mask_v)
        j_ids = all_j_ids[b_ids, i_ids]
        mconf = conf_matrix[b_ids, i_ids, j_ids]

        if self.training:  # pad the predictions with ground-truth matches for the fine stage
            if "mask0" not in data:
                max_candidates = n * max(conf_matrix.shape[1], conf_matrix.shape[2])
            else:
                m0, m1 = data["mask0"].reshape(n, -1), data["mask1"].reshape(n, -1)
                max_candidates = int(torch.minimum(m0.sum(1), m1.sum(1)).sum())
            num_train = int(max_candidates * self.train_coarse_percent)
            num_pred = len(b_ids)
            if self.train_pad_num_gt_min >= num_train:
                raise ValueError("train_pad_num_gt_min must be below the number of train matches")
            if num_pred <= num_train - self.train_pad_num_gt_min:
                pred = torch.arange(num_pred, device=device)
            else:
                pred = torch.randint(
                    num_pred, (num_train - self.train_pad_num_gt_min,), device=device
                )
            n_gt = len(data["spv_b_ids"])
            gt = torch.randint(
                n_gt, (max(num_train - num_pred, self.train_pad_num_gt_min),), device=device
            )
            mconf_gt = torch.zeros(n_gt, device=device, dtype=mconf.dtype)
            b_ids = torch.cat([b_ids[pred], data["spv_b_ids"][gt]])
            i_ids = torch.cat([i_ids[pred], data["spv_i_ids"][gt]])
            j_ids = torch.cat([j_ids[pred], data["spv_j_ids"][gt]])
            mconf = torch.cat([mconf[pred], mconf_gt[gt]])

        scale = data["hw0_i"][0] / data["hw0_c"][0]
        scale0 = scale * data["scale0"][b_ids] if "scale0" in data else scale
        scale1 = scale * data["scale1"][b_ids] if "scale1" in data else scale
        w0, w1 = data["hw0_c"][1], data["hw1_c"][1]
        mkpts0_c = torch.stack([i_ids % w0, i_ids // w0], dim=1) * scale0
        mkpts1_c = torch.stack([j_ids % w1, j_ids // w1], dim=1) * scale1
        predicted = mconf != 0  # mconf == 0: ground-truth pads
        return {
            "b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids, "m_bids": b_ids[predicted],
            "mkpts0_c": mkpts0_c[predicted], "mkpts1_c": mkpts1_c[predicted],
            "mconf": mconf[predicted],
        }  # fmt: skip


class FinePreprocess(nn.Module):
    """Windows of the 1/2 features under each coarse match, plus the coarse feature."""

    def __init__(self, config: dict) -> None:
        super().__init__()
        self.window = config["resolution"][0] // config["resolution"][1]
        self.down = nn.Linear(config["coarse_dim"], config["fine_dim"])
        self.fine_dim = config["fine_dim"]

    def forward(self, feat_c0: Tensor, feat_c1: Tensor, data: dict) -> tuple[Tensor, Tensor]:
        """Returns (feat_f0_unfold, feat_f1_unfold), each (M, W * W, C_f)."""
        W, C = self.window, self.fine_dim
        b, i, j = data["b_ids"], data["i_ids"], data["j_ids"]
        if b.numel() == 0:
            empty = feat_c0.new_zeros(0, W * W, C)
            return empty, empty.clone()
        if "feats_x2" in data:
            f0, f1 = data["feats_x2"].split(data["bs"])
        else:
            f0, f1 = data["feats_x2_0"], data["feats_x2_1"]
        u0 = F.unfold(f0, W, stride=W).view(f0.shape[0], C, W * W, -1).permute(0, 3, 2, 1)
        u1 = F.unfold(f1, W, stride=W).view(f1.shape[0], C, W * W, -1).permute(0, 3, 2, 1)
        w0 = u0[b, i] + self.down(feat_c0[b, i])[:, None]
        w1 = u1[b, j] + self.down(feat_c1[b, j])[:, None]
        return w0, w1


class FineMatching(nn.Module):
    """Soft-argmax of the centre feature of window 0 over window 1; refines ``mkpts1_c``."""

    def __init__(self, config: dict) -> None:
        super().__init__()
        self.stride_f = config["resolution"][1]

    def forward(self, feat_0: Tensor, feat_1: Tensor, data: dict) -> None:
        """feat_0, feat_1: the fine windows (M, W * W, C); writes expec_f and mkpts0/1_f."""
        feat_f0_unfold, feat_f1_unfold = feat_0, feat_1
        M, WW, C = feat_f0_unfold.shape
        W = int(math.isqrt(WW))
        if M == 0:
            data.update({"expec_f": feat_f0_unfold.new_zeros(0, 2)})
            data.update({"mkpts0_f": data["mkpts0_c"], "mkpts1_f": data["mkpts1_c"]})
            return
        centre = feat_f0_unfold[:, WW // 2]
        heat = torch.einsum("mc,mrc->mr", centre, feat_f1_unfold) / math.sqrt(C)
        heat = heat.softmax(-1).view(M, W, W)
        grid = torch.linspace(-1.0, 1.0, W, device=heat.device, dtype=heat.dtype)
        expec = torch.stack([(heat.sum(1) * grid).sum(-1), (heat.sum(2) * grid).sum(-1)], -1)
        data.update({"expec_f": expec})
        scale1 = (
            self.stride_f * data["scale1"][data["b_ids"]] if "scale0" in data else self.stride_f
        )
        offset = (expec * (W // 2) * scale1)[: len(data["mconf"])]
        data.update({"mkpts0_f": data["mkpts0_c"], "mkpts1_f": data["mkpts1_c"] + offset})


class LoFTR(nn.Module):
    """The top module, ``forward(data)`` in the real order; returns None."""

    def __init__(self, config: Optional[dict] = None) -> None:
        super().__init__()
        self.config = copy.deepcopy(DEFAULT_CONFIG if config is None else config)
        self.backbone = Backbone(self.config)
        self.loftr_coarse = LocalFeatureTransformer(self.config)
        self.coarse_matching = CoarseMatching(self.config["match_coarse"])
        self.fine_preprocess = FinePreprocess(self.config)
        self.fine_matching = FineMatching(self.config)

    def forward(self, data: dict) -> None:
        data.update(
            {
                "bs": data["image0"].size(0),
                "hw0_i": data["image0"].shape[2:],
                "hw1_i": data["image1"].shape[2:],
            }
        )
        if data["hw0_i"] == data["hw1_i"]:
            ret = self.backbone(torch.cat([data["image0"], data["image1"]], dim=0))
            feat_c0, feat_c1 = ret["feats_c"].split(data["bs"])
            data.update({"feats_x2": ret["feats_x2"], "feats_x1": ret["feats_x1"]})
        else:
            ret0, ret1 = self.backbone(data["image0"]), self.backbone(data["image1"])
            feat_c0, feat_c1 = ret0["feats_c"], ret1["feats_c"]
            data.update({"feats_x2_0": ret0["feats_x2"], "feats_x1_0": ret0["feats_x1"]})
            data.update({"feats_x2_1": ret1["feats_x2"], "feats_x1_1": ret1["feats_x1"]})
        mul = self.config["resolution"][0] // self.config["resolution"][1]
        data.update(
            {
                "hw0_c": feat_c0.shape[2:],
                "hw1_c": feat_c1.shape[2:],
                "hw0_f": [feat_c0.shape[2] * mul, feat_c0.shape[3] * mul],
                "hw1_f": [feat_c1.shape[2] * mul, feat_c1.shape[3] * mul],
            }
        )
        mask_c0 = mask_c1 = None
        if "mask0" in data:
            mask_c0, mask_c1 = data["mask0"], data["mask1"]
        feat_c0, feat_c1 = self.loftr_coarse(feat_c0, feat_c1, mask_c0, mask_c1)
        feat_c0 = feat_c0.flatten(2).transpose(1, 2)  # n c h w -> n (h w) c
        feat_c1 = feat_c1.flatten(2).transpose(1, 2)
        self.coarse_matching(
            feat_c0, feat_c1, data,
            mask_c0=mask_c0.view(mask_c0.size(0), -1) if mask_c0 is not None else mask_c0,
            mask_c1=mask_c1.view(mask_c1.size(0), -1) if mask_c1 is not None else mask_c1,
        )  # fmt: skip
        feat_c0 = feat_c0 / feat_c0.shape[-1] ** 0.5
        feat_c1 = feat_c1 / feat_c1.shape[-1] ** 0.5
        feat_f0_unfold, feat_f1_unfold = self.fine_preprocess(feat_c0, feat_c1, data)
        self.fine_matching(feat_f0_unfold, feat_f1_unfold, data)


# ----- supervision and loss --------------------------------------------------------------------
def _warp(points: Tensor, H: Optional[Tensor]) -> Tensor:
    """Apply homographies (N, 3, 3) to points (N, L, 2); None = identity."""
    if H is None:
        return points
    ones = torch.ones_like(points[..., :1])
    warped = torch.cat([points, ones], -1) @ H.transpose(1, 2).to(points.dtype)
    return warped[..., :2] / warped[..., 2:].clamp_min(1e-8)


@torch.no_grad()
def spvs_coarse(data: dict, config: dict) -> None:
    """Ground-truth coarse matches from a homography ``data['H_0to1']`` (or the identity).

    Writes conf_matrix_gt (N, L0, L1), spv_b_ids / spv_i_ids / spv_j_ids (M,), spv_w_pt0_i
    (N, L0, 2) and spv_pt1_i (N, L1, 2), as ``spvs_coarse`` does.
    """
    device = data["image0"].device
    N, _, H0, W0 = data["image0"].shape
    _, _, H1, W1 = data["image1"].shape
    stride = config["resolution"][0]
    h0, w0, h1, w1 = H0 // stride, W0 // stride, H1 // stride, W1 // stride
    scale0 = stride * data["scale0"][:, None] if "scale0" in data else stride
    scale1 = stride * data["scale1"][:, None] if "scale1" in data else stride

    def grid(h: int, w: int) -> Tensor:
        index = torch.arange(h * w, device=device)
        return torch.stack([index % w, index // w], -1).float()[None].expand(N, h * w, 2)

    pt0_i, pt1_i = scale0 * grid(h0, w0), scale1 * grid(h1, w1)
    if "mask0" in data:  # padded cells go to the corner, which is ignored below
        pt0_i = pt0_i * data["mask0"].reshape(N, -1, 1)
        pt1_i = pt1_i * data["mask1"].reshape(N, -1, 1)
    H01 = data.get("H_0to1")
    H10 = torch.linalg.inv(H01) if H01 is not None else None
    w_pt0_i, w_pt1_i = _warp(pt0_i, H01), _warp(pt1_i, H10)
    w_pt0_c, w_pt1_c = (w_pt0_i / scale1).round().long(), (w_pt1_i / scale0).round().long()

    def outside(pt: Tensor, w: int, h: int) -> Tensor:
        return (pt[..., 0] < 0) | (pt[..., 0] >= w) | (pt[..., 1] < 0) | (pt[..., 1] >= h)

    nearest1 = (w_pt0_c[..., 0] + w_pt0_c[..., 1] * w1).masked_fill(outside(w_pt0_c, w1, h1), 0)
    nearest0 = (w_pt1_c[..., 0] + w_pt1_c[..., 1] * w0).masked_fill(outside(w_pt1_c, w0, h0), 0)
    loop_back = torch.gather(nearest0, 1, nearest1)
    correct = loop_back == torch.arange(h0 * w0, device=device)[None]
    correct[:, 0] = False  # the corner also collects every out-of-bounds point
    conf_matrix_gt = torch.zeros(N, h0 * w0, h1 * w1, device=device)
    b_ids, i_ids = torch.where(correct)
    j_ids = nearest1[b_ids, i_ids]
    conf_matrix_gt[b_ids, i_ids, j_ids] = 1
    data.update({"conf_matrix_gt": conf_matrix_gt})
    if len(b_ids) == 0:
        b_ids = i_ids = j_ids = torch.zeros(1, dtype=torch.long, device=device)
    data.update({"spv_b_ids": b_ids, "spv_i_ids": i_ids, "spv_j_ids": j_ids})
    data.update({"spv_w_pt0_i": w_pt0_i, "spv_pt1_i": pt1_i})


def compute_supervision_coarse(data: dict, config: dict) -> None:
    """The dispatcher ELoFTR's trainer calls (one data source here)."""
    spvs_coarse(data, config)


@torch.no_grad()
def spvs_fine(data: dict, config: dict, logger: Any = None) -> None:
    """``expec_f_gt`` (M, 2): the ground-truth offset inside the fine window, in [-1, 1]."""
    stride_c, stride_f = config["resolution"]
    radius = (stride_c // stride_f) // 2
    b, i, j = data["b_ids"], data["i_ids"], data["j_ids"]
    scale = stride_f * data["scale1"][b] if "scale0" in data else stride_f
    gt = (data["spv_w_pt0_i"][b, i] - data["spv_pt1_i"][b, j]) / scale / radius
    data.update({"expec_f_gt": gt})


def compute_supervision_fine(data: dict, config: dict, logger: Any = None) -> None:
    """The dispatcher ELoFTR's trainer calls."""
    spvs_fine(data, config, logger)


class LoFTRLoss(nn.Module):
    """Focal loss on ``conf_matrix`` plus an L2 fine loss; writes data['loss'/'loss_scalars']."""

    def __init__(self, config: dict) -> None:
        super().__init__()
        self.config = config["loss"]
        self.skip_softmax = config["match_coarse"]["skip_softmax"]

    def coarse_loss(self, conf: Tensor, conf_gt: Tensor, weight: Optional[Tensor]) -> Tensor:
        alpha, gamma = self.config["focal_alpha"], self.config["focal_gamma"]
        pos, neg = conf_gt == 1, conf_gt == 0
        if weight is not None:
            pos, neg = pos & weight, neg & weight
        conf = conf.clamp(1e-6, 1 - 1e-6)
        loss_pos = -alpha * (1 - conf[pos]).pow(gamma) * conf[pos].log()
        loss_neg = -alpha * conf[neg].pow(gamma) * (1 - conf[neg]).log()
        pos_mean = loss_pos.mean() if loss_pos.numel() else conf.sum() * 0.0
        return pos_mean + loss_neg.mean()

    def forward(self, data: dict) -> None:
        weight = None
        if "mask0" in data:
            n = data["mask0"].shape[0]
            weight = data["mask0"].reshape(n, -1)[..., None] & data["mask1"].reshape(n, -1)[:, None]
        conf = data["conf_matrix"]
        if self.skip_softmax:
            conf = conf.sigmoid()
        loss_c = self.coarse_loss(conf, data["conf_matrix_gt"], weight)
        loss = self.config["coarse_weight"] * loss_c
        scalars = {"loss_c": loss_c.clone().detach().cpu()}
        inside = data["expec_f_gt"].abs().amax(-1) < 1.0 if "expec_f_gt" in data else None
        if inside is not None and bool(inside.any()):
            loss_f = ((data["expec_f"] - data["expec_f_gt"])[inside] ** 2).sum(-1).mean()
            loss = loss + self.config["fine_weight"] * loss_f
            scalars["loss_f"] = loss_f.clone().detach().cpu()
        else:
            scalars["loss_f"] = torch.tensor(1.0)  # the upper bound, as ELoFTR logs it
        scalars["loss"] = loss.clone().detach().cpu()
        data.update({"loss": loss, "loss_scalars": scalars})


# ----- data and the training step ---------------------------------------------------------------
def make_pair(
    batch: int = 1,
    size: int = 64,
    *,
    shift: int = 8,
    seed: int = 0,
    pad: bool = False,
    config: Optional[dict] = None,
) -> dict:
    """image0: a textured crop; image1: the crop ``shift`` pixels to the right (H_0to1 known).

    With ``pad`` the last item's right-most coarse column is padding (mask0/mask1 at coarse
    resolution, as ELoFTR's data loaders give them).
    """
    g = torch.Generator().manual_seed(seed)
    stride = (config or DEFAULT_CONFIG)["resolution"][0]
    base = torch.rand(batch, 1, size // 4 + 4, (size + shift) // 4 + 4, generator=g)
    base = F.interpolate(base, scale_factor=4, mode="bilinear", align_corners=False)
    base = base + 0.1 * torch.rand(base.shape, generator=g)
    image0 = base[..., :size, :size].contiguous()
    image1 = base[..., :size, shift : shift + size].contiguous()
    H = torch.eye(3).repeat(batch, 1, 1)
    H[:, 0, 2] = -float(shift)  # x1 = x0 - shift
    data = {"image0": image0, "image1": image1, "H_0to1": H}
    if pad:
        h = w = size // stride
        mask = torch.ones(batch, h, w, dtype=torch.bool)
        mask[-1, :, -1] = False
        data.update({"mask0": mask, "mask1": mask.clone()})
    return data


def training_step(matcher: nn.Module, loss_module: nn.Module, data: dict, config: dict) -> Tensor:
    """ELoFTR's Lightning order: coarse supervision, matcher, fine supervision, loss."""
    compute_supervision_coarse(data, config)
    matcher(data)
    compute_supervision_fine(data, config)
    loss_module(data)
    return data["loss"]
