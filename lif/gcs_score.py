"""Where ``lif gcs score``'s instants come from (:class:`gcs.score.Instant`: one keyframe's truth, every node's
report, the station's aggregate); they read the dataset and run the edge, hence here and not in :mod:`gcs`.

* :func:`instants_from_run` -- a lockstep swarm (:func:`edge.swarm.run_swarm`) whose every node's report goes,
  encoded, signed and as datagrams, through a real :class:`gcs.station.GroundStation` (one per scene);
* :func:`instants_from_store` -- a station's database (a real run, e.g. ``lif demo``'s): the stored objects, and
  the nodes' reports decoded from the stored LIF_FUSED_BOXES messages; each instant is matched to the keyframe
  whose UAV positions best fit the UAVs' reported BEV origins.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from edge.camera import ReplayCameraSource
from edge.swarm import SwarmRun
from gcs.aggregate import AggregatedFrame, Aggregator, UavFrame
from gcs.score import F64, Instant, nearest_keyframe


def _keyframes(dataset: str | Path, split: str, scene: str) -> list[Any]:
    src = ReplayCameraSource(dataset, split, scene, 0)
    return [src.sample(k) for k in src.frame_indices]


def _instant(s: Any, nodes: Mapping[int, tuple[F64, F64]], agg: AggregatedFrame) -> Instant:
    return Instant(s.scene_name, int(s.frame_index), np.asarray(s.boxes_world, dtype=np.float64),
                   tuple(s.instance_tokens), {u + 1: np.asarray(p.ground_point_world[:2], dtype=np.float64)
                                              for u, p in enumerate(s.uavs)}, nodes, agg)


def instants_from_store(db: str | Path, dataset: str | Path, split: str, scene: str) -> list[Instant]:
    """Every stored instant of a station's database (read only) on the replayed ``scene``'s truth."""
    from gcs.aggregate import AggObject
    from gcs.stores import open_store
    from lifcore.mavlink.codec import BoxesPart, LifPacketDecoder

    frames = _keyframes(dataset, split, scene)
    uav_xy = np.stack([[u.ground_point_world[:2] for u in s.uavs] for s in frames])
    dec = LifPacketDecoder()
    out = []
    store = open_store(db, create=False)
    try:
        for f in store.iter_frames():
            parts: dict[int, list[BoxesPart]] = {}
            for m in store.messages_of(f.id):
                for d in dec.feed(m.raw):
                    if isinstance(d, BoxesPart) and d.fused:
                        parts.setdefault(d.header.sender_sysid, []).append(d)
            if not parts:
                continue
            views = {u: UavFrame.from_parts(p) for u, p in parts.items()}
            s = frames[nearest_keyframe(uav_xy, {u: v.origin_xy_world_m for u, v in views.items()})]
            objs = tuple(AggObject(o.track_id, np.array([o.x, o.y, o.z, o.l, o.w, o.h, o.yaw]), o.score, o.seen_by,
                                   np.array([o.vx, o.vy]), 1, 1) for o in store.objects_of(f.id))
            agg = AggregatedFrame(f.t_us, objs, tuple(f.uavs), sum(len(v.scores) for v in views.values()))
            out.append(_instant(s, {u: (v.boxes_world, v.scores) for u, v in views.items()}, agg))
    finally:
        store.close()
    return out


def instants_from_run(run: SwarmRun, dataset: str | Path, split: str,
                      make_aggregator: Callable[[], Aggregator] = Aggregator) -> list[Instant]:
    """Every keyframe of a lockstep run through a real ground station: each node's fused boxes encoded as its
    LIF_FUSED_BOXES report (what :meth:`edge.node.EdgeNode._report` sends), signed by its own link, received as
    datagrams by a :class:`~gcs.station.GroundStation` (a fresh one per scene, no store) and closed per keyframe."""
    from gcs.station import GCS_COMPID, GCS_SYSID, GroundStation
    from lifcore.mavlink import codec
    from lifcore.mavlink.secure_link import SecureLink
    from lifcore.mavlink.transport import CaptureTransport

    dec = codec.LifPacketDecoder()
    key = bytes(range(32))  # in-memory links only
    by_scene: dict[str, dict[int, dict[int, Any]]] = {}
    for (scene, k, u), rec in run.records.items():
        by_scene.setdefault(scene, {}).setdefault(k, {})[u] = rec
    out = []
    for scene, keyframes in by_scene.items():
        truth = {int(s.frame_index): s for s in _keyframes(dataset, split, scene)}
        station = GroundStation(SecureLink(CaptureTransport(), key, 250, GCS_SYSID, GCS_COMPID),
                                aggregator=make_aggregator())
        uav_links: dict[int, SecureLink] = {}
        for k in sorted(keyframes):
            nodes = {}
            for u, rec in sorted(keyframes[k].items()):
                sysid, origin = u + 1, run.origins[(scene, k, u)]
                link = uav_links.setdefault(sysid, SecureLink(CaptureTransport(), key, 0, sysid, 191))
                keep = codec.codable_boxes(rec.fused_boxes_world, rec.fused_scores, origin)
                for msg in codec.encode_fused_boxes(rec.fused_boxes_world[keep], rec.fused_scores[keep], origin,
                                                    rec.t_capture_us, rec.frame_seq):
                    link.send(msg)
                parts = []
                for datagram in link.transport.sent:
                    station.receive(datagram, ("127.0.0.1", 14550 + sysid))
                    parts += [p for p in dec.feed(datagram) if isinstance(p, codec.BoxesPart)]
                link.transport.sent.clear()
                if parts:  # the node's boxes at wire precision, as the station decodes them
                    view = UavFrame.from_parts(parts)
                    nodes[sysid] = (view.boxes_world, view.scores)
            done = station.close_due(force=True)
            if len(done) == 1:  # else refused by the station (counted there): nothing to score for this keyframe
                out.append(_instant(truth[k], nodes, done[0]))
    return out
