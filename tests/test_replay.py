"""Replay autopilots: the trajectory, the messages and rates, commands, and real clients (MAVSDK)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lifcore.geodesy import DEFAULT_ORIGIN, enu_from_geodetic
from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.transport import CaptureTransport
from lifcore.rotations import frd_attitude_from_enu, quat_to_matrix, rot_x, rot_y, rot_z, rotation_angle_between
from lifcore.transforms import make_transform
from lifcore.uav3d.records import Sample, UavView
from sim_link.replay.swarm import ReplaySwarm, scene_samples, tracks_from_samples
from sim_link.replay.trajectory import Trajectory
from sim_link.replay.vehicle import PX4_ONBOARD_RATES_HZ, ReplayVehicle
from tests.net_helpers import free_base_port as _free_base_port


def _pose(k: int, u: int) -> np.ndarray:
    R = rot_z(0.3 * u + 0.25 * k) @ rot_y(0.04 * math.sin(k)) @ rot_x(-0.03 * u)
    return make_transform(R, [25.0 * u + 3.0 * k + 0.1234, -15.0 * u + 2.0 * k * k / 5 + 0.5678, 65.0 + 0.3 * u])


def _sample(k: int, scene: str = "scene_0001", n_uavs: int = 5) -> Sample:
    uavs = tuple(UavView(u, _pose(k, u), ()) for u in range(n_uavs))
    return Sample(f"{scene}-{k}", scene, k, 1_700_000_000_000_000 + k * 500_000, np.zeros((0, 7)), (), (), uavs)


def _vehicle(n_keyframes: int = 5, speed: float = 1.0):
    tracks = tracks_from_samples([_sample(k) for k in range(n_keyframes)])
    clock = {"us": 0}
    link = CaptureTransport()
    v = ReplayVehicle(1, tracks[0].trajectory, link, lambda: clock["us"], speed=speed,
                      keyframe_index=tracks[0].frame_index)
    return v, link, clock


def _decode(frames: list[bytes]) -> list:
    parser = mavlink_module().MAVLink(None, 0, 0)
    out = []
    for f in frames:
        out += parser.parse_buffer(f) or []
    return out


# --- trajectory ----------------------------------------------------------------------


def test_trajectory_passes_through_keyframes_and_is_smooth():
    tracks = tracks_from_samples([_sample(k) for k in range(6)])
    tr = tracks[2].trajectory
    for k in range(6):
        t = tr.t_us[k]
        s = tr.state(float(t))
        np.testing.assert_allclose(s.xyz_world_m, _pose(k, 2)[:3, 3], atol=1e-9)
        assert rotation_angle_between(s.R_world_from_body, _pose(k, 2)[:3, :3]) < 1e-6
    for k in range(1, 5):  # C1: no velocity or attitude jump across an inner keyframe
        t = float(tr.t_us[k])
        _, v_before = tr.position(t - 1.0)
        _, v_after = tr.position(t + 1.0)
        np.testing.assert_allclose(v_before, v_after, atol=1e-3)
        q_b, q_a = quat_to_matrix(tr.quaternion(t - 1.0)), quat_to_matrix(tr.quaternion(t + 1.0))
        assert math.degrees(rotation_angle_between(q_b, q_a)) < 1e-3


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=3, max_size=6), st.floats(0.0, 1.0))
def test_squad_stays_on_the_unit_sphere_and_between_keyframes(yaws, h):
    T = np.stack([make_transform(rot_z(y), [0, 0, 0]) for y in yaws])
    tr = Trajectory(np.arange(len(yaws)) * 1_000_000, T)
    q = tr.quaternion(h * 1e6)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-9
    # about a fixed axis the squad stays on the rotation path from keyframe 0 to 1
    R = quat_to_matrix(q)
    assert abs(R[2, 2] - 1.0) < 1e-9


def test_tracks_reject_bad_sample_lists():
    with pytest.raises(ValueError, match="no samples"):
        tracks_from_samples([])
    with pytest.raises(ValueError, match="several scenes"):
        tracks_from_samples([_sample(0), _sample(1, scene="scene_0003")])
    with pytest.raises(ValueError, match="share a timestamp"):
        tracks_from_samples([_sample(0), _sample(0)])


def test_scene_selection_accepts_numbers_and_stops_at_the_scene_end():
    samples = [_sample(k, "scene_0001") for k in range(3)] + [_sample(k, "scene_0003") for k in range(2)]
    assert len(scene_samples(samples, "1")) == 3
    assert len(scene_samples(samples, "scene_0003")) == 2
    assert scene_samples(samples, "7") == []


# --- messages ------------------------------------------------------------------------


def test_messages_carry_the_trajectory_pose():
    v, _, _ = _vehicle()
    boot_ms = 700
    s = v.state_at_boot_ms(boot_ms)
    att = v.encode("ATTITUDE", boot_ms)
    np.testing.assert_allclose([att.roll, att.pitch, att.yaw], frd_attitude_from_enu(s.R_world_from_body))
    lp = v.encode("LOCAL_POSITION_NED", boot_ms)
    np.testing.assert_allclose([lp.y, lp.x, -lp.z], s.xyz_world_m)
    gp = v.encode("GLOBAL_POSITION_INT", boot_ms)
    back = enu_from_geodetic([gp.lat * 1e-7, gp.lon * 1e-7, gp.alt * 1e-3], DEFAULT_ORIGIN)
    np.testing.assert_allclose(back, s.xyz_world_m, atol=0.011)  # 1e-7 deg quantisation
    assert gp.relative_alt == round(s.xyz_world_m[2] * 1000)
    hb = v.encode("HEARTBEAT", boot_ms)
    assert (hb.type, hb.autopilot) == (2, 12)  # a PX4 quadrotor


def test_streams_run_at_px4_onboard_rates_and_triggers_at_keyframes():
    v, link, clock = _vehicle(n_keyframes=5)
    for ms in range(0, 2000):
        clock["us"] = ms * 1000
        v.step()
    counts = {name: v.sent[name] for name in PX4_ONBOARD_RATES_HZ}
    for name, hz in PX4_ONBOARD_RATES_HZ.items():
        assert abs(counts[name] - 2 * hz) <= 1, (name, counts[name])
    triggers = [m for m in _decode(link.sent) if m.get_type() == "CAMERA_TRIGGER"]
    assert [(m.time_usec, m.seq) for m in triggers] == [(0, 0), (500_000, 1), (1_000_000, 2), (1_500_000, 3)]


def _command(v, command: int, p1: float = 0.0, p2: float = 0.0) -> list:
    mav = mavlink_module().MAVLink(None, 255, 190)
    v.transport.sent.clear()
    v.handle_bytes(mav.command_long_encode(1, 1, command, 0, p1, p2, 0, 0, 0, 0, 0).pack(mav))
    return _decode(v.transport.sent)


def test_set_message_interval_changes_the_rate():
    v, _, clock = _vehicle()
    d = mavlink_module()
    replies = _command(v, 511, d.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10_000)  # 100 Hz
    assert [(m.get_type(), m.command, m.result) for m in replies] == [("COMMAND_ACK", 511, 0)]
    before = v.sent["LOCAL_POSITION_NED"]
    for ms in range(0, 1000):
        clock["us"] = ms * 1000
        v.step()
    assert abs(v.sent["LOCAL_POSITION_NED"] - before - 100) <= 1
    assert _command(v, 511, d.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1)[0].result == 0
    assert v.rates_hz["LOCAL_POSITION_NED"] == 0
    assert _command(v, 511, 60104, 1000)[0].result == 2  # a message it does not produce: denied


def test_request_message_and_capabilities_send_autopilot_version():
    v, _, _ = _vehicle()
    d = mavlink_module()
    replies = _command(v, 512, d.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert [m.get_type() for m in replies] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert replies[1].capabilities & d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert [m.get_type() for m in _command(v, 520, 1)] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    interval = _command(v, 510, d.MAVLINK_MSG_ID_ATTITUDE)
    assert interval[1].get_type() == "MESSAGE_INTERVAL" and interval[1].interval_us == 10_000
    assert _command(v, 400)[0].result == 3  # arming is not something a replay does: unsupported


def test_timesync_request_is_answered_with_boot_time():
    v, link, clock = _vehicle()
    clock["us"] = 1_234_000
    mav = mavlink_module().MAVLink(None, 255, 190)
    v.handle_bytes(mav.timesync_encode(0, 987).pack(mav))
    reply = _decode(link.sent)[-1]
    assert (reply.get_type(), reply.tc1, reply.ts1) == ("TIMESYNC", 1_234_000_000, 987)
    v.handle_bytes(b"\xfd\x09garbage")  # never raises
    assert v.received["TIMESYNC"] == 1


def test_speed_zero_holds_the_first_keyframe():
    v, _, _ = _vehicle(speed=0.0)
    s = v.state_at_boot_ms(5000)
    np.testing.assert_allclose(s.xyz_world_m, _pose(0, 0)[:3, 3])
    assert v.duration_us == 0


# --- real clients ----------------------------------------------------------------------


def test_mavsdk_discovers_every_vehicle_and_reads_the_dataset_pose():
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.telemetry import Telemetry

    samples = [_sample(k) for k in range(3)]
    base = _free_base_port(5)
    swarm = ReplaySwarm(tracks_from_samples(samples), base_port=base, speed=0.0)  # hold at the first keyframe
    swarm.start(15.0)
    client = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        for u in range(5):
            client.add_any_connection(f"udpin://127.0.0.1:{base + u}")
        t_end = time.monotonic() + 8.0
        while client.system_count() < 5 and time.monotonic() < t_end:
            time.sleep(0.05)
        systems = {s.get_system_id(): s for s in client.get_systems()}
        assert sorted(systems) == [1, 2, 3, 4, 5]
        for sysid, system in systems.items():
            tel = Telemetry(system)
            t_end = time.monotonic() + 3.0
            while True:  # the first read subscribes; values follow within a few messages
                pv, e = tel.position_velocity_ned(), tel.attitude_euler()
                if (math.isfinite(pv.position.north_m) and math.isfinite(e.yaw_deg)) or time.monotonic() > t_end:
                    break
                time.sleep(0.02)
            T = samples[0].uavs[sysid - 1].world_from_body
            np.testing.assert_allclose([pv.position.east_m, pv.position.north_m, -pv.position.down_m], T[:3, 3],
                                       atol=0.01)
            roll, pitch, yaw = np.degrees(frd_attitude_from_enu(T[:3, :3]))
            assert abs(e.roll_deg - roll) < 0.1 and abs(e.pitch_deg - pitch) < 0.1
            assert abs((e.yaw_deg - yaw + 180.0) % 360.0 - 180.0) < 0.1
    finally:
        client.destroy()
        swarm.close()


# --- command line --------------------------------------------------------------------


def test_cli_replay_names_a_missing_dataset(tmp_path, capsys):
    from lif.cli import main

    assert main(["sim", "replay", "--dataset", str(tmp_path / "nope"), "--scene", "1"]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["sim", "replay", "--dataset", str(tmp_path), "--scene", "1", "--speed", "-1"]) == 2
    assert "--speed" in capsys.readouterr().err


def test_cli_replay_of_a_missing_scene_lists_the_scenes_of_every_split(tmp_path, capsys):
    from uav3d_fakes import fake_scene_source

    from lif.cli import main
    from sim_link.synth import generate_dataset

    generate_dataset(tmp_path, scenes=[1], n_frames=2, seed=0, image_size=(64, 36), scene_source=fake_scene_source,
                     progress=False)  # scene 1 only: a val scene
    for scene, split in (("7", "train"), ("11", "test"), ("3", "val")):  # 7 and 11 pick splits with no scene here
        assert main(["sim", "replay", "--dataset", str(tmp_path), "--scene", scene]) == 2
        err = capsys.readouterr().err
        assert f"not in the {split} split" in err and "the scenes it holds: scene_0001 (val)" in err, err


def test_cli_pose_accuracy_prints_the_figure(capsys):
    from lif.cli import main

    assert main(["sim", "pose-accuracy", "--duration", "3"]) == 0
    out = capsys.readouterr().out
    assert "position error max" in out and "attitude error max" in out
