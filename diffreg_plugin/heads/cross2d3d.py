"""The 2D-3D head ``cross2d3d`` (image to point cloud registration, 2D3D-MATR-style hosts).

Rows are the point cloud's superpoints (the source, as in the paper), columns the image's
superpixels. The condition: ``feats0`` (B, M, C0) point features, ``feats1`` (B, N, C1) image
features, ``pos0`` (B, M, 3) superpoints in the point cloud's frame, ``pos1`` (B, N, 2)
superpixel centres in pixels, ``extras["K"]`` the intrinsics, ``extras["depth1"]`` (B, N) the
superpixel depths (lifted variant), optional ``extras["image_size"] = (h, w)``; see
:mod:`diffreg_plugin.heads.cross2d3d`.

Stages: embed = LayerNorm + Linear of each modality's features, then the registered 2D-3D
match-to-warp embedding (``lifted_procrustes_fourier``: soft Procrustes onto depth-lifted
superpixels; ``pnp_fourier``: weighted PnP from soft 2D-3D pairs), which adds Fourier codes of
the warped superpoints and of the superpixels; transformer = interleaved self/cross layers with
standard attention (no rotary codes: the two sides live in different spaces; their shared
codes are in the tokens); logits = ``<W0 f0, W1 f1> / sqrt(d)``, bias-free; projection =
Sinkhorn with a learnable dustbin (the official code's ``log_optimal_transport`` with a bin
score: many superpoints fall outside the image).

Match-to-warp embeddings (``lifted_procrustes_fourier``, ``pnp_fourier``).

Rows are the point cloud's superpoints (the source), columns the image's superpixels. The
condition carries:

- ``cond.pos0`` (B, M, 3): superpoint coordinates in the point cloud's own frame;
- ``cond.pos1`` (B, N, 2): superpixel centres ``(u, v)`` in pixels;
- ``cond.extras["K"]``: the intrinsics, (B, 3, 3) or one (3, 3) for the batch (required);
- ``cond.extras["depth1"]`` (B, N): camera-frame depth of each superpixel centre (the lifted
  variant; from the sensor or a monocular estimator; valid where finite and > 0);
- ``cond.extras["image_size"]``: ``(h, w)`` in pixels, or a (B, 2) tensor of them (optional;
  default ``(2 cy + 1, 2 cx + 1)`` from ``K``), used to normalise pixels.

Both embeddings read the projected noisy matrix ``p_t`` (B, M, N), estimate the camera pose it
implies, move the superpoints into the camera frame and add NeRF-style Fourier codes (linear
layers) to the tokens; a shared code layer gives a superpoint and the superpixel it lands on the
same additive code:

- ``lifted_procrustes_fourier`` (the paper's depth-lifted variant): superpixel centres are lifted
  to 3D with ``depth1``; soft Procrustes (as ``procrustes_rotary``) aligns the superpoints to
  their soft lifted partners; tokens get the 3D code of the warped superpoints / the lifted
  centres and the 2D code of their pixels. The translation is kept (the official code centres
  the warped points by their own mean, which erases it).
- ``pnp_fourier`` (the paper's "Diff-PnP", no depth): each superpoint's soft pixel
  (row-normalised ``p_t @ pos1``) and :func:`~diffreg_plugin.pnp.weighted_pnp` give the pose;
  tokens get the 2D code of the projected superpoints / of the superpixel centres.

Flags instead of NaN: an item whose pose is undetermined keeps the identity (flag
``degenerate``); superpoints behind the camera get a zero pixel code and the flag ``front = 0``;
superpixels without valid depth a zero 3D code and ``valid = 0``. As in
:mod:`~diffreg_plugin.heads.points3d`, the geometry runs without autograd (``p_t`` is the
projection of a noisy input; no parameter sits upstream of it).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping, NamedTuple, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin._checks import check_int, check_positive, check_tensor, is_tracing
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import Tokens
from diffreg_plugin.embeddings import fourier_features
from diffreg_plugin.geometry import apply_transform, weighted_procrustes
from diffreg_plugin.heads.generic import GenericConfig, GenericDenoiser
from diffreg_plugin.heads.points3d import soft_targets
from diffreg_plugin.pnp import _pinhole, lift_pixels, project_points, weighted_pnp
from diffreg_plugin.registry import DENOISERS, EMBEDDINGS

__all__ = [
    "check_cross_condition",
    "Cross2D3DConfig",
    "Cross2D3DDenoiser",
    "CrossWarp",
    "image_size",
    "intrinsics",
    "LiftedProcrustesFourierEmbedding",
    "normalized_pixels",
    "PnPFourierEmbedding",
    "superpixel_depth",
]


# ----- warp embeddings -------------------------------------------------------------------------
# ----- the condition ------------------------------------------------------------------------------
def intrinsics(cond: MatchingCondition, name: str = "cross2d3d") -> Tensor:
    """``cond.extras["K"]`` as a (B, 3, 3) tensor (a (3, 3) one is shared by the batch).

    Raises:
        ValueError: missing, not a floating tensor of shape (B, 3, 3) / (3, 3), on another
            device, or non-finite.
    """
    if "K" not in cond.extras:
        raise ValueError(
            f"{name} needs the camera intrinsics in cond.extras['K'] (B, 3, 3), pixels; "
            f"extras has {sorted(cond.extras)}"
        )
    K = cond.extras["K"]
    B = cond.batch_size
    if isinstance(K, Tensor) and K.dim() == 2:
        check_tensor("cond.extras['K']", K, (3, 3), floating=True)
        K = K.expand(B, 3, 3)
    check_tensor("cond.extras['K']", K, (B, 3, 3), floating=True, finite=True)
    if K.device != cond.device:
        raise ValueError(f"cond.extras['K']: expected device {cond.device}, got {K.device}")
    return K


def superpixel_depth(cond: MatchingCondition, name: str = "cross2d3d") -> Tensor:
    """``cond.extras["depth1"]`` (B, N); NaN, inf and values <= 0 are allowed (= no depth)."""
    if "depth1" not in cond.extras:
        raise ValueError(
            f"{name} needs the depth of each superpixel centre in cond.extras['depth1'] (B, N) "
            "(camera-frame z, > 0 where valid); use embedding='pnp_fourier' when there is no "
            f"depth; extras has {sorted(cond.extras)}"
        )
    B, _, N = cond.shape
    depth = check_tensor("cond.extras['depth1']", cond.extras["depth1"], (B, N), floating=True)
    if depth.device != cond.device:
        raise ValueError(
            f"cond.extras['depth1']: expected device {cond.device}, got {depth.device}"
        )
    return depth


def image_size(cond: MatchingCondition, K: Tensor) -> Tensor:
    """The image size per item as a (B, 2) tensor ``(w, h)`` (note: x first), floating.

    From ``cond.extras["image_size"] = (h, w)`` (or a (B, 2) tensor of ``(h, w)`` rows), else
    ``(2 cx + 1, 2 cy + 1)`` from ``K``: about the image when the principal point is central.
    """
    B = cond.batch_size
    dtype = torch.promote_types(K.dtype, torch.float32)
    value: Any = cond.extras.get("image_size")
    if value is None:
        return torch.stack([2 * K[:, 0, 2] + 1, 2 * K[:, 1, 2] + 1], dim=-1).to(dtype)
    message = (
        "cond.extras['image_size']: expected (h, w) in pixels (two numbers > 0) or a (B, 2) "
        f"tensor of them, got {value!r}"
    )
    if isinstance(value, Tensor):
        if value.shape not in ((2,), (B, 2)) or value.is_complex():
            raise ValueError(message)
        hw = value.to(device=K.device, dtype=dtype).reshape(-1, 2).expand(B, 2)
    else:
        try:
            h, w = (float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(message) from None
        hw = torch.tensor([[h, w]], dtype=dtype, device=K.device).expand(B, 2)
    # A data-dependent check: skipped while torch.export/compile trace (see is_tracing).
    if hw.numel() and not is_tracing() and not bool(((hw > 0) & torch.isfinite(hw)).all()):
        raise ValueError(message)
    return hw.flip(-1)


def normalized_pixels(pixels: Tensor, size_wh: Tensor, clip: float = 1.0) -> Tensor:
    """Pixels ``(u, v)`` (B, L, 2) to ``(u / w - 1/2, v / h - 1/2)``, clamped to ``[-clip, clip]``.

    Inside the image the values lie in ``[-1/2, 1/2]``; with the default clip the NeRF code's
    lowest frequency (angle ``pi x``) is one-to-one on everything it sees.
    """
    return (pixels / size_wh[:, None, :] - 0.5).clamp(-clip, clip)


def _check_positions(name: str, cond: MatchingCondition) -> None:
    for side, dim, what in (("pos0", 3, "superpoint xyz"), ("pos1", 2, "superpixel (u, v)")):
        pos = getattr(cond, side)
        length = cond.shape[1 + int(side[-1])]
        if pos is None:
            raise ValueError(
                f"{name} needs cond.{side} (B, {'MN'[int(side[-1])]}, {dim}): the {what} "
                f"positions; cond.{side} is missing"
            )
        if pos.shape[-1] != dim or pos.shape[1] != length:
            raise ValueError(
                f"{name}: cond.{side} must be (B, {'MN'[int(side[-1])]}, {dim}) ({what}), got "
                f"{tuple(pos.shape)}"
            )


def check_cross_condition(cond: MatchingCondition, name: str, need_depth: bool) -> None:
    """Raise a ValueError naming the field when ``cond`` lacks what a 2D-3D embedding needs.

    Checks ``cond.pos0`` (B, M, 3), ``cond.pos1`` (B, N, 2), ``cond.extras['K']``, optionally
    ``cond.extras['depth1']``, and the format of ``cond.extras['image_size']``. Works for M = 0.
    """
    _check_positions(name, cond)
    K = intrinsics(cond, name)
    if need_depth:
        superpixel_depth(cond, name)
    image_size(cond, K)


# ----- the warp -----------------------------------------------------------------------------------
class CrossWarp(NamedTuple):
    """The camera pose and the warp a 2D-3D matrix implies.

    warped0: (B, M, 3) superpoints moved into the camera frame (``pos0 @ R.T + t``).
    pixels0: (B, M, 2) their projection (pixels; 0 where not in front).
    front0: (B, M) bool, the warped superpoint has depth > 0.
    mass0: (B, M) row mass of ``p_t``; mass1: (B, N) column mass.
    R: (B, 3, 3), t: (B, 3): the pose (identity / zero for degenerate items).
    degenerate: (B,) bool.
    lifted1: (B, N, 3) lifted superpixel centres (0 where invalid), or None (PnP variant).
    valid1: (B, N) bool, valid depth (and valid column), or None (PnP variant).
    """

    warped0: Tensor
    pixels0: Tensor
    front0: Tensor
    mass0: Tensor
    mass1: Tensor
    R: Tensor
    t: Tensor
    degenerate: Tensor
    lifted1: Optional[Tensor] = None
    valid1: Optional[Tensor] = None


def _geometry_dtype(device: torch.device) -> torch.dtype:
    """float64 for the pose solvers where the device has it (not MPS), else float32.

    The systems are small (3 x 3, 12 x 12 per item), and the DLT's normal matrix squares the
    condition number: in float32 nearly planar clouds would be flagged degenerate.
    """
    return torch.float32 if device.type == "mps" else torch.float64


class _CrossFourierEmbedding(nn.Module):
    """Shared part: the 2D code layer, per-side flag/mass layers, the forward."""

    name = "cross2d3d"
    need_depth = False
    n_extra1 = 1

    def __init__(self, d_model: int, n_freqs: int = 10) -> None:
        super().__init__()
        self.d_model = check_int("d_model", d_model, 1)
        self.n_freqs = check_int("n_freqs", n_freqs, 1)
        # One code layer per modality, shared by both sides: partners get equal codes.
        self.code2 = nn.Linear(4 * self.n_freqs, d_model)
        # [row mass, degenerate, front, inside the image]; [column mass (, valid depth)].
        self.extra0 = nn.Linear(4, d_model)
        self.extra1 = nn.Linear(self.n_extra1, d_model)

    def check_condition(self, cond: MatchingCondition) -> None:
        """Raise a ValueError naming the missing / malformed field of ``cond``."""
        check_cross_condition(cond, self.name, self.need_depth)

    def warp(self, p_t: Tensor, cond: MatchingCondition) -> CrossWarp:  # pragma: no cover
        raise NotImplementedError

    def _pixel_code(self, pixels: Tensor, size_wh: Tensor, dtype: torch.dtype) -> Tensor:
        return self.code2(
            fourier_features(normalized_pixels(pixels, size_wh), self.n_freqs).to(dtype)
        )

    def _extra1(self, w: CrossWarp) -> Tensor:
        return w.mass1[..., None]

    def _codes3(
        self, w: CrossWarp, cond: MatchingCondition, dtype: torch.dtype
    ) -> tuple[Tensor, Tensor]:
        zero0 = torch.zeros((), dtype=dtype, device=cond.device)
        return zero0, zero0

    def forward(self, p_t: Tensor, cond: MatchingCondition, tokens: Tokens) -> Tokens:
        """Add the codes of the warp implied by ``p_t``.

        Args:
            p_t: projected noisy matrix, (B, M, N), exactly 0 at invalid entries.
            cond: the condition (see the module docstring for the fields).
            tokens: base tokens tok0 (B, M, d), tok1 (B, N, d).

        Returns:
            Tokens(tok0, tok1, pe0, pe1) with the codes added (pe passed through).
        """
        w = self.warp(p_t, cond)  # validates cond
        dtype = tokens.tok0.dtype
        K = intrinsics(cond, self.name)
        size = image_size(cond, K).to(w.pixels0.dtype)
        front = w.front0[..., None]
        pixels0 = torch.where(front, w.pixels0, torch.zeros_like(w.pixels0))
        inside = front & ((w.pixels0 >= 0) & (w.pixels0 <= size[:, None, :])).all(-1, keepdim=True)
        code0 = self._pixel_code(pixels0, size, dtype) * front.to(dtype)
        code1 = self._pixel_code(cond.pos1.to(size.dtype), size, dtype)
        extra0 = torch.cat(
            [w.mass0[..., None], w.degenerate[:, None, None].expand_as(front), front, inside], -1
        ).to(dtype)
        c30, c31 = self._codes3(w, cond, dtype)
        tok0 = tokens.tok0 + code0 + c30 + self.extra0(extra0)
        tok1 = tokens.tok1 + code1 + c31 + self.extra1(self._extra1(w).to(dtype))
        return Tokens(tok0, tok1, tokens.pe0, tokens.pe1)


@EMBEDDINGS.register("lifted_procrustes_fourier")
class LiftedProcrustesFourierEmbedding(_CrossFourierEmbedding):
    """Depth-lifted 2D-3D match-to-warp: soft Procrustes onto the lifted superpixel centres.

    The superpixel centres are lifted with ``cond.extras["depth1"]`` (only columns with a
    valid depth take part). Each superpoint's soft target is ``y_i = sum_j p_ij X_j / m_i``
    over those columns, ``m_i`` its mass there; weighted Procrustes (weights ``m_i``) gives the
    pose ``(R, t)`` that best explains the whole soft matrix, and the superpoints move into the
    camera frame, translation included. Codes (added to the tokens):

    - 3D: ``Linear(fourier((x - o) / position_scale))`` of the warped superpoints (tok0) and of
      the lifted centres (tok1; zero without depth), one layer for both; ``o`` is the mean of
      the item's valid lifted centres, a shared origin that keeps the values small (partners
      still get identical codes; the absolute camera-frame offset is kept, unlike the official
      code's per-side centring);
    - 2D: the shared pixel code of the warped superpoints' projection (tok0, zero behind the
      camera) and of the superpixel centres (tok1);
    - flags: ``Linear([row mass, degenerate, front, inside])`` (tok0),
      ``Linear([column mass, valid depth])`` (tok1).

    Args:
        d_model: token width.
        n_freqs: Fourier frequencies ``pi 2^k``, k < n_freqs (official code: 10, without pi).
        position_scale: metres (the positions' units) per unit of the 3D code. The default 4
            with values clamped to [-1, 1] gives periods from 8 m down to 1.6 cm for 10
            frequencies (the official code: 6.3 m to 1.2 cm), covering indoor RGB-D scenes.
    """

    name = "lifted_procrustes_fourier"
    need_depth = True
    n_extra1 = 2

    def __init__(self, d_model: int, n_freqs: int = 10, position_scale: float = 4.0) -> None:
        super().__init__(d_model, n_freqs)
        self.position_scale = check_positive("position_scale", position_scale)
        self.code3 = nn.Linear(6 * self.n_freqs, d_model)

    @torch.no_grad()
    def warp(self, p_t: Tensor, cond: MatchingCondition) -> CrossWarp:
        """The soft-Procrustes warp of ``cond.pos0`` onto the lifted centres; no autograd."""
        self.check_condition(cond)
        K = intrinsics(cond, self.name)
        cdtype = _geometry_dtype(p_t.device)
        Kc = K.to(cdtype)
        lifted = lift_pixels(cond.pos1.to(cdtype), superpixel_depth(cond, self.name).to(cdtype), Kc)
        valid1 = lifted.valid & cond.mask1
        p = p_t.to(cdtype).masked_fill(~cond.pair_mask, 0.0)
        target, mass_lifted = soft_targets(p.masked_fill(~valid1[:, None, :], 0.0), lifted.points)
        x = cond.pos0.to(cdtype)
        R, t, degenerate = weighted_procrustes(x, target, mass_lifted, cond.mask0)
        eye = torch.eye(3, dtype=cdtype, device=p.device).expand_as(R)
        R = torch.where(degenerate[:, None, None], eye, R)
        t = torch.where(degenerate[:, None], torch.zeros_like(t), t)
        warped = apply_transform(x, R, t)
        proj = _pinhole(warped, Kc)
        front = (proj.depth > 0) & cond.mask0
        return CrossWarp(
            warped, proj.pixels, front, p.sum(-1), p.sum(1), R, t, degenerate,
            lifted.points, valid1,
        )  # fmt: skip

    def _extra1(self, w: CrossWarp) -> Tensor:
        return torch.stack([w.mass1, w.valid1.to(w.mass1.dtype)], -1)

    def _codes3(
        self, w: CrossWarp, cond: MatchingCondition, dtype: torch.dtype
    ) -> tuple[Tensor, Tensor]:
        valid = w.valid1[..., None].to(w.lifted1.dtype)
        count = valid.sum(1, keepdim=True)
        origin = (w.lifted1 * valid).sum(1, keepdim=True) / count.clamp_min(1.0)

        def code(x: Tensor) -> Tensor:
            scaled = ((x - origin) / self.position_scale).clamp(-1.0, 1.0)
            return self.code3(fourier_features(scaled, self.n_freqs).to(dtype))

        return code(w.warped0), code(w.lifted1) * valid.to(dtype)


@EMBEDDINGS.register("pnp_fourier")
class PnPFourierEmbedding(_CrossFourierEmbedding):
    """Depth-free 2D-3D match-to-warp ("Diff-PnP"): weighted PnP from the soft 2D-3D pairs.

    Each superpoint's soft pixel is ``y_i = sum_j p_ij pos1_j / m_i`` with its row mass
    ``m_i`` as the weight; :func:`~diffreg_plugin.pnp.weighted_pnp` (DLT + refinement, float64
    where the device has it) gives the pose, and the superpoints are projected into the image.
    Codes: the shared pixel code of the projected superpoints (tok0, zero behind the camera)
    and of the superpixel centres (tok1); flags ``Linear([row mass, degenerate, front,
    inside])`` (tok0) and ``Linear([column mass])`` (tok1).

    The paper names EPnP; the official code has no Diff-PnP. We use the weighted DLT, which
    needs at least 6 non-coplanar weighted superpoints (fewer, or a planar cloud, gives the
    identity with ``degenerate`` set).

    ``robust_iters`` > 0 re-solves with Cauchy weights ``m_i / (1 + (e_i / s)^2)``, ``e_i`` the
    reprojection error of row i under the current pose and ``s`` their median (>= 1 px); rows
    behind the current camera drop out; an item keeps its previous pose where a re-solve is
    degenerate. Off by default: on small synthetic problems it made the pose from moderately
    noisy matrices (t = 200-300 of 1000) several times more accurate but did not speed up
    learning, and each iteration is one more PnP solve.

    Args:
        d_model: token width.
        n_freqs: Fourier frequencies of the pixel code.
        refine_steps: Levenberg-Marquardt steps after the DLT (see ``weighted_pnp``).
        robust_iters: iteratively reweighted re-solves (0 = one weighted solve).
    """

    name = "pnp_fourier"

    def __init__(
        self,
        d_model: int,
        n_freqs: int = 10,
        refine_steps: int = 3,
        robust_iters: int = 0,
    ) -> None:
        super().__init__(d_model, n_freqs)
        self.refine_steps = check_int("refine_steps", refine_steps, 0)
        self.robust_iters = check_int("robust_iters", robust_iters, 0)

    @torch.no_grad()
    def warp(self, p_t: Tensor, cond: MatchingCondition) -> CrossWarp:
        """The weighted-PnP pose implied by ``p_t`` and the projected superpoints; no autograd."""
        self.check_condition(cond)
        K = intrinsics(cond, self.name).to(_geometry_dtype(p_t.device))
        p = p_t.to(K.dtype).masked_fill(~cond.pair_mask, 0.0)
        soft_pixels, mass0 = soft_targets(p, cond.pos1.to(K.dtype))
        x = cond.pos0.to(K.dtype)
        weights = mass0
        R, t, degenerate = weighted_pnp(
            x, soft_pixels, weights, K, cond.mask0, refine_steps=self.refine_steps
        )
        for _ in range(self.robust_iters):
            proj = project_points(x, R, t, K)
            err = (proj.pixels - soft_pixels).norm(dim=-1)
            seen = (proj.depth > 0) & cond.mask0 & (weights > 0)
            err = torch.where(seen, err, torch.full_like(err, float("nan")))
            scale = torch.nanmedian(err, dim=1, keepdim=True).values
            scale = torch.where(torch.isfinite(scale), scale, torch.ones_like(scale)).clamp_min(1.0)
            # Cauchy weights; points behind the current camera and empty rows drop out.
            robust = torch.where(seen, weights / (1.0 + (err / scale) ** 2), torch.zeros_like(err))
            R2, t2, bad = weighted_pnp(
                x, soft_pixels, robust, K, cond.mask0, refine_steps=self.refine_steps
            )
            R = torch.where(bad[:, None, None], R, R2)
            t = torch.where(bad[:, None], t, t2)
        proj = project_points(x, R, t, K)
        warped = apply_transform(x, R, t)
        front = (proj.depth > 0) & cond.mask0
        return CrossWarp(warped, proj.pixels, front, mass0, p.sum(1), R, t, degenerate)


# ----- the heads -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Cross2D3DConfig(GenericConfig):
    """Options of the ``cross2d3d`` head (the shared ones are documented on ``DenoiserConfig``).

    feat_dim: width C0 of the point features ``cond.feats0``; feat_dim1: width C1 of the image
        features ``cond.feats1``. 2D3D-MATR's coarse features are 256 wide on both sides; the
        two may differ.
    n_freqs: Fourier frequencies of the embeddings' codes (official code: 10).
    position_scale: units of ``pos0`` (metres) per unit of the lifted 3D code (see
        ``LiftedProcrustesFourierEmbedding``).
    pnp_refine_steps: Levenberg-Marquardt steps after the DLT of ``pnp_fourier``.
    The three are handed to the embedding unless ``embedding_options`` sets them.

    Defaults: d_model 96, 6 layers (self/cross x 3, as the official denoiser), 4 heads,
    Gaussian noise (the official RGB-D config), Sinkhorn with 10 iterations and a learnable
    dustbin (initial score 1.0; the official code: 3 iterations, bin score 1.0), the lifted
    embedding, no timestep embedding (the official code has none).
    """

    d_model: int = 96
    n_layers: int = 6
    n_heads: int = 4
    noise: str = "gaussian"
    projection: str = "sinkhorn"
    sinkhorn_iters: int = 10
    dustbin: bool = True
    embedding: str = "lifted_procrustes_fourier"
    feat_dim: int = 256
    feat_dim1: Optional[int] = 256
    n_freqs: int = 10
    position_scale: float = 4.0
    pnp_refine_steps: int = 3

    BOUNDS: ClassVar[Mapping[str, tuple]] = {
        **GenericConfig.BOUNDS,
        "n_freqs": (1, None),
        "position_scale": ("> 0", None),
        "pnp_refine_steps": (0, None),
    }


@DENOISERS.register("cross2d3d")
class Cross2D3DDenoiser(GenericDenoiser):
    """Diff-Reg's 2D-3D head: point cloud superpoints (rows) against image superpixels (columns).

    The generic network with the 2D-3D warp embeddings. Needs features of widths ``feat_dim`` /
    ``feat_dim1`` and, with the built-in embeddings, ``cond.pos0`` (B, M, 3), ``cond.pos1``
    (B, N, 2), ``cond.extras["K"]`` and, for the lifted variant, ``cond.extras["depth1"]``.
    See the module docstring for the stages.
    """

    config_class = Cross2D3DConfig

    def embedding_defaults(self) -> dict:
        cfg = self.config
        return {
            "n_freqs": cfg.n_freqs,
            "position_scale": cfg.position_scale,
            "refine_steps": cfg.pnp_refine_steps,
        }

    def repeat_condition(self, cond: MatchingCondition, k: int) -> MatchingCondition:
        """Repeat each item ``k`` times; a shared (3, 3) ``K`` or ``(h, w)`` image size is first
        expanded to one row per item, so that it is not mistaken for per-item values."""
        extras = dict(cond.extras)
        if "K" in extras:
            K = intrinsics(cond)
            extras["K"] = K
            if "image_size" in extras:
                extras["image_size"] = image_size(cond, K).flip(-1)
        return dataclasses.replace(cond, extras=extras).repeat_items(k)

    def example_condition(
        self, batch: int = 2, *, generator: Optional[torch.Generator] = None
    ) -> MatchingCondition:
        """6 points 1-3 m in front of an 80 x 60 px camera (identity pose), seen at 5 of 5
        superpixels with their depths; ``K``, ``depth1`` and ``image_size`` in the extras."""
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        cond = super().example_condition(batch, generator=g)
        B, M, N = cond.shape
        dtype, device = cond.dtype, cond.device
        K = torch.tensor([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]], dtype=dtype)
        pixels = torch.rand(B, max(M, N), 2, generator=g, dtype=dtype) * torch.tensor(
            [80.0, 60.0], dtype=dtype
        )
        depth = 1.0 + 2.0 * torch.rand(B, max(M, N), generator=g, dtype=dtype)
        points = torch.cat([(pixels - K[:2, 2]) / 100.0 * depth[..., None], depth[..., None]], -1)
        return dataclasses.replace(
            cond,
            pos0=points[:, :M].to(device),
            pos1=pixels[:, :N].to(device),
            extras={"K": K.to(device), "depth1": depth[:, :N].to(device), "image_size": (60, 80)},
        )
