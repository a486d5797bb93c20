"""A swarm of edge nodes stepped in lockstep over a UAV3D-format dataset: reproducible numbers.

Each UAV is an :class:`~edge.node.EdgeNode` with its own detector (the swarm may mix them:
LIF FP32, LIF INT8, other fusion variants, box-only detectors) and its own signed MAVLink link
on an in-memory broadcast medium (:class:`MemoryBus`). Every keyframe runs the node's steps in
the real order -- all perceive and broadcast requests; requests are delivered; all answer;
answers are delivered; all fuse -- with real encoding, signing, verification and decoding, but
no wall-clock deadlines, so a run gives the same numbers every time. The real-time, multi-process
form of the same steps is ``lif edge run``.

    lif edge swarm --dataset data/val10 --uavs full,full-int8,bobev,vpe-int8,boxes-int8
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge.camera import ReplayCameraSource
from edge.config import TimingConfig
from edge.detector import BoxDetectorAdapter, Detector, LifOnnxDetector, encoder_boxes
from edge.exchange import ExchangeConfig
from edge.model_files import fusion_file, int8_file
from edge.node import EdgeNode, FrameRecord
from lifcore.mavlink.secure_link import SecureLink
from lifcore.metrics.detection import EgoKey, in_bev_range, protocol_view, score_by_ego

DEFAULT_MODELS = Path(__file__).resolve().parent / "models" / "default"
SWARM_KEY = bytes(range(32))  # in-memory links only; a real swarm loads its key file
HETEROGENEOUS = "full,full-int8,bobev,vpe-int8,boxes-int8"

# detector specs: "<variant>[-int8]" with variant full | vpe | bobev | paper (LIF fusion), late (the
# encoder's boxes, late-fused), boxes (the encoder behind the box-only adapter: a stand-in for a
# third-party 3D detector)
VARIANTS = ("full", "vpe", "bobev", "paper", "late", "boxes")


def make_detector(spec: str, model_dir: str | Path = DEFAULT_MODELS, threads: int = 2) -> Detector:
    """A detector from a spec such as ``full``, ``full-int8``, ``bobev``, ``late``, ``boxes-int8``."""
    variant, _, precision = spec.partition("-")
    if variant not in VARIANTS or precision not in ("", "int8"):
        raise ValueError(f"unknown detector {spec!r}: expected <variant>[-int8] with variant in {VARIANTS}")
    enc = int8_file("encoder.onnx") if precision else "encoder.onnx"
    if variant in ("late", "boxes"):
        det = LifOnnxDetector(model_dir, enc, "", threads, name=spec)
        return BoxDetectorAdapter(encoder_boxes(det), det.grid, name=spec) if variant == "boxes" else det
    fus = fusion_file(variant)
    return LifOnnxDetector(model_dir, enc, int8_file(fus) if precision else fus, threads, name=spec)


class MemoryBus:
    """A broadcast medium in memory: a datagram one endpoint sends reaches every other endpoint."""

    def __init__(self) -> None:
        self.endpoints: list[MemoryTransport] = []

    def endpoint(self) -> MemoryTransport:
        t = MemoryTransport(self)
        self.endpoints.append(t)
        return t


class MemoryTransport:
    """One endpoint of a :class:`MemoryBus` (the :class:`~lifcore.mavlink.transport.Transport` interface)."""

    is_datagram = True

    def __init__(self, bus: MemoryBus) -> None:
        self.bus = bus
        self.queue: deque[bytes] = deque()
        self.bytes_sent = 0

    def send(self, data: bytes) -> bool:
        self.bytes_sent += len(data)
        for t in self.bus.endpoints:
            if t is not self:
                t.queue.append(bytes(data))
        return True

    def recv(self, timeout_s: float) -> bytes:
        return self.queue.popleft() if self.queue else b""

    def close(self) -> None:
        self.queue.clear()


class SimClock:
    """The swarm's synchronised clock in lockstep: the current keyframe's time, µs."""

    def __init__(self) -> None:
        self.t_us = 0

    def __call__(self) -> int:
        return self.t_us


def _deliver(nodes: Sequence[EdgeNode], transports: Sequence[MemoryTransport]) -> None:
    for node, t in zip(nodes, transports, strict=True):
        while t.queue:  # bounded: nothing is sent while delivering
            node.receive(t.queue.popleft())


@dataclass
class SwarmRun:
    """What a lockstep run produced: every node's records and the ground truth per (scene, frame, UAV)."""

    specs: list[str]
    records: dict[EgoKey, FrameRecord]
    gts: dict[EgoKey, np.ndarray]
    origins: dict[EgoKey, np.ndarray]
    wall_s: float
    counters: list[dict[str, int]]


def run_swarm(dataset: str | Path, split: str, specs: Sequence[str], model_dir: str | Path = DEFAULT_MODELS,
              exchange: ExchangeConfig | None = None, scenes: int | None = None, frames: int | None = None,
              threads: int = 2, progress: bool = True) -> SwarmRun:
    """Play ``scenes`` scenes (all by default) of a UAV3D-format split through one node per UAV."""
    from tqdm import tqdm

    from lifcore.uav3d.reader import Uav3dDataset

    ds = Uav3dDataset(dataset, split)
    scene_names = ds.scene_names[:scenes] if scenes else ds.scene_names
    n_uavs = len(ds[0].uavs)
    if len(specs) != n_uavs:
        raise ValueError(f"{len(specs)} detectors given for {n_uavs} UAVs ({', '.join(specs)})")
    cache: dict[str, Detector] = {}
    detectors = [cache.setdefault(s, make_detector(s, model_dir, threads)) for s in specs]
    exchange = exchange or ExchangeConfig()
    timing = TimingConfig(max_age_ms=2000, max_future_ms=1000)
    records: dict[EgoKey, FrameRecord] = {}
    gts: dict[EgoKey, np.ndarray] = {}
    origins: dict[EgoKey, np.ndarray] = {}
    counters: list[dict[str, int]] = [{} for _ in specs]
    t_start = time.perf_counter()
    per_scene = len(ds) // max(1, len(ds.scene_names))
    total = len(scene_names) * (min(frames, per_scene) if frames else per_scene)
    bar = tqdm(total=total, desc="swarm", unit="keyframe", disable=not progress)
    for scene in scene_names:
        clock = SimClock()
        bus = MemoryBus()
        transports = [bus.endpoint() for _ in specs]
        links = [SecureLink(t, SWARM_KEY, u, u + 1, 191) for u, t in enumerate(transports)]
        nodes = [EdgeNode(d, link, exchange, timing, clock_us=clock) for d, link in zip(detectors, links, strict=True)]
        first = ReplayCameraSource(dataset, split, scene, 0)
        cams = [first.with_uav(u) for u in range(n_uavs)]
        for k in cams[0].frame_indices[:frames] if frames else cams[0].frame_indices:
            fr = [c.frames_for_index(k) for c in cams]
            clock.t_us = fr[0].t_capture_us
            states = [n.perceive(f, f.gt_world_from_body) for n, f in zip(nodes, fr, strict=True)]
            _deliver(nodes, transports)
            for n, st in zip(nodes, states, strict=True):
                n.answer(st)
            _deliver(nodes, transports)
            for u, (n, st) in enumerate(zip(nodes, states, strict=True)):
                rec = n.finish(st)
                sample = cams[u].sample(k)
                key = (sample.scene_name, k, u)
                origin = fr[u].gt_world_from_body[:2, 3]
                records[key], origins[key] = rec, origin
                gts[key] = sample.boxes_world[in_bev_range(sample.boxes_world, origin)]
            _deliver(nodes, transports)
            bar.update(1)
        for u, n in enumerate(nodes):
            for name, v in n.counters.items():
                counters[u][name] = counters[u].get(name, 0) + int(v)
            for name, v in n.inbox.counters.items():
                counters[u][f"inbox_{name}"] = counters[u].get(f"inbox_{name}", 0) + int(v)
            for name, v in n.link.counters().items():
                counters[u][f"link_{name}"] = counters[u].get(f"link_{name}", 0) + int(v)
            n.close()
    bar.close()
    return SwarmRun(list(specs), records, gts, origins, time.perf_counter() - t_start, counters)


def score_run(run: SwarmRun) -> dict[str, Any]:
    """mAP/NDS of every UAV's single-agent and fused outputs, per UAV and over the swarm (every UAV as ego)."""
    n = len(run.specs)
    single = {k: protocol_view(r.single_boxes_world, r.single_scores, run.origins[k]) for k, r in run.records.items()}
    fused = {k: protocol_view(r.fused_boxes_world, r.fused_scores, run.origins[k]) for k, r in run.records.items()}
    out: dict[str, Any] = {"uavs": [], "swarm": {}}
    for u, spec in enumerate(run.specs):
        keys = [k for k in run.records if k[2] == u]
        recs = [run.records[k] for k in keys]
        peer_bytes = [r.bytes_out.get("request", 0) + r.bytes_out.get("answer", 0) for r in recs]
        out["uavs"].append({
            "uav": u, "detector": spec,
            "single": score_by_ego(run.gts, {k: single[k] for k in keys}, n),
            "fused": score_by_ego(run.gts, {k: fused[k] for k in keys}, n),
            "bytes_to_peers_per_frame": float(np.mean(peer_bytes)) if peer_bytes else 0.0,
            "peer_boxes_per_frame": float(np.mean([r.peer_boxes for r in recs])) if recs else 0.0,
            "frames": len(recs),
        })
    out["swarm"] = {"single": score_by_ego(run.gts, single, n), "fused": score_by_ego(run.gts, fused, n),
                    "bytes_to_peers_per_frame": float(np.mean([u["bytes_to_peers_per_frame"] for u in out["uavs"]])),
                    "frames": len(run.records), "wall_s": run.wall_s}
    return out


def format_scores(scores: dict[str, Any]) -> str:
    """The scores as a fixed-width table."""
    rows = [f"{'UAV':<6}{'detector':<12}{'single mAP':>12}{'fused mAP':>11}{'single NDS':>12}{'fused NDS':>11}"
            f"{'B to peers/frame':>18}{'peer boxes/frame':>18}"]
    for u in scores["uavs"]:
        rows.append(f"{u['uav']:<6}{u['detector']:<12}{u['single']['mAP']:>12.3f}{u['fused']['mAP']:>11.3f}"
                    f"{u['single']['NDS']:>12.3f}{u['fused']['NDS']:>11.3f}{u['bytes_to_peers_per_frame']:>18,.0f}"
                    f"{u['peer_boxes_per_frame']:>18.1f}")
    s = scores["swarm"]
    rows.append(f"{'swarm':<18}{s['single']['mAP']:>12.3f}{s['fused']['mAP']:>11.3f}{s['single']['NDS']:>12.3f}"
                f"{s['fused']['NDS']:>11.3f}{s['bytes_to_peers_per_frame']:>18,.0f}")
    rows.append(f"{s['frames']} UAV-frames in {s['wall_s']:.0f} s")
    return "\n".join(rows)
