"""Merging boxes from several sources: late fusion on a UAV and aggregation at the GCS.

Both the Late-fusion baseline (ego + peers' boxes in the ego frame) and the ground
station (every UAV's fused boxes in the world frame) use these functions.

* :func:`circle_nms` — CenterPoint's circle NMS: keep the best box, drop every box
  whose centre lies within ``radius_m`` of a kept one.
* :func:`weighted_merge` — the same greedy gating, but each cluster becomes one box:
  score-weighted mean of centres and sizes, score-weighted circular mean of yaw,
  and the cluster's best score; it also returns which input rows formed each
  output box (the GCS records which UAVs saw an object); :func:`weighted_merge_flat` gives the
  same with the members flat (one index array and the cluster sizes), the ground station's form.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.boxes import BOX_DIM, YAW, as_boxes

F64 = NDArray[np.float64]


def close_pairs(xy: F64, radius: NDArray[np.float64] | float, centres: F64 | None = None
                 ) -> tuple[NDArray[np.int64], NDArray[np.int64], F64]:
    """Every (a, b, dist) with ``dist = hypot(xy[b] - c[a]) <= radius[a]`` (c = ``centres``, default ``xy``).

    ``dist`` is computed exactly as the per-row loops compute it (``np.hypot`` of the coordinate differences),
    so a pair is found here iff the loop would find it; each pair once. Candidates: points in horizontal strips
    of height ``h`` (twice the median radius) sorted by strip then x; a centre whose radius is below ``h``
    looks at its own strip and the two beside it, within ``radius`` in x (a few candidates each). The rare
    centres with a bigger radius (a track's gate after a long gap) look at every point within ``radius`` in
    x. Small margins keep rounding in these windows from losing a pair.
    """
    c = xy if centres is None else centres
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(c),))
    empty = np.zeros(0, dtype=np.int64)
    if len(xy) == 0 or len(c) == 0:
        return empty, empty, np.zeros(0)
    h = 2.0 * float(np.median(r))
    in_grid = r * (1 + 1e-6) + 1e-9 < h  # |dy| <= r < h: the point is in the centre's strip or the next one
    a_parts, b_parts = [], []

    def windows(keys_sorted: F64, order: NDArray[np.int64], q: NDArray[np.int64], base: F64, rq: F64,
                margin: float, by_base: NDArray[np.int64]) -> None:
        # the queries searched in ascending order (``by_base``), the answers put back in q's order: a binary
        # search per query in random order misses the cache at every step (~4x slower for thousands)
        lo = np.empty(len(q), dtype=np.int64)
        hi = np.empty(len(q), dtype=np.int64)
        lo[by_base] = np.searchsorted(keys_sorted, (base - rq - margin)[by_base], side="left")
        hi[by_base] = np.searchsorted(keys_sorted, (base + rq + margin)[by_base], side="right")
        counts = np.maximum(hi - lo, 0)
        total = int(counts.sum())
        if not total:
            return
        starts = np.repeat(lo - (np.cumsum(counts) - counts), counts)
        a_parts.append(np.repeat(q, counts))
        b_parts.append(order[np.arange(total) + starts])

    if np.any(in_grid):
        y0 = min(float(xy[:, 1].min()), float(c[:, 1].min()))
        x0 = min(float(xy[:, 0].min()), float(c[:, 0].min())) - h
        width = max(float(xy[:, 0].max()), float(c[:, 0].max())) - x0 + 2.0 * h + 1.0  # > x span + 2 radii
        key = np.floor((xy[:, 1] - y0) / h) * width + (xy[:, 0] - x0)
        order = np.argsort(key, kind="stable")
        skey = key[order]
        margin = 1e-6 + 1e-12 * float(np.abs(skey).max())
        q = np.flatnonzero(in_grid)
        strip_q = np.floor((c[q, 1] - y0) / h)
        if centres is None and len(q) == len(xy):  # the queries are the points: their order is ``order``
            by_base = order
        else:  # the same order for every ds
            by_base = np.argsort(strip_q * width + (c[q, 0] - x0), kind="stable")
        for ds in (-1.0, 0.0, 1.0):
            windows(skey, order, q, (strip_q + ds) * width + (c[q, 0] - x0), r[q], margin, by_base)
    if not np.all(in_grid):
        order = np.argsort(xy[:, 0], kind="stable")
        skey = xy[order, 0]
        q = np.flatnonzero(~in_grid)
        windows(skey, order, q, c[q, 0], r[q], 1e-6 + 1e-12 * float(np.abs(skey).max()),
                np.argsort(c[q, 0], kind="stable"))
    if not a_parts:
        return empty, empty, np.zeros(0)
    a = np.concatenate(a_parts)
    b = np.concatenate(b_parts)
    d = np.hypot(xy[b, 0] - c[a, 0], xy[b, 1] - c[a, 1])
    keep = d <= r[a]
    return a[keep], b[keep], d[keep]


def _components(n: int, a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int64]:
    """Connected-component label (its smallest index) of each of ``n`` nodes joined by edges a-b."""
    labels = np.arange(n)
    while True:  # label propagation with pointer jumping; ends when no label changes (at most n rounds)
        new = labels.copy()
        np.minimum.at(new, a, labels[b])
        np.minimum.at(new, b, labels[a])
        new = new[new]
        if np.array_equal(new, labels):
            return labels
        labels = new


def _greedy_clusters(boxes: F64, scores: F64, radius_m: float, groups: NDArray[np.int64] | None = None
                     ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """Greedy clusters, best score first: each takes the free boxes within ``radius_m`` of its seed, seed first,
    then by score. The same as the plain loop over seeds, in ~O(n log n). With ``groups`` (n,) (e.g. the UAV
    each box came from), a cluster takes at most one box of each group: the seed's own, and of every other group
    its free box nearest the seed (ties: the better score, then the first given). Two boxes one source kept apart
    are two objects to that source (its decode's NMS separated them), so a merge must not join them.

    Returns them flat: ``members`` (n,), every cluster's boxes one cluster after another, and ``sizes`` (M,)
    (one list of small arrays per cluster cost more than the clustering for thousands of boxes); and
    ``crowded`` (M,): the cluster's seed is joined by a chain of within-radius pairs to another cluster's seed
    (a cluster alone in its chain has no other cluster's seed within the radius: a soft-NMS after the merge
    need only look at the crowded ones).
    The greedy pass (best free box first takes every free box within ``radius_m``) only ever looks at boxes
    joined by a chain of within-radius pairs, so it runs separately in each connected component of that
    graph, in the global score order: a component of one or two boxes is one cluster; bigger ones run the
    original loop on their few boxes (ascending index, so ties break as in the global ``argsort``). The
    clusters are then put back in the order of their seeds in the global pass.
    """
    n = len(boxes)
    order = np.argsort(-scores, kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    xy = boxes[:, :2]
    a, b, _ = close_pairs(xy, radius_m)
    off = a != b
    labels = _components(n, a[off], b[off])
    node_size = np.bincount(labels, minlength=n)[labels]
    singles = np.flatnonzero(node_size == 1)
    # a component of two boxes is one cluster (the two are within radius): the better first, ties by index
    pairs = np.flatnonzero(node_size == 2)
    pairs = pairs[np.argsort(labels[pairs], kind="stable")].reshape(-1, 2)  # ascending index in each
    if groups is not None:  # a pair of one group is two clusters of one
        same = groups[pairs[:, 0]] == groups[pairs[:, 1]]
        if np.any(same):
            singles = np.sort(np.concatenate([singles, pairs[same].ravel()]))
            pairs = pairs[~same]
    swap = scores[pairs[:, 1]] > scores[pairs[:, 0]]
    pairs[swap] = pairs[swap][:, ::-1]
    seeds, parts, sizes = [singles, pairs[:, 0]], [singles, pairs.ravel()], [np.ones(len(singles), np.int64),
                                                                             np.full(len(pairs), 2, np.int64)]
    multi = np.flatnonzero(node_size > 2)
    if len(multi):
        m_seeds, m_sizes = [], []
        by_label = multi[np.argsort(labels[multi], kind="stable")]  # ascending index within each component
        cuts = np.flatnonzero(np.diff(labels[by_label])) + 1
        for idx in np.split(by_label, cuts):
            sub_xy, sub_s = xy[idx], scores[idx]
            free = np.ones(len(idx), dtype=bool)
            for i in np.argsort(-sub_s, kind="stable"):
                if not free[i]:
                    continue
                d = np.hypot(*(sub_xy - sub_xy[i]).T)
                members = np.flatnonzero(free & (d <= radius_m))
                if groups is not None:
                    members = _one_per_group(members, i, groups[idx], d, sub_s)
                members = members[np.argsort(-sub_s[members], kind="stable")]
                free[members] = False
                m_seeds.append(int(idx[i]))
                m_sizes.append(len(members))
                parts.append(idx[members])
        seeds.append(np.asarray(m_seeds, dtype=np.int64))
        sizes.append(np.asarray(m_sizes, dtype=np.int64))
    flat, size = np.concatenate(parts), np.concatenate(sizes)
    seed = np.concatenate(seeds)
    perm = np.argsort(rank[seed], kind="stable")
    starts = np.cumsum(size) - size
    size = size[perm]
    lab = labels[seed[perm]]
    crowded = np.bincount(lab, minlength=n)[lab] > 1
    return flat[np.repeat(starts[perm] - (np.cumsum(size) - size), size) + np.arange(len(flat))], size, crowded


def _one_per_group(members: NDArray[np.int64], seed: int, groups: NDArray[np.int64], d: F64, scores: F64
                   ) -> NDArray[np.int64]:
    """Of the candidate ``members`` (ascending, the seed among them) the seed and, for every other group than the
    seed's, the member nearest the seed (``d``), ties by the better score then the lower index; ascending."""
    others = members[(groups[members] != groups[seed])]
    if not len(others):
        return np.array([seed], dtype=np.int64)
    others = others[np.lexsort((others, -scores[others], d[others], groups[others]))]  # by group, best first
    first = np.ones(len(others), dtype=bool)
    first[1:] = groups[others[1:]] != groups[others[:-1]]
    return np.sort(np.concatenate([[seed], others[first]])).astype(np.int64)


def weighted_merge_flat(boxes: F64, scores: F64, radius_m: float, groups: NDArray[np.int64] | None = None
                        ) -> tuple[F64, F64, NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """:func:`weighted_merge` on validated inputs, its members flat: (boxes (M, 7), scores (M,), members (n,),
    sizes (M,), crowded (M,)) as :func:`_greedy_clusters` gives them (``groups``: at most one box of each group
    per cluster); fast for thousands of boxes per instant (the ground station).

    Clusters of one and of two boxes (nearly all of them at the ground station) are fused in one vectorised
    step with the same floating-point operations as the per-cluster loop (a one- or two-term sum does not depend
    on the summation order), bigger ones by that loop.
    """
    flat, sizes, crowded = _greedy_clusters(boxes, scores, radius_m, groups)
    m = len(sizes)
    first = np.cumsum(sizes) - sizes
    out = np.zeros((m, BOX_DIM))
    out_s = np.zeros(m)
    for size in (1, 2):
        ks = np.flatnonzero(sizes == size)
        if not len(ks):
            continue
        idx = flat[first[ks, None] + np.arange(size)]  # (K, size)
        w = np.maximum(scores[idx], 1e-6)
        tot = w[:, 0] if size == 1 else w[:, 0] + w[:, 1]
        w = w / tot[:, None]
        part = boxes[idx, :YAW] * w[:, :, None]
        sin = w * np.sin(boxes[idx, YAW])
        cos = w * np.cos(boxes[idx, YAW])
        if size == 1:
            out[ks, :YAW], ys, yc = part[:, 0], sin[:, 0], cos[:, 0]
        else:
            out[ks, :YAW], ys, yc = part[:, 0] + part[:, 1], sin[:, 0] + sin[:, 1], cos[:, 0] + cos[:, 1]
        out[ks, YAW] = np.arctan2(ys, yc)
        out_s[ks] = scores[idx].max(axis=1)
    for k in np.flatnonzero(sizes > 2).tolist():
        members = flat[first[k]:first[k] + sizes[k]]
        w = np.maximum(scores[members], 1e-6)
        w = w / w.sum()
        out[k, :YAW] = (boxes[members, :YAW] * w[:, None]).sum(axis=0)
        out[k, YAW] = np.arctan2((w * np.sin(boxes[members, YAW])).sum(), (w * np.cos(boxes[members, YAW])).sum())
        out_s[k] = scores[members].max()
    return out, out_s, flat, sizes, crowded


def _checked(boxes: ArrayLike, scores: ArrayLike) -> tuple[F64, F64]:
    b = as_boxes(boxes)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(b) != len(s):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    return b, s


def circle_nms(boxes: ArrayLike, scores: ArrayLike, radius_m: float) -> NDArray[np.int64]:
    """Indices of the boxes kept, best score first (ties: the first given): the greedy loop's seeds.

    A box is kept iff no better-ranked kept box lies within ``radius_m``. Solved on the graph of close pairs
    (:func:`close_pairs`) rather than seed by seed: each round decides every box whose better neighbours are
    all decided (suppressed if one is kept, else kept), so it takes as many rounds as the longest chain of
    overlapping boxes, each one vectorised over the pairs (the BEV decode runs it on ~1,000 candidate cells
    per frame, where it is several times faster than the per-cluster loop of :func:`_greedy_clusters`).
    """
    b, s = _checked(boxes, scores)
    n = len(b)
    order = np.argsort(-s, kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    a, c, _ = close_pairs(b[:, :2], radius_m)
    off = a != c
    a, c = a[off], c[off]
    a_first = rank[a] < rank[c]
    better, worse = np.where(a_first, a, c), np.where(a_first, c, a)
    undecided, kept = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    while undecided.any():  # bounded: the best undecided box is decided in every round
        waits = np.bincount(worse[undecided[better]], minlength=n) > 0
        beaten = np.bincount(worse[kept[better]], minlength=n) > 0
        kept |= undecided & ~waits & ~beaten
        undecided &= ~beaten & waits
    return order[kept[order]]


def weighted_merge(
    boxes: ArrayLike, scores: ArrayLike, radius_m: float
) -> tuple[F64, F64, list[NDArray[np.int64]]]:
    """Merge boxes within ``radius_m`` of a better one: (boxes (M, 7), scores (M,), members per box)."""
    out, out_s, flat, sizes, _ = weighted_merge_flat(*_checked(boxes, scores), radius_m)
    return out, out_s, np.split(flat, np.cumsum(sizes)[:-1]) if len(sizes) else []


LATE_FUSION_RADIUS_M = 2.0  # centre distance under which two cars are one (a car is ~4.5 x 1.9 m)


def late_fusion(own_boxes: ArrayLike, own_scores: ArrayLike, peer_boxes: ArrayLike, peer_scores: ArrayLike,
                radius_m: float = LATE_FUSION_RADIUS_M) -> tuple[F64, F64]:
    """Late fusion: the ego's and its peers' boxes (one frame) through :func:`circle_nms`.

    Returns the kept boxes (N, 7) and scores, best first.
    """
    b = np.concatenate([as_boxes(own_boxes), as_boxes(peer_boxes)])
    s = np.concatenate([np.asarray(own_scores, np.float64).ravel(), np.asarray(peer_scores, np.float64).ravel()])
    keep = circle_nms(b, s, radius_m)
    return b[keep], s[keep]
