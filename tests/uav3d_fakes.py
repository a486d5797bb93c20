"""Hand-made SynthFrames for the UAV3D format tests (independent of the synthetic world)."""

from __future__ import annotations

import numpy as np

from lifcore.camera import Camera, intrinsics_from_hfov
from lifcore.rotations import FLU_FROM_OPTICAL, euler_zyx_to_matrix, rot_y, rot_z
from lifcore.transforms import make_transform
from lifcore.uav3d.records import CAMERA_NAMES
from sim_link.world.synth_frame import SynthFrame, SynthUav

_AZ = {"CAMERA_FRONT": 0.0, "CAMERA_BACK": np.pi, "CAMERA_LEFT": np.pi / 2, "CAMERA_RIGHT": -np.pi / 2}


def _body_from_cam(name: str) -> np.ndarray:
    if name == "CAMERA_BOTTOM":
        return make_transform(rot_y(np.pi / 2) @ FLU_FROM_OPTICAL, [0.0, 0.0, -0.2])
    return make_transform(rot_z(_AZ[name]) @ rot_y(np.deg2rad(45.0)) @ FLU_FROM_OPTICAL, [0.1, 0.0, 0.0])


def make_frame(scene: int, frame: int, seed: int = 0, n_boxes: int = 6, n_uavs: int = 5,
               size: tuple[int, int] = (64, 36), tilt: bool = True) -> SynthFrame:
    """A frame with random boxes near the swarm, random UAV poses (slightly tilted) and flat-colour images."""
    rng = np.random.default_rng([seed, scene, frame])
    w, h = size
    K = intrinsics_from_hfov(w, h, 90.0)
    uavs = []
    for u in range(n_uavs):
        yaw = rng.uniform(-np.pi, np.pi)
        roll, pitch = (rng.uniform(-0.05, 0.05, 2) if tilt else (0.0, 0.0))
        T = make_transform(euler_zyx_to_matrix(roll, pitch, yaw), [*rng.uniform(-80, 80, 2), rng.uniform(60, 70)])
        cams = tuple(Camera(K, T @ _body_from_cam(n), w, h) for n in CAMERA_NAMES)
        colours = [tuple(int(v) for v in rng.integers(0, 256, 3)) for _ in CAMERA_NAMES]

        def render(colours=colours, w=w, h=h):
            return tuple(np.full((h, w, 3), col, dtype=np.uint8) for col in colours)

        uavs.append(SynthUav(uav_index=u, world_from_body=T, cameras=cams, render=render))
    # the same instances keep their ids through a scene; sizes fixed per instance
    ids = np.arange(100, 100 + n_boxes, dtype=np.int64)
    irng = np.random.default_rng([seed, scene])
    lwh = np.column_stack([irng.uniform(4.2, 5.0, n_boxes), irng.uniform(1.8, 2.1, n_boxes),
                           irng.uniform(1.4, 1.7, n_boxes)])
    xy = irng.uniform(-150, 150, (n_boxes, 2)) + frame * 2.0
    boxes = np.column_stack([xy, lwh[:, 2] / 2 + rng.uniform(-0.1, 0.1, n_boxes), lwh,
                             irng.uniform(-np.pi, np.pi, n_boxes)])
    names = tuple("vehicle.car" if i % 3 else "vehicle.truck" for i in range(n_boxes))
    visible = rng.random((n_boxes, n_uavs, 5)) < 0.3
    visible_px = np.where(visible, rng.integers(1, 500, visible.shape), 0).astype(np.int32)
    return SynthFrame(
        scene_index=scene, frame_index=frame, timestamp_us=1_700_000_000_000_000 + scene * 10**8 + frame * 500_000,
        boxes_world=boxes, instance_ids=ids, category_names=names, uavs=tuple(uavs), visible=visible,
        visible_px=visible_px,
    )


def fake_scene_source(scene_index, seed, n_frames=20, image_size=(64, 36), config=None):
    """Stands in for sim_link.world.scene.generate_scene."""
    for f in range(n_frames):
        yield make_frame(scene_index, f, seed, size=image_size)
