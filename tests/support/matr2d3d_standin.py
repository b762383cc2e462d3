"""A stand-in for 2D3D-MATR (minhaolee/2D3DMATR) with its exact interfaces and tiny random layers.

Mirrored from the real code (github:minhaolee/2D3DMATR HEAD c8ddbb9, experiments/
2d3dmatr.rgbdv2.stage4.level3.stage1/{model,loss,config}.py, and the vision3d modules it imports,
github:qinzheng93/vision3d HEAD 7c61728), rewritten small:

- ``MATR2D3D(cfg).forward(data_dict) -> output_dict``: asserts ``batch_size == 1``; unpacks
  ``image`` (1, H, W), ``depth`` (1, H, W), ``intrinsics`` (3, 3), ``transform`` (4, 4),
  ``points`` (list, fine first, superpoints last), ``feats``; ``img_backbone(image)`` (maps,
  finest first), ``pcd_backbone(pcd_feats, data_dict)``; the stride-8 map resized to
  ``(img_h_c, img_w_c)``; ``transformer(img_feats_c, img_pixels_c, pcd_feats_c, pcd_points_c)``
  (``CrossModalFusionModule``, batched (1, L, C)); ``img_pyramid``; both coarse features
  L2-normalised; ``point_to_node_partition`` and ``patchify(..., stride=2)`` per level; the
  coarse ground truth per level (``get_2d3d_node_correspondences``); and only when not training
  ``coarse_matching(img_feats_c, pcd_feats_c, img_node_masks, pcd_node_masks) ->
  (img_node_corr_indices, pcd_node_corr_indices, node_corr_scores)`` followed by the fine stage
  that reads those indices (per level, ``batch_mutual_topk_select(k=1, threshold=0.75)``,
  duplicate removal). Output keys as the real model.
- ``SuperPointMatchingMutualTopk(num_correspondences, k, threshold=None, mutual=True,
  eps=1e-8).forward(src_feats, tgt_feats, src_masks=None, tgt_masks=None)``: masked items
  removed, distances ``sqrt(2 - 2 xy + eps)``, mutual top-k smallest, threshold with the
  top-``num_correspondences`` fallback, original indices restored.
- ``OverallLoss(cfg).forward(data_dict, output_dict) -> {'loss', 'c_loss', 'f_loss',
  'f_recall'}`` (coarse circle loss with overlaps, as the real one reading the min overlaps
  for both masks; fine circle loss on ``img_corr_pixels`` / ``pcd_corr_indices``).
- The config tree of the real ``config.py`` (``cfg.model.*``, ``cfg.loss.*``), sized down.

Layers are tiny: the ResNet-FPN and KPConv backbones become a few convolutions and a per-point
MLP with max-pooling to the nearest superpoint; the geometric helpers (back-projection,
partition, ground truth) come from the reference host, which implements the same rules.
``img_h_c`` / ``img_w_c`` are the real attribute names; the stand-in reads them from the config
so a test image can be small. No ``.cuda()``.
"""

from __future__ import annotations

from typing import Any, Optional

import torch
import torch.nn.functional as F
from diffreg_plugin.adapters.matr2d3d_geometry import patch_pixel_indices
from torch import Tensor, nn

from diffreg_plugin.hosts.matr2d3d import (
    back_project,
    circle_loss,
    create_meshgrid,
    make_matr2d3d_batch,
    make_synthetic_scene,
    node_correspondences,
    point_to_node_partition,
    render,
)


class EasyDict(dict):
    """Attribute access to dict keys (2D3D-MATR's config.py uses easydict)."""

    def __getattr__(self, key: str) -> Any:
        try:
            return self[key]
        except KeyError as exc:
            raise AttributeError(key) from exc


def make_cfg(grid: tuple[int, int] = (8, 8), num_levels: int = 3, feat_dim: int = 32) -> EasyDict:
    """2D3D-MATR's config tree (rgbdv2 stage4 level3 stage1), sized down."""
    E = EasyDict
    return E(
        model=E(
            ground_truth_matching_radius_2d=8.0,
            ground_truth_matching_radius_3d=0.0375,
            pcd_num_points_in_patch=32,
            img_grid=grid,  # stand-in only: the real model fixes 24 x 32
            img_num_levels=num_levels,
            image_backbone=E(input_dim=1, output_dim=16, init_dim=16, dilation=1),
            point_backbone=E(
                num_stages=2,
                base_voxel_size=0.025,
                kernel_size=15,
                kpconv_radius=2.5,
                kpconv_sigma=2.0,
                input_dim=1,
                init_dim=8,
                output_dim=16,
            ),  # fmt: skip
            coarse_matching=E(
                num_targets=128,
                overlap_threshold=0.3,
                num_correspondences=12,
                topk=3,
                similarity_threshold=0.75,
                dual_normalization=False,
            ),  # fmt: skip
            transformer=E(
                img_input_dim=24,
                pcd_input_dim=24,
                hidden_dim=feat_dim,
                output_dim=feat_dim,
                num_heads=4,
                blocks=["self", "cross"],
                use_embedding=True,
            ),  # fmt: skip
        ),
        loss=E(
            coarse_loss=E(
                positive_margin=0.1,
                negative_margin=1.4,
                positive_optimal=0.1,
                negative_optimal=1.4,
                log_scale=40,
                positive_overlap=0.3,
                negative_overlap=0.2,
                weight=1.0,
            ),  # fmt: skip
            fine_loss=E(
                positive_margin=0.1,
                negative_margin=1.4,
                positive_optimal=0.1,
                negative_optimal=1.4,
                log_scale=24,
                positive_radius_3d=0.0375,
                negative_radius_3d=0.1,
                positive_radius_2d=8.0,
                negative_radius_2d=12.0,
                max_correspondences=64,
                weight=1.0,
            ),  # fmt: skip
        ),
    )


# ----- vision3d ops, as the real code calls them -------------------------------------------------
def mutual_topk_select(
    score_mat: Tensor, k: int, largest: bool = True, threshold=None, mutual=True
):
    """vision3d's mutual top-k selection -> (row_corr_indices, col_corr_indices, corr_scores)."""
    num_rows, num_cols = score_mat.shape
    row_topk = score_mat.topk(k=k, largest=largest, dim=1)[1]
    row_corr = torch.zeros_like(score_mat, dtype=torch.bool)
    row_corr[torch.arange(num_rows).view(-1, 1).expand(-1, k), row_topk] = True
    col_topk = score_mat.topk(k=k, largest=largest, dim=0)[1]
    col_corr = torch.zeros_like(score_mat, dtype=torch.bool)
    col_corr[col_topk, torch.arange(num_cols).view(1, -1).expand(k, -1)] = True
    corr = row_corr & col_corr if mutual else row_corr | col_corr
    if threshold is not None:
        corr &= score_mat > threshold if largest else score_mat < threshold
    rows, cols = torch.nonzero(corr, as_tuple=True)
    return rows, cols, score_mat[rows, cols]


def batch_mutual_topk_select(score_mat, k, row_masks=None, col_masks=None, largest=True,
                             threshold=None, mutual=True):  # fmt: skip
    """vision3d's batched variant -> (batch, row, col indices, scores)."""
    B, N, M = score_mat.shape
    row_topk = score_mat.topk(k=k, largest=largest, dim=2)[1]
    row_corr = torch.zeros_like(score_mat, dtype=torch.bool).scatter_(2, row_topk, True)
    col_topk = score_mat.topk(k=k, largest=largest, dim=1)[1]
    col_corr = torch.zeros_like(score_mat, dtype=torch.bool).scatter_(1, col_topk, True)
    corr = row_corr & col_corr if mutual else row_corr | col_corr
    if threshold is not None:
        corr &= score_mat > threshold if largest else score_mat < threshold
    if row_masks is not None:
        corr &= row_masks[:, :, None]
    if col_masks is not None:
        corr &= col_masks[:, None, :]
    b, r, c = torch.nonzero(corr, as_tuple=True)
    return b, r, c, score_mat[b, r, c]


def patchify(img_points, img_pixels, img_masks, img_h_f, img_w_f, img_h_c, img_w_c, stride=1):
    """2D3D-MATR's ``patchify`` -> (knn_points, knn_pixels, knn_indices, knn_masks, masks)."""
    knn_indices = patch_pixel_indices(
        (img_h_f, img_w_f), (img_h_c, img_w_c), stride, img_points.device
    )
    knn_masks = img_masks[knn_indices]
    return (
        img_points[knn_indices],
        img_pixels[knn_indices],
        knn_indices,
        knn_masks,
        knn_masks.any(1),
    )


# ----- tiny layers with the real signatures ------------------------------------------------------
class ImageBackbone(nn.Module):
    def __init__(self, input_dim, output_dim, init_dim, dilation=1):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(input_dim, init_dim, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(init_dim, init_dim, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(init_dim, 24, 3, 2, 1),
        )  # fmt: skip
        self.out_proj = nn.Conv2d(input_dim, output_dim, 3, 1, 1)

    def forward(self, x):
        latent_s4 = self.encoder(x)  # 1/8
        latent_s1 = self.out_proj(x) + F.interpolate(
            latent_s4[:, :1], size=x.shape[2:], mode="bilinear", align_corners=True
        )
        return [latent_s1, latent_s4]  # finest first, as after the real feats_list.reverse()


class PointBackbone(nn.Module):
    def __init__(self, input_dim, output_dim, init_dim, kernel_size, init_radius, init_sigma):
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(input_dim + 3, init_dim), nn.ReLU())
        self.coarse = nn.Linear(init_dim, 24)
        self.out_proj = nn.Linear(init_dim, output_dim)

    def forward(self, feats, data_dict):
        points_list = data_dict["points"]
        fine, nodes = points_list[0], points_list[-1]
        h = self.encoder(torch.cat([feats, fine - fine.mean(0)], 1))
        owner = torch.cdist(fine, nodes).argmin(1)
        index = owner[:, None].expand_as(h)
        pooled = h.new_zeros(nodes.shape[0], h.shape[1]).scatter_reduce(
            0, index, h, "amax", include_self=False
        )
        return [self.out_proj(h), self.coarse(pooled)]


class FourierEmbedding(nn.Module):
    def __init__(self, length, use_pi=False, use_input=True):
        super().__init__()
        self.length = length
        self.use_pi = use_pi
        self.use_input = use_input

    def forward(self, inputs):
        freqs = 2.0 ** torch.arange(self.length, dtype=inputs.dtype, device=inputs.device)
        if self.use_pi:
            freqs = freqs * torch.pi
        angles = (inputs[..., None] * freqs).flatten(-2)
        parts = [inputs] if self.use_input else []
        return torch.cat(parts + [torch.sin(angles), torch.cos(angles)], dim=-1)


class TransformerLayer(nn.Module):
    def __init__(self, d_model, num_heads, dropout=None, act_cfg="ReLU"):
        super().__init__()
        self.attention = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.norm = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(
            nn.Linear(d_model, d_model), nn.ReLU(), nn.Linear(d_model, d_model)
        )

    def forward(self, q, k, v, k_masks=None):
        pad = None if k_masks is None else ~k_masks
        x = self.norm(q + self.attention(q, k, v, key_padding_mask=pad, need_weights=False)[0])
        return x + self.ffn(x)


class CrossModalFusionModule(nn.Module):
    def __init__(
        self, img_input_dim, pcd_input_dim, output_dim, hidden_dim, num_heads, blocks,
        dropout=None, activation_fn="ReLU", use_embedding=True, embedding_dim=10,
    ):  # fmt: skip
        super().__init__()
        self.use_embedding = use_embedding
        self.embedding = FourierEmbedding(embedding_dim, use_pi=False, use_input=True)
        self.img_emb_proj = nn.Linear(embedding_dim * 4 + 2, hidden_dim)
        self.pcd_emb_proj = nn.Linear(embedding_dim * 6 + 3, hidden_dim)
        self.img_in_proj = nn.Linear(img_input_dim, hidden_dim)
        self.pcd_in_proj = nn.Linear(pcd_input_dim, hidden_dim)
        self.out_proj = nn.Linear(hidden_dim, output_dim)
        self.blocks = blocks
        self.transformer = nn.ModuleList(TransformerLayer(hidden_dim, num_heads) for _ in blocks)

    def forward(self, img_feats, img_pixels, pcd_feats, pcd_points, img_masks=None, pcd_masks=None):
        img_tokens = self.img_in_proj(img_feats)
        pcd_tokens = self.pcd_in_proj(pcd_feats)
        if self.use_embedding:
            img_tokens = img_tokens + self.img_emb_proj(self.embedding(img_pixels))
            centred = pcd_points - pcd_points.mean(dim=1)
            pcd_tokens = pcd_tokens + self.pcd_emb_proj(self.embedding(centred))
        for i, block in enumerate(self.blocks):
            if block == "self":
                img_tokens = self.transformer[i](
                    img_tokens, img_tokens, img_tokens, k_masks=img_masks
                )
                pcd_tokens = self.transformer[i](
                    pcd_tokens, pcd_tokens, pcd_tokens, k_masks=pcd_masks
                )
            else:
                img_tokens = self.transformer[i](
                    img_tokens, pcd_tokens, pcd_tokens, k_masks=pcd_masks
                )
                pcd_tokens = self.transformer[i](
                    pcd_tokens, img_tokens, img_tokens, k_masks=img_masks
                )
        return self.out_proj(img_tokens), self.out_proj(pcd_tokens)


class FeaturePyramid(nn.Module):
    def __init__(self, d_model, norm_cfg="GroupNorm", act_cfg="LeakyReLU", num_levels=3):
        super().__init__()
        self.latents = nn.ModuleList(nn.Conv2d(d_model, d_model, 1) for _ in range(num_levels))
        self.downsamples = nn.ModuleList(
            nn.Conv2d(d_model, d_model, 3, 2, 1) for _ in range(num_levels - 1)
        )

    def forward(self, feats):
        maps = [feats]
        for down in self.downsamples:
            maps.append(down(maps[-1]))
        return tuple(latent(x) for latent, x in zip(self.latents, maps))


class SuperPointProposalGenerator(nn.Module):
    """Built by the real model (``coarse_target``) and never called in its forward."""

    def __init__(self, num_targets, overlap_threshold):
        super().__init__()
        self.num_targets = num_targets
        self.overlap_threshold = overlap_threshold


class SuperPointMatchingMutualTopk(nn.Module):
    def __init__(self, num_correspondences, k, threshold=None, mutual=True, eps=1e-8):
        super().__init__()
        self.num_correspondences = num_correspondences
        self.k = k
        self.threshold = threshold
        self.mutual = mutual
        self.eps = eps

    def forward(self, src_feats, tgt_feats, src_masks=None, tgt_masks=None):
        if src_masks is not None:
            src_feats = src_feats[src_masks]
        if tgt_masks is not None:
            tgt_feats = tgt_feats[tgt_masks]
        xy = src_feats @ tgt_feats.T
        score_mat = torch.sqrt((2.0 - 2.0 * xy).clamp(min=0.0) + self.eps)
        src_corr, tgt_corr, corr_scores = mutual_topk_select(
            score_mat, self.k, largest=False, threshold=None, mutual=self.mutual
        )
        if self.threshold is not None:
            num = min(self.num_correspondences, corr_scores.numel())
            masks = torch.le(corr_scores, self.threshold)
            if masks.sum().item() < num:
                corr_scores, top = corr_scores.topk(k=num, largest=False)
                src_corr, tgt_corr = src_corr[top], tgt_corr[top]
            else:
                src_corr, tgt_corr, corr_scores = (
                    src_corr[masks],
                    tgt_corr[masks],
                    corr_scores[masks],
                )
        if src_masks is not None:
            src_corr = torch.nonzero(src_masks, as_tuple=True)[0][src_corr]
        if tgt_masks is not None:
            tgt_corr = torch.nonzero(tgt_masks, as_tuple=True)[0][tgt_corr]
        return src_corr, tgt_corr, corr_scores


# ----- the model ---------------------------------------------------------------------------------
class MATR2D3D(nn.Module):
    fine_threshold = 0.75  # the real model hard-codes it in the fine stage

    def __init__(self, cfg):
        super().__init__()
        self.matching_radius_2d = cfg.model.ground_truth_matching_radius_2d
        self.matching_radius_3d = cfg.model.ground_truth_matching_radius_3d
        self.pcd_num_points_in_patch = cfg.model.pcd_num_points_in_patch
        self.img_h_c, self.img_w_c = cfg.model.img_grid
        self.img_num_levels_c = cfg.model.img_num_levels
        self.overlap_threshold = 0.3
        self.pcd_min_node_size = 5
        ib, pb, tr = cfg.model.image_backbone, cfg.model.point_backbone, cfg.model.transformer
        self.img_backbone = ImageBackbone(
            ib.input_dim, ib.output_dim, ib.init_dim, dilation=ib.dilation
        )
        self.pcd_backbone = PointBackbone(
            pb.input_dim, pb.output_dim, pb.init_dim, pb.kernel_size,
            pb.base_voxel_size * pb.kpconv_radius, pb.base_voxel_size * pb.kpconv_sigma,
        )  # fmt: skip
        self.transformer = CrossModalFusionModule(
            tr.img_input_dim, tr.pcd_input_dim, tr.output_dim, tr.hidden_dim, tr.num_heads,
            tr.blocks, use_embedding=tr.use_embedding,
        )  # fmt: skip
        self.img_pyramid = FeaturePyramid(tr.output_dim, num_levels=self.img_num_levels_c)
        cm = cfg.model.coarse_matching
        self.coarse_target = SuperPointProposalGenerator(cm.num_targets, cm.overlap_threshold)
        self.coarse_matching = SuperPointMatchingMutualTopk(
            cm.num_correspondences, k=cm.topk, threshold=cm.similarity_threshold
        )

    def forward(self, data_dict):
        assert data_dict["batch_size"] == 1, "Only batch size of 1 is supported."
        output_dict = {}
        image = data_dict["image"].unsqueeze(1).detach()  # (B, 1, H, W)
        depth = data_dict["depth"].detach()
        intrinsics = data_dict["intrinsics"].detach()
        transform = data_dict["transform"].detach()
        img_h, img_w = image.shape[2], image.shape[3]
        img_points, img_masks = back_project(depth, intrinsics, 1000.0, 6.0)
        img_pixels = create_meshgrid(img_h, img_w).float()
        img_points_f, img_masks_f, img_pixels_f = img_points, img_masks, img_pixels
        output_dict.update(img_points=img_points, img_pixels=img_pixels, img_masks=img_masks,
                           img_points_f=img_points_f, img_pixels_f=img_pixels_f,
                           img_masks_f=img_masks_f)  # fmt: skip

        pcd_feats = data_dict["feats"].detach()
        pcd_points = data_dict["points"][0].detach()
        pcd_points_f = data_dict["points"][0].detach()
        pcd_points_c = data_dict["points"][-1].detach()
        pcd_pixels_f = render(pcd_points_f, intrinsics, transform)
        output_dict.update(pcd_points=pcd_points, pcd_points_c=pcd_points_c,
                           pcd_points_f=pcd_points_f, pcd_pixels_f=pcd_pixels_f)  # fmt: skip

        img_feats_list = self.img_backbone(image)
        img_feats_x, img_feats_f = img_feats_list[-1], img_feats_list[0]
        pcd_feats_list = self.pcd_backbone(pcd_feats, data_dict)
        pcd_feats_c, pcd_feats_f = pcd_feats_list[-1], pcd_feats_list[0]

        img_feats_c = F.interpolate(img_feats_x, size=(self.img_h_c, self.img_w_c), mode="bilinear",
                                    align_corners=True)  # fmt: skip
        img_feats_c = img_feats_c.squeeze(0).view(-1, self.img_h_c * self.img_w_c).transpose(0, 1)
        img_pixels_c = create_meshgrid(self.img_h_c, self.img_w_c, normalized=True)
        img_feats_c, pcd_feats_c = self.transformer(
            img_feats_c.unsqueeze(0), img_pixels_c.unsqueeze(0), pcd_feats_c.unsqueeze(0),
            pcd_points_c.unsqueeze(0),
        )  # fmt: skip
        img_feats_c = (
            img_feats_c.transpose(1, 2).contiguous().view(1, -1, self.img_h_c, self.img_w_c)
        )
        all_img_feats_c = self.img_pyramid(img_feats_c)
        all_img_feats_c = [
            x.squeeze(0).view(x.shape[1], -1).transpose(0, 1) for x in all_img_feats_c
        ]
        img_feats_c = F.normalize(torch.cat(all_img_feats_c, dim=0), p=2, dim=1)
        pcd_feats_c = F.normalize(pcd_feats_c.squeeze(0), p=2, dim=1)
        output_dict["img_feats_c"] = img_feats_c
        output_dict["pcd_feats_c"] = pcd_feats_c

        _, pcd_node_sizes, pcd_node_masks, pcd_node_knn_indices, pcd_node_knn_masks = (
            point_to_node_partition(pcd_points_f, pcd_points_c, self.pcd_num_points_in_patch)
        )
        pcd_node_masks = torch.logical_and(
            pcd_node_masks, torch.gt(pcd_node_sizes, self.pcd_min_node_size)
        )
        pad_points = torch.cat([pcd_points_f, torch.ones_like(pcd_points_f[:1]) * 1e10], dim=0)
        pcd_node_knn_points = pad_points[pcd_node_knn_indices]
        pad_pixels = torch.cat([pcd_pixels_f, torch.ones_like(pcd_pixels_f[:1]) * 1e10], dim=0)
        pcd_node_knn_pixels = pad_pixels[pcd_node_knn_indices]

        all_knn_indices, all_node_masks, all_levels, all_total = [], [], [], []
        gt = {"img": [], "pcd": [], "img_ov": [], "pcd_ov": [], "lvl": []}
        img_h_c, img_w_c, total = self.img_h_c, self.img_w_c, 0
        for i in range(self.img_num_levels_c):
            knn_points, knn_pixels, knn_indices, knn_masks, node_masks = patchify(
                img_points_f, img_pixels_f, img_masks_f, img_h, img_w, img_h_c, img_w_c, stride=2
            )
            num_nodes = img_h_c * img_w_c
            all_knn_indices.append(knn_indices)
            all_node_masks.append(node_masks)
            all_levels.append(torch.full((num_nodes,), i, dtype=torch.long))
            all_total.append(total)
            ii, pp, io, po = node_correspondences(
                node_masks, knn_points, knn_pixels, knn_masks, pcd_node_masks,
                pcd_node_knn_points, pcd_node_knn_pixels, pcd_node_knn_masks, transform,
                self.matching_radius_2d, self.matching_radius_3d,
            )  # fmt: skip
            gt["img"].append(ii + total)
            gt["pcd"].append(pp)
            gt["img_ov"].append(io)
            gt["pcd_ov"].append(po)
            gt["lvl"].append(torch.full_like(ii, i))
            img_h_c, img_w_c = img_h_c // 2, img_w_c // 2
            total += num_nodes
        img_node_masks = torch.cat(all_node_masks, dim=0)
        img_node_levels = torch.cat(all_levels, dim=0)
        output_dict["img_num_nodes"] = total
        output_dict["pcd_num_nodes"] = pcd_points_c.shape[0]
        io, po = torch.cat(gt["img_ov"]), torch.cat(gt["pcd_ov"])
        output_dict["gt_img_node_corr_indices"] = torch.cat(gt["img"])
        output_dict["gt_pcd_node_corr_indices"] = torch.cat(gt["pcd"])
        output_dict["gt_img_node_corr_overlaps"] = io
        output_dict["gt_pcd_node_corr_overlaps"] = po
        output_dict["gt_img_node_corr_levels"] = torch.cat(gt["lvl"])
        output_dict["gt_node_corr_min_overlaps"] = torch.minimum(io, po)
        output_dict["gt_node_corr_max_overlaps"] = torch.maximum(io, po)

        img_channels_f = img_feats_f.shape[1]
        img_feats_f = F.normalize(
            img_feats_f.squeeze(0).view(img_channels_f, -1).transpose(0, 1), p=2, dim=1
        )
        pcd_feats_f = F.normalize(pcd_feats_f, p=2, dim=1)
        output_dict["img_feats_f"] = img_feats_f
        output_dict["pcd_feats_f"] = pcd_feats_f

        if not self.training:
            img_node_corr_indices, pcd_node_corr_indices, node_corr_scores = self.coarse_matching(
                img_feats_c, pcd_feats_c, img_node_masks, pcd_node_masks
            )
            img_node_corr_levels = img_node_levels[img_node_corr_indices]
            output_dict["img_node_corr_indices"] = img_node_corr_indices
            output_dict["pcd_node_corr_indices"] = pcd_node_corr_indices
            output_dict["img_node_corr_levels"] = img_node_corr_levels
            pcd_padded_feats_f = torch.cat([pcd_feats_f, torch.zeros_like(pcd_feats_f[:1])], dim=0)
            all_img_corr, all_pcd_corr = [], []
            for i in range(self.img_num_levels_c):
                node_corr_masks = torch.eq(img_node_corr_levels, i)
                if node_corr_masks.sum().item() == 0:
                    continue
                cur_img = img_node_corr_indices[node_corr_masks] - all_total[i]
                cur_pcd = pcd_node_corr_indices[node_corr_masks]
                img_knn = all_knn_indices[i][cur_img]
                img_knn_masks = torch.ones_like(img_knn, dtype=torch.bool)
                pcd_knn = pcd_node_knn_indices[cur_pcd]
                pcd_knn_masks = pcd_node_knn_masks[cur_pcd]
                similarity = img_feats_f[img_knn] @ pcd_padded_feats_f[pcd_knn].transpose(1, 2)
                b, r, c, _ = batch_mutual_topk_select(
                    similarity, k=1, row_masks=img_knn_masks, col_masks=pcd_knn_masks,
                    threshold=self.fine_threshold, largest=True, mutual=True,
                )  # fmt: skip
                all_img_corr.append(img_knn[b, r])
                all_pcd_corr.append(pcd_knn[b, c])
            img_corr_indices = torch.cat(all_img_corr, dim=0)
            pcd_corr_indices = torch.cat(all_pcd_corr, dim=0)
            num_points_f = pcd_points_f.shape[0]
            unique = torch.unique(img_corr_indices * num_points_f + pcd_corr_indices)
            img_corr_indices = torch.div(unique, num_points_f, rounding_mode="floor")
            pcd_corr_indices = unique % num_points_f
            output_dict["img_corr_points"] = img_points_f[img_corr_indices]
            output_dict["img_corr_pixels"] = img_pixels_f[img_corr_indices]
            output_dict["img_corr_indices"] = img_corr_indices
            output_dict["pcd_corr_points"] = pcd_points_f[pcd_corr_indices]
            output_dict["pcd_corr_pixels"] = pcd_pixels_f[pcd_corr_indices]
            output_dict["pcd_corr_indices"] = pcd_corr_indices
            output_dict["corr_scores"] = (
                img_feats_f[img_corr_indices] * pcd_feats_f[pcd_corr_indices]
            ).sum(1)
        output_dict["duration"] = 0.0
        return output_dict


def create_model(cfg):
    return MATR2D3D(cfg)


# ----- the loss ----------------------------------------------------------------------------------
class CircleLoss(nn.Module):
    def __init__(self, pos_margin, neg_margin, pos_optimal, neg_optimal, log_scale):
        super().__init__()
        self.args = (pos_margin, neg_margin, pos_optimal, neg_optimal)
        self.log_scale = log_scale

    def forward(self, pos_masks, neg_masks, feat_dists, pos_scales=None):
        return circle_loss(feat_dists, pos_masks, neg_masks, *self.args, log_scale=self.log_scale,
                           pos_scales=pos_scales)  # fmt: skip


class CoarseMatchingLoss(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        c = cfg.loss.coarse_loss
        self.weighted_circle_loss = CircleLoss(
            c.positive_margin, c.negative_margin, c.positive_optimal, c.negative_optimal,
            c.log_scale,
        )  # fmt: skip
        self.positive_overlap = c.positive_overlap
        self.negative_overlap = c.negative_overlap
        self.eps = 1e-8

    def forward(self, output_dict):
        img_feats, pcd_feats = output_dict["img_feats_c"], output_dict["pcd_feats_c"]
        i, j = output_dict["gt_img_node_corr_indices"], output_dict["gt_pcd_node_corr_indices"]
        min_ov = output_dict["gt_node_corr_min_overlaps"]
        max_ov = output_dict["gt_node_corr_min_overlaps"]  # sic: the real loss reads the min here
        feat_dists = torch.sqrt((2.0 - 2.0 * img_feats @ pcd_feats.T).clamp(min=0.0) + self.eps)
        min_overlaps = torch.zeros_like(feat_dists)
        min_overlaps[i, j] = min_ov
        pos_masks = torch.gt(min_overlaps, self.positive_overlap)
        pos_scales = torch.sqrt(min_overlaps * pos_masks.float())
        max_overlaps = torch.zeros_like(feat_dists)
        max_overlaps[i, j] = max_ov
        neg_masks = torch.lt(max_overlaps, self.negative_overlap)
        return self.weighted_circle_loss(pos_masks, neg_masks, feat_dists, pos_scales)


class FineMatchingLoss(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        f = cfg.loss.fine_loss
        self.max_correspondences = f.max_correspondences
        self.radii = (
            f.positive_radius_3d,
            f.negative_radius_3d,
            f.positive_radius_2d,
            f.negative_radius_2d,
        )
        self.circle_loss = CircleLoss(f.positive_margin, f.negative_margin, f.positive_optimal,
                                      f.negative_optimal, f.log_scale)  # fmt: skip

    def forward(self, data_dict, output_dict):
        assert data_dict["batch_size"] == 1, "Only support the batch_size of 1."
        transform = data_dict["transform"]
        pixels = data_dict["img_corr_pixels"][: self.max_correspondences]  # deterministic here
        pcd_sel = data_dict["pcd_corr_indices"][: self.max_correspondences]
        img_sel = pixels[:, 0] * data_dict["image_w"] + pixels[:, 1]
        pcd_points = output_dict["pcd_points_f"] @ transform[:3, :3].T + transform[:3, 3]
        d3 = torch.cdist(output_dict["img_points_f"][img_sel], pcd_points[pcd_sel])
        d2 = torch.cdist(pixels.float(), output_dict["pcd_pixels_f"][pcd_sel])
        p3, n3, p2, n2 = self.radii
        pos = (d3 < p3) & (d2 < p2)
        neg = (d3 > n3) | (d2 > n2)
        img_f, pcd_f = output_dict["img_feats_f"][img_sel], output_dict["pcd_feats_f"][pcd_sel]
        fdist = torch.cdist(img_f, pcd_f) ** 2  # pairwise_distance(normalized=False): squared
        loss = self.circle_loss(pos, neg, fdist)
        with torch.no_grad():
            hit = pos[torch.arange(len(fdist)), fdist.argmin(1)] & pos.any(1)
            recall = hit.sum() / (pos.any(1).sum() + 1e-12)
        return loss, recall


class OverallLoss(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.c_loss = CoarseMatchingLoss(cfg)
        self.f_loss = FineMatchingLoss(cfg)
        self.weight_c_loss = cfg.loss.coarse_loss.weight
        self.weight_f_loss = cfg.loss.fine_loss.weight

    def forward(self, data_dict, output_dict):
        c_loss = self.c_loss(output_dict) * self.weight_c_loss
        f_loss, f_recall = self.f_loss(data_dict, output_dict)
        f_loss = f_loss * self.weight_f_loss
        return {"loss": c_loss + f_loss, "c_loss": c_loss, "f_loss": f_loss, "f_recall": f_recall}


# ----- test helpers ------------------------------------------------------------------------------
def build_standin(seed: int = 0, **cfg_options: Any) -> tuple[MATR2D3D, OverallLoss]:
    """A tiny stand-in model and its loss, with seeded random weights."""
    torch.manual_seed(seed)
    cfg = make_cfg(**cfg_options)
    return create_model(cfg), OverallLoss(cfg)


def make_standin_batch(seed: int = 0, height: int = 48, width: int = 64,
                       num_nodes: int = 24, transform: Optional[bool] = True) -> dict:  # fmt: skip
    """One tiny synthetic RGB-D + point cloud sample in the collated 2D3D-MATR layout."""
    g = torch.Generator().manual_seed(seed)
    scene = make_synthetic_scene(height, width, num_points=600, generator=g)
    return make_matr2d3d_batch(
        scene["image"], scene["depth"], scene["intrinsics"], scene["points"],
        scene["transform"] if transform else None, num_nodes=num_nodes,
    )  # fmt: skip
