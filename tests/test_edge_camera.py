"""Edge camera sources: CAMERA_TRIGGER capture, the replay source over a dataset, OpenCV devices, rig files."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from uav3d_fakes import _body_from_cam, fake_scene_source

from edge.camera import (
    CameraFrame,
    CameraNotFoundError,
    CameraSourceError,
    OpenCvCameraSource,
    ReplayCameraSource,
    Rig,
)
from edge.pose.gates import MotionLimits
from edge.pose.source import CAMERA_TRIGGER_QUEUE, MavlinkPoseSource
from lifcore.uav3d import rig as uav3d_rig
from lifcore.uav3d.reader import Uav3dDataset
from lifcore.uav3d.records import CAMERA_NAMES
from sim_link.synth import generate_dataset
from tests.net_helpers import feed as _feed
from tests.net_helpers import free_udp_port as _free_udp_port

SCENE = "scene_0001"  # the first val scene by UAV3D's pattern


class _NullTransport:
    is_datagram = True

    def send(self, data: bytes) -> None:
        pass

    def recv(self, timeout_s: float) -> bytes:
        return b""

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    generate_dataset(root, scenes=[1], n_frames=3, seed=2, image_size=(64, 36), scene_source=fake_scene_source,
                     progress=False)
    return root


# --- CAMERA_TRIGGER in the pose source ---------------------------------------------------


def test_pose_source_collects_camera_triggers_of_its_autopilot_only():
    src = MavlinkPoseSource(_NullTransport())
    _feed(src, lambda mav: [mav.camera_trigger_encode(5, 0)], sysid=1)  # before any HEARTBEAT: no target yet
    _feed(src, lambda mav: [mav.heartbeat_encode(2, 12, 0, 0, 4)], sysid=1)
    _feed(src, lambda mav: [mav.camera_trigger_encode(1_000_000, 3), mav.camera_trigger_encode(1_500_000, 4)])
    _feed(src, lambda mav: [mav.camera_trigger_encode(2_000_000, 9)], sysid=2)  # a peer's autopilot
    assert src.camera_triggers() == [(1_000_000, 3), (1_500_000, 4)]
    assert src.camera_triggers() == []  # taken
    assert src.counters["camera_triggers"] == 2 and src.status()["camera_triggers"] == 2


def test_pose_source_trigger_queue_is_bounded_and_counts_what_it_drops():
    src = MavlinkPoseSource(_NullTransport(), target_system=1)
    n = CAMERA_TRIGGER_QUEUE + 5
    _feed(src, lambda mav: [mav.camera_trigger_encode(1000 * k, k) for k in range(n)])
    got = src.camera_triggers()
    assert len(got) == CAMERA_TRIGGER_QUEUE and got[0] == (5000, 5) and got[-1] == (1000 * (n - 1), n - 1)
    assert src.counters["camera_triggers_dropped"] == 5


def test_local_time_is_the_inverse_of_autopilot_time():
    src = MavlinkPoseSource(_NullTransport(), target_system=1)
    with pytest.raises(LookupError):
        src.local_time_us(1_000_000)
    unix_us = 1_700_000_000_123_456
    _feed(src, lambda mav: [mav.system_time_encode(unix_us, 42_000)])  # coarse sync: boot 42 s at unix_us
    assert src.local_time_us(42_000_000) == unix_us
    for t in (unix_us, unix_us + 777, unix_us - 5_000_000):
        assert src.local_time_us(src.autopilot_time_us(t)) == t


# --- replay source -----------------------------------------------------------------------


def test_replay_source_errors_name_what_is_missing(dataset, tmp_path):
    with pytest.raises(CameraSourceError, match="not a folder"):
        ReplayCameraSource(tmp_path / "nope", "val", SCENE, 0)
    with pytest.raises(CameraSourceError, match=r"not in the test split .*scenes there: none"):
        ReplayCameraSource(dataset, "test", SCENE, 0)
    with pytest.raises(CameraSourceError, match="unknown split"):
        ReplayCameraSource(dataset, "holdout", SCENE, 0)
    with pytest.raises(CameraSourceError, match=r"scene 'scene_0099' is not in the val split .*scene_0001"):
        ReplayCameraSource(dataset, "val", "scene_0099", 0)
    with pytest.raises(CameraSourceError, match=r"UAV 5 is not in scene_0001 .*0\.\.4"):
        ReplayCameraSource(dataset, "val", SCENE, 5)
    with pytest.raises(CameraSourceError, match="no replay dataset"):
        ReplayCameraSource("", "val", SCENE, 0)


def test_replay_frames_for_index_match_the_dataset(dataset):
    src = ReplayCameraSource(dataset, "val", "1", uav_index=2)  # the scene by number
    assert src.scene_name == SCENE and src.frame_indices == [0, 1, 2]
    frame = src.frames_for_index(1)
    sample = next(s for s in Uav3dDataset(dataset, "val") if s.frame_index == 1)
    uav = sample.uavs[2]
    assert isinstance(frame, CameraFrame) and frame.frame_index == 1 and frame.t_capture_us == sample.timestamp_us
    assert len(frame.images_bgr) == 5 and frame.K.shape == (5, 3, 3) and frame.body_from_cam.shape == (5, 4, 4)
    for c, view in enumerate(uav.cameras):
        np.testing.assert_array_equal(frame.images_bgr[c], view.image())
        assert frame.images_bgr[c].shape == (36, 64, 3) and frame.images_bgr[c].dtype == np.uint8
        np.testing.assert_allclose(frame.K[c], view.camera.K)
        # pose composition: world_from_body @ body_from_cam is the dataset's camera pose ...
        np.testing.assert_allclose(frame.gt_world_from_body @ frame.body_from_cam[c], view.camera.world_from_cam,
                                   atol=1e-9)
        # ... and the mount is the rig the fake world was built with (through the CARLA tables)
        np.testing.assert_allclose(frame.body_from_cam[c], _body_from_cam(CAMERA_NAMES[c]), atol=1e-5)
    assert src.frames_for_index(1, t_capture_us=123).t_capture_us == 123
    with pytest.raises(CameraSourceError, match="has no frame 7"):
        src.frames_for_index(7)


class _FakeTriggers:
    """A pose source stand-in: triggers to hand out; the clock offset known after ``sync_after`` calls."""

    def __init__(self, triggers, offset_us: int = 1_700_000_000_000_000, sync_after: int = 0) -> None:
        self.triggers = list(triggers)
        self.offset_us = offset_us
        self.calls = 0
        self.sync_after = sync_after

    def camera_triggers(self):
        out, self.triggers = self.triggers, []
        return out

    def local_time_us(self, t_boot_us: int) -> int:
        self.calls += 1
        if self.calls <= self.sync_after:
            raise LookupError("not synced")
        return t_boot_us + self.offset_us


def test_replay_poll_turns_triggers_into_frames_and_skips_unknown_ones(dataset):
    fake = _FakeTriggers([(500_000, 1), (600_000, 42), (1_000_000, 2)])
    src = ReplayCameraSource(dataset, "val", SCENE, 0, fake)
    frames = src.poll(0.0)
    assert [f.frame_index for f in frames] == [1, 2]
    assert [f.t_capture_us for f in frames] == [500_000 + fake.offset_us, 1_000_000 + fake.offset_us]
    assert src.counters["triggers_unknown_frame"] == 1 and src.counters["frames"] == 2
    t0 = time.monotonic()
    assert src.poll(0.05) == [] and 0.04 < time.monotonic() - t0 < 1.0  # waits, bounded


def test_replay_poll_keeps_triggers_until_the_clock_is_synced(dataset):
    fake = _FakeTriggers([(500_000, 0)], sync_after=1)
    src = ReplayCameraSource(dataset, "val", SCENE, 0, fake)
    assert src.poll(0.0) == [] and src.counters["triggers_waiting_clock"] == 1
    assert [f.frame_index for f in src.poll(0.0)] == [0]
    # a Unix time stamp (an autopilot that sends time_usec in Unix µs) is used as it is
    fake.triggers = [(1_700_000_000_000_000, 1)]
    assert src.poll(0.0)[0].t_capture_us == 1_700_000_000_000_000


def test_replay_poll_never_raises_on_a_missing_image(dataset, tmp_path):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    src = ReplayCameraSource(copy, "val", SCENE, 0, _FakeTriggers([(0, 0), (1, 1)]))
    src.sample(0).uavs[0].cameras[3].image_path.unlink()
    frames = src.poll(0.0)
    assert [f.frame_index for f in frames] == [1] and src.counters["image_errors"] == 1
    assert "missing" in src.last_error


def test_replay_over_mavlink_frames_at_camera_triggers_with_the_pose(dataset):
    """The replay autopilot triggers each keyframe; frames come with a capture time the pose source maps."""
    from sim_link.replay.swarm import ReplaySwarm, scene_samples, tracks_from_samples

    samples = scene_samples(Uav3dDataset(dataset, "val"), SCENE)
    tracks = tracks_from_samples(samples)
    port = _free_udp_port()
    # the fake UAVs jump between random poses (hundreds of m/s): open the motion gates wide for them
    pose = MavlinkPoseSource.open(f"udpin:127.0.0.1:{port}", limits=MotionLimits(1e4, 1e6))
    cams = ReplayCameraSource(dataset, "val", SCENE, 0, pose)
    swarm = ReplaySwarm(tracks[:1], base_port=port)
    trigger_boot_us = [swarm.vehicles[0].boot_us_of(int(t)) for t in tracks[0].trajectory.t_us]
    frames: list[CameraFrame] = []
    checks = []
    pose.start()
    swarm.start(3.0)
    try:
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end and len(frames) < 3:
            frames += cams.poll(0.05)
        time.sleep(0.1)  # telemetry past the last keyframe
        for f in frames[1:]:
            p = pose.pose_at(f.t_capture_us)
            checks.append((pose.autopilot_time_us(f.t_capture_us),
                           np.linalg.norm(p.world_from_body[:3, 3] - f.gt_world_from_body[:3, 3])))
    finally:
        swarm.close()
        pose.close()
    assert [f.frame_index for f in frames] == [0, 1, 2]
    assert pose.counters["camera_triggers"] == 3
    assert all(abs(f.t_capture_us - time.time_ns() // 1000) < 10_000_000 for f in frames)  # local Unix µs
    # the capture time maps back to the trigger's boot time (to the clock estimate's change since: < 2 ms) ...
    for k, (t_boot, _) in enumerate(checks, start=1):
        assert abs(t_boot - trigger_boot_us[k]) < 2_000
    # ... and the pose there is the keyframe's (an inner keyframe: the fake UAVs fly ~150 m/s and stop dead
    # at the last one, where 20 ms telemetry cannot follow)
    assert checks[0][1] < 0.1


# --- OpenCV source -----------------------------------------------------------------------


def _video(path, n_frames: int = 6, size=(64, 48)) -> str:
    w, h = size
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    assert vw.isOpened()
    for k in range(n_frames):
        img = np.full((h, w, 3), (20 * k) % 256, np.uint8)
        cv2.putText(img, str(k), (5, h - 5), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2)
        vw.write(img)
    vw.release()
    return str(path)


def test_opencv_source_grabs_five_videos_with_the_default_rig(tmp_path):
    files = [_video(tmp_path / f"cam{c}.avi") for c in range(5)]
    with OpenCvCameraSource(files, rate_hz=50.0) as src:
        t_before = time.time_ns() // 1000
        [frame] = src.poll(1.0)
        t_after = time.time_ns() // 1000
        assert t_before <= frame.t_capture_us <= t_after
        assert frame.frame_index == 0 and len(frame.images_bgr) == 5
        assert all(im.shape == (48, 64, 3) and im.dtype == np.uint8 for im in frame.images_bgr)
        K = frame.K[0]
        assert K[0, 0] == pytest.approx(400 * 64 / 800) and K[1, 1] == pytest.approx(400 * 48 / 450)
        for c, name in enumerate(CAMERA_NAMES):
            np.testing.assert_allclose(frame.body_from_cam[c], uav3d_rig.body_from_cam(name))
        assert frame.gt_world_from_body is None and frame.source.startswith("opencv:")
        assert src.poll(1.0)[0].frame_index == 1
        assert src.status()["frames"] == 2


def test_opencv_source_respects_the_rate(tmp_path):
    f = _video(tmp_path / "a.avi")
    with OpenCvCameraSource([f] * 5, rate_hz=4.0) as src:
        assert len(src.poll(0.0)) == 1
        t0 = time.monotonic()
        assert src.poll(0.0) == []  # not due: returns at once
        assert time.monotonic() - t0 < 0.05
        assert len(src.poll(1.0)) == 1  # waits for the next slot (0.25 s)
        assert 0.15 < time.monotonic() - t0 < 0.6


def test_opencv_source_counts_read_failures_and_recovers(tmp_path):
    f = _video(tmp_path / "short.avi", n_frames=3)
    with OpenCvCameraSource([f] * 5, rate_hz=1000.0) as src:
        got = sum(len(src.poll(0.01)) for _ in range(20))  # past the end of the file: grabs fail
    assert src.counters["dropped_frames"] > 0
    assert src.counters["reopened"] > 0 and got > 3  # reopened: the file plays again


def test_opencv_source_names_the_device_that_cannot_be_opened(tmp_path):
    f = _video(tmp_path / "a.avi")
    with pytest.raises(CameraNotFoundError, match=r"missing\.avi") as exc:
        OpenCvCameraSource([f, f, str(tmp_path / "missing.avi"), f, f])
    assert exc.value.device.endswith("missing.avi")
    with pytest.raises(CameraNotFoundError, match="/dev/video97"):
        OpenCvCameraSource([f, f, f, f, "/dev/video97"])
    with pytest.raises(CameraSourceError, match="needs 5 devices"):
        OpenCvCameraSource([f, f])


def _rig_toml(rig: Rig, skip: str | None = None, extra: str = "", scale_first: float = 1.0) -> str:
    out = []
    for i, c in enumerate(rig.cameras):
        if c.name == skip:
            continue
        T = c.body_from_cam.copy()
        if i == 0:
            T[:3, :3] *= scale_first
        rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in T)
        out.append(f'[[camera]]\nname = "{c.name}"\nwidth_px = {c.width_px}\nheight_px = {c.height_px}\n'
                   f"fx = {c.fx}\nfy = {c.fy}\ncx = {c.cx}\ncy = {c.cy}\nbody_from_cam = [{rows}]\n{extra}")
    return "\n".join(out)


def test_rig_file_round_trip_and_errors(tmp_path):
    default = Rig.uav3d_default()
    p = tmp_path / "rig.toml"
    p.write_text(_rig_toml(default))
    rig = Rig.load(p)
    np.testing.assert_allclose(rig.body_from_cam, default.body_from_cam)
    np.testing.assert_allclose(rig.K_at([(800, 450)] * 5)[0], uav3d_rig.native_intrinsics())
    p.write_text(_rig_toml(default, skip="CAMERA_LEFT"))
    with pytest.raises(CameraSourceError, match="exactly 5"):
        Rig.load(p)
    p.write_text(_rig_toml(default, extra="gain = 2\n"))
    with pytest.raises(CameraSourceError, match=r"camera\[0\]: unknown key\(s\) \['gain'\]"):
        Rig.load(p)
    p.write_text(_rig_toml(default, scale_first=2.0))
    with pytest.raises(CameraSourceError, match="not a rigid transform"):
        Rig.load(p)
    with pytest.raises(CameraSourceError, match="not found"):
        Rig.load(tmp_path / "none.toml")


def test_opencv_source_uses_a_calibration_scaled_to_the_frame(tmp_path):
    f = _video(tmp_path / "a.avi", size=(80, 45))
    rig = Rig.uav3d_default()  # calibrated at 800 x 450; the frames are 80 x 45
    with OpenCvCameraSource([f] * 5, calibration=rig, rate_hz=50.0) as src:
        [frame] = src.poll(1.0)
    assert frame.K[0][0, 0] == pytest.approx(40.0) and frame.K[0][0, 2] == pytest.approx(0.1 * 400.5 - 0.5)
