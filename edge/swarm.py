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

import heapq
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.camera import CameraFrame, ReplayCameraSource
from edge.config import TimingConfig
from edge.detector import BoxDetectorAdapter, Detector, LifOnnxDetector, encoder_boxes
from edge.exchange import ExchangeConfig
from edge.model_files import SHIPPED_MODELS, fusion_file, int8_file
from edge.node import EdgeNode, FrameRecord
from lifcore.link_model import LinkModel, LinkParams, link_rng
from lifcore.mavlink.secure_link import SecureLink
from lifcore.mavlink.transport import CaptureTransport
from lifcore.metrics.detection import EgoKey, in_bev_range, protocol_view, score_by_ego
from lifcore.uav3d.reader import Uav3dDataset

F64 = NDArray[np.float64]
DEFAULT_MODELS = SHIPPED_MODELS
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
    """A broadcast medium in memory: a datagram one endpoint sends reaches every other endpoint.

    Each directed link goes through the radio emulator's model (:class:`~lifcore.link_model.LinkModel`:
    loss, bursts, latency, jitter, duplication, a byte-rate cap) when ``link`` is given, seeded per link
    (:func:`~lifcore.link_model.link_rng`) so a run is reproducible; without it every datagram arrives
    at once, exactly once. Time is the swarm's ``clock`` (µs): a datagram is received once the clock has
    reached its arrival time.
    """

    def __init__(self, clock: Callable[[], int] | None = None, link: LinkParams | None = None, seed: int = 0) -> None:
        self.endpoints: list[MemoryTransport] = []
        self.clock = clock or (lambda: 0)
        self.link = link
        self.seed = seed
        self.links: dict[tuple[int, int], LinkModel] = {}
        self._order = 0  # FIFO among datagrams that arrive at the same µs

    def endpoint(self) -> MemoryTransport:
        t = MemoryTransport(self, len(self.endpoints))
        self.endpoints.append(t)
        return t

    def carry(self, src: int, data: bytes) -> None:
        """Offer one datagram of endpoint ``src`` to every other endpoint's link."""
        now_us = self.clock()
        for t in self.endpoints:
            if t.index == src:
                continue
            if self.link is None:
                arrivals = [now_us]
            else:
                model = self.links.get((src, t.index))
                if model is None:
                    model = self.links[(src, t.index)] = LinkModel(self.link, link_rng(self.seed, src, t.index))
                arrivals = [round(s * 1e6) for s in model.deliveries(now_us / 1e6, len(data))]
            for a in arrivals:
                heapq.heappush(t.pending, (a, self._order, bytes(data)))
                self._order += 1


class MemoryTransport:
    """One endpoint of a :class:`MemoryBus` (the :class:`~lifcore.mavlink.transport.Transport` interface)."""

    is_datagram = True

    def __init__(self, bus: MemoryBus, index: int) -> None:
        self.bus = bus
        self.index = index
        self.pending: list[tuple[int, int, bytes]] = []  # heap of (arrival µs, order, datagram)
        self.bytes_sent = 0

    def send(self, data: bytes) -> bool:
        self.bytes_sent += len(data)
        self.bus.carry(self.index, data)
        return True

    def recv(self, timeout_s: float) -> bytes:
        """The next datagram that has arrived by the bus clock, or b"" (never waits: the clock is simulated)."""
        if self.pending and self.pending[0][0] <= self.bus.clock():
            return heapq.heappop(self.pending)[2]
        return b""

    def close(self) -> None:
        self.pending.clear()


class SimClock:
    """The swarm's synchronised clock in lockstep: the current keyframe's time, µs."""

    def __init__(self) -> None:
        self.t_us = 0

    def __call__(self) -> int:
        return self.t_us


def deliver(nodes: Sequence[EdgeNode], transports: Sequence[MemoryTransport]) -> None:
    for node, t in zip(nodes, transports, strict=True):
        queued = []
        while True:  # bounded: nothing is sent while delivering, and recv pops
            data = t.recv(0.0)
            if not data:
                break
            queued.append(data)
        node.receive_many(queued)


@dataclass(frozen=True)
class SwarmFrame:
    """One UAV's input at one keyframe: its cameras' frame, its pose, and the truth it is scored on."""

    camera: CameraFrame
    world_from_body: F64  # 4x4, the pose at the capture time
    gt_boxes_world: F64  # (N, 7), every car of the keyframe


class Lockstep:
    """One scene of a swarm stepped in lockstep: one :class:`~edge.node.EdgeNode` per detector, a
    :class:`MemoryBus` between their signed links, and the clock.

    :meth:`step` runs a keyframe through the node's steps at the node's own deadlines: all perceive and
    broadcast requests at the capture time t; what has arrived by t + request_wait is received and all
    answer; what has arrived by t + deadline is received and all fuse. Reports to the ground station go
    to a counting sink, not to the peers.
    """

    def __init__(self, detectors: Sequence[Detector], exchange: ExchangeConfig | None = None,
                 timing: TimingConfig | None = None, link: LinkParams | None = None, seed: int = 0) -> None:
        self.timing = timing or LOCKSTEP_TIMING
        self.clock = SimClock()
        self.bus = MemoryBus(self.clock, link, seed)
        self.transports = [self.bus.endpoint() for _ in detectors]
        self.nodes = [EdgeNode(d, SecureLink(t, SWARM_KEY, u, u + 1, 191), exchange, self.timing, clock_us=self.clock,
                               gcs_link=SecureLink(CaptureTransport(keep=False), SWARM_KEY, u, u + 1, 191))
                      for u, (d, t) in enumerate(zip(detectors, self.transports, strict=True))]
        # wall seconds each node spent in the last step: in its own steps, and receiving (``lif bench edge``)
        self.step_s = [0.0] * len(self.nodes)
        self.receive_s = [0.0] * len(self.nodes)

    def _receive(self) -> None:
        for u, (node, t) in enumerate(zip(self.nodes, self.transports, strict=True)):
            t0 = time.perf_counter()
            deliver([node], [t])
            self.receive_s[u] += time.perf_counter() - t0

    def step(self, frames: Sequence[SwarmFrame]) -> list[FrameRecord]:
        """One keyframe, every UAV's frame (in the detectors' order); returns their records."""
        self.step_s = [0.0] * len(self.nodes)
        self.receive_s = [0.0] * len(self.nodes)
        t = frames[0].camera.t_capture_us
        self.clock.t_us = t
        states = [self._timed(u, n.perceive, f.camera, f.world_from_body)
                  for u, (n, f) in enumerate(zip(self.nodes, frames, strict=True))]
        self.clock.t_us = t + self.timing.request_wait_ms * 1000
        self._receive()
        for u, (n, st) in enumerate(zip(self.nodes, states, strict=True)):
            self._timed(u, n.answer, st)
        self.clock.t_us = t + self.timing.deadline_ms * 1000
        self._receive()
        return [self._timed(u, n.finish, st) for u, (n, st) in enumerate(zip(self.nodes, states, strict=True))]

    def _timed(self, u: int, call: Callable[..., Any], *args: Any) -> Any:
        t0 = time.perf_counter()
        out = call(*args)
        self.step_s[u] += time.perf_counter() - t0
        return out

    def close(self) -> list[dict[str, int]]:
        """Close the nodes; every node's counters (its own, ``inbox_*``, ``link_*``)."""
        out = []
        for n in self.nodes:
            c = {k: int(v) for k, v in n.counters.items()}
            c.update({f"inbox_{k}": int(v) for k, v in n.inbox.counters.items()})
            c.update({f"link_{k}": int(v) for k, v in n.link.counters().items()})
            out.append(c)
            n.close()
        return out


# the lockstep default: the node's deadlines, and a wider age window than a real-time node's (a keyframe is 0.5 s)
LOCKSTEP_TIMING = TimingConfig(max_age_ms=2000, max_future_ms=1000)


@dataclass
class SwarmRun:
    """What a lockstep run produced: every node's records and the ground truth per (scene, frame, UAV)."""

    specs: list[str]
    records: dict[EgoKey, FrameRecord]
    gts: dict[EgoKey, np.ndarray]
    origins: dict[EgoKey, np.ndarray]
    wall_s: float
    counters: list[dict[str, int]]


# a scene: its name and its keyframes, each the list of every UAV's frame
Scene = tuple[str, Iterable[Sequence[SwarmFrame]]]


def run_lockstep(scenes: Iterable[Scene], detectors_for: Callable[[str], Sequence[Detector]],
                 exchange: ExchangeConfig | None = None, timing: TimingConfig | None = None,
                 link: LinkParams | None = None, seed: int = 0, progress: bool = True,
                 total: int | None = None, desc: str = "swarm") -> SwarmRun:
    """The one engine every swarm number comes from: each scene through a fresh :class:`Lockstep` of
    ``detectors_for(scene)`` (one per UAV), keyframe by keyframe. Links are seeded by ``seed`` and the
    scene's position in ``scenes``; GT is kept within each ego's BEV range."""
    from tqdm import tqdm

    records: dict[EgoKey, FrameRecord] = {}
    gts: dict[EgoKey, np.ndarray] = {}
    origins: dict[EgoKey, np.ndarray] = {}
    counters: list[dict[str, int]] = []
    names: list[str] = []
    t_start = time.perf_counter()
    bar = tqdm(total=total, desc=desc, unit="keyframe", disable=not progress)
    for s, (scene, keyframes) in enumerate(scenes):
        detectors = list(detectors_for(scene))
        names = names or [d.name for d in detectors]
        swarm = Lockstep(detectors, exchange, timing, link, seed * 100_003 + s)
        for frames in keyframes:
            for u, (f, rec) in enumerate(zip(frames, swarm.step(frames), strict=True)):
                key = (scene, f.camera.frame_index, u)
                origin = np.asarray(f.world_from_body, np.float64)[:2, 3].copy()
                records[key], origins[key] = rec, origin
                gts[key] = f.gt_boxes_world[in_bev_range(f.gt_boxes_world, origin)]
            bar.update(1)
        for u, c in enumerate(swarm.close()):
            if u >= len(counters):
                counters.append({})
            for name, v in c.items():
                counters[u][name] = counters[u].get(name, 0) + v
    bar.close()
    return SwarmRun(names, records, gts, origins, time.perf_counter() - t_start, counters)


def run_swarm(dataset: str | Path, split: str, specs: Sequence[str], model_dir: str | Path = DEFAULT_MODELS,
              exchange: ExchangeConfig | None = None, scenes: int | None = None, frames: int | None = None,
              threads: int = 2, progress: bool = True, link: LinkParams | None = None, seed: int = 0) -> SwarmRun:
    """Play ``scenes`` scenes (all by default) of a UAV3D-format split through one ONNX node per UAV."""
    ds = Uav3dDataset(dataset, split)
    scene_names = ds.scene_names[:scenes] if scenes else ds.scene_names
    n_uavs = len(ds[0].uavs)
    if len(specs) != n_uavs:
        raise ValueError(f"{len(specs)} detectors given for {n_uavs} UAVs ({', '.join(specs)})")
    cache: dict[str, Detector] = {}
    detectors = [cache.setdefault(s, make_detector(s, model_dir, threads)) for s in specs]

    def keyframes(scene: str) -> Iterator[list[SwarmFrame]]:
        first = ReplayCameraSource(dataset, split, scene, 0)
        cams = [first.with_uav(u) for u in range(n_uavs)]
        for k in cams[0].frame_indices[:frames] if frames else cams[0].frame_indices:
            fr = [c.frames_for_index(k) for c in cams]
            yield [SwarmFrame(f, f.gt_world_from_body, cams[u].sample(k).boxes_world) for u, f in enumerate(fr)]

    per_scene = len(ds) // max(1, len(ds.scene_names))
    total = len(scene_names) * (min(frames, per_scene) if frames else per_scene)
    run = run_lockstep(((s, keyframes(s)) for s in scene_names), lambda _: detectors, exchange, link=link,
                       seed=seed, progress=progress, total=total)
    run.specs = list(specs)
    return run


def protocol_views(run: SwarmRun, fused: bool = True) -> dict[EgoKey, tuple[np.ndarray, np.ndarray]]:
    """Every record's fused (or single-agent) boxes and scores as the protocol scores them (in the ego's range)."""
    return {k: protocol_view(r.fused_boxes_world if fused else r.single_boxes_world,
                             r.fused_scores if fused else r.single_scores, run.origins[k])
            for k, r in run.records.items()}


def score_run(run: SwarmRun) -> dict[str, Any]:
    """mAP/NDS of every UAV's single-agent and fused outputs, per UAV and over the swarm (every UAV as ego)."""
    n = len(run.specs)
    single, fused = protocol_views(run, fused=False), protocol_views(run)
    out: dict[str, Any] = {"uavs": [], "swarm": {}}
    for u, spec in enumerate(run.specs):
        keys = [k for k in run.records if k[2] == u]
        recs = [run.records[k] for k in keys]
        peer_bytes = [r.bytes_to_peers for r in recs]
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
