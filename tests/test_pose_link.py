"""Pose ingestion from autopilots that are not ours, and from links that lie (issue 14, items 2 and 3).

* the clock: never from a zero or repeated boot time; without TIMESYNC answers, from the telemetry's
  arrival times, said in the log and the status; a pose older than ``autopilot.max_pose_age_ms`` is
  refused and its frame dropped;
* the link: locked to the first autopilot source, motion gates, reboots only from the locked source,
  MAVLink 2 signing with ``autopilot.key_file``.

The live tests read back the pose a vehicle publishes over loopback UDP: our PX4-like replay
autopilot and a real MAVSDK ``TelemetryServer`` (MAVSDK-Python 4 runs its C++ core in-process, so
no ``mavsdk_server`` binary is needed; the test is skipped only where the ``mavsdk`` wheel is missing).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import pytest

from edge.pose.buffer import PoseUnavailableError
from edge.pose.clock import ClockSync
from edge.pose.source import MavlinkPoseSource
from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.transport import UdpTransport
from lifcore.rotations import rot_z, rotation_angle_between
from lifcore.transforms import make_transform
from tests.net_helpers import free_udp_port

T0_NS = 1_700_000_000 * 10**9  # a local Unix time for the in-memory tests


class _NullTransport:
    is_datagram = True

    def send(self, data: bytes) -> bool:
        return True

    def recv(self, timeout_s: float) -> bytes:
        return b""

    def close(self) -> None:
        pass


def _feed(src: MavlinkPoseSource, msgs: Iterable[tuple[int, Any]], sysid: int = 1) -> None:
    """Hand ``(t_rx_ns, build(mav))`` pairs to ``src.handle``, packed and parsed as system ``sysid`` sends them."""
    d = mavlink_module()
    mav = d.MAVLink(None, sysid, 1)
    parser = d.MAVLink(None, 0, 0)
    for t_rx, build in msgs:
        for parsed in parser.parse_buffer(build(mav).pack(mav)) or []:
            src.handle(parsed, t_rx)


def _local(boot_ms: int, north_m: float, east_m: float = 0.0, vn: float = 0.0) -> Callable[[Any], Any]:
    return lambda mav: mav.local_position_ned_encode(boot_ms, north_m, east_m, -65.0, vn, 0.0, 0.0)


def _level(boot_ms: int) -> Callable[[Any], Any]:
    return lambda mav: mav.attitude_quaternion_encode(boot_ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4)


# --- the clock -----------------------------------------------------------------------------


def test_clock_never_comes_from_a_zero_or_repeated_boot_time():
    sync = ClockSync()
    # MAVSDK's SYSTEM_TIME: a real Unix time and time_boot_ms = 0
    assert not sync.on_system_time(time_unix_us=1_797_489_414_660_566, time_boot_ms=0, t_rx_local_ns=T0_NS)
    assert not sync.on_telemetry(0, T0_NS)  # its first telemetry is stamped 0 too
    assert not sync.synced and sync.source == "none"
    rng = np.random.default_rng(1)
    true_offset = 5_000_000_000 - T0_NS  # boot 5 s at local T0
    for k in range(1, 200):
        boot_us = 5_000_000 + 20_000 * k
        latency_ns = int(200_000 + rng.exponential(3e6))  # 0.2 ms floor, queueing on top
        assert sync.on_telemetry(boot_us, boot_us * 1000 - true_offset + latency_ns)
        assert not sync.on_telemetry(boot_us, boot_us * 1000 - true_offset + latency_ns + 10**6)  # same stamp again
    assert sync.source == "arrival" and sync.synced and not sync.precise
    assert 0 <= true_offset - sync.offset_ns() < 300_000  # late by the least latency seen, not the mean (3 ms)
    assert sync.ignored_boot_times == 1 + 1 + 199


# --- the age limit -------------------------------------------------------------------------


def test_a_pose_older_than_max_pose_age_is_never_returned_as_current():
    from edge.pose.buffer import PoseTooOldError
    from edge.run import frame_pose

    src = MavlinkPoseSource(_NullTransport(), target_system=1, max_pose_age_ms=200)
    msgs = []
    for k in range(1, 501):  # 10 s flying north at 10 m/s, each sample arriving 1 ms after its stamp
        ms = 20 * k
        rx = T0_NS + ms * 10**6 + 10**6
        msgs += [(rx, _local(ms, 0.2 * k, vn=10.0)), (rx, _level(ms))]
    _feed(src, msgs)
    now_us = (T0_NS + 10_001 * 10**6) // 1000
    assert src.status()["clock_source"] == "arrival"
    assert src.pose_at(now_us - 100_000).xyz_world_m[1] == pytest.approx(99.0, abs=0.02)
    # a TIMESYNC answer on another clock (here 8 s behind the telemetry's) maps "now" onto old samples
    ts1 = T0_NS + 10_001 * 10**6
    src.clock.note_request(ts1)
    _feed(src, [(ts1 + 10**6, lambda mav: mav.timesync_encode(2_000 * 10**6, ts1))])
    assert src.status()["clock_source"] == "timesync"
    with pytest.raises(PoseTooOldError, match="max_pose_age_ms"):
        src.pose_at(now_us)  # without the limit: a pose 8 s old (80 m behind) returned as current
    assert src.counters["pose_too_old"] == 1
    assert frame_pose(src, now_us) == (None, "stale_pose")  # lif edge run drops the frame and counts it
    assert isinstance(PoseTooOldError("x"), PoseUnavailableError)


# --- the motion gates ----------------------------------------------------------------------


def _north_track(t0_ms: int, n: int, offset_m: float = 0.0) -> list[tuple[int, Any]]:
    """n positions 20 ms apart of a level vehicle flying north at 10 m/s from 0 m at 0 ms (plus ``offset_m``),
    and its attitude at the same stamps."""
    out = []
    for ms in range(t0_ms, t0_ms + 20 * n, 20):
        out += [(0, _local(ms, 0.01 * ms + offset_m, vn=10.0)), (0, _level(ms))]
    return out


def test_a_vehicle_that_stops_dead_is_not_rejected():
    """A replay (or a landing) stops at its last position: the reported velocity steps from 10 m/s to 0 while the
    positions stay where a real vehicle can be, so every sample is accepted (the demo's last keyframe needs them)."""
    src = MavlinkPoseSource(_NullTransport(), target_system=1)
    _feed(src, _north_track(1000, 50))  # 1.00 .. 1.98 s, at 19.8 m
    _feed(src, [m for ms in range(2000, 2400, 20) for m in ((0, _local(ms, 19.9)), (0, _level(ms)))])  # then holds
    assert src.counters["rejected_speed"] == 0 and src.counters["rejected_accel"] == 0
    assert src.buffer.span_us[1] == 2_380_000


def test_motion_gates_reject_jumps_no_multirotor_could_fly():
    src = MavlinkPoseSource(_NullTransport(), target_system=1)
    _feed(src, _north_track(1000, 50))  # 1.00 .. 1.98 s
    _feed(src, [(0, _local(2010, 19.9 + 700.0, vn=10.0))])  # 700 m in 30 ms
    _feed(src, [(0, _local(2020, 20.2, east_m=1.5, vn=10.0))])  # 1.5 m sideways in 40 ms: ~1,900 m/s²
    _feed(src, [(0, lambda mav: mav.local_position_ned_encode(2030, 20.3, 0, -65, 41.0, 0, 0))])  # 41 m/s
    _feed(src, _north_track(2040, 10))
    assert src.counters["rejected_speed"] == 2 and src.counters["rejected_accel"] == 1
    assert src.buffer.span_us == (1_000_000, 2_220_000)  # the genuine stream goes on
    assert src.buffer.at(2_010_000).xyz_world_m[1] == pytest.approx(20.1, abs=1e-3)  # no 700 m spike
    # a forged track interleaved with the genuine one, however consistent, never takes over
    forged = [(0, _local(ms + 10, 0.01 * ms + 700.0, vn=10.0)) for ms in range(2240, 4240, 20)]
    genuine = _north_track(2240, 100)
    _feed(src, [m for k, f in enumerate(forged) for m in (genuine[2 * k], genuine[2 * k + 1], f)])
    assert src.counters["rejected_speed"] == 2 + 100 and src.counters["position_reanchored"] == 0


def test_a_real_estimator_reset_is_followed_after_a_second():
    lines: list[str] = []
    src = MavlinkPoseSource(_NullTransport(), target_system=1, log=lines.append)
    _feed(src, _north_track(1000, 50))
    _feed(src, _north_track(2000, 100, offset_m=100.0))  # the estimate jumps 100 m (GPS regained) and stays
    assert src.counters["position_reanchored"] == 1
    assert 45 <= src.counters["rejected_speed"] <= 51  # one second of it
    assert src.buffer.at(3_980_000).xyz_world_m[1] == pytest.approx(0.01 * 3980 + 100.0, abs=1e-3)
    assert any("position_reanchored" in ln for ln in lines) and any("jumped" in ln for ln in lines)


def test_motion_limit_keys_have_multirotor_defaults_and_are_checked():
    from edge.config import ConfigError, load_config

    a = load_config(None).autopilot
    assert (a.max_pose_age_ms, a.max_speed_m_s, a.max_accel_m_s2, a.key_file) == (200, 40.0, 30.0, "")
    for key in ("autopilot.max_pose_age_ms", "autopilot.max_speed_m_s", "autopilot.max_accel_m_s2"):
        with pytest.raises(ConfigError, match=key):
            load_config(None, {key: "0"})


# --- the source lock ----------------------------------------------------------------------


def test_the_lock_moves_only_after_the_locked_source_fell_silent():
    lines: list[str] = []
    src = MavlinkPoseSource(_NullTransport(), log=lines.append)
    d = mavlink_module()
    mav, parser = d.MAVLink(None, 1, 1), d.MAVLink(None, 0, 0)

    def send(build: Callable[[Any], Any], t_rx: int, source: tuple[str, int]) -> None:
        for parsed in parser.parse_buffer(build(mav).pack(mav)) or []:
            src.handle(parsed, t_rx, source)

    def heartbeat(m: Any) -> Any:
        return m.heartbeat_encode(2, 12, 0, 0, 4)

    a, b = ("10.0.0.2", 14580), ("10.0.0.9", 14580)
    send(heartbeat, T0_NS, a)
    send(_local(1000, 1.0), T0_NS, a)
    send(_level(1000), T0_NS, a)
    send(heartbeat, T0_NS + 10**9, b)  # another address, while the autopilot talks: refused
    send(_local(1020, 500.0), T0_NS + 10**9, b)
    send(_level(1020), T0_NS + 10**9, b)
    assert src.status()["locked_source"] == "10.0.0.2:14580" and src.counters["foreign_source"] == 3
    assert src.buffer.span_us == (1_000_000, 1_000_000)
    send(heartbeat, T0_NS + 12 * 10**9, b)  # 12 s of silence from the locked one: an autopilot restarted elsewhere
    assert src.status()["locked_source"] == "10.0.0.9:14580" and src.counters["relocks"] == 1
    assert sum("claims system 1" in ln for ln in lines) == 1 and any("locked to it" in ln for ln in lines)


# --- live vehicles -------------------------------------------------------------------------

R_M, OMEGA = 20.0, 0.3  # the circle the vehicles fly: 6 m/s, 17 deg/s of yaw


def _circle(t_s: float) -> tuple[np.ndarray, float]:
    """ENU position and ENU yaw (heading along the tangent) of the circling vehicle at ``t_s``."""
    a = OMEGA * t_s
    return np.array([R_M * math.cos(a), R_M * math.sin(a), 65.0]), a + math.pi / 2


class _ReplayVehicle:
    """Our PX4-like replay autopilot flying the circle (answers TIMESYNC)."""

    clock_source = "timesync"

    def __init__(self, port: int) -> None:
        from sim_link.replay.swarm import ReplaySwarm, UavTrack
        from sim_link.replay.trajectory import Trajectory

        t_s = np.arange(0.0, 20.0, 0.25)
        poses = [make_transform(rot_z(_circle(t)[1]), _circle(t)[0]) for t in t_s]
        self.track = UavTrack(0, Trajectory((t_s * 1e6).astype(np.int64), np.stack(poses)), tuple(range(len(t_s))))
        self.swarm = ReplaySwarm([self.track], base_port=port)
        self.vehicle = self.swarm.vehicles[0]

    def start(self) -> None:
        self.swarm.start(15.0)

    def truth(self, t_local_us: int) -> tuple[np.ndarray, np.ndarray]:
        boot_us = self.swarm.boot_us() - (time.time_ns() // 1000 - t_local_us)
        s = self.track.trajectory.state(self.vehicle.trajectory_time_us(boot_us))
        return s.xyz_world_m, s.R_world_from_body

    def stop(self) -> None:
        self.swarm.close()


class _MavsdkVehicle:
    """A MAVSDK TelemetryServer as the autopilot, published at 50 Hz. What it sends (checked on the wire):
    HEARTBEAT as MAV_TYPE/MAV_AUTOPILOT_GENERIC, SYSTEM_TIME with time_boot_ms = 0, LOCAL_POSITION_NED and
    GLOBAL_POSITION_INT stamped with ms since it started (the first one 0), ATTITUDE stamped with the
    publisher's ``EulerAngle.timestamp_us`` / 1000 -- 0 when none is given; no TIMESYNC answers (it does
    honour SET_MESSAGE_INTERVAL). ``stamp_attitude``: give it µs since the publisher started."""

    clock_source = "arrival"

    def __init__(self, port: int, stamp_attitude: bool) -> None:
        self.stamp_attitude = stamp_attitude
        mavsdk = pytest.importorskip("mavsdk")
        from mavsdk.plugins import telemetry_server as ts

        self.ts = ts
        self.mavsdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.AUTOPILOT))
        self.port = port
        self.server: Any = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish, daemon=True)
        self.t0_s = 0.0
        self._destroyed = False

    def start(self) -> None:
        self.mavsdk.add_any_connection(f"udpout://127.0.0.1:{self.port}")
        self.server = self.ts.TelemetryServer(self.mavsdk.server_component())
        self.t0_s = time.time()
        self._thread.start()

    def _publish(self) -> None:
        ts = self.ts
        t_end = time.monotonic() + 15.0
        next_s = time.monotonic()
        while not self._stop.is_set() and time.monotonic() < t_end:  # bounded by t_end
            now = time.time()
            xyz, yaw_enu = _circle(now - self.t0_s)
            v = R_M * OMEGA * np.array([-math.sin(OMEGA * (now - self.t0_s)), math.cos(OMEGA * (now - self.t0_s))])
            yaw_ned_deg = math.degrees(math.pi / 2 - yaw_enu) % 360.0
            vel = ts.VelocityNed(float(v[1]), float(v[0]), 0.0)
            self.server.publish_position_velocity_ned(
                ts.PositionVelocityNed(ts.PositionNed(float(xyz[1]), float(xyz[0]), -65.0), vel))
            stamp_us = int((now - self.t0_s) * 1e6) if self.stamp_attitude else None
            self.server.publish_attitude(ts.EulerAngle(0.0, 0.0, yaw_ned_deg, stamp_us),
                                         ts.AngularVelocityBody(0.0, 0.0, -OMEGA))
            self.server.publish_position(ts.Position(47.0, 8.0, 465.0, 65.0), vel, ts.Heading(yaw_ned_deg))
            self.server.publish_unix_epoch_time(int(now * 1e6))
            next_s += 0.02
            time.sleep(max(0.0, next_s - time.monotonic()))

    def truth(self, t_local_us: int) -> tuple[np.ndarray, np.ndarray]:
        xyz, yaw = _circle(t_local_us / 1e6 - self.t0_s)
        return xyz, rot_z(yaw)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if not self._destroyed:
            self._destroyed = True
            self.mavsdk.destroy()


@pytest.mark.parametrize("kind", ["px4_replay", "mavsdk_unstamped_attitude", "mavsdk_stamped_attitude"])
def test_the_pose_a_vehicle_publishes_is_read_back_and_never_served_stale(kind):
    port = free_udp_port()
    lines: list[str] = []
    vehicle = _ReplayVehicle(port) if kind == "px4_replay" else _MavsdkVehicle(port, kind.endswith("_stamped_attitude"))
    src = MavlinkPoseSource.open(f"udpin:127.0.0.1:{port}", log=lines.append)
    src.start()
    vehicle.start()
    try:
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and not (src.clock.source == vehicle.clock_source and src.buffer.span_us):
            time.sleep(0.05)
        time.sleep(1.5)
        checks = []
        for lag_ms in (100, 200, 300, 400):
            t = time.time_ns() // 1000 - lag_ms * 1000
            # before the fix, MAVSDK's: "older than the buffer" for as long as it streamed (stamped attitude), or
            # "no position telemetry" (each unstamped ATTITUDE, at 0 ms, was taken for a reboot)
            pose = src.pose_at(t)
            xyz, R = vehicle.truth(t)
            checks.append((lag_ms, float(np.linalg.norm(pose.xyz_world_m - xyz)),
                           math.degrees(rotation_angle_between(pose.world_from_body[:3, :3], R))))
        t_streaming = time.time_ns() // 1000 - 100_000
        status = src.status()
        vehicle.stop()
        time.sleep(0.6)  # longer than max_pose_age_ms
        t_now = time.time_ns() // 1000
        for lag_ms in (0, 100, 300):
            with pytest.raises(PoseUnavailableError):
                src.pose_at(t_now - lag_ms * 1000)  # before the fix, MAVSDK's stopped vehicle: old poses as current
        late = src.pose_at(t_streaming)  # a frame captured while it streamed may still be processed late
        assert np.linalg.norm(late.xyz_world_m - vehicle.truth(t_streaming)[0]) < 0.3
    finally:
        vehicle.stop()
        src.close()
    for lag_ms, pos_err_m, att_err_deg in checks:
        assert pos_err_m < 0.3 and att_err_deg < 1.0, (kind, lag_ms, pos_err_m, att_err_deg)
    assert status["clock_synced"] and status["clock_source"] == vehicle.clock_source
    assert any(ln.startswith("autopilot clock:") for ln in lines)
    if kind.startswith("mavsdk"):
        assert not status["clock_precise"] and status["system_time_ignored"] > 0  # time_boot_ms = 0
        assert (status.get("stamped_at_arrival", 0) > 0) == (kind == "mavsdk_unstamped_attitude")
        assert any("telemetry arrival times" in ln and "not answered TIMESYNC" in ln for ln in lines)


def _replay_on(port: int) -> tuple[Any, Any, Any]:
    from sim_link.replay.swarm import ReplaySwarm, UavTrack
    from sim_link.replay.trajectory import Trajectory

    poses = [make_transform(rot_z(0.1 * k), [2.0 * k, 1.0 * k, 65.0]) for k in range(40)]
    track = UavTrack(0, Trajectory(np.arange(40) * 500_000, np.stack(poses)), tuple(range(40)))
    swarm = ReplaySwarm([track], base_port=port)
    return swarm, swarm.vehicles[0], track


def _truth_xyz(swarm: Any, vehicle: Any, track: Any, t_local_us: int) -> np.ndarray:
    boot_us = swarm.boot_us() - (time.time_ns() // 1000 - t_local_us)
    return track.trajectory.state(vehicle.trajectory_time_us(boot_us)).xyz_world_m


def _pose_errors_m(src: MavlinkPoseSource, swarm: Any, vehicle: Any, track: Any) -> list[float]:
    out = []
    for lag_ms in (40, 80, 150, 300):
        t = time.time_ns() // 1000 - lag_ms * 1000
        out.append(float(np.linalg.norm(src.pose_at(t).xyz_world_m - _truth_xyz(swarm, vehicle, track, t))))
    return out


def _spoofs(mav: Any, boot_ms: int, xyz_enu: np.ndarray) -> list[bytes]:
    """A 700 m jump 30 ms ahead, a future-dated sample (an hour ahead) and a heartbeat, all as system 1."""
    x, y, z = xyz_enu
    return [mav.local_position_ned_encode(boot_ms + 30, y + 700.0, x, -z, 0, 0, 0).pack(mav),
            mav.local_position_ned_encode(boot_ms + 3_600_000, y, x, -z, 0, 0, 0).pack(mav),
            mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)]


def test_spoofed_telemetry_from_another_port_is_locked_out():
    port = free_udp_port()
    lines: list[str] = []
    src = MavlinkPoseSource.open(f"udpin:127.0.0.1:{port}", log=lines.append)
    swarm, vehicle, track = _replay_on(port)
    spoofer = UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port))
    spoof_port, vehicle_addr = spoofer.local_address[1], vehicle.transport.local_address
    mav = mavlink_module().MAVLink(None, 1, 1)  # the vehicle's system and component id, unsigned
    src.start()
    swarm.start(10.0)
    try:
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and not (src.clock.precise and src.buffer.span_us):
            time.sleep(0.05)
        time.sleep(0.3)
        for _ in range(10):
            t = time.time_ns() // 1000
            for frame in _spoofs(mav, swarm.boot_us() // 1000, _truth_xyz(swarm, vehicle, track, t)):
                spoofer.send(frame)
            time.sleep(0.05)
        time.sleep(0.4)
        errors = _pose_errors_m(src, swarm, vehicle, track)
        status = src.status()
        peer = src.transport.peer
    finally:
        swarm.close()
        src.close()
        spoofer.close()
    assert status.get("autopilot_reboots", 0) == 0  # before: each future-dated spoof cleared the buffer as a "reboot"
    assert max(errors) < 0.05, errors  # before: a 700 m jump entered the buffer
    assert status["foreign_source"] == 30 and status["locked_source"] == f"127.0.0.1:{vehicle_addr[1]}"
    assert peer == vehicle_addr and status["clock_precise"]  # our requests still go to the autopilot
    named = [ln for ln in lines if f"127.0.0.1:{spoof_port} claims system 1" in ln]
    assert len(named) == 1, lines  # said once, counted every time


def test_signed_autopilot_link_drops_unsigned_and_forged_frames_even_from_its_port(tmp_path):
    from edge.config import load_config
    from edge.run import open_pose_source
    from lifcore.mavlink.secure_link import generate_key_file, signing_timestamp_from_unix

    key_file = tmp_path / "autopilot.key"
    key = generate_key_file(key_file)
    port = free_udp_port()
    swarm, vehicle, track = _replay_on(port)
    signing = vehicle.mav.signing  # the autopilot signs its link (PX4 MAV_SIGN_CFG, ArduPilot signing)
    signing.secret_key, signing.link_id, signing.sign_outgoing = key, 1, True
    signing.timestamp = signing_timestamp_from_unix(time.time())
    cfg = load_config(None, {"autopilot.url": f"udpin:127.0.0.1:{port}", "autopilot.key_file": str(key_file)})
    src = open_pose_source(cfg)
    d = mavlink_module()
    unsigned = d.MAVLink(None, 1, 1)
    forged = d.MAVLink(None, 1, 1)
    forged.signing.secret_key, forged.signing.sign_outgoing = os.urandom(32), True
    forged.signing.timestamp = signing_timestamp_from_unix(time.time()) + 100_000
    src.start()
    swarm.start(10.0)
    try:
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and not (src.clock.precise and src.buffer.span_us):
            time.sleep(0.05)
        time.sleep(0.3)
        for _ in range(10):  # from the autopilot's own socket: the source lock cannot tell them apart
            t = time.time_ns() // 1000
            boot_ms, xyz = swarm.boot_us() // 1000, _truth_xyz(swarm, vehicle, track, t)
            for frame in _spoofs(unsigned, boot_ms, xyz)[:2] + _spoofs(forged, boot_ms, xyz)[:2]:
                vehicle.transport.send(frame)
            time.sleep(0.05)
        time.sleep(0.4)
        errors = _pose_errors_m(src, swarm, vehicle, track)
        status = src.status()
    finally:
        swarm.close()
        src.close()
    assert max(errors) < 0.05, errors
    assert status["signing"]["unsigned"] == 20 and status["signing"]["bad_signature"] == 20
    assert status["signing"]["accepted"] > 100 and status.get("autopilot_reboots", 0) == 0
    # our TIMESYNC requests are signed: the autopilot (pymavlink, checking signatures) answered them
    assert status["clock_precise"] and vehicle.received["TIMESYNC"] > 0
