"""Exact rendering and the visibility rule, on a hand-made scene and on a generated one."""

from __future__ import annotations

import numpy as np
import pytest

from lifcore.camera import Camera
from lifcore.rotations import rot_z
from lifcore.transforms import make_transform
from lifcore.uav3d.rig import uav_cameras
from sim_link.world import ground as gnd
from sim_link.world.mesh import concat_facesets, prisms_faceset, rect_xy, regular_polygon
from sim_link.world.scene import (
    OBJ_BUILDING,
    OBJ_CANOPY,
    GroundModel,
    Lighting,
    SceneWorld,
    WorldConfig,
    camera_visibility,
    car_faceset,
    face_colours,
    generate_scene,
    render_image,
)

GROUND_BGR = (90, 90, 90)


def _light() -> Lighting:
    sun = np.array([0.3, 0.2, 0.9])
    return Lighting(sun / np.linalg.norm(sun), 0.45, 0.6, np.ones(3), 0.0, False)


def _palette(fs, light, n: int) -> np.ndarray:
    return np.clip(np.round(face_colours(fs, light)[fs.obj == n]), 0, 255)


def _matches(pixel: np.ndarray, palette: np.ndarray, tol: float = 1.0) -> bool:
    return bool(np.any(np.all(np.abs(palette - pixel.astype(np.float64)) <= tol, axis=1)))


def _hand_scene(with_occluders: bool):
    # car 0 in the open, car 1 under a tree canopy, car 2 behind a tall building (seen from +x)
    boxes = np.array([
        [0.0, 15.0, 0.75, 4.6, 1.9, 1.5, 0.3],
        [25.0, 0.0, 0.75, 4.6, 1.9, 1.5, 1.2],
        [-25.0, 0.0, 0.75, 4.6, 1.9, 1.5, -0.4],
    ])
    colours = np.array([[40, 40, 185], [150, 75, 30], [228, 228, 228]], np.float64)
    parts = [car_faceset(boxes, colours, np.arange(3))]
    if with_occluders:
        ring = regular_polygon(8, 4.5)[None] + [25.0, 0.0]
        parts.append(prisms_faceset(ring, 0.6 * (ring - [25.0, 0.0]) + [25.0, 0.0], 3.0, 9.0, [OBJ_CANOPY],
                                    np.array([[40, 105, 55]])))
        fp = rect_xy(np.array([[-19.0, 0.0]]), np.array([6.0]), np.array([24.0]), np.array([0.0]))
        parts.append(prisms_faceset(fp, fp, 0.0, 40.0, [OBJ_BUILDING], np.array([[170, 182, 192]])))
    fs = concat_facesets(parts)
    # a UAV 60 m above (10, 0) heading +y: its nadir camera spans world x in [-50, 70]
    wfb = make_transform(rot_z(np.pi / 2), [10.0, 0.0, 60.0])
    cam: Camera = uav_cameras(wfb)[4]
    return fs, boxes, cam


@pytest.mark.parametrize("with_occluders", [True, False])
def test_hand_made_scene_visibility_and_colours(with_occluders: bool) -> None:
    fs, boxes, cam = _hand_scene(with_occluders)
    light = _light()
    ground = GroundModel((gnd.flat_level(-200, -200, 200, 200, GROUND_BGR),), np.eye(3))
    visible, vis_px, fid = camera_visibility(fs, boxes, cam, WorldConfig())
    img = render_image(fs, cam, light, ground, fid=fid)
    bare = render_image(concat_facesets([]), cam, light, ground)
    uv, _ = cam.project(boxes[:, :3])
    for n in range(3):
        c, r = np.round(uv[n]).astype(int)
        assert 0 <= c < cam.width_px and 0 <= r < cam.height_px  # all three centres are in the image
        on_car = _matches(img[r, c], _palette(fs, light, n))
        if with_occluders and n > 0:
            assert not visible[n], f"car {n} is hidden by {'a canopy' if n == 1 else 'a building'}"
            assert vis_px[n] < 20
            assert not on_car
        else:
            assert visible[n]
            assert vis_px[n] > 100  # a 4.6 m car at 60 m is ~30 x 13 px
            assert on_car
            assert np.abs(bare[r, c].astype(int) - img[r, c]).max() > 3  # and it is not the ground's colour


def test_hand_made_depth_order_is_per_pixel() -> None:
    """A canopy drawn *before* the car in face order still hides it (z-buffer, not painter's order)."""
    fs, boxes, cam = _hand_scene(True)
    reordered = concat_facesets([prisms_faceset(regular_polygon(8, 4.5)[None] + [25.0, 0.0],
                                                0.6 * regular_polygon(8, 4.5)[None] + [25.0, 0.0], 3.0, 9.0,
                                                [OBJ_CANOPY], np.array([[40, 105, 55]])),
                                 car_faceset(boxes[1:2], np.array([[150, 75, 30.0]]), [1])])
    _, px_a, _ = camera_visibility(reordered, boxes, cam, WorldConfig())
    _, px_b, _ = camera_visibility(fs, boxes, cam, WorldConfig())
    assert px_a[1] == px_b[1] < 20


@pytest.fixture(scope="module")
def native_scene():
    cfg = WorldConfig(sensor_noise=False)
    frames = list(generate_scene(3, seed=11, n_frames=1, config=cfg))
    world = SceneWorld(3, 11, 1, cfg)
    return cfg, frames, world


def test_generated_scene_visible_cars_show_their_colour(native_scene) -> None:
    """For every visible GT car, the colour image at its projected centre is one of that car's colours."""
    _, frames, world = native_scene
    fr = frames[0]
    boxes = world.boxes_at(0)
    np.testing.assert_array_equal(boxes, fr.boxes_world)
    fs, _ = world.faces_at(0, boxes)
    lit_car = world.cars_lit(boxes)
    lit = np.where(fs.obj >= 0, lit_car[np.maximum(fs.obj, 0)], True)
    cols = np.clip(np.round(face_colours(fs, world.light, lit)), 0, 255)
    ground = world.ground()
    n_checked = n_hidden = 0
    hidden_ok = 0
    ground_differs = 0
    for u in (0, 2):
        images = fr.uavs[u].render()
        for c, cam in enumerate(fr.uavs[u].cameras):
            bare = render_image(concat_facesets([]), cam, world.light, ground)
            uv, z = cam.project(boxes[:, :3])
            for n in np.flatnonzero(fr.visible[:, u, c]):
                col, row = np.round(uv[n]).astype(int)
                pal = cols[fs.obj == n]
                assert _matches(images[c][row, col], pal), f"UAV {u} cam {c} car {n}: centre pixel not the car's"
                ground_differs += np.abs(bare[row, col].astype(int) - images[c][row, col]).max() > 3
                n_checked += 1
            # cars with no pixel at all whose centre is in the image: the centre shows something else
            inside = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < cam.width_px - 1) & (uv[:, 1] > 0) & (
                uv[:, 1] < cam.height_px - 1)
            for n in np.flatnonzero(inside & (fr.visible_px[:, u, c] == 0)):
                col, row = np.round(uv[n]).astype(int)
                hidden_ok += not _matches(images[c][row, col], cols[fs.obj == n])
                n_hidden += 1
    assert n_checked > 100
    assert ground_differs >= 0.97 * n_checked
    assert n_hidden > 10 and hidden_ok >= 0.97 * n_hidden


def test_generated_scene_has_occluded_cars(native_scene) -> None:
    """Buildings and canopies hide cars: some cars near a UAV are seen by no camera of it."""
    _, frames, _ = native_scene
    fr = frames[0]
    for u, uav in enumerate(fr.uavs):
        d = np.abs(fr.boxes_world[:, :2] - uav.world_from_body[:2, 3]).max(axis=1)
        near = d < 60.0
        assert near.sum() > 10
        assert (~fr.visible[near, u].any(axis=1)).sum() >= 1
