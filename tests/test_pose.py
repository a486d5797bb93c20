"""Pose ingestion: conversions, plausibility checks, the pose buffer, TIMESYNC, and the source over UDP."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.pose import convert
from edge.pose.buffer import PoseBuffer, PoseUnavailableError
from edge.pose.clock import ClockSync
from edge.pose.source import MavlinkPoseSource
from lif.pose_accuracy import measure_pose_interpolation
from lifcore.geodesy import GeoOrigin, enu_from_geodetic, geodetic_from_enu
from lifcore.mavlink.bindings import mavlink_module
from lifcore.rotations import (
    euler_zyx_to_matrix,
    matrix_to_quat,
    quat_to_matrix,
    rot_z,
    rotation_angle_between,
)
from lifcore.transforms import make_transform
from tests.net_helpers import feed as _feed
from tests.net_helpers import free_udp_port as _free_udp_port

angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)
pitches = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)


# --- geodesy -------------------------------------------------------------------------


def test_geodesy_matches_known_degree_lengths():
    o = GeoOrigin(45.0, 10.0, 100.0)
    # one degree of latitude at 45 deg is 111,132 m; of longitude 78,847 m (WGS-84)
    lat, lon, alt = geodetic_from_enu([78_847.0, 111_132.0, 5.0], o)
    assert lat == pytest.approx(46.0, abs=5e-3) and lon == pytest.approx(11.0, abs=1e-3) and alt == 105.0
    # the resolution of GLOBAL_POSITION_INT: 1e-7 deg of latitude is about 1.1 cm
    assert enu_from_geodetic([45.0 + 1e-7, 10.0, 100.0], o)[1] == pytest.approx(0.0111, abs=2e-4)


@settings(max_examples=50, deadline=None)
@given(st.floats(-80, 80), st.floats(-179, 179), st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-50, 200))
def test_geodesy_round_trip(lat0, lon0, x, y, z):
    o = GeoOrigin(lat0, lon0, 400.0)
    back = enu_from_geodetic(geodetic_from_enu([x, y, z], o), o)
    np.testing.assert_allclose(back, [x, y, z], atol=1e-6)


def test_geo_origin_rejects_bad_values():
    with pytest.raises(ValueError, match="latitude"):
        GeoOrigin(95.0, 0.0)
    with pytest.raises(ValueError, match="longitude"):
        GeoOrigin(0.0, float("nan"))


# --- conversions ---------------------------------------------------------------------


def test_level_vehicle_heading_north_points_body_x_to_world_y():
    q_wb = convert.quat_world_from_body_from_euler(0.0, 0.0, 0.0)  # NED yaw 0 = north
    np.testing.assert_allclose(quat_to_matrix(q_wb) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    T = convert.world_from_body([10.0, 20.0, -65.0], quat_to_matrix(q_wb))  # NED: 10 north, 20 east, 65 up
    np.testing.assert_allclose(T[:3, 3], [20.0, 10.0, 65.0])


@settings(max_examples=60, deadline=None)
@given(angles, pitches, angles)
def test_quaternion_and_euler_telemetry_agree(roll, pitch, yaw):
    q_ned = matrix_to_quat(euler_zyx_to_matrix(roll, pitch, yaw))  # what ATTITUDE_QUATERNION carries
    R_q = quat_to_matrix(convert.quat_world_from_body_from_ned_quat(q_ned))
    R_e = quat_to_matrix(convert.quat_world_from_body_from_euler(roll, pitch, yaw))
    np.testing.assert_allclose(R_q, R_e, atol=1e-12)
    q_back = convert.ned_quat_from_world_from_body(R_q)
    np.testing.assert_allclose(quat_to_matrix(q_back), quat_to_matrix(q_ned), atol=1e-12)


def _level_gimbal_q(yaw_ned_rad: float) -> np.ndarray:
    return matrix_to_quat(rot_z(yaw_ned_rad))


@pytest.mark.parametrize(
    ("flags", "expected_forward_enu"),
    [
        (convert.GIMBAL_FLAG_YAW_IN_EARTH_FRAME, [0.0, 1.0, 0.0]),  # yaw 0 in earth frame: north
        (convert.GIMBAL_FLAG_YAW_IN_VEHICLE_FRAME, [1.0, 0.0, 0.0]),  # yaw 0 relative to an east-facing vehicle
        (convert.GIMBAL_FLAG_YAW_LOCK, [0.0, 1.0, 0.0]),  # legacy lock: earth frame
        (0, [1.0, 0.0, 0.0]),  # legacy, no lock: vehicle frame
        (convert.GIMBAL_FLAG_YAW_IN_VEHICLE_FRAME | convert.GIMBAL_FLAG_YAW_LOCK, [1.0, 0.0, 0.0]),  # new flag wins
    ],
)
def test_gimbal_yaw_frame_flags(flags, expected_forward_enu):
    world_from_body = make_transform(rot_z(0.0), [5.0, 6.0, 65.0])  # body x along ENU x: heading east
    T = convert.world_from_gimbal_camera(world_from_body, _level_gimbal_q(0.0), flags, mount_xyz_body_m=[0.1, 0, 0])
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], expected_forward_enu, atol=1e-12)  # optical z = forward
    np.testing.assert_allclose(T[:3, :3] @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # image down = world down
    np.testing.assert_allclose(T[:3, 3], [5.1, 6.0, 65.0], atol=1e-12)


def test_gimbal_pointing_down_looks_at_the_ground():
    q_down = matrix_to_quat(euler_zyx_to_matrix(0.0, -math.pi / 2, 0.0))
    T = convert.world_from_gimbal_camera(np.eye(4), q_down, convert.GIMBAL_FLAG_YAW_IN_VEHICLE_FRAME)
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize(
    ("check", "reason"),
    [
        (lambda: convert.check_position_ned([float("nan"), 0, 0]), "not_finite"),
        (lambda: convert.check_position_ned([0, float("inf"), 0]), "not_finite"),
        (lambda: convert.check_position_ned([2e5, 0, 0]), "absurd"),
        (lambda: convert.check_quaternion([0.5, 0, 0, 0]), "absurd"),
        (lambda: convert.check_euler(0.0, 2.0, 0.0), "absurd"),
        (lambda: convert.check_velocity([300.0, 0, 0], "LOCAL_POSITION_NED"), "absurd"),
        (lambda: convert.check_global_position(95 * 10**7, 0, 0), "absurd"),
        (lambda: convert.check_global_position(0, 0, 100_000), "no_fix"),
        (lambda: convert.check_global_position(47 * 10**7, 8 * 10**7, 10**9), "absurd"),
    ],
)
def test_implausible_telemetry_is_rejected(check, reason):
    with pytest.raises(convert.TelemetryRejectedError) as exc:
        check()
    assert exc.value.reason == reason


def test_source_counts_and_drops_bad_telemetry():
    d = mavlink_module()
    src = MavlinkPoseSource(_NullTransport(), target_system=1)
    mav = d.MAVLink(None, 1, 1)
    good_q = [1.0, 0.0, 0.0, 0.0]
    msgs = [
        mav.attitude_quaternion_encode(100, *good_q, 0, 0, 0, [0.0] * 4),
        mav.attitude_quaternion_encode(120, float("nan"), 0, 0, 0, 0, 0, 0, [0.0] * 4),
        mav.attitude_quaternion_encode(140, 3.0, 0, 0, 0, 0, 0, 0, [0.0] * 4),
        mav.local_position_ned_encode(100, 1.0, 2.0, -3.0, 0, 0, 0),
        mav.local_position_ned_encode(120, float("inf"), 2.0, -3.0, 0, 0, 0),
        mav.local_position_ned_encode(140, 1.0, 2.0, -3.0, 1e4, 0, 0),
    ]
    for m in msgs:
        frame = m.pack(mav)
        for parsed in d.MAVLink(None, 0, 0).parse_buffer(frame):
            src.handle(parsed, 0)
    assert src.counters["rejected_not_finite"] == 2 and src.counters["rejected_absurd"] == 2
    with pytest.raises(PoseUnavailableError, match="newer than the latest"):
        src.buffer.at(130_000)  # nothing after t = 100 ms was stored
    np.testing.assert_allclose(src.buffer.at(100_000).xyz_world_m, [2.0, 1.0, 3.0])


# --- the pose buffer -----------------------------------------------------------------


def _buffer_with_turn() -> PoseBuffer:
    buf = PoseBuffer(capacity=16, max_gap_us=150_000)
    for k in range(5):
        t = k * 100_000
        buf.add_position(t, [k * 1.0, 0.0, 65.0])
        buf.add_attitude(t, matrix_to_quat(rot_z(k * math.pi / 8)))
    return buf


def test_buffer_interpolates_position_linearly_and_attitude_by_slerp():
    buf = _buffer_with_turn()
    pose = buf.at(150_000)
    np.testing.assert_allclose(pose.xyz_world_m, [1.5, 0.0, 65.0])
    np.testing.assert_allclose(pose.world_from_body[:3, :3], rot_z(1.5 * math.pi / 8), atol=1e-12)
    assert buf.at(200_000).xyz_world_m[0] == 2.0  # exactly at a sample


def test_buffer_errors_say_what_is_wrong():
    buf = _buffer_with_turn()
    with pytest.raises(PoseUnavailableError, match="older than the buffer"):
        buf.at(-1)
    with pytest.raises(PoseUnavailableError, match="stale"):
        buf.at(450_000)
    buf.add_position(700_000, [7.0, 0, 65.0])  # 300 ms without position: a gap
    buf.add_attitude(700_000, [1.0, 0, 0, 0])
    with pytest.raises(PoseUnavailableError, match="gap"):
        buf.at(600_000)
    with pytest.raises(PoseUnavailableError, match="no position"):
        PoseBuffer().at(0)


def test_buffer_is_bounded_and_ignores_out_of_order_samples():
    buf = PoseBuffer(capacity=4)
    for k in range(10):
        buf.add_position(k, [k, 0, 0])
        buf.add_attitude(k, [1, 0, 0, 0])
    buf.add_position(5, [0, 0, 0])
    assert buf.span_us == (6, 9) and buf.out_of_order == 1


# --- clock ---------------------------------------------------------------------------


def test_clock_sync_keeps_the_low_rtt_replies():
    rng = np.random.default_rng(0)
    true_offset = 123_456_789_000  # autopilot minus local, ns
    sync = ClockSync(window=32)
    local = 1_000_000_000
    for _ in range(40):
        up, down = 50_000 + rng.exponential(2e6), 50_000 + rng.exponential(2e6)  # queueing: asymmetric
        sync.note_request(local)
        tc1 = local + int(up) + true_offset
        sync.on_reply(tc1, local, local + int(up + down))
        local += 100_000_000
    assert abs(sync.offset_ns() - true_offset) < 300_000  # 0.3 ms, though the mean RTT is 4 ms
    assert not sync.on_reply(5, 42, 50)  # a reply to no request of ours
    with pytest.raises(LookupError, match="no TIMESYNC"):
        ClockSync().offset_ns()


def test_clock_falls_back_to_system_time():
    sync = ClockSync()
    sync.on_system_time(time_unix_us=1_700_000_000_000_000, time_boot_ms=5000, t_rx_local_ns=0)
    assert sync.synced and not sync.precise
    assert sync.offset_ns() == 5000 * 10**6 - 1_700_000_000_000_000_000


# --- interpolation accuracy (the stated figure) --------------------------------------


def test_pose_interpolation_error_on_a_turn_at_50hz_is_within_1cm_and_0_05deg():
    r = measure_pose_interpolation(rate_hz=50.0, duration_s=8.0, n_queries=500)
    assert r["pos_err_max_m"] <= 0.01 and r["att_err_max_deg"] <= 0.05
    # the check can fail: at 2 Hz the same turn is far outside the bound
    coarse = measure_pose_interpolation(rate_hz=2.0, duration_s=8.0, n_queries=200)
    assert coarse["pos_err_max_m"] > 0.01


# --- the source against a replay vehicle over UDP ------------------------------------


class _NullTransport:
    is_datagram = True

    def send(self, data: bytes) -> bool:
        return True

    def recv(self, timeout_s: float) -> bytes:
        return b""

    def close(self) -> None:
        pass


def test_source_over_udp_syncs_clock_requests_rates_and_gives_the_pose():
    from sim_link.replay.swarm import ReplaySwarm, UavTrack
    from sim_link.replay.trajectory import Trajectory

    poses = [make_transform(rot_z(0.4 * k), [3.0 * k, 1.0 * k, 65.0]) for k in range(9)]
    track = UavTrack(0, Trajectory(np.arange(9) * 500_000, np.stack(poses)), tuple(range(9)))
    port = _free_udp_port()
    src = MavlinkPoseSource.open(f"udpin:127.0.0.1:{port}")
    swarm = ReplaySwarm([track], base_port=port)
    vehicle = swarm.vehicles[0]
    swarm.start(6.0)
    src.start()
    try:
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and not (src.clock.precise and vehicle.rates_hz["LOCAL_POSITION_NED"] == 50):
            time.sleep(0.05)
        time.sleep(0.5)
        t_local_us, boot_us = time.time_ns() // 1000, swarm.boot_us()
        pose = src.pose_at(t_local_us - 200_000)
        truth = track.trajectory.state(vehicle.trajectory_time_us(boot_us - 200_000))
    finally:
        src.close()
        swarm.close()
    assert src.target_system == 1 and src.autopilot == 12  # locked onto the PX4-like vehicle
    assert vehicle.rates_hz["LOCAL_POSITION_NED"] == 50.0  # SET_MESSAGE_INTERVAL took effect
    assert vehicle.received["TIMESYNC"] > 0  # the source answered the vehicle's TIMESYNC requests
    assert np.linalg.norm(pose.xyz_world_m - truth.xyz_world_m) < 0.02
    assert math.degrees(rotation_angle_between(pose.world_from_body[:3, :3], truth.R_world_from_body)) < 0.1


def test_source_locks_onto_the_autopilot_and_ignores_a_gcs():
    src = MavlinkPoseSource(_NullTransport())
    _feed(src, lambda mav: [mav.heartbeat_encode(6, 8, 0, 0, 4)], sysid=255)  # a GCS heartbeat
    assert src.target_system is None
    _feed(src, lambda mav: [mav.heartbeat_encode(2, 12, 0, 0, 4)], sysid=3)
    assert (src.target_system, src.autopilot) == (3, 12)
    _feed(src, lambda mav: [mav.local_position_ned_encode(10, 1, 2, 3, 0, 0, 0)], sysid=4)  # another vehicle
    assert src.buffer.span_us is None


def test_source_falls_back_to_attitude_and_global_position():
    origin = GeoOrigin(47.0, 8.0, 400.0)
    src = MavlinkPoseSource(_NullTransport(), target_system=1, origin=origin)
    lat, lon, alt = geodetic_from_enu([30.0, -40.0, 65.0], origin)

    def msgs(mav):
        out = []
        for ms in (100, 200):
            out.append(mav.attitude_encode(ms, 0.0, 0.0, math.pi / 2, 0, 0, 0))  # facing east
            out.append(mav.global_position_int_encode(ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                                      65_000, 0, 0, 0, 9000))
        return out

    _feed(src, msgs)
    pose = src.buffer.at(150_000)
    np.testing.assert_allclose(pose.xyz_world_m, [30.0, -40.0, 65.0], atol=0.02)
    np.testing.assert_allclose(pose.world_from_body[:3, :3] @ [1, 0, 0], [1, 0, 0], atol=1e-6)  # float32


def test_source_clears_the_buffer_when_the_autopilot_reboots():
    src = MavlinkPoseSource(_NullTransport(), target_system=1)
    _feed(src, lambda mav: [mav.local_position_ned_encode(ms, 0, 0, 0, 0, 0, 0) for ms in (50_000, 50_100)])
    _feed(src, lambda mav: [mav.local_position_ned_encode(300, 0, 0, 0, 0, 0, 0)])
    assert src.counters["autopilot_reboots"] == 1
    with pytest.raises(PoseUnavailableError, match="newer than the latest telemetry \\(300000 us"):
        src.buffer.at(50_000_000)  # the samples of before the reboot are gone


class _JunkTransport(_NullTransport):
    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = list(chunks)

    def recv(self, timeout_s: float) -> bytes:
        return self.chunks.pop(0) if self.chunks else b""


def test_pose_at_needs_a_synced_clock_and_junk_never_raises():
    src = MavlinkPoseSource(_NullTransport(), target_system=1)
    with pytest.raises(PoseUnavailableError, match="clock offset unknown"):
        src.pose_at(1_700_000_000_000_000)
    d = mavlink_module()
    mav = d.MAVLink(None, 1, 1)
    good = mav.local_position_ned_encode(100, 1, 2, 3, 0, 0, 0).pack(mav)
    att = mav.attitude_quaternion_encode(100, 1, 0, 0, 0, 0, 0, 0, [0.0] * 4).pack(mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    junk = _JunkTransport([b"\xfd\xff\x00" + bytes(20), bytes(bad_crc), b"\xfe\x01garbage", good + att])
    src = MavlinkPoseSource(junk, target_system=1)
    src.poll(0.1)
    assert src.counters["rx_LOCAL_POSITION_NED"] == 1 and src.buffer.at(100_000).xyz_world_m[0] == 2.0
    assert src.counters["parse_errors"] == 2 and src.status()["malformed_chunks"] == 1  # 2 bad CRCs, 1 truncated


# --- links -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:0.0.0.0:14540", ("udpin", "0.0.0.0", 14540)),
        ("udpin://0.0.0.0:14540", ("udpin", "0.0.0.0", 14540)),
        ("udp:127.0.0.1:14550", ("udpin", "127.0.0.1", 14550)),
        ("udpout:127.0.0.1:14541", ("udpout", "127.0.0.1", 14541)),
        ("tcp:127.0.0.1:5760", ("tcp", "127.0.0.1", 5760)),
        ("tcpout://127.0.0.1:5770", ("tcp", "127.0.0.1", 5770)),
        ("tcpin:0.0.0.0:5760", ("tcpin", "0.0.0.0", 5760)),
        ("/dev/ttyACM0:921600", ("serial", "/dev/ttyACM0", 921600)),
        ("serial:/dev/ttyUSB0", ("serial", "/dev/ttyUSB0", 57600)),
    ],
)
def test_link_urls(url, expected):
    from lifcore.mavlink.transport import parse_link_url

    u = parse_link_url(url)
    assert (u.kind, u.host, u.port) == expected


@pytest.mark.parametrize(
    "url", ["http://x:1", "udpin:0.0.0.0", "udpin:0.0.0.0:99999", "tcp::5760", "serial:/dev/x:fast"]
)
def test_bad_link_urls_are_named(url):
    from lifcore.mavlink.transport import parse_link_url

    with pytest.raises(ValueError, match="link URL"):
        parse_link_url(url)


class _CaptureTransport(_NullTransport):
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> bool:
        self.sent.append(bytes(data))
        return True


def test_rate_requests_px4_and_ardupilot():
    d = mavlink_module()
    for autopilot, expect_streams in ((12, False), (3, True)):
        link = _CaptureTransport()
        src = MavlinkPoseSource(link)
        _feed(src, lambda mav, ap=autopilot: [mav.heartbeat_encode(2, ap, 0, 0, 4)], sysid=7)
        src.request_rates()
        msgs = [m for f in link.sent for m in d.MAVLink(None, 0, 0).parse_buffer(f) or []]
        intervals = {int(m.param1): m.param2 for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 511}
        assert intervals[d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == 20_000 and all(m.target_system == 7 for m in msgs)
        streams = [m for m in msgs if m.get_type() == "REQUEST_DATA_STREAM"]
        assert bool(streams) == expect_streams


def test_source_over_tcp_like_ardupilot_sitl():
    import socket
    import threading

    from lifcore.mavlink.transport import TcpTransport
    from sim_link.replay.trajectory import Trajectory
    from sim_link.replay.vehicle import ReplayVehicle

    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    server = TcpTransport("127.0.0.1", port, listen=True)
    t0 = time.monotonic()
    traj = Trajectory([0, 1_000_000], np.stack([make_transform(np.eye(3), [1, 2, 3])] * 2))
    vehicle = ReplayVehicle(1, traj, server, lambda: int((time.monotonic() - t0) * 1e6))
    stop = threading.Event()

    def serve() -> None:
        t_end = time.monotonic() + 5.0
        while not stop.is_set() and time.monotonic() < t_end:
            vehicle.step()
            data = server.recv(0.002)
            if data:
                vehicle.handle_bytes(data)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    src = MavlinkPoseSource.open(f"tcp:127.0.0.1:{port}")
    try:
        t_end = time.monotonic() + 3.0
        # until poses arrived and the vehicle's thread has handled the rate requests (poses can come first)
        while time.monotonic() < t_end and (src.buffer.span_us is None or not vehicle.received["COMMAND_LONG"]):
            src.poll(0.05)
    finally:
        stop.set()
        th.join(2.0)
        src.close()
        server.close()
    assert src.target_system == 1 and src.buffer.span_us is not None
    assert vehicle.received["COMMAND_LONG"] > 0  # the rate requests went up the stream
