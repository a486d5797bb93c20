"""Late-fusion / GCS merging: circle NMS and score-weighted merge."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lifcore.merge import circle_nms, weighted_merge


def _box(x, y, yaw=0.0, l=4.5):
    return [x, y, 0.8, l, 1.9, 1.5, yaw]


def test_circle_nms_keeps_best_of_each_cluster():
    b = np.array([_box(0, 0), _box(0.5, 0), _box(10, 0), _box(10.3, 0.2)])
    keep = circle_nms(b, [0.5, 0.9, 0.4, 0.3], radius_m=2.0)
    assert keep.tolist() == [1, 2]


def test_weighted_merge_averages_by_score_and_tracks_members():
    b = np.array([_box(0, 0, 0.1, 4.0), _box(1, 0, 0.3, 5.0), _box(50, 0)])
    out, s, members = weighted_merge(b, [0.75, 0.25, 0.6], radius_m=2.0)
    assert len(out) == 2 and s.tolist() == [0.75, 0.6]
    assert out[0, 0] == pytest.approx(0.25) and out[0, 3] == pytest.approx(4.25)
    assert out[0, 6] == pytest.approx(np.arctan2(0.75 * np.sin(0.1) + 0.25 * np.sin(0.3),
                                                  0.75 * np.cos(0.1) + 0.25 * np.cos(0.3)))
    assert sorted(members[0].tolist()) == [0, 1] and members[1].tolist() == [2]


def test_yaw_mean_across_the_wrap():
    b = np.array([_box(0, 0, np.pi - 0.05), _box(0.1, 0, -np.pi + 0.05)])
    out, _, _ = weighted_merge(b, [0.5, 0.5], 1.0)
    assert abs(abs(out[0, 6]) - np.pi) < 1e-9


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(0.01, 1)), min_size=0, max_size=30),
       st.floats(0.5, 5))
def test_merge_partitions_inputs_and_kept_boxes_are_apart(rows, radius):
    b = np.array([_box(x, y) for x, y, _ in rows]).reshape(-1, 7)
    s = np.array([r[2] for r in rows])
    out, out_s, members = weighted_merge(b, s, radius)
    assert sorted(np.concatenate(members).tolist() if members else []) == list(range(len(b)))
    keep = circle_nms(b, s, radius)
    kept = b[keep, :2]
    for i in range(len(kept)):
        for j in range(i + 1, len(kept)):
            assert np.hypot(*(kept[i] - kept[j])) > radius
    assert np.allclose(out_s, s[keep]) if len(b) else len(out) == 0


def _loop_clusters(b, s, radius_m, groups=None):
    """The plain greedy loop the fast clustering must equal (seed = best free box, then its free neighbours; with
    groups, the seed and per other group its nearest free neighbour, ties by score then index)."""
    order = np.argsort(-s, kind="stable")
    free = np.ones(len(b), dtype=bool)
    out = []
    for i in order:
        if free[i]:
            d = np.hypot(*(b[:, :2] - b[i, :2]).T)
            members = np.flatnonzero(free & (d <= radius_m))
            if groups is not None:
                best = {}
                for j in members.tolist():
                    g = groups[j]
                    if j != i and g != groups[i] and (g not in best or (d[j], -s[j], j) < best[g][0]):
                        best[g] = ((d[j], -s[j], j), j)
                members = np.array(sorted([i] + [j for _, j in best.values()]), dtype=np.int64)
            members = members[np.argsort(-s[members], kind="stable")]
            free[members] = False
            out.append(members)
    return out


def test_fast_clusters_equal_the_plain_greedy_loop():
    from lifcore.merge import _greedy_clusters

    rng = np.random.default_rng(5)
    for _ in range(200):
        n = int(rng.integers(0, 80))
        b = np.zeros((n, 7))
        b[:, :2] = rng.uniform(-15, 15, (n, 2))
        s = rng.choice([0.3, 0.5, 0.9], n) if n and rng.random() < 0.3 else rng.uniform(0, 1, n)
        flat, sizes, _ = _greedy_clusters(b, s, 2.0)
        got, want = np.split(flat, np.cumsum(sizes)[:-1]) if n else [], _loop_clusters(b, s, 2.0)
        assert [c.tolist() for c in got] == [c.tolist() for c in want]


def test_clusters_of_groups_take_one_box_per_group_as_the_plain_loop_does():
    """The ground station's form: two boxes one UAV reported apart are two objects, whatever the radius."""
    from lifcore.merge import _greedy_clusters

    rng = np.random.default_rng(11)
    for _ in range(300):
        n = int(rng.integers(0, 70))
        b = np.zeros((n, 7))
        b[:, :2] = np.round(rng.uniform(-10, 10, (n, 2)), 1)  # ties in distance occur on the 0.1 m lattice
        s = rng.choice([0.3, 0.5, 0.9], n) if n and rng.random() < 0.3 else rng.uniform(0, 1, n)
        g = rng.integers(1, 5, n)
        flat, sizes, crowded = _greedy_clusters(b, s, 2.0, g)
        got = np.split(flat, np.cumsum(sizes)[:-1]) if n else []
        assert [c.tolist() for c in got] == [c.tolist() for c in _loop_clusters(b, s, 2.0, g)]
        assert all(len(set(g[c].tolist())) == len(c) for c in got)
        comp = np.arange(n)  # connected components of the within-radius graph, by repeated relabelling
        near = np.hypot(b[:, None, 0] - b[None, :, 0], b[:, None, 1] - b[None, :, 1]) <= 2.0
        for _ in range(n):
            comp = np.where(near, comp[None, :], n).min(axis=1)
        seed_comp = [comp[c[0]] for c in got]
        assert crowded.tolist() == [seed_comp.count(k) > 1 for k in seed_comp]
    # two cars 1.6 m apart from one UAV and a third UAV's box between them: two objects, not one
    two = np.array([[0.0, 0, 0, 4.5, 1.9, 1.5, 0], [1.6, 0, 0, 4.5, 1.9, 1.5, 0], [0.7, 0, 0, 4.5, 1.9, 1.5, 0]])
    flat, sizes, _ = _greedy_clusters(two, np.array([0.9, 0.8, 0.7]), 2.0, np.array([1, 1, 2]))
    assert sizes.tolist() == [2, 1] and flat.tolist() == [0, 2, 1]
    flat, sizes, _ = _greedy_clusters(two, np.array([0.9, 0.8, 0.7]), 2.0)
    assert sizes.tolist() == [3]


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 120), st.integers(0, 60), st.booleans())
def test_close_pairs_are_exactly_the_pairs_within_each_radius(seed, n, m, with_centres):
    from lifcore.merge import close_pairs

    rng = np.random.default_rng(seed)
    xy = np.round(rng.uniform(-40, 40, (n, 2)), 1)  # a 0.1 m lattice: pairs at exactly the radius occur
    c = np.round(rng.uniform(-40, 40, (m, 2)), 1) if with_centres else xy
    r = rng.choice([1.0, 2.0, 2.5, 30.0], len(c))  # mostly small radii, a few wide gates (a long gap)
    a, b, d = close_pairs(xy, r, c if with_centres else None)
    want = {(i, j) for i in range(len(c)) for j in range(n) if np.hypot(*(xy[j] - c[i])) <= r[i]}
    assert sorted(zip(a.tolist(), b.tolist(), strict=True)) == sorted(want)  # each pair once
    np.testing.assert_array_equal(d, np.hypot(xy[b, 0] - c[a, 0], xy[b, 1] - c[a, 1]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.sampled_from([0.1, 0.5, 0.5, 0.9])),
                min_size=0, max_size=60), st.floats(0.3, 6))
def test_circle_nms_equals_the_plain_greedy_loop(rows, radius):
    # dense clusters and tied scores: chains of overlapping boxes, where a seed-by-seed shortcut would go wrong
    b = np.array([_box(x, y) for x, y, _ in rows]).reshape(-1, 7)
    s = np.array([r[2] for r in rows])
    want = []
    for i in np.argsort(-s, kind="stable"):
        if all(np.hypot(*(b[i, :2] - b[j, :2])) > radius for j in want):
            want.append(int(i))
    assert circle_nms(b, s, radius).tolist() == want
