"""Scoring the ground station's aggregate (gcs.score, lif gcs score): detection next to the nodes, MOT metrics."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from uav3d_fakes import fake_scene_source

from gcs.aggregate import AggObject, AggregatedFrame
from gcs.score import Instant, nearest_keyframe, score_instants, track_metrics
from lif.gcs_score import instants_from_run
from lifcore.metrics.detection import in_bev_range
from sim_link.synth import generate_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    generate_dataset(root, scenes=[1], n_frames=4, seed=3, image_size=(64, 36), scene_source=fake_scene_source,
                     progress=False)
    return root


def _half_views_run(dataset):
    """A lockstep run's records where UAV u reports, jittered by 0.3 m, only the cars in its range whose index has
    u's parity (each node misses half of what it could see), plus one weak false positive."""
    from edge.camera import ReplayCameraSource
    from lifcore.uav3d.reader import Uav3dDataset

    scene = Uav3dDataset(dataset, "val").scene_names[0]
    src = ReplayCameraSource(dataset, "val", scene, 0)
    rng = np.random.default_rng(0)
    records, origins = {}, {}
    for k in src.frame_indices:
        s = src.sample(k)
        for u, uav in enumerate(s.uavs):
            xy = np.asarray(uav.ground_point_world[:2], dtype=np.float64)
            idx = np.flatnonzero(in_bev_range(s.boxes_world, xy))
            idx = idx[idx % 2 == u % 2]
            b = s.boxes_world[idx].copy()
            b[:, :2] += rng.normal(0, 0.3, (len(b), 2))
            b = np.concatenate([b, [[xy[0] + 7.0, xy[1] - 9.0, 0.8, 4.5, 1.9, 1.6, 0.0]]])
            scores = np.concatenate([np.full(len(idx), 0.8), [0.2]])
            records[(scene, k, u)] = SimpleNamespace(t_capture_us=int(s.timestamp_us), frame_seq=int(k),
                                                     fused_boxes_world=b, fused_scores=scores)
            origins[(scene, k, u)] = xy
    return SimpleNamespace(records=records, origins=origins)


def test_the_station_beats_every_node_when_the_nodes_see_different_cars(dataset):
    """Through a real GroundStation (signed datagrams): the merged picture has both halves, so on each UAV's own
    range it scores above that UAV's fused boxes, and over the union above the best node."""
    instants = instants_from_run(_half_views_run(dataset), dataset, "val")
    assert len(instants) == 4 and all(len(i.station.uavs) == len(i.uav_xy_world_m) for i in instants)
    det = score_instants(instants)
    for e in det["egos"]:
        assert e["station"]["mAP"] > e["node"]["mAP"] + 0.1, e
    assert det["station_mean"]["mAP"] > det["best_node"]["mAP"]
    assert det["union"]["station"]["mAP"] > det["union"]["best_node"]["mAP"]
    mot = track_metrics(instants)
    assert mot["IDSW"] == 0 and mot["MOTA"] > 0.5 and mot["IDF1"] > 0.7  # cars keep their track over the frames


def _instant(t: int, gt_xy, ids, obj_xy, track_ids, scores=None) -> Instant:
    gt = np.array([[x, y, 0.8, 4.5, 1.9, 1.6, 0.0] for x, y in gt_xy]).reshape(-1, 7)
    objs = tuple(AggObject(tid, np.array([x, y, 0.8, 4.5, 1.9, 1.6, 0.0]), s, (1,), np.zeros(2), 1, 1)
                 for (x, y), tid, s in zip(obj_xy, track_ids, scores or [0.9] * len(obj_xy), strict=True))
    return Instant("s", t, gt, tuple(ids), {1: np.zeros(2)}, {}, AggregatedFrame(t + 1, objs, (1,), len(objs)))


def test_perfect_tracks_score_one_and_a_swap_counts_id_switches():
    cars = [(0.0, 0.0), (10.0, 0.0)]
    perfect = [_instant(t, cars, ("a", "b"), cars, (1, 2)) for t in range(6)]
    m = track_metrics(perfect)
    assert m["MOTA"] == pytest.approx(1.0) and m["IDF1"] == pytest.approx(1.0) and m["IDSW"] == 0
    assert m["HOTA"] == pytest.approx(1.0)
    swapped = perfect[:3] + [_instant(t, cars, ("a", "b"), cars, (2, 1)) for t in range(3, 6)]
    s = track_metrics(swapped)
    assert s["IDSW"] == 2 and s["IDF1"] < 0.75 and s["MOTA"] < 1.0
    # tracks under the display cut are not shown, so not scored as tracks: every car missed
    weak = [_instant(t, cars, ("a", "b"), cars, (1, 2), [0.1, 0.1]) for t in range(6)]
    assert track_metrics(weak)["MOTA"] == pytest.approx(0.0)


def test_scores_are_kept_so_a_low_score_car_still_counts_for_map():
    """The 0.3 cut belongs to the live page: a true car at 0.2 raises recall (AP@4 m) instead of vanishing."""
    cars = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0)]
    one = [_instant(t, cars, ("a", "b", "c"), cars, (1, 2, 3), [0.9, 0.8, 0.2]) for t in range(3)]
    cut = [_instant(t, cars, ("a", "b", "c"), cars[:2], (1, 2), [0.9, 0.8]) for t in range(3)]
    assert score_instants(one)["union"]["station"]["mAP"] > score_instants(cut)["union"]["station"]["mAP"]


def test_nearest_keyframe_matches_reported_origins_to_the_truth():
    pos = np.array([[[0.0, 0.0], [50.0, 0.0]], [[5.0, 0.0], [55.0, 0.0]], [[10.0, 0.0], [60.0, 0.0]]])
    assert nearest_keyframe(pos, {1: (5.4, 0.2), 2: (54.0, 0.0)}) == 1
    assert nearest_keyframe(pos, {2: (61.0, 0.0), 9: (0.0, 0.0)}) == 2  # an unknown sysid is ignored


def test_track_min_scores_option_reads_scores_and_names_a_bad_one():
    from lif.gcs_cli import _score_list

    assert _score_list("0.3, 0.45,") == [0.3, 0.45] and _score_list("") == []
    with pytest.raises(ValueError, match="'high' is not a number"):
        _score_list("0.3,high")
    with pytest.raises(ValueError, match=r"1\.5 is not a score"):
        _score_list("1.5")
