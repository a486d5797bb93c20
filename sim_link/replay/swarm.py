"""One replay vehicle per UAV of a scene, all served by one bounded loop.

UAV ``u`` is system id ``u + 1`` and, by PX4's port convention, sends to
``udp 127.0.0.1:14540 + u`` (where its companion computer, or MAVSDK, listens with
``udpin``); replies come back to the vehicle's own socket.
"""

from __future__ import annotations

import select
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from lifcore.background import BackgroundThread
from lifcore.clock import now_us
from lifcore.geodesy import DEFAULT_ORIGIN, GeoOrigin
from lifcore.mavlink.transport import UdpTransport
from lifcore.uav3d.layout import scene_aliases
from lifcore.uav3d.records import Sample
from sim_link.replay.trajectory import Trajectory
from sim_link.replay.vehicle import ReplayVehicle

PX4_ONBOARD_BASE_PORT = 14540
MAX_SLEEP_S = 0.005  # the loop wakes at least this often to keep 100 Hz streams on time


@dataclass(frozen=True)
class UavTrack:
    """The keyframes of one UAV through a scene."""

    uav_index: int
    trajectory: Trajectory
    frame_index: tuple[int, ...]


def scene_samples(samples: Iterable[Sample], scene: str) -> list[Sample]:
    """The samples of one scene in time order; ``scene`` is its name or number ("scene_0001", "0001", "1").

    Stops reading at the end of the scene when the samples come scene by scene (as the reader's do).
    """
    wanted = scene_aliases(scene)
    out: list[Sample] = []
    for s in samples:
        if s.scene_name in wanted:
            out.append(s)
        elif out:
            break
    return sorted(out, key=lambda s: s.timestamp_us)




def tracks_from_samples(samples: Sequence[Sample]) -> list[UavTrack]:
    """Per-UAV trajectories through the keyframes of one scene (samples in any order).

    Raises ValueError naming the problem for an empty list, mixed scenes, repeated
    timestamps or UAVs missing from some samples.
    """
    if not samples:
        raise ValueError("no samples to replay")
    scenes = {s.scene_name for s in samples}
    if len(scenes) > 1:
        raise ValueError(f"samples of several scenes given ({sorted(scenes)}); replay one scene at a time")
    ordered = sorted(samples, key=lambda s: s.timestamp_us)
    t = np.array([s.timestamp_us for s in ordered], dtype=np.int64)
    if np.any(np.diff(t) <= 0):
        raise ValueError(f"scene {ordered[0].scene_name}: samples share a timestamp; cannot build a trajectory")
    uav_ids = sorted({u.uav_index for u in ordered[0].uavs})
    tracks = []
    for u in uav_ids:
        poses = []
        for s in ordered:
            match = [v for v in s.uavs if v.uav_index == u]
            if not match:
                raise ValueError(f"scene {s.scene_name}: UAV {u} missing from sample {s.token}")
            poses.append(match[0].world_from_body)
        tracks.append(UavTrack(u, Trajectory(t, np.stack(poses)), tuple(s.frame_index for s in ordered)))
    return tracks


class ReplaySwarm(BackgroundThread):
    """Vehicles for the given tracks, sending to ``host:base_port + uav_index``."""

    def __init__(
        self,
        tracks: Sequence[UavTrack],
        host: str = "127.0.0.1",
        base_port: int = PX4_ONBOARD_BASE_PORT,
        speed: float = 1.0,
        loop: bool = False,
        origin: GeoOrigin = DEFAULT_ORIGIN,
    ) -> None:
        self._t0 = time.monotonic()
        boot_unix_us = now_us()
        self.vehicles: list[ReplayVehicle] = []
        for tr in tracks:
            local = "127.0.0.1" if host in ("127.0.0.1", "localhost") else "0.0.0.0"
            transport = UdpTransport((local, 0), (host, base_port + tr.uav_index))
            self.vehicles.append(
                ReplayVehicle(tr.uav_index + 1, tr.trajectory, transport, self.boot_us, speed=speed, loop=loop,
                              origin=origin, keyframe_index=tr.frame_index, boot_unix_us=boot_unix_us)
            )
        self.speed = speed
        self.loop = loop
        BackgroundThread.__init__(self)

    def boot_us(self) -> int:
        """Time since the swarm's (common) boot, µs."""
        return int((time.monotonic() - self._t0) * 1e6)

    @property
    def playback_s(self) -> float:
        """Seconds until every vehicle has reached its last keyframe."""
        return max((v.duration_us for v in self.vehicles), default=0) / 1e6

    def run(self, duration_s: float, progress: bool = False) -> None:
        """Serve all vehicles for ``duration_s`` seconds (or until :meth:`stop`)."""
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=round(duration_s, 1), unit="s", desc="replay",
                       bar_format="{l_bar}{bar}| {n:.1f}/{total} s")
        t_end = time.monotonic() + duration_s
        socks = {v.transport.sock: v for v in self.vehicles}
        last_bar = time.monotonic()
        try:
            while not self._stop.is_set():  # bounded by t_end
                now = time.monotonic()
                if now >= t_end:
                    break
                next_due_us = min((v.step() for v in self.vehicles), default=self.boot_us() + 10_000)
                wait_s = min(MAX_SLEEP_S, max(0.0, next_due_us / 1e6 - (time.monotonic() - self._t0)), t_end - now)
                ready, _, _ = select.select(list(socks), [], [], max(0.0, wait_s))
                for s in ready:
                    data = socks[s].transport.recv(0.0)
                    if data:
                        socks[s].handle_bytes(data)
                if bar is not None and now - last_bar >= 0.2:
                    bar.update(round(now - last_bar, 1))
                    last_bar = now
        finally:
            if bar is not None:
                bar.close()

    def start(self, duration_s: float) -> None:
        """Run in a background thread (tests, the demo)."""
        self._start_thread(self.run, "replay-swarm", duration_s)

    def close(self) -> None:
        self.stop()
        for v in self.vehicles:
            v.transport.close()
