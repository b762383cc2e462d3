"""Scorers of sampled hypotheses: which of K sampled chains explains the pair best.

``sample(cond, num_samples=K)`` draws K independent chains per item and keeps the one its
scorer rates highest. A scorer is registered in ``SCORERS`` (entry-point group
``diffreg_plugin.scorers``) and called as::

    scorer(matrix, cond, *, threshold, **options) -> scores (B,) or (scores, extras)

with ``matrix (B, M, N)`` one estimate per item (the chains are items of a repeated
condition), ``threshold`` the head's hard-match threshold, and ``options`` the head's
``scorer_options``. Higher is better. ``extras`` (optional) is a dict of per-chain tensors
(B, ...) of what the scorer computed to judge a chain; ``sample`` returns the chosen chain's
entries in ``SampleOutput.extras`` (:func:`~diffreg_plugin.sampling.split_scores` reads either
form). Every scorer reads the hard matches (mutual maxima above
``threshold``, :func:`~diffreg_plugin.geometry.mutual_max_mask`) so that a chain is judged by
what its read-out would return.

- ``confidence``: the summed matrix value of the hard matches (any task, no geometry).
- ``rigid_inliers``: the most hard matches one rigid motion explains within ``radius`` (a
  batched RANSAC over 3-match hypotheses); needs ``cond.pos0``/``pos1`` (B, L, 3).
- ``rigid_fitness``: the fitness of each chain's RANSAC pose on the full views (the share of
  source points it lays within ``fitness_radius`` of the target view); needs the positions and
  the views ``cond.views`` (the Lepard adapter fills them from Lepard's ``src_pcd_list`` /
  ``tgt_pcd_list``). Its extras are the pose it judged and that pose's inlier matches.
- ``isometry``: hard matches whose distances to their ``k`` nearest matched neighbours are
  kept within ``radius`` by the match (locally rigid, non-rigid motions); needs positions.
- ``flow_fitness``: how closely each chain's flow (blended from its hard matches, the
  non-rigid read-out's :func:`~diffreg_plugin.geometry.interpolate_flow`) lays the source
  view onto the target view; needs the positions and ``cond.views``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from diffreg_plugin._checks import check_int, check_positive
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.geometry import (
    _even_subset,
    extract_matches,
    interpolate_flow,
    mutual_max_mask,
    pose_fitness,
    ransac_procrustes,
    view_matchability,
    weighted_procrustes,
)
from diffreg_plugin.registry import SCORERS

__all__ = [
    "confidence_score",
    "rigid_inlier_score",
    "rigid_fitness_score",
    "isometry_score",
    "flow_fitness_score",
]


def _hard_partners(matrix: Tensor, cond: MatchingCondition, threshold: float, name: str):
    """(matched (B, M) bool, x (B, M, D) source points, y (B, M, D) their hard partners)."""
    if cond.pos0 is None or cond.pos1 is None:
        raise ValueError(f"scorer {name!r} needs cond.pos0 and cond.pos1 (B, L, D)")
    hard = mutual_max_mask(matrix, cond.mask0, cond.mask1, threshold)
    matched = hard.any(-1)
    j = hard.to(torch.uint8).argmax(-1)  # the partner of a matched row; 0 elsewhere (unused)
    dtype = torch.promote_types(cond.pos0.dtype, torch.float32)
    x = cond.pos0.to(dtype)
    y = torch.gather(cond.pos1.to(dtype), 1, j[..., None].expand(-1, -1, cond.pos1.shape[-1]))
    return matched, x, y


def _item_views(cond: MatchingCondition, items: int, name: str) -> list:
    """The (source cloud, target cloud) of each of the ``items`` scored items, on the CPU."""
    if cond.views is None:
        raise ValueError(
            f"scorer {name!r} needs cond.views: Views(source, target), one (P_b, 3) cloud per "
            "item on each side (MatchingCondition(..., views=Views(...)))"
        )
    if cond.batch_size != items:
        raise ValueError(
            f"scorer {name!r}: cond.views holds {cond.batch_size} items, the matrix {items}"
        )
    cpu: dict = {}  # the chains of one item share its views: one copy each

    def on_cpu(view: Tensor) -> Tensor:
        if id(view) not in cpu:
            cpu[id(view)] = view.detach().cpu()
        return cpu[id(view)]

    return [(on_cpu(src), on_cpu(tgt)) for src, tgt in zip(*cond.views)]


@SCORERS.register("confidence")
def confidence_score(matrix: Tensor, cond: MatchingCondition, *, threshold: float = 0.1) -> Tensor:
    """Summed value of the hard matches of each item, (B,)."""
    hard = mutual_max_mask(matrix, cond.mask0, cond.mask1, threshold)
    return (matrix * hard).sum((1, 2))


@SCORERS.register("rigid_inliers")
def rigid_inlier_score(
    matrix: Tensor,
    cond: MatchingCondition,
    *,
    threshold: float = 0.1,
    radius: float = 0.08,
    hypotheses: int = 64,
    seed: int = 0,
) -> Tensor:
    """The most hard matches one rigid motion brings within ``radius``, per item, (B,).

    ``hypotheses`` triplets of hard matches per item are drawn (from a private generator
    seeded with ``seed``, so the score is deterministic and the global stream untouched) and
    solved in one batched Procrustes; an item with fewer than 3 hard matches scores its match
    count. ``radius`` is in the units of ``cond.pos0``/``pos1``.
    """
    radius = check_positive("radius", radius)
    hypotheses = check_int("hypotheses", hypotheses)
    matched, x, y = _hard_partners(matrix, cond, threshold, "rigid_inliers")
    B, M, D = x.shape
    count = matched.sum(-1)
    if M == 0:
        return count.to(x.dtype)
    enough = count >= 3
    weights = torch.where(enough[:, None], matched.to(x.dtype), torch.ones_like(x[..., 0]))
    generator = torch.Generator(device=x.device).manual_seed(int(seed))
    idx = torch.multinomial(weights, 3 * hypotheses, replacement=True, generator=generator)
    idx = idx.view(B, hypotheses, 3)
    take = idx.reshape(B, -1, 1).expand(-1, -1, D)
    xs = torch.gather(x, 1, take).view(B * hypotheses, 3, D)
    ys = torch.gather(y, 1, take).view(B * hypotheses, 3, D)
    fit = weighted_procrustes(xs, ys)
    R, t = fit.R.view(B, hypotheses, D, D), fit.t.view(B, hypotheses, D)
    moved = torch.einsum("bhij,bmj->bhmi", R, x) + t[:, :, None, :]
    close = ((moved - y[:, None]).norm(dim=-1) < radius) & matched[:, None, :]
    inliers = close.sum(-1).masked_fill(fit.degenerate.view(B, hypotheses), 0)
    best = inliers.amax(-1)
    return torch.where(enough, best, count).to(x.dtype)


@SCORERS.register("rigid_fitness")
def rigid_fitness_score(
    matrix: Tensor,
    cond: MatchingCondition,
    *,
    threshold: float = 0.1,
    radius: float = 0.08,
    fitness_radius: float = 0.02,
    hypotheses: int = 1000,
    candidates: int = 1000,
    matchability: bool = True,
    seed: int = 0,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The fitness on the full views of each item's rigid pose, and that pose.

    Each item's matches (:func:`~diffreg_plugin.geometry.extract_matches`, mutual maxima above
    ``threshold``, in its order) go through :func:`~diffreg_plugin.geometry.ransac_procrustes`
    with the views (``hypotheses`` triplets, inlier distance ``radius``, ``candidates``
    re-scored at ``fitness_radius``; the triplets from a private generator seeded with
    ``seed``); the item scores the :func:`~diffreg_plugin.geometry.pose_fitness` of the pose it
    returns, 0 when no pose is found. So a chain is judged by the pose its read-out gives:
    inlier counts favour chains whose near-miss matches agree on a slightly wrong pose. With
    ``matchability`` the check is weighted by each view point's predicted matchability, read
    off the item's own matrix (:func:`~diffreg_plugin.geometry.view_matchability`): contact
    between regions the matrix leaves unmatched counts against a pose (scores in [-1, 1];
    without it shares in [0, 1]).

    The views are ``cond.views``, in the frame and units of ``cond.pos0`` / ``pos1``. Runs on
    the CPU (one RANSAC per item). Without the views use ``rigid_inliers``.

    Returns:
        (scores (B,) float64, extras) with the pose that was judged, so that no caller solves
        the chain again: ``R`` (B, 3, 3) and ``t`` (B, 3) float64 (``tgt ~= src @ R.T + t``;
        without a pose, i.e. no inlier, RANSAC's identity and centroid shift) and ``inliers``
        (B, M, N) bool, the hard matches within ``radius`` under that pose. On the matrix's
        device.
    """
    radius = check_positive("radius", radius)
    if not isinstance(matchability, bool):
        raise ValueError(f"matchability: expected a bool, got {matchability!r}")
    item_views = _item_views(cond, matrix.shape[0], "rigid_fitness")
    if cond.pos0 is None or cond.pos1 is None:
        raise ValueError("scorer 'rigid_fitness' needs cond.pos0 and cond.pos1 (B, L, 3)")
    B, M, N = matrix.shape
    found = extract_matches(matrix.detach(), cond.mask0, cond.mask1, threshold=threshold)
    scores = torch.zeros(B, dtype=torch.float64)
    R_all = torch.zeros(B, 3, 3, dtype=torch.float64)
    t_all = torch.zeros(B, 3, dtype=torch.float64)
    inlier_matches = torch.zeros(B, M, N, dtype=torch.bool)
    for b, views in enumerate(item_views):
        i, j = found.i[found.b == b], found.j[found.b == b]
        x, y = (p.detach().cpu().float() for p in (cond.pos0[b, i], cond.pos1[b, j]))
        weights = None
        if matchability:
            weights = view_matchability(
                matrix[b], cond.pos0[b], cond.pos1[b], views, cond.mask0[b], cond.mask1[b]
            )
        R, t, inliers = ransac_procrustes(
            x, y, iterations=hypotheses, tau=radius, clouds=views, candidates=candidates,
            generator=torch.Generator().manual_seed(int(seed)), fitness_radius=fitness_radius,
            weights=weights,
        )  # fmt: skip
        R_all[b], t_all[b] = R, t
        inlier_matches[b, i.cpu()[inliers], j.cpu()[inliers]] = True
        if bool(inliers.any()):
            scores[b] = pose_fitness(*views, R[None], t[None], fitness_radius, weights)[0]
    device = matrix.device
    extras = {"R": R_all.to(device), "t": t_all.to(device), "inliers": inlier_matches.to(device)}
    return scores.to(device), extras


@SCORERS.register("isometry")
def isometry_score(
    matrix: Tensor,
    cond: MatchingCondition,
    *,
    threshold: float = 0.1,
    radius: float = 0.08,
    k: int = 8,
) -> Tensor:
    """Hard matches that keep the distances to most of their ``k`` nearest matched neighbours.

    A match (i, j) counts when, for more than half of the ``k`` matched source points nearest
    to i, ``| |x_i - x_n| - |y_j - y_n| | < radius`` (a near-isometric motion keeps local
    distances; wrong matches break them). ``radius`` is in the units of the positions. (B,).
    """
    radius = check_positive("radius", radius)
    k = check_int("k", k)
    matched, x, y = _hard_partners(matrix, cond, threshold, "isometry")
    B, M, _ = x.shape
    if M < 2:
        return matched.sum(-1).to(x.dtype)
    d0 = torch.cdist(x, x)
    d1 = torch.cdist(y, y)
    pair = matched[:, :, None] & matched[:, None, :]
    pair &= ~torch.eye(M, dtype=torch.bool, device=x.device)
    k = min(k, M - 1)
    near = d0.masked_fill(~pair, float("inf")).topk(k, dim=-1, largest=False)
    real = torch.isfinite(near.values)
    kept = ((near.values - torch.gather(d1, 2, near.indices)).abs() < radius) & real
    good = matched & (2 * kept.sum(-1) > real.sum(-1)) & real.any(-1)
    return good.sum(-1).to(x.dtype)


@SCORERS.register("flow_fitness")
def flow_fitness_score(
    matrix: Tensor,
    cond: MatchingCondition,
    *,
    threshold: float = 0.1,
    radius: float = 0.05,
    k: int = 3,
    points: int = 2048,
    rows: bool = False,
    neighbours: int = 16,
) -> Tensor:
    """How closely each item's flow lays the source view onto the target view, in [0, 1].

    The item's hard matches are the anchors of its flow. Up to ``points`` source-view points
    (evenly spaced in index) move by the flow blended from their ``k`` nearest anchors
    (:func:`~diffreg_plugin.geometry.interpolate_flow`, the non-rigid read-out), and each
    scores ``max(0, 1 - d / radius)`` with ``d`` its distance to the nearest target-view point
    (one minus a chamfer distance truncated at ``radius``, over ``radius``). A wrong anchor
    drags its neighbourhood off the target surface. An item without hard matches scores 0.

    Returns (B,): the mean over the points. With ``rows`` (``sample(combine="rows")``),
    (B, M): row i scores the points nearest to one of the ``neighbours`` valid source
    superpoints (``cond.pos0``) nearest to superpoint i, so that each row can be taken from
    the chain whose flow fits best around it; invalid rows score 0.

    The views are ``cond.views``, as for :func:`rigid_fitness_score`; ``radius`` in the units of
    the clouds. Runs on the CPU, in chunks of about 4 M distances.
    """
    radius = check_positive("radius", radius)
    k = check_int("k", k)
    points = check_int("points", points)
    neighbours = check_int("neighbours", neighbours)
    item_views = _item_views(cond, matrix.shape[0], "flow_fitness")
    matched, x, y = _hard_partners(matrix, cond, threshold, "flow_fitness")
    B, M, _ = x.shape
    scores = torch.zeros((B, M) if rows else (B,), dtype=torch.float64)
    for b, (src, tgt) in enumerate(item_views):
        keep = matched[b].cpu()
        if not bool(keep.any()) or len(src) == 0 or len(tgt) == 0:
            continue
        query, tgt = _even_subset(src, points).double(), tgt.double()
        xb, yb = x[b].detach().cpu().double(), y[b].detach().cpu().double()
        moved = query + interpolate_flow(xb[keep], yb[keep], query, k=k)
        chunk = max(1, 4_000_000 // len(tgt))
        nearest = torch.cat(
            [torch.cdist(moved[i : i + chunk], tgt).amin(-1) for i in range(0, len(moved), chunk)]
        )
        fit = (1.0 - nearest / radius).clamp_min(0.0)
        scores[b] = (
            _row_means(fit, query, xb, cond.mask0[b].cpu(), neighbours) if rows else fit.mean()
        )
    return scores.to(matrix.device)


def _row_means(
    values: Tensor, query: Tensor, pos: Tensor, valid: Tensor, neighbours: int
) -> Tensor:
    """(M,): per source superpoint, the mean of ``values`` (P,) over the query points (P, 3)
    whose nearest valid superpoint is one of its ``neighbours`` nearest valid superpoints."""
    M = len(pos)
    out = torch.zeros(M, dtype=torch.float64)
    rows = valid.nonzero().squeeze(1)
    if len(rows) == 0:
        return out
    cell = torch.cdist(query, pos[rows]).argmin(-1)  # each query point's superpoint
    sums = torch.zeros(len(rows), dtype=torch.float64).index_add_(0, cell, values)
    counts = torch.bincount(cell, minlength=len(rows)).double()
    near = torch.cdist(pos[rows], pos[rows]).topk(min(neighbours, len(rows)), largest=False)
    out[rows] = sums[near.indices].sum(-1) / counts[near.indices].sum(-1).clamp_min(1)
    return out
