"""How good is the ground station's picture? Its aggregate against the truth, next to the nodes it aggregates.

    lif gcs score --dataset data/val4 [--scenes 2] [--frames 10] [--uavs full,full,full,full,full]
    lif gcs score --db out/demo/gcs.sqlite --dataset data/demo --scene 1

An :class:`Instant` is one keyframe: the truth, what every node reported, what the station made of it. Its two
sources (a lockstep swarm through a real station, or a station's database) read the dataset and run the edge, so
they live above both, in :mod:`lif.gcs_score`.

Detection (:func:`score_instants`) is the UAV3D protocol (DESIGN.md §5, :mod:`lifcore.metrics.detection`) with
every score kept (the display cut, ``DISPLAY_MIN_SCORE``, is the live page's): per ego, exactly as the nodes are
scored (GT and predictions within the ego's ±102.4 m range), the node's fused boxes and the station's objects on
the same GT; and over the union of the UAVs' ranges (GT within range of any UAV), where a node can only find what
its range holds.

Tracking (:func:`track_metrics`): MOTA, IDF1, HOTA and ID switches by TrackEval (CLEAR, Identity, HOTA) over each
scene, the GT's identities being the dataset's instance tokens; GT within the union of the ranges, the station's
tracks shown on the live page (score >= the display cut). Similarity is ``max(0, 1 - d / 4 m)`` for the centre
distance d, so TrackEval's 0.5 threshold is the protocol's 2 m true-positive distance.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.aggregate import DISPLAY_MIN_SCORE, AggregatedFrame
from lifcore.metrics.detection import (
    DetectionConfig,
    evaluate,
    in_bev_range,
    protocol_view,
)

F64 = NDArray[np.float64]
MOT_MATCH_M = DetectionConfig.dist_th_tp_m  # a track matches a car within 2 m (similarity >= 0.5)
HEADLINE = ("mAP", "NDS", "mATE", "mAOE")


@dataclass(frozen=True, eq=False)
class Instant:
    """One keyframe of a scene as the station saw it (world frame, metres).

    ``gt_boxes_world`` (N, 7) every car of the keyframe, ``gt_ids`` their instance tokens; ``uav_xy_world_m``
    each UAV's true ground point (the centre of its range) by sysid; ``nodes`` the fused boxes and scores each
    UAV reported, as the station decoded them; ``station`` the station's aggregate of them.
    """

    scene: str
    frame_index: int
    gt_boxes_world: F64
    gt_ids: tuple[str, ...]
    uav_xy_world_m: Mapping[int, F64]
    nodes: Mapping[int, tuple[F64, F64]]
    station: AggregatedFrame

    def station_boxes(self) -> tuple[F64, F64, NDArray[np.int64]]:
        """The station's objects: boxes (M, 7), scores (M,), track ids (M,)."""
        objs = self.station.objects
        return (np.array([o.box_world for o in objs], dtype=np.float64).reshape(-1, 7),
                np.array([o.score for o in objs], dtype=np.float64),
                np.array([o.track_id for o in objs], dtype=np.int64))

    def in_union(self, boxes: F64) -> NDArray[np.bool_]:
        """Which boxes lie within range of any UAV."""
        near = np.zeros(len(boxes), dtype=bool)
        for xy in self.uav_xy_world_m.values():
            if len(boxes):
                near |= in_bev_range(boxes, xy)
        return near


def _top(boxes: F64, scores: F64, keep: NDArray[np.bool_]) -> tuple[F64, F64]:
    """The kept boxes, at most the protocol's 500, best first (as :func:`protocol_view` cuts one ego's)."""
    b, s = boxes[keep], scores[keep]
    top = np.argsort(-s, kind="stable")[:DetectionConfig.max_boxes_per_sample]
    return b[top], s[top]


def _empty() -> tuple[F64, F64]:
    return np.zeros((0, 7)), np.zeros(0)


def score_instants(instants: Sequence[Instant]) -> dict[str, Any]:
    """Detection scores of the station's aggregate and of every node, on the same GT (module docstring).

    Returns ``{"egos": [{"sysid", "node", "station"}], "node_mean", "station_mean", "best_node": {"sysid", ...},
    "union": {"station", "nodes": {sysid: ...}, "best_node"}, "instants"}``; each score is
    :meth:`~lifcore.metrics.detection.DetectionResult.as_dict`.
    """
    if not instants:
        raise ValueError("no instants to score")
    sysids = sorted({s for i in instants for s in i.uav_xy_world_m})
    egos = []
    for u in sysids:
        gts: dict[str, F64] = {}
        node: dict[str, tuple[F64, F64]] = {}
        station: dict[str, tuple[F64, F64]] = {}
        for i in instants:
            if u not in i.uav_xy_world_m:
                continue
            key, xy = f"{i.scene}/{i.frame_index}", i.uav_xy_world_m[u]
            gts[key] = i.gt_boxes_world[in_bev_range(i.gt_boxes_world, xy)]
            node[key] = protocol_view(*i.nodes.get(u, _empty()), xy)  # a lost report scores as no boxes
            station[key] = protocol_view(*i.station_boxes()[:2], xy)
        egos.append({"sysid": u, "node": evaluate(gts, node).as_dict(), "station": evaluate(gts, station).as_dict()})
    gts = {f"{i.scene}/{i.frame_index}": i.gt_boxes_world[i.in_union(i.gt_boxes_world)] for i in instants}
    union_station = {}
    for i in instants:
        b, s, _ = i.station_boxes()
        union_station[f"{i.scene}/{i.frame_index}"] = _top(b, s, i.in_union(b))
    union_nodes = {u: evaluate(gts, {f"{i.scene}/{i.frame_index}": i.nodes.get(u, _empty()) for i in instants})
                   .as_dict() for u in sysids}
    best = max(egos, key=lambda e: e["node"]["mAP"])
    best_union = max(union_nodes, key=lambda u: union_nodes[u]["mAP"])
    return {"egos": egos,
            "node_mean": mean_over_egos_dicts([e["node"] for e in egos]),
            "station_mean": mean_over_egos_dicts([e["station"] for e in egos]),
            "best_node": {"sysid": best["sysid"], **best["node"]},
            "station_at_best_node": best["station"],
            "union": {"station": evaluate(gts, union_station).as_dict(), "nodes": union_nodes,
                      "best_node": {"sysid": best_union, **union_nodes[best_union]}},
            "instants": len(instants)}


def mean_over_egos_dicts(dicts: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """:func:`~lifcore.metrics.detection.mean_over_egos` of already computed ``as_dict`` results."""
    if not dicts:
        raise ValueError("no results to average")
    return {k: float(np.mean([d[k] for d in dicts])) for k in dicts[0]}


# --- tracking -------------------------------------------------------------------------------------------------------

def _trackeval_metrics() -> tuple[Any, Any, Any]:
    """TrackEval's HOTA, CLEAR and Identity metric objects (``pip install '.[eval]'``: README)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # its package import prints about optional datasets
            from trackeval.metrics import CLEAR, HOTA, Identity
    except ImportError:
        raise ImportError("tracking metrics need TrackEval: pip install --no-deps trackeval==1.3.0 "
                          "(README, 'The ground station's aggregate')") from None
    quiet = {"THRESHOLD": 0.5, "PRINT_CONFIG": False}
    return HOTA(), CLEAR(quiet), Identity(quiet)


def _relabel(ids: Sequence[Any], table: dict[Any, int]) -> NDArray[np.int64]:
    return np.array([table.setdefault(k, len(table)) for k in ids], dtype=np.int64)


def sequence_data(instants: Sequence[Instant], min_score: float = DISPLAY_MIN_SCORE) -> dict[str, Any]:
    """One scene's instants (in time order) as TrackEval's per-sequence data: GT within the union of the ranges,
    the station's tracks with score >= ``min_score``, ids renumbered from 0, centre-distance similarity."""
    gt_table: dict[Any, int] = {}
    tr_table: dict[Any, int] = {}
    gt_ids, tr_ids, sims = [], [], []
    for i in instants:
        near = i.in_union(i.gt_boxes_world)
        g = i.gt_boxes_world[near]
        gid = _relabel([t for t, n in zip(i.gt_ids, near.tolist(), strict=True) if n], gt_table)
        b, s, tid = i.station_boxes()
        keep = (s >= min_score) & i.in_union(b)
        b, tid = b[keep], tid[keep]
        d = np.hypot(g[:, None, 0] - b[None, :, 0], g[:, None, 1] - b[None, :, 1]).reshape(len(g), len(b))
        gt_ids.append(gid)
        tr_ids.append(_relabel(tid.tolist(), tr_table))
        sims.append(np.maximum(0.0, 1.0 - d / (2.0 * MOT_MATCH_M)))
    return {"num_timesteps": len(instants), "num_gt_ids": len(gt_table), "num_tracker_ids": len(tr_table),
            "num_gt_dets": int(sum(len(x) for x in gt_ids)), "num_tracker_dets": int(sum(len(x) for x in tr_ids)),
            "gt_ids": gt_ids, "tracker_ids": tr_ids, "similarity_scores": sims}


def track_metrics(instants: Iterable[Instant], min_score: float = DISPLAY_MIN_SCORE) -> dict[str, float]:
    """MOTA, MOTP, IDF1, HOTA (mean over TrackEval's localisation thresholds), DetA, AssA and ID switches of the
    station's tracks, each scene a sequence, combined over scenes as TrackEval combines sequences."""
    hota, clear, ident = _trackeval_metrics()
    by_scene: dict[str, list[Instant]] = {}
    for i in instants:
        by_scene.setdefault(i.scene, []).append(i)
    if not by_scene:
        raise ValueError("no instants to score")
    res: dict[str, dict[str, dict[str, Any]]] = {"HOTA": {}, "CLEAR": {}, "Identity": {}}
    for scene, seq in sorted(by_scene.items()):
        data = sequence_data(sorted(seq, key=lambda i: i.frame_index), min_score)
        for name, metric in (("HOTA", hota), ("CLEAR", clear), ("Identity", ident)):
            res[name][scene] = metric.eval_sequence(data)
    h = hota.combine_sequences(res["HOTA"])
    c = clear.combine_sequences(res["CLEAR"])
    i_ = ident.combine_sequences(res["Identity"])
    return {"MOTA": float(c["MOTA"]), "MOTP": float(c["MOTP"]), "IDF1": float(i_["IDF1"]),
            "HOTA": float(np.mean(h["HOTA"])), "DetA": float(np.mean(h["DetA"])), "AssA": float(np.mean(h["AssA"])),
            "IDSW": int(c["IDSW"]), "scenes": len(by_scene), "min_score": float(min_score)}


# --- sources of instants ----------------------------------------------------------------------------------------------

def nearest_keyframe(uav_xy: NDArray[np.float64], origins: Mapping[int, Sequence[float]]) -> int:
    """The keyframe whose UAV ground points ``uav_xy`` (K, U, 2; UAV index = sysid - 1) best fit the reported
    ``origins`` {sysid: (x, y)} (least summed distance); the truth of a replayed instant."""
    cost = np.zeros(uav_xy.shape[0])
    for sysid, xy in origins.items():
        if 1 <= sysid <= uav_xy.shape[1]:
            cost += np.hypot(*(uav_xy[:, sysid - 1] - np.asarray(xy, dtype=np.float64)).T)
    return int(np.argmin(cost))


# --- text -----------------------------------------------------------------------------------------------------------

def _m(d: Mapping[str, float]) -> str:
    return " ".join(f"{k} {d[k]:.3f}" for k in HEADLINE)


def format_score(det: Mapping[str, Any], mot: Mapping[str, Any] | None = None) -> str:
    """The scores as text: per ego (node vs station on the node's own range), means, the union, the tracks."""
    rows = [f"ground station aggregate vs the nodes, UAV3D protocol, all scores kept ({det['instants']} instants)",
            f"  {'ego range':<10}{'node fused mAP':>16}{'station mAP':>13}{'node NDS':>10}{'station NDS':>13}"]
    for e in det["egos"]:
        rows.append(f"  UAV {e['sysid']:<6}{e['node']['mAP']:>16.3f}{e['station']['mAP']:>13.3f}"
                    f"{e['node']['NDS']:>10.3f}{e['station']['NDS']:>13.3f}")
    b = det["best_node"]
    rows.append(f"  mean over egos: nodes {_m(det['node_mean'])} | station {_m(det['station_mean'])}")
    rows.append(f"  best node (UAV {b['sysid']}) mAP {b['mAP']:.3f}; the station on its range "
                f"{det['station_at_best_node']['mAP']:.3f}")
    u = det["union"]
    rows.append(f"  union of the ranges: station {_m(u['station'])}; best node there (UAV {u['best_node']['sysid']}) "
                f"mAP {u['best_node']['mAP']:.3f}")
    if mot:
        rows.append(format_tracks(mot))
    return "\n".join(rows)


def format_tracks(mot: Mapping[str, Any]) -> str:
    """One line of :func:`track_metrics`' scores."""
    return (f"  tracks (TrackEval, score >= {mot['min_score']:g}, {mot['scenes']} scenes): MOTA {mot['MOTA']:.3f} "
            f"IDF1 {mot['IDF1']:.3f} HOTA {mot['HOTA']:.3f} (DetA {mot['DetA']:.3f} AssA {mot['AssA']:.3f}) MOTP "
            f"{mot['MOTP']:.3f} ID switches {mot['IDSW']}")
