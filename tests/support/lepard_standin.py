"""A stand-in for Lepard (rabbityl/lepard) with its exact interfaces and tiny random layers.

Mirrored from the real code (read at github:rabbityl/lepard, HEAD 23a93d0), rewritten small:

- ``Pipeline.forward(data, timers=None)``: ``backbone(data, phase="coarse")`` -> ``split_feats``
  -> ``data.update(s_pcd, t_pcd)`` -> ``coarse_transformer(src_feats, tgt_feats, s_pcd, t_pcd,
  src_mask, tgt_mask, data, timers=timers)`` -> ``coarse_matching(src_feats, tgt_feats, src_pe,
  tgt_pe, src_mask, tgt_mask, data, pe_type=self.pe_type)`` -> ``data.update(conf_matrix_pred,
  coarse_match_pred)`` -> ``soft_procrustes(conf_matrix_pred, s_pcd, t_pcd, src_mask, tgt_mask)``
  -> ``data.update(R_s2t_pred, t_s2t_pred)``; returns ``data``.
- ``Matching(config)``: ``forward(src_feats, tgt_feats, src_pe, tgt_pe, src_mask, tgt_mask, data,
  pe_type="rotary") -> (conf_matrix, coarse_match)``; the static, no-grad
  ``get_match(conf_matrix, thr, mutual=True) -> (index (K, 3), mconf, mask)``; Lepard's source
  projection used for both sides; dual softmax with -inf masking.
- ``RepositioningTransformer`` with layer types self / cross / positioning (procrustes), which
  holds a second ``Matching`` inside the transformer (the adapter must hook only the named one),
  ``entangled`` codes, ``VolumetricPositionEncoding`` (rotary, [cos, sin] in the last dim).
- ``MatchMotionLoss(config).forward(data) -> {'focal_coarse', 'recall_coarse',
  'precision_coarse', 'loss'}``; the trainer back-propagates ``loss_info['loss']``; the loss
  module is not a submodule of the model.
- The collate function's batch keys (``points``, ``stack_lengths``, ``features``,
  ``coarse_matches`` as (2, K) int64 per item, ``src_mask``/``tgt_mask`` bool,
  ``src_ind_coarse_split``, ``src_ind_coarse``, ..., ``batched_rot`` (B, 3, 3),
  ``batched_trn`` (B, 3, 1), ``gt_cov``).

The KPConv backbone is replaced by a 2-layer MLP on the coarse points (the adapter never sees it).
"""

from __future__ import annotations

import copy
import math
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffreg_plugin.hosts.lepard import mutual_nn_matches, random_transform


class EasyDict(dict):
    """Attribute access to dict keys (Lepard's main.py wraps its YAML config in easydict)."""

    def __getattr__(self, key: str) -> Any:
        try:
            return self[key]
        except KeyError as exc:
            raise AttributeError(key) from exc


def standin_config(
    feature_dim: int = 48,
    n_head: int = 4,
    entangled: bool = False,
    positioning: bool = True,
    confidence_threshold: float = 0.05,
) -> EasyDict:
    """The config tree of Lepard's train YAML (4DMatch layout), sized down."""
    matching = EasyDict(
        feature_dim=feature_dim, confidence_threshold=confidence_threshold,
        dsmax_temperature=0.1, match_type="dual_softmax", entangled=entangled,
        skh_init_bin_score=1.0, skh_iters=3, skh_prefilter=False,
    )  # fmt: skip
    layers = ["self", "cross", "positioning", "self", "cross"] if positioning else ["self", "cross"]
    return EasyDict(
        kpfcn_config=EasyDict(coarse_level=-1, in_feats_dim=1, coarse_feature_dim=feature_dim),
        coarse_matching=matching,
        coarse_transformer=EasyDict(
            feature_dim=feature_dim,
            n_head=n_head,
            layer_types=layers,
            positioning_type="procrustes",
            pe_type="rotary",
            entangled=entangled,
            vol_bnds=[[-3.6, -2.4, 1.14], [1.093, 0.78, 2.92]],
            voxel_size=0.04,
            feature_matching=matching,
            procrustes=EasyDict(max_condition_num=40, sample_rate=1.0),
        ),  # fmt: skip
        train_loss=EasyDict(
            focal_alpha=0.25,
            focal_gamma=2.0,
            pos_weight=1.0,
            neg_weight=1.0,
            motion_loss_type="L1",
            motion_weight=0.1,
            match_weight=1,
            match_type="dual_softmax",
            positioning_type="procrustes" if positioning else "oracle",
            confidence_threshold_metric=0.1,
            inlier_thr=0.04,
            fmr_thr=0.5,
            registration_threshold=0.2,
            dataset="3dmatch",
            mutual_nearest=True,
        ),  # fmt: skip
    )


# ----- position encoding -------------------------------------------------------------------------
class VolumetricPositionEncoding(nn.Module):
    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        self.feature_dim = config.feature_dim
        self.vol_bnds = config.vol_bnds
        self.voxel_size = config.voxel_size
        self.vol_origin = self.vol_bnds[0]
        self.pe_type = config.pe_type

    def voxelize(self, xyz: Tensor) -> Tensor:
        origin = torch.tensor(self.vol_origin, dtype=xyz.dtype, device=xyz.device)
        return (xyz - origin) / self.voxel_size

    @staticmethod
    def embed_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        # pairs (x0, x1) -> (-x1, x0), interleaved
        turned = torch.stack([-x[..., 1::2], x[..., 0::2]], dim=-1).reshape_as(x)
        return x * cos + turned * sin

    @staticmethod
    def embed_pos(pe_type: str, x: Tensor, pe: Tensor) -> Tensor:
        if pe_type == "rotary":
            return VolumetricPositionEncoding.embed_rotary(x, pe[..., 0], pe[..., 1])
        if pe_type == "sinusoidal":
            return x + pe
        raise KeyError(pe_type)

    def forward(self, XYZ: Tensor) -> Tensor:
        B, N, _ = XYZ.shape
        vox = self.voxelize(XYZ)
        freq = torch.exp(
            torch.arange(0, self.feature_dim // 3, 2, dtype=torch.float, device=XYZ.device)
            * (-math.log(10000.0) / (self.feature_dim // 3))
        )
        angles = vox[..., :, None] * freq  # (B, N, 3, d/6)
        angles = angles.repeat_interleave(2, dim=-1).reshape(B, N, -1)  # [x | y | z] blocks
        return torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1).detach()


VolPE = VolumetricPositionEncoding


# ----- matching ----------------------------------------------------------------------------------
class Matching(nn.Module):
    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        self.match_type = config["match_type"]
        self.confidence_threshold = config["confidence_threshold"]
        d_model = config["feature_dim"]
        self.src_proj = nn.Linear(d_model, d_model, bias=False)
        self.tgt_proj = nn.Linear(d_model, d_model, bias=False)  # unused, as in Lepard
        self.entangled = config["entangled"]
        if self.match_type != "dual_softmax":
            raise NotImplementedError("the stand-in implements dual_softmax only")
        self.temperature = config["dsmax_temperature"]

    @staticmethod
    @torch.no_grad()
    def get_match(conf_matrix: Tensor, thr: float, mutual: bool = True):
        mask = conf_matrix > thr
        if mutual:
            mask = (
                mask
                * (conf_matrix == conf_matrix.max(dim=2, keepdim=True)[0])
                * (conf_matrix == conf_matrix.max(dim=1, keepdim=True)[0])
            )
        index = mask.nonzero()
        mconf = conf_matrix[index[:, 0], index[:, 1], index[:, 2]]
        return index, mconf, mask

    def forward(
        self, src_feats, tgt_feats, src_pe, tgt_pe, src_mask, tgt_mask, data, pe_type="rotary"
    ):
        src_feats = self.src_proj(src_feats)
        tgt_feats = self.src_proj(tgt_feats)  # Lepard's source projection on both sides
        data["src_feats_nopos"] = src_feats
        data["tgt_feats_nopos"] = tgt_feats
        if not self.entangled:
            src_feats = VolPE.embed_pos(pe_type, src_feats, src_pe)
            tgt_feats = VolPE.embed_pos(pe_type, tgt_feats, tgt_pe)
        data["src_feats"] = src_feats
        data["tgt_feats"] = tgt_feats
        scale = src_feats.shape[-1] ** 0.5
        sim = torch.einsum("bsc,btc->bst", src_feats / scale, tgt_feats / scale) / self.temperature
        if src_mask is not None:
            rows = sim.masked_fill(~src_mask[:, :, None], float("-inf"))
            cols = sim.masked_fill(~tgt_mask[:, None, :], float("-inf"))
            conf_matrix = F.softmax(rows, 1) * F.softmax(cols, 2)
        else:
            conf_matrix = F.softmax(sim, 1) * F.softmax(sim, 2)
        coarse_match, _, _ = self.get_match(conf_matrix, self.confidence_threshold)
        return conf_matrix, coarse_match


class SoftProcrustesLayer(nn.Module):
    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        self.sample_rate = config.sample_rate
        self.max_condition_num = config.max_condition_num

    def forward(self, conf_matrix, src_pcd, tgt_pcd, src_mask, tgt_mask):
        B, M, N = conf_matrix.shape
        entry_max = torch.maximum(src_mask.sum(1), tgt_mask.sum(1))
        entry_max = (entry_max * self.sample_rate).int()
        n = max(int(entry_max.float().mean().int()), 1)
        conf, idx = conf_matrix.reshape(B, -1).sort(descending=True, dim=1)
        w, idx = conf[:, :n].clone(), idx[:, :n]
        w[torch.arange(n, device=w.device)[None] >= entry_max[:, None]] = 0.0
        b = torch.arange(B, device=w.device)[:, None]
        x, y = src_pcd[b, idx // N], tgt_pcd[b, idx % N]
        wn = (w / (w.sum(1, keepdim=True) + 1e-4))[..., None]
        mx, my = (wn * x).sum(1, keepdim=True), (wn * y).sum(1, keepdim=True)
        H = ((y - my).transpose(1, 2) @ (wn * (x - mx))).double()
        U, D, V = torch.svd(H)
        condition = (D.max(1)[0] / D.min(1)[0]).to(conf_matrix)
        S = torch.eye(3, dtype=H.dtype, device=H.device).repeat(B, 1, 1)
        S[:, 2, 2] = torch.det(U) * torch.det(V)
        R = (U @ S @ V.transpose(1, 2)).to(conf_matrix)
        t = my.transpose(1, 2) - R @ mx.transpose(1, 2)
        solution_mask = condition < self.max_condition_num
        R_forwd, t_forwd = R.clone(), t.clone()
        R_forwd[~solution_mask] = torch.eye(3, dtype=R.dtype, device=R.device)
        t_forwd[~solution_mask] = 0.0
        return R, t, R_forwd, t_forwd, condition, solution_mask


# ----- transformer -------------------------------------------------------------------------------
class GeometryAttentionLayer(nn.Module):
    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        d_model, self.nhead = config["feature_dim"], config["n_head"]
        self.dim = d_model // self.nhead
        self.pe_type = config["pe_type"]
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(True),
            nn.Linear(2 * d_model, d_model, bias=False),
        )  # fmt: skip
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x, source, x_pe, source_pe, x_mask=None, source_mask=None):
        bs = x.size(0)
        qw, kw, vw = self.q_proj(x), self.k_proj(source), self.v_proj(source)
        if x_pe is not None:  # disentangled codes
            qw = VolPE.embed_rotary(qw, x_pe[..., 0], x_pe[..., 1])
            kw = VolPE.embed_rotary(kw, source_pe[..., 0], source_pe[..., 1])
        qw, kw, vw = (z.view(bs, -1, self.nhead, self.dim) for z in (qw, kw, vw))
        a = torch.einsum("nlhd,nshd->nlsh", qw, kw)
        if source_mask is not None:
            a = a.masked_fill(
                x_mask[:, :, None, None] & ~source_mask[:, None, :, None], float("-inf")
            )
        a = torch.softmax(a / self.dim**0.5, dim=2)
        o = torch.einsum("nlsh,nshd->nlhd", a, vw).reshape(bs, -1, self.nhead * self.dim)
        message = self.norm2(self.mlp(torch.cat([x, self.norm1(self.merge(o))], dim=2)))
        return x + message


class RepositioningTransformer(nn.Module):
    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        self.d_model = config["feature_dim"]
        self.layer_types = config["layer_types"]
        self.positioning_type = config["positioning_type"]
        self.pe_type = config["pe_type"]
        self.entangled = config["entangled"]
        self.positional_encoding = VolPE(config)
        layer = GeometryAttentionLayer(config)
        self.layers = nn.ModuleList()
        for kind in self.layer_types:
            if kind in ("self", "cross"):
                self.layers.append(copy.deepcopy(layer))
            elif kind == "positioning":
                self.layers.append(
                    nn.ModuleList(
                        [
                            Matching(config["feature_matching"]),
                            SoftProcrustesLayer(config["procrustes"]),
                        ]
                    )
                )
            else:
                raise KeyError(kind)

    def forward(
        self, src_feat, tgt_feat, s_pcd, t_pcd, src_mask, tgt_mask, data, T=None, timers=None
    ):
        assert self.d_model == src_feat.size(2)
        src_pe = self.positional_encoding(s_pcd)
        tgt_pe = self.positional_encoding(t_pcd)
        data.update({"position_layers": {}})
        if self.entangled:
            src_feat = VolPE.embed_pos(self.pe_type, src_feat, src_pe)
            tgt_feat = VolPE.embed_pos(self.pe_type, tgt_feat, tgt_pe)
        sp, tp = (None, None) if self.entangled else (src_pe, tgt_pe)
        position_layer = 0
        for layer, kind in zip(self.layers, self.layer_types):
            if kind == "self":
                src_feat = layer(src_feat, src_feat, sp, sp, src_mask, src_mask)
                tgt_feat = layer(tgt_feat, tgt_feat, tp, tp, tgt_mask, tgt_mask)
            elif kind == "cross":
                src_feat = layer(src_feat, tgt_feat, sp, tp, src_mask, tgt_mask)
                tgt_feat = layer(tgt_feat, src_feat, tp, sp, tgt_mask, src_mask)
            elif kind == "positioning" and not self.entangled:
                conf_matrix, match_pred = layer[0](
                    src_feat,
                    tgt_feat,
                    src_pe,
                    tgt_pe,
                    src_mask,
                    tgt_mask,
                    data,
                    pe_type=self.pe_type,
                )
                position_layer += 1
                R, t, R_forwd, t_forwd, condition, solution_mask = layer[1](
                    conf_matrix, s_pcd, t_pcd, src_mask, tgt_mask
                )
                data["position_layers"][position_layer] = {
                    "conf_matrix": conf_matrix, "match_pred": match_pred, "R_s2t_pred": R,
                    "t_s2t_pred": t, "solution_mask": solution_mask, "condition": condition,
                }  # fmt: skip
                warped = (R_forwd @ s_pcd.transpose(1, 2) + t_forwd).transpose(1, 2)
                src_pe = self.positional_encoding(warped)
                tgt_pe = self.positional_encoding(t_pcd)
                sp, tp = src_pe, tgt_pe
        return src_feat, tgt_feat, src_pe, tgt_pe


# ----- backbone and pipeline ---------------------------------------------------------------------
class KPFCN(nn.Module):
    """Stand-in backbone: an MLP over the coarse points, stacked (P_coarse, C) like KPFCN."""

    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        self.coarse_level = config["coarse_level"]
        C = config["coarse_feature_dim"]
        self.mlp = nn.Sequential(nn.Linear(3, C), nn.ReLU(), nn.Linear(C, C))

    def forward(self, batch, phase="encode"):
        if phase != "coarse":
            raise NotImplementedError(phase)
        x = batch["features"].clone().detach()  # the real input features, unused further here
        pts = batch["points"][self.coarse_level]
        return self.mlp(pts) + 0.0 * x.sum()


class Pipeline(nn.Module):
    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        self.config = config
        self.backbone = KPFCN(config["kpfcn_config"])
        self.pe_type = config["coarse_transformer"]["pe_type"]
        self.positioning_type = config["coarse_transformer"]["positioning_type"]
        self.coarse_transformer = RepositioningTransformer(config["coarse_transformer"])
        self.coarse_matching = Matching(config["coarse_matching"])
        self.soft_procrustes = SoftProcrustesLayer(config["coarse_transformer"]["procrustes"])

    def forward(self, data, timers=None):
        self.timers = timers
        coarse_feats = self.backbone(data, phase="coarse")
        src_feats, tgt_feats, s_pcd, t_pcd, src_mask, tgt_mask = self.split_feats(
            coarse_feats, data
        )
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

    def split_feats(self, geo_feats, data):
        pcd = data["points"][self.config["kpfcn_config"]["coarse_level"]]
        src_mask, tgt_mask = data["src_mask"], data["tgt_mask"]
        b_size, src_max = src_mask.shape
        tgt_max = tgt_mask.shape[1]
        C = geo_feats.shape[-1]
        src_feats = geo_feats.new_zeros(b_size * src_max, C)
        tgt_feats = geo_feats.new_zeros(b_size * tgt_max, C)
        src_pcd = pcd.new_zeros(b_size * src_max, 3)
        tgt_pcd = pcd.new_zeros(b_size * tgt_max, 3)
        src_feats[data["src_ind_coarse_split"]] = geo_feats[data["src_ind_coarse"]]
        tgt_feats[data["tgt_ind_coarse_split"]] = geo_feats[data["tgt_ind_coarse"]]
        src_pcd[data["src_ind_coarse_split"]] = pcd[data["src_ind_coarse"]]
        tgt_pcd[data["tgt_ind_coarse_split"]] = pcd[data["tgt_ind_coarse"]]
        return (
            src_feats.view(b_size, src_max, -1), tgt_feats.view(b_size, tgt_max, -1),
            src_pcd.view(b_size, src_max, -1), tgt_pcd.view(b_size, tgt_max, -1),
            src_mask, tgt_mask,
        )  # fmt: skip


# ----- loss --------------------------------------------------------------------------------------
class MatchMotionLoss(nn.Module):
    def __init__(self, config: EasyDict) -> None:
        super().__init__()
        self.focal_alpha = config["focal_alpha"]
        self.focal_gamma = config["focal_gamma"]
        self.pos_w = config["pos_weight"]
        self.neg_w = config["neg_weight"]
        self.mot_w = config["motion_weight"]
        self.mat_w = config["match_weight"]
        self.match_type = config["match_type"]
        self.positioning_type = config["positioning_type"]
        self.dataset = config["dataset"]

    def forward(self, data):
        loss_info = {}
        loss = self.ge_coarse_loss(data, loss_info)
        loss_info.update({"loss": loss})
        return loss_info

    def ge_coarse_loss(self, data, loss_info, eval_metric=False):
        src_mask, tgt_mask = data["src_mask"], data["tgt_mask"]
        conf_matrix_pred = data["conf_matrix_pred"]
        match_gt = data["coarse_matches"]
        s_overlap = torch.zeros_like(src_mask).bool()
        for bi, corr in enumerate(match_gt):
            s_overlap[bi][corr[0]] = True
        c_weight = (src_mask[:, :, None] * tgt_mask[:, None, :]).float()
        conf_matrix_gt = self.match_2_conf_matrix(match_gt, conf_matrix_pred)
        data["conf_matrix_gt"] = conf_matrix_gt
        focal = self.compute_correspondence_loss(conf_matrix_pred, conf_matrix_gt, weight=c_weight)
        recall, precision = self.compute_match_recall(conf_matrix_gt, data["coarse_match_pred"])
        loss_info.update(
            {"focal_coarse": focal, "recall_coarse": recall, "precision_coarse": precision}
        )
        loss = self.mat_w * focal
        if recall > 0.01 and self.mot_w > 0:
            loss = loss + self.mot_w * self._motion(
                data, data["R_s2t_pred"], data["t_s2t_pred"], s_overlap
            )
        if self.positioning_type == "procrustes":
            for layer in data["position_layers"].values():
                loss = loss + self.mat_w * self.compute_correspondence_loss(
                    layer["conf_matrix"], conf_matrix_gt, weight=c_weight
                )
        return loss

    @staticmethod
    def _motion(data, R, t, overlap):
        s = data["s_pcd"]
        pred = (R @ s.transpose(1, 2) + t).transpose(1, 2)
        gt = (data["batched_rot"] @ s.transpose(1, 2) + data["batched_trn"]).transpose(1, 2)
        return (pred - gt).abs().sum(2)[overlap].mean()

    def compute_correspondence_loss(self, conf, conf_gt, weight=None):
        pos_mask = conf_gt == 1
        pos_w = self.pos_w
        if not pos_mask.any():  # Lepard's corner case: a dummy positive with zero weight
            pos_mask[0, 0, 0] = True
            if weight is not None:
                weight[0, 0, 0] = 0.0
            pos_w = 0.0
        conf = torch.clamp(conf, 1e-6, 1 - 1e-6)
        pos = conf[pos_mask]
        loss_pos = -self.focal_alpha * torch.pow(1 - pos, self.focal_gamma) * pos.log()
        if weight is not None:
            loss_pos = loss_pos * weight[pos_mask]
        return pos_w * loss_pos.mean()

    def match_2_conf_matrix(self, matches_gt, matrix_pred):
        matrix_gt = torch.zeros_like(matrix_pred)
        for b, match in enumerate(matches_gt):
            matrix_gt[b][match[0], match[1]] = 1
        return matrix_gt

    @staticmethod
    def compute_match_recall(conf_matrix_gt, match_pred):
        pred = torch.zeros_like(conf_matrix_gt)
        pred[match_pred[:, 0], match_pred[:, 1], match_pred[:, 2]] = 1.0
        true_positive = (pred == conf_matrix_gt) * conf_matrix_gt
        recall = true_positive.sum() / conf_matrix_gt.sum()
        precision = true_positive.sum() / max(len(match_pred), 1)
        return recall, precision


# ----- batches -----------------------------------------------------------------------------------
def make_standin_batch(
    n_src: Sequence[int] = (12, 9),
    n_tgt: Sequence[int] = (10, 12),
    *,
    seed: int = 0,
    gt: bool = True,
    radius: float = 0.3,
    coarse_level: int = -1,
) -> dict:
    """A batch with the keys of Lepard's collate function (coarse level only).

    The target of item b is its source moved by a random rigid motion with a little noise,
    truncated or extended to ``n_tgt[b]`` points; the ground truth is Lepard's mutual NN rule.
    """
    g = torch.Generator().manual_seed(seed)
    B = len(n_src)
    src_list, tgt_list, rots, trns = [], [], [], []
    for b in range(B):
        src = torch.rand(n_src[b], 3, generator=g) * 2.0
        T = random_transform(20.0, 0.3, generator=g)
        moved = src @ T[:3, :3].T + T[:3, 3] + 0.01 * torch.randn(src.shape, generator=g)
        extra = torch.rand(max(n_tgt[b] - n_src[b], 0), 3, generator=g) * 2.0 + 3.0
        tgt = torch.cat([moved, extra])[: n_tgt[b]]
        src_list.append(src)
        tgt_list.append(tgt)
        rots.append(T[:3, :3])
        trns.append(T[:3, 3:])
    stacked = torch.cat([p for pair in zip(src_list, tgt_list) for p in pair])
    lengths = torch.tensor([p.shape[0] for pair in zip(src_list, tgt_list) for p in pair])
    s_max, t_max = max(n_src), max(n_tgt)
    src_mask = torch.zeros(B, s_max, dtype=torch.bool)
    tgt_mask = torch.zeros(B, t_max, dtype=torch.bool)
    s_split, t_split, s_ind, t_ind, matches = [], [], [], [], []
    accumu = 0
    for b in range(B):
        ns, nt = n_src[b], n_tgt[b]
        src_mask[b, :ns] = True
        tgt_mask[b, :nt] = True
        s_split.append(torch.arange(ns) + b * s_max)
        t_split.append(torch.arange(nt) + b * t_max)
        s_ind.append(torch.arange(ns) + accumu)
        t_ind.append(torch.arange(nt) + accumu + ns)
        warped = src_list[b] @ rots[b].T + trns[b][:, 0]
        matches.append(mutual_nn_matches(warped, tgt_list[b], radius))
        accumu += ns + nt
    data = {
        "src_pcd_list": src_list,
        "tgt_pcd_list": tgt_list,
        "points": [stacked, stacked],  # [fine, coarse]: one level of each is enough here
        "features": torch.ones(stacked.shape[0], 1),
        "stack_lengths": [lengths, lengths],
        "src_mask": src_mask,
        "tgt_mask": tgt_mask,
        "src_ind_coarse_split": torch.cat(s_split),
        "tgt_ind_coarse_split": torch.cat(t_split),
        "src_ind_coarse": torch.cat(s_ind),
        "tgt_ind_coarse": torch.cat(t_ind),
        "batched_rot": torch.stack(rots),
        "batched_trn": torch.stack(trns),
        "gt_cov": None,
    }
    if gt:
        data["coarse_matches"] = matches
    return data


def clone_batch(data: dict) -> dict:
    """A fresh copy of a batch (the pipeline writes into its batch dict)."""
    out = {}
    for key, value in data.items():
        if isinstance(value, Tensor):
            out[key] = value.clone()
        elif isinstance(value, list):
            out[key] = [v.clone() if isinstance(v, Tensor) else v for v in value]
        else:
            out[key] = value
    return out


def build_standin(seed: int = 0, **config_overrides: Any) -> tuple[Pipeline, MatchMotionLoss]:
    """(model, loss module) built from :func:`standin_config` with a fixed seed."""
    torch.manual_seed(seed)
    config = standin_config(**config_overrides)
    return Pipeline(config), MatchMotionLoss(config["train_loss"])
