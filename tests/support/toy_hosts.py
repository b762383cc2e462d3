"""Stand-in hosts for the wrap tests: tiny matchers with the calling conventions of real ones.

- :class:`DictHost`: a Lepard-like host; its ``matcher`` returns a dict, its loss module returns
  ``{'loss': ...}``; the ground truth travels in the batch dict the matcher also receives.
- :class:`InPlaceHost`: an ELoFTR-like host; ``coarse_matching(feat_c0, feat_c1, data,
  mask_c0=, mask_c1=)`` returns None and writes into ``data``; its loss module writes
  ``data['loss']`` and ``data['loss_scalars']`` and returns None. :class:`InPlaceAdapter` serves it.
- :class:`TinyDenoiser`: a minimal user-defined ``MatchingMatrixDenoiser``.

Torch only; no dependency on the library's projections.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import torch
from torch import Tensor, nn

from diffreg_plugin.adapter import Adapter, TapData, bind_arguments
from diffreg_plugin.api import MatchingCondition, MatchingMatrixDenoiser, Tokens

IN_DIM = 8
FEAT_DIM = 16


# ----- shared maths ------------------------------------------------------------------------------
def dual_softmax(
    feats0: Tensor, feats1: Tensor, mask0: Optional[Tensor], mask1: Optional[Tensor], temp: float
) -> Tensor:
    """Dual-softmax matrix (B, M, N) of feats0 (B, M, C) and feats1 (B, N, C), 0 where invalid."""
    B, M, N = feats0.shape[0], feats0.shape[1], feats1.shape[1]
    mask0 = torch.ones(B, M, dtype=torch.bool, device=feats0.device) if mask0 is None else mask0
    mask1 = torch.ones(B, N, dtype=torch.bool, device=feats0.device) if mask1 is None else mask1
    valid = mask0[:, :, None] & mask1[:, None, :]
    sim = feats0 @ feats1.transpose(1, 2) / (math.sqrt(feats0.shape[-1]) * temp)
    sim = sim.masked_fill(~valid, -1e4)  # finite: fully padded rows must not give NaN
    return (sim.softmax(1) * sim.softmax(2)).masked_fill(~valid, 0.0)


def mutual_matches(conf: Tensor, threshold: float) -> Tensor:
    """Mutual nearest neighbours above ``threshold``: bool (B, M, N)."""
    row = conf == conf.amax(2, keepdim=True)
    col = conf == conf.amax(1, keepdim=True)
    return row & col & (conf > threshold)


def make_batch(
    B: int = 2, M: int = 5, N: int = 6, *, seed: int = 0, gt: bool = True, pad: bool = True
) -> dict:
    """A batch dict: x0 (B, M, IN_DIM), x1 (B, N, IN_DIM), masks, pos0/pos1 (B, L, 3), gt."""
    g = torch.Generator().manual_seed(seed)
    data = {
        "x0": torch.randn(B, M, IN_DIM, generator=g),
        "x1": torch.randn(B, N, IN_DIM, generator=g),
        "pos0": torch.randn(B, M, 3, generator=g),
        "pos1": torch.randn(B, N, 3, generator=g),
        "mask0": torch.ones(B, M, dtype=torch.bool),
        "mask1": torch.ones(B, N, dtype=torch.bool),
    }
    if pad:
        data["mask0"][-1, -1] = False
        data["mask1"][-1, -2:] = False
    if gt:
        target = torch.zeros(B, M, N, dtype=torch.bool)
        for b in range(B):
            perm = torch.randperm(N, generator=g)[:M]
            target[b, torch.arange(M), perm] = True
        valid = data["mask0"][:, :, None] & data["mask1"][:, None, :]
        data["gt_matrix"] = target & valid
    return data


# ----- a dict-returning host (Lepard-like) ------------------------------------------------------
class Matcher(nn.Module):
    """``forward(feats0, feats1, mask0=None, mask1=None, data=None)`` -> conf_matrix, matches."""

    def __init__(self, temperature: float = 0.1, threshold: float = 0.01) -> None:
        super().__init__()
        self.temperature = temperature
        self.threshold = threshold

    def forward(
        self,
        feats0: Tensor,
        feats1: Tensor,
        mask0: Optional[Tensor] = None,
        mask1: Optional[Tensor] = None,
        data: Optional[dict] = None,
    ) -> dict:
        conf = dual_softmax(feats0, feats1, mask0, mask1, self.temperature)
        return {"conf_matrix": conf, "matches": self.get_matches(conf)}

    def get_matches(self, conf: Tensor) -> Tensor:
        """The host's own read-out of a matching matrix, (B, M, N) bool."""
        return mutual_matches(conf, self.threshold)


class HostLoss(nn.Module):
    """NLL of the ground-truth matches under the host's matrix; returns ``{'loss': ...}``."""

    def forward(self, out: dict, data: dict) -> dict:
        gt = data["gt_matrix"].to(out["conf_matrix"].dtype)
        nll = -(gt * out["conf_matrix"].clamp_min(1e-6).log()).sum() / gt.sum().clamp_min(1.0)
        return {"loss": nll, "loss_match": nll.detach()}


class DictHost(nn.Module):
    """encoder (Linear) -> matcher -> a later stage that reads the matrix; draws from the RNG."""

    def __init__(self, in_dim: int = IN_DIM, feat_dim: int = FEAT_DIM) -> None:
        super().__init__()
        self.encoder = nn.Linear(in_dim, feat_dim)
        self.matcher = Matcher()
        self.criterion = HostLoss()
        self.dropout = nn.Dropout(0.25)
        self.register_buffer("gain", torch.tensor(2.0))

    def forward(self, data: dict) -> dict:
        f0, f1 = self.encoder(data["x0"]), self.encoder(data["x1"])
        out = dict(self.matcher(f0, f1, data.get("mask0"), mask1=data.get("mask1"), data=data))
        # later stages: read the (possibly replaced) matrix and draw from the global RNG
        out["score"] = self.gain * self.dropout(out["conf_matrix"]).sum((1, 2))
        out["noise"] = torch.rand(f0.shape[0])
        return out


def extract_dict_host(module: nn.Module, args: tuple, kwargs: dict, output: Any):
    """Generic-adapter ``extract`` for DictHost's matcher: (cond, target or None)."""
    a = bind_arguments(module, args, kwargs)
    data = a["data"] or {}
    cond = MatchingCondition(
        a["feats0"], a["feats1"], a["mask0"], a["mask1"],
        pos0=data.get("pos0"), pos1=data.get("pos1"), prior=output["conf_matrix"].detach(),
    )  # fmt: skip
    return cond, data.get("gt_matrix")


def write_back_dict_host(sample, tap, module, args, kwargs, output) -> dict:
    """Generic-adapter ``write_back``: new matrix, matches re-derived by the host's method."""
    return {**output, "conf_matrix": sample.matrix, "matches": module.get_matches(sample.matrix)}


def generic_options(**extra: Any) -> dict:
    """Keyword arguments that make ``wrap(host, "generic", head, **opts)`` serve DictHost."""
    opts = dict(
        tap="matcher",
        extract=extract_dict_host,
        write_back=write_back_dict_host,
        expected_params=("feats0", "feats1", "mask0", "mask1"),
    )
    opts.update(extra)
    return opts


def condition_of(host: DictHost, data: dict) -> MatchingCondition:
    """The condition the adapter sees, computed without hooks (for direct comparisons)."""
    f0, f1 = host.encoder(data["x0"]), host.encoder(data["x1"])
    prior = dual_softmax(f0, f1, data["mask0"], data["mask1"], host.matcher.temperature)
    return MatchingCondition(
        f0, f1, data["mask0"], data["mask1"], pos0=data["pos0"], pos1=data["pos1"], prior=prior
    )


# ----- an in-place host (ELoFTR-like) -----------------------------------------------------------
class CoarseMatching(nn.Module):
    """``forward(feat_c0, feat_c1, data, mask_c0=None, mask_c1=None)`` -> None, fills ``data``."""

    def __init__(self, temperature: float = 0.1, threshold: float = 0.01) -> None:
        super().__init__()
        self.temperature = temperature
        self.threshold = threshold

    def forward(self, feat_c0, feat_c1, data, mask_c0=None, mask_c1=None) -> None:
        conf = dual_softmax(feat_c0, feat_c1, mask_c0, mask_c1, self.temperature)
        data["conf_matrix"] = conf
        self.get_coarse_match(conf, data)

    def get_coarse_match(self, conf: Tensor, data: dict) -> None:
        data["matches"] = mutual_matches(conf, self.threshold)


class InPlaceLoss(nn.Module):
    """Writes ``data['loss']`` and ``data['loss_scalars']``; returns None."""

    def forward(self, data: dict) -> None:
        gt = data["conf_matrix_gt"].to(data["conf_matrix"].dtype)
        nll = -(gt * data["conf_matrix"].clamp_min(1e-6).log()).sum() / gt.sum().clamp_min(1.0)
        data["loss"] = nll
        data["loss_scalars"] = {"loss_c": nll.detach()}


class InPlaceHost(nn.Module):
    """encoder -> coarse_matching(data) -> a later stage; everything lives in ``data``."""

    def __init__(self, in_dim: int = IN_DIM, feat_dim: int = FEAT_DIM) -> None:
        super().__init__()
        self.encoder = nn.Linear(in_dim, feat_dim)
        self.coarse_matching = CoarseMatching()

    def forward(self, data: dict) -> None:
        f0, f1 = self.encoder(data["x0"]), self.encoder(data["x1"])
        self.coarse_matching(f0, f1, data, mask_c0=data["mask0"], mask_c1=data["mask1"])
        data["score"] = (data["conf_matrix"] * data["matches"]).sum((1, 2))


def in_place_batch(**kwargs: Any) -> dict:
    data = make_batch(**kwargs)
    if "gt_matrix" in data:
        data["conf_matrix_gt"] = data.pop("gt_matrix")
    return data


class InPlaceAdapter(Adapter):
    """Adapter for InPlaceHost: reads and writes the data dict; edits ``data['loss']``."""

    name = "inplace_test"
    taps = ("coarse_matching",)
    expected_params = {"coarse_matching": ("feat_c0", "feat_c1", "data", "mask_c0", "mask_c1")}

    def extract(self, module, args, kwargs, output) -> TapData:
        a = bind_arguments(module, args, kwargs)
        data = a["data"]
        cond = MatchingCondition(
            a["feat_c0"], a["feat_c1"], a["mask_c0"], a["mask_c1"],
            prior=data["conf_matrix"].detach(),
        )  # fmt: skip
        return TapData(cond, data.get("conf_matrix_gt"), data)

    def write_back(self, sample, tap, module, args, kwargs, output, mode) -> None:
        data = tap.context
        if mode == "replace":
            data["conf_matrix"] = sample.matrix
            module.get_coarse_match(sample.matrix, data)  # the host's own read-out
        else:
            data["conf_matrix_diffreg"] = sample.matrix
        return None

    def inject_loss(self, loss_output, diffusion_loss, weight, args, kwargs) -> None:
        data = args[0] if args else kwargs["data"]
        data["loss"] = data["loss"] + weight * diffusion_loss
        data["loss_scalars"]["loss_diffreg"] = diffusion_loss.detach()
        return None

    def report(self, tap, diffusion_loss) -> None:
        tap.context["reported_diffreg"] = diffusion_loss.detach()


# ----- hosts that do not fit ---------------------------------------------------------------------
class NoMatcherHost(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(IN_DIM, FEAT_DIM)
        self.matchr = Matcher()  # misspelt on purpose

    def forward(self, data: dict) -> Tensor:
        return self.encoder(data["x0"])


class WrongSignatureMatcher(nn.Module):
    def forward(self, a: Tensor, b: Tensor) -> dict:
        return {"conf_matrix": dual_softmax(a, b, None, None, 0.1)}


class WrongSignatureHost(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(IN_DIM, FEAT_DIM)
        self.matcher = WrongSignatureMatcher()

    def forward(self, data: dict) -> dict:
        return self.matcher(self.encoder(data["x0"]), self.encoder(data["x1"]))


# ----- a user-defined denoiser -------------------------------------------------------------------
class TinyDenoiser(MatchingMatrixDenoiser):
    """Minimal head: per-side Linear embeddings mixed through the noisy matrix, bilinear logits.

    Args:
        feat_dim: channels of cond.feats0 / feats1.
        dropout: dropout in the transformer stage (draws from the global RNG in training).
        **overrides: DenoiserConfig options (d_model, n_heads, projection, ...).
    """

    def __init__(self, feat_dim: int = FEAT_DIM, dropout: float = 0.0, **overrides: Any) -> None:
        super().__init__(None, **overrides)
        d = self.config.d_model
        self.in0, self.in1 = nn.Linear(feat_dim, d), nn.Linear(feat_dim, d)
        self.mix0, self.mix1 = nn.Linear(d, d), nn.Linear(d, d)
        self.out0, self.out1 = nn.Linear(d, d), nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def embed(self, p_t: Tensor, t: Tensor, cond: MatchingCondition) -> Tokens:
        a0, a1 = self.in0(cond.feats0), self.in1(cond.feats1)
        return Tokens(a0 + p_t @ a1, a1 + p_t.transpose(1, 2) @ a0)

    def transformer(self, tokens: Tokens, cond: MatchingCondition) -> Tokens:
        tok0 = tokens.tok0 + self.drop(torch.relu(self.mix0(tokens.tok0)))
        tok1 = tokens.tok1 + self.drop(torch.relu(self.mix1(tokens.tok1)))
        return Tokens(tok0, tok1)

    def logits(self, tokens: Tokens, cond: MatchingCondition) -> Tensor:
        scale = 1.0 / math.sqrt(self.config.d_model)
        return self.out0(tokens.tok0) @ self.out1(tokens.tok1).transpose(1, 2) * scale
