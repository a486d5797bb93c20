"""The stage-1 cache as a swarm for the one engine (:func:`edge.swarm.run_lockstep`).

The encoder runs once per split (:func:`export.cache.build_cache`); every number that depends on
what peers exchange -- the methods table's rows that share results, the bandwidth and robustness
sweeps, the precision table -- then replays those recorded perceptions through the node's own steps:
a :class:`~edge.detector.RecordedDetector` per UAV, on signed MAVLink links over the in-memory bus
(with the radio emulator's link model when given), at the node's deadlines. Only the fusion runner
and the exchange settings differ between rows.

    run = replay(cache, meta, TorchRunner(fusion, FUSION_INPUTS), "offset", "LIF full")
    scores = score_replay(run)     # mAP/NDS/... of the fused and single outputs, bytes per agent-frame
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from edge.camera import CameraFrame
from edge.detector import Fused, Perception, RecordedDetector, Runner, late_fused
from edge.exchange import ExchangeConfig
from edge.inbox import PeerData
from edge.results import FrameResults
from edge.swarm import Scene, SwarmFrame, SwarmRun, protocol_views, run_lockstep
from export.cache import CacheEntry, perturb_pose
from export.config import FusionAugment
from lifcore.link_model import LinkParams
from lifcore.mavlink.sizes import paper_bytes
from lifcore.metrics.detection import score_by_ego

Key = tuple[str, int, int]
KEYFRAME_US = 500_000  # UAV3D keyframes are 0.5 s apart
T0_US = 1_000_000  # the first keyframe's capture time on the replay clock
# what a UAV shares instead of its own results (None: its results), per (key, entry): a benchmark's condition
SharedFn = Callable[[Key, CacheEntry], FrameResults | None]


def keyframes_of(cache: dict[Key, CacheEntry]) -> dict[str, list[int]]:
    """Scene -> its keyframes that every UAV of the cache has (in time order)."""
    n_uavs = 1 + max(k[2] for k in cache)
    by_scene: dict[str, list[int]] = {}
    for scene, frame in sorted({(k[0], k[1]) for k in cache}):
        if all((scene, frame, u) in cache for u in range(n_uavs)):
            by_scene.setdefault(scene, []).append(frame)
    return by_scene


def _pose(origin_xy_world_m: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:2, 3] = origin_xy_world_m[:2]
    return T


def cache_scenes(cache: dict[Key, CacheEntry]) -> list[Scene]:
    """The cache's scenes as the engine's input: per keyframe, every UAV's (empty) camera frame, pose and GT."""
    n_uavs = 1 + max(k[2] for k in cache)

    def frames(scene: str, frame: int) -> list[SwarmFrame]:
        out = []
        for u in range(n_uavs):
            e = cache[(scene, frame, u)]
            cam = CameraFrame(T0_US + frame * KEYFRAME_US, frame, (), np.zeros((0, 3, 3)), np.zeros((0, 4, 4)),
                              "stage-1 cache", _pose(e.origin_xy_world_m))
            out.append(SwarmFrame(cam, cam.gt_world_from_body, e.gt_boxes_world))
        return out

    return [(scene, [frames(scene, f) for f in fs]) for scene, fs in keyframes_of(cache).items()]


def recorded_perceptions(cache: dict[Key, CacheEntry], scene: str, uav: int, frames: list[int],
                         shared: SharedFn | None = None) -> Iterator[Perception]:
    """One UAV's recorded perceptions of a scene, made one at a time (each holds a float32 copy of F)."""
    for f in frames:
        e = cache[(scene, f, uav)]
        yield Perception(e.results, e.origin_xy_world_m, e.bev_feat[None].astype(np.float32), {},
                         shared((scene, f, uav), e) if shared is not None else None)


def replay(cache: dict[Key, CacheEntry], meta: dict[str, Any], fusion: Runner | None, bobev_layout: str,
           name: str, exchange: ExchangeConfig | None = None, link: LinkParams | None = None, seed: int = 0,
           shared: SharedFn | None = None, progress: bool = False) -> SwarmRun:
    """Every keyframe of the cache through a lockstep swarm of recorded detectors (``fusion`` None: late
    fusion) with ``meta`` the encoder's export metadata (grid, thresholds)."""
    n_uavs = 1 + max(k[2] for k in cache)
    frames = keyframes_of(cache)

    def detectors_for(scene: str) -> list[RecordedDetector]:
        return [RecordedDetector(meta, recorded_perceptions(cache, scene, u, frames[scene], shared), fusion, name,
                                 bobev_layout) for u in range(n_uavs)]

    return run_lockstep(cache_scenes(cache), detectors_for, exchange, link=link, seed=seed, progress=progress,
                        total=sum(len(f) for f in frames.values()), desc=name)


def score_replay(run: SwarmRun) -> dict[str, Any]:
    """Scores of a replay, every UAV as the ego: ``fused`` and ``single`` metrics (:func:`score_by_ego`),
    ``wire_bytes`` (signed MAVLink bytes a UAV sends its peers per frame, request + answer) and
    ``paper_bytes`` (the paper's formula for what it sent)."""
    n = 1 + max(k[2] for k in run.records)
    recs = list(run.records.values())
    return {"fused": score_by_ego(run.gts, protocol_views(run), n),
            "single": score_by_ego(run.gts, protocol_views(run, fused=False), n),
            "wire_bytes": float(np.mean([r.bytes_to_peers for r in recs])),
            "paper_bytes": float(np.mean([paper_bytes(r.sent_centres, r.sent_boxes) for r in recs]))}


class CapturingDetector(RecordedDetector):
    """A recorded detector that keeps what its node received for each frame (stage 2's inputs) and late-fuses."""

    def __init__(self, meta: dict[str, Any], perceptions: Iterable[Perception], frames: Sequence[int],
                 name: str) -> None:
        super().__init__(meta, perceptions, None, name)
        self._frames = iter(frames)
        self._frame = -1
        self.received: dict[int, PeerData] = {}

    def perceive(self, images_bgr: Sequence[Any], cameras: Sequence[Any], origin_xy_world_m: Any) -> Perception:
        self._frame = next(self._frames)
        return super().perceive(images_bgr, cameras, origin_xy_world_m)

    def fuse(self, perception: Perception, peers: PeerData) -> Fused:
        self.received[self._frame] = peers
        return late_fused(perception, peers, time.perf_counter())


def augmented_share(cache: dict[Key, CacheEntry], aug: FusionAugment, rng: np.random.Generator) -> SharedFn:
    """Stage 2's augmentation of what a UAV sends: with ``latency_prob`` its previous keyframe's view (it is
    that old), and its pose off by one rigid error (``pose_noise_m`` / ``_deg``) about its position."""
    def shared(key: Key, e: CacheEntry) -> FrameResults | None:
        r = e.results
        if aug.latency_prob > 0 and rng.random() < aug.latency_prob and (key[0], key[1] - 1, key[2]) in cache:
            r = cache[(key[0], key[1] - 1, key[2])].results
        if aug.pose_noise_m > 0 or aug.pose_noise_deg > 0:
            b, c = perturb_pose(r.boxes_world, r.centres_xy_world_m, e.origin_xy_world_m, rng, aug.pose_noise_m,
                                aug.pose_noise_deg)
            r = dataclasses.replace(r, boxes_world=b, centres_xy_world_m=c)
        return None if r is e.results else r

    return shared


def received_pass(cache: dict[Key, CacheEntry], meta: dict[str, Any], exchange: ExchangeConfig | None = None,
                  aug: FusionAugment | None = None, seed: int = 0, progress: bool = False) -> dict[Key, PeerData]:
    """What every UAV's node receives for every frame of the cache: one lockstep run of the node's steps
    (request, selection, codec, signed links, inbox). ``aug`` (stage 2's) drops each packet with
    ``peer_dropout`` on every link and changes what a UAV shares (:func:`augmented_share`)."""
    n_uavs = 1 + max(k[2] for k in cache)
    frames = keyframes_of(cache)
    rng = np.random.default_rng([seed, 7])
    shared = augmented_share(cache, aug, rng) if aug is not None else None
    link = LinkParams(loss=aug.peer_dropout) if aug is not None and aug.peer_dropout > 0 else None
    detectors: dict[str, list[CapturingDetector]] = {}

    def detectors_for(scene: str) -> list[CapturingDetector]:
        detectors[scene] = [CapturingDetector(meta, recorded_perceptions(cache, scene, u, frames[scene], shared),
                                              frames[scene], f"uav{u}") for u in range(n_uavs)]
        return detectors[scene]

    run_lockstep(cache_scenes(cache), detectors_for, exchange, link=link, seed=seed, progress=progress,
                 total=sum(len(f) for f in frames.values()), desc="exchange")
    return {(scene, f, u): p for scene, ds in detectors.items() for u, d in enumerate(ds)
            for f, p in d.received.items()}
