"""Scorers of sampled hypotheses: which of K sampled chains explains the pair best.

``sample(cond, num_samples=K)`` draws K independent chains per item and keeps the one its
scorer rates highest. A scorer is registered in ``SCORERS`` (entry-point group
``diffreg_plugin.scorers``) and called as::

    scorer(matrix, cond, *, threshold, **options) -> (B,) float

with ``matrix (B, M, N)`` one estimate per item (the chains are items of a repeated
condition), ``threshold`` the head's hard-match threshold, and ``options`` the head's
``scorer_options``. Higher is better. Every scorer reads the hard matches (mutual maxima above
``threshold``, :func:`~diffreg_plugin.geometry.mutual_max_mask`) so that a chain is judged by
what its read-out would return.

- ``confidence``: the summed matrix value of the hard matches (any task, no geometry).
- ``rigid_inliers``: the most hard matches one rigid motion explains within ``radius`` (a
  batched RANSAC over 3-match hypotheses); needs ``cond.pos0``/``pos1`` (B, L, 3).
- ``rigid_fitness``: the fitness of each chain's RANSAC pose on the full views (the share of
  source points it lays within ``fitness_radius`` of the target view); needs the positions and
  ``cond.extras["clouds"]``, one (source cloud, target cloud) pair per item of the condition
  before it was repeated for the K chains (the Lepard adapter fills it from Lepard's
  ``src_pcd_list`` / ``tgt_pcd_list``).
- ``isometry``: hard matches whose distances to their ``k`` nearest matched neighbours are
  kept within ``radius`` by the match (locally rigid, non-rigid motions); needs positions.
- ``flow_fitness``: how closely each chain's flow (blended from its hard matches, the
  non-rigid read-out's :func:`~diffreg_plugin.geometry.interpolate_flow`) lays the source
  view onto the target view; needs the positions and ``cond.extras["clouds"]`` as
  ``rigid_fitness`` does.
"""

from __future__ import annotations

import torch
from torch import Tensor

from diffreg_plugin._checks import check_int, check_positive, check_tensor
from diffreg_plugin.api import MatchingCondition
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
    """The (source cloud, target cloud) of each of ``items`` scored items, on the CPU.

    ``cond.extras["clouds"]`` holds one pair per item of the condition before it was
    repeated for the chains: with B items and C pairs, item b uses pair ``b // (B / C)``.
    """
    clouds = cond.extras.get("clouds")
    if not isinstance(clouds, (tuple, list)) or not clouds:
        raise ValueError(
            f"scorer {name!r} needs cond.extras['clouds']: one (source cloud (P, 3), "
            "target cloud (Q, 3)) pair per item"
        )
    if items % len(clouds):
        raise ValueError(
            f"cond.extras['clouds']: {len(clouds)} pairs do not divide the {items} items scored"
        )
    for c, pair in enumerate(clouds):
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise ValueError(
                f"cond.extras['clouds'][{c}]: expected a (source cloud, target cloud) pair, "
                f"got {type(pair).__name__}"
            )
    views = [
        tuple(
            check_tensor(f"cond.extras['clouds'][{c}][{side}]", view, (None, 3), floating=True)
            .detach()
            .cpu()
            for side, view in enumerate(pair)
        )
        for c, pair in enumerate(clouds)
    ]
    chains = items // len(clouds)
    return [views[b // chains] for b in range(items)]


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
    refit: bool = False,
    matchability: bool = True,
    seed: int = 0,
) -> Tensor:
    """The fitness on the full views of each item's rigid pose, (B,) float64 in [-1, 1].

    Each item's matches (:func:`~diffreg_plugin.geometry.extract_matches`, mutual maxima above
    ``threshold``, in its order) go through :func:`~diffreg_plugin.geometry.ransac_procrustes`
    with the views (``hypotheses`` triplets, inlier distance ``radius``, ``candidates``
    re-scored at ``fitness_radius``, refitted first with ``refit``; the triplets from a
    private generator seeded with ``seed``); the item scores the
    :func:`~diffreg_plugin.geometry.pose_fitness` of the pose it returns, 0 when no pose is
    found. So a chain is judged by the pose its read-out gives: inlier counts favour chains
    whose near-miss matches agree on a slightly wrong pose. With ``matchability`` the check is
    weighted by each view point's predicted matchability, read off the item's own matrix
    (:func:`~diffreg_plugin.geometry.view_matchability`): contact between regions the matrix
    leaves unmatched counts against a pose (scores in [-1, 1]; without it shares in [0, 1]).
    Solving the same read-out with the same arguments and a generator seeded with ``seed``
    returns the pose that was scored.

    ``cond.extras["clouds"]`` holds one (source cloud (P, 3), target cloud (Q, 3)) pair per
    item of the condition before it was repeated for the chains: with B items and C clouds,
    item b uses clouds ``b // (B / C)``. The clouds are in the frame and units of
    ``cond.pos0`` / ``pos1``. Runs on the CPU (one RANSAC per item). Without the views use
    ``rigid_inliers``.
    """
    radius = check_positive("radius", radius)
    if not isinstance(matchability, bool):
        raise ValueError(f"matchability: expected a bool, got {matchability!r}")
    item_views = _item_views(cond, matrix.shape[0], "rigid_fitness")
    if cond.pos0 is None or cond.pos1 is None:
        raise ValueError("scorer 'rigid_fitness' needs cond.pos0 and cond.pos1 (B, L, 3)")
    found = extract_matches(matrix.detach(), cond.mask0, cond.mask1, threshold=threshold)
    scores = torch.zeros(matrix.shape[0], dtype=torch.float64)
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
            refit=refit, weights=weights,
        )  # fmt: skip
        if bool(inliers.any()):
            scores[b] = pose_fitness(*views, R[None], t[None], fitness_radius, weights)[0]
    return scores.to(matrix.device)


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

    ``cond.extras["clouds"]`` as for :func:`rigid_fitness_score`; ``radius`` in the units of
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
