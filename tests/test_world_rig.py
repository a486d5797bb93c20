"""The UAV camera rig and the formation flight of generated scenes."""

from __future__ import annotations

import numpy as np
import pytest

from lifcore.rotations import rot_x, rot_y, rot_z
from lifcore.transforms import make_transform
from lifcore.uav3d.records import CAMERA_NAMES
from lifcore.uav3d.rig import body_from_cam, uav_cameras
from sim_link.world.scene import FRAME_DT_US, WorldConfig, generate_scene

SMALL = WorldConfig(town_margin_m=250.0, car_margin_m=150.0)


def test_native_intrinsics_and_scaling() -> None:
    cams = uav_cameras(np.eye(4))
    assert [c.width_px for c in cams] == [800] * 5
    np.testing.assert_allclose(cams[0].K, [[400, 0, 400], [0, 400, 225], [0, 0, 1]])
    small = uav_cameras(np.eye(4), (400, 225))
    np.testing.assert_allclose(small[0].K, [[200, 0, 199.75], [0, 200, 112.25], [0, 0, 1]])


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_bottom_camera_looks_straight_down_at_the_point_below(yaw: float) -> None:
    wfb = make_transform(rot_z(yaw), [12.0, -7.0, 65.0])
    bottom = uav_cameras(wfb)[CAMERA_NAMES.index("CAMERA_BOTTOM")]
    np.testing.assert_allclose(bottom.world_from_cam[:3, 2], [0, 0, -1], atol=1e-12)
    uv, depth = bottom.project(np.array([12.0, -7.0, 0.0]))
    np.testing.assert_allclose(uv, [bottom.K[0, 2], bottom.K[1, 2]], atol=1e-9)
    assert depth == pytest.approx(65.0)
    # the top of the image is the UAV's front
    ahead = np.array([12.0, -7.0, 0.0]) + 10.0 * np.array([np.cos(yaw), np.sin(yaw), 0.0])
    uv_a, _ = bottom.project(ahead)
    assert uv_a[1] < bottom.K[1, 2] - 10 and abs(uv_a[0] - bottom.K[0, 2]) < 1e-6


@pytest.mark.parametrize("yaw", [0.0, 0.7, 3.0])
def test_side_cameras_look_along_their_axes_pitched_down(yaw: float) -> None:
    wfb = make_transform(rot_z(yaw), [0.0, 0.0, 60.0])
    cams = uav_cameras(wfb, side_pitch_deg=45.0)
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    left = np.array([-np.sin(yaw), np.cos(yaw)])
    for name, d in (("CAMERA_FRONT", heading), ("CAMERA_BACK", -heading), ("CAMERA_LEFT", left),
                    ("CAMERA_RIGHT", -left)):
        axis = cams[CAMERA_NAMES.index(name)].world_from_cam[:3, 2]
        np.testing.assert_allclose(axis, np.r_[d * np.sqrt(0.5), -np.sqrt(0.5)], atol=1e-12)
        # optical x (image right) stays horizontal: no roll in the mount
        assert abs(cams[CAMERA_NAMES.index(name)].world_from_cam[2, 0]) < 1e-12
    # the point 60 m ahead on the ground is the FRONT image centre (45 deg down from 60 m)
    uv, _ = cams[0].project(np.r_[60.0 * heading, 0.0])
    np.testing.assert_allclose(uv, [400, 225], atol=1e-9)


def test_all_cameras_sit_at_the_uav() -> None:
    wfb = make_transform(rot_z(0.3) @ rot_y(0.02) @ rot_x(-0.01), [5.0, 6.0, 70.0])
    for cam in uav_cameras(wfb):
        np.testing.assert_allclose(cam.world_from_cam[:3, 3], [5.0, 6.0, 70.0])
    with pytest.raises(ValueError, match="unknown camera"):
        body_from_cam("CAMERA_TOP")


@pytest.fixture(scope="module")
def flight():
    return list(generate_scene(1, seed=5, n_frames=4, image_size=(160, 90), config=SMALL))


def test_generated_flight(flight) -> None:
    assert [f.frame_index for f in flight] == [0, 1, 2, 3]
    assert np.all(np.diff([f.timestamp_us for f in flight]) == FRAME_DT_US)
    pos = np.array([[u.world_from_body[:3, 3] for u in f.uavs] for f in flight])  # (T, U, 3)
    assert pos.shape == (4, 5, 3)
    assert np.all((pos[..., 2] >= 55.0) & (pos[..., 2] <= 75.0))
    # spacing: every pair of UAVs is tens of metres apart
    d = np.linalg.norm(pos[0, :, None, :2] - pos[0, None, :, :2], axis=-1)
    assert d[~np.eye(5, dtype=bool)].min() > 30.0
    vel = (pos[1:] - pos[:-1]) / (FRAME_DT_US / 1e6)
    for k, f in enumerate(flight[:-1]):
        for u, uav in enumerate(f.uavs):
            assert len(uav.cameras) == 5
            R = uav.world_from_body[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            # body x is horizontal within the 2 deg jitter and along the flight direction
            v = vel[k, u, :2] / np.linalg.norm(vel[k, u, :2])
            fwd = R[:2, 0] / np.linalg.norm(R[:2, 0])
            assert np.degrees(np.arccos(np.clip(v @ fwd, -1, 1))) < 2.5
            assert np.degrees(np.arcsin(abs(R[2, 0]))) <= 2.0 + 1e-9
            front_axis = uav.cameras[0].world_from_cam[:3, 2]
            assert np.degrees(np.arccos(np.clip(front_axis[:2] / np.linalg.norm(front_axis[:2]) @ v, -1, 1))) < 3.0
            bottom_axis = uav.cameras[4].world_from_cam[:3, 2]
            assert np.degrees(np.arccos(-bottom_axis[2])) < 3.0
            assert uav.cameras[0].width_px == 160 and uav.render is not None
