"""Synthetic UAV3D scenes: a town, its traffic, 5 UAVs in formation, exact renders.

Entry point: :func:`generate_scene` yields one :class:`SynthFrame` per keyframe
(2 Hz). Everything is in our frames (world ENU, OpenCV optical cameras, boxes with
geometric centres). Deterministic: the same (seed, scene_index) gives identical
arrays and images; each scene is drawn from its own random stream.

Rendering (see raster.py, ground.py): ground = texture warped by the exact plane
homography; solids (buildings, car body + cabin, tree canopies and trunks) are convex
prisms z-buffered per pixel with exact depth. The same rasterisation gives the
object-id buffer from which visibility is counted.

Visibility rule (per car, per camera, always counted at the native 800 x 450 so the
labels do not depend on the render size): ``visible_px`` = pixels of the car in the
id buffer; the car is *visible* when
  * its projected box centre lies in the image (in front of the camera), and
  * ``visible_px >= min_visible_px`` (30 px at 800 x 450, ~7 px at 400 x 225), and
  * ``visible_px >= min_visible_fraction`` (0.3) of its unoccluded footprint in the
    image (the area of the convex hull of its projected vertices, clipped to the image),
so a car mostly hidden under a canopy or behind a building is not visible, while
a car half-cut by the image border still is if enough of it shows.

Object ids (:func:`object_id_buffer`): cars 0..N-1 (the row in ``boxes_world``),
buildings -1, canopies -2, trunks -3, ground NO_OBJECT; in the *face* buffer of the
rasteriser -1 means "ground".

Tuning (from the world's own statistics only — ``python -m lif.world_measure``,
never from a model): building heights, tree cover (street trees over the parking
strips, crowns 4-7 m up), formation spacing and the visibility thresholds were swept
on seed 0, scenes 0-15 (2 frames each), aiming at a peer-only share of 0.25-0.33 with
few cars invisible to all. Held out (seed 1, scenes 0-3, 20 frames): peer-only 0.304,
ego-visible 0.590, invisible 0.106, 169 cars per ego range; median car length 26 px at
0-40 m, 15.5 px at 80-120 m, 9 px beyond 160 m at 800 x 450 (half that at 400 x 225).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields

import cv2
import numpy as np
from numpy.typing import NDArray

from lifcore.camera import Camera
from lifcore.rotations import euler_zyx_to_matrix, rot_z
from lifcore.transforms import invert_transform, make_transform
from lifcore.uav3d.records import CAMERA_NAMES
from lifcore.uav3d.rig import NATIVE_SIZE_PX, uav_cameras
from sim_link.world import ground as gnd
from sim_link.world.mesh import FaceSet, concat_facesets, prisms_faceset, rect_xy
from sim_link.world.raster import rasterize
from sim_link.world.synth_frame import SynthFrame, SynthUav
from sim_link.world.town import Solids, Town, build_town

F64 = NDArray[np.float64]

OBJ_BUILDING, OBJ_CANOPY, OBJ_TRUNK = -1, -2, -3
NO_OBJECT = -1000  # ground in an object-id buffer
FRAME_DT_US = 500_000  # 2 Hz keyframes
SCENE_EPOCH_US = 1_700_000_000_000_000
CAR_CATEGORY = "vehicle.car"

_FORMATIONS = {
    # (along-track, cross-track) in units of the spacing; UAV 0 first
    "cross": [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)],
    "line": [(0, 0), (0, 1), (0, -1), (0, 2), (0, -2)],
    "vee": [(0, 0), (-0.8, 0.8), (-0.8, -0.8), (-1.6, 1.6), (-1.6, -1.6)],
    "box": [(0, 0), (0.8, 0.8), (0.8, -0.8), (-0.8, 0.8), (-0.8, -0.8)],
    "column": [(0, 0), (1, 0), (-1, 0), (2, 0), (-2, 0)],
}


@dataclass(frozen=True)
class WorldConfig:
    """Everything that shapes a scene. Defaults were tuned from the world's own statistics."""

    n_uavs: int = 5
    altitude_range_m: tuple[float, float] = (55.0, 75.0)
    uav_speed_range_mps: tuple[float, float] = (5.0, 10.0)
    formation_spacing_range_m: tuple[float, float] = (45.0, 75.0)
    formations: tuple[str, ...] = ("cross", "line", "vee", "box", "column")
    side_pitch_deg: float = 45.0
    attitude_jitter_deg: float = 0.7  # sigma of roll / pitch / yaw jitter, clipped at 2 deg
    # town
    town_margin_m: float = 420.0
    car_margin_m: float = 250.0
    block_pitch_range_m: tuple[float, float] = (60.0, 100.0)
    block_kind_p: tuple[float, ...] = (0.5, 0.15, 0.12, 0.13, 0.1)  # dense, houses, park, lot, plaza
    building_height_range_m: tuple[float, float] = (8.0, 30.0)
    building_max_m: float = 48.0
    tower_prob: float = 0.25
    canopy_radius_range_m: tuple[float, float] = (3.0, 5.5)
    canopy_base_range_m: tuple[float, float] = (4.0, 7.0)  # crown base height above the ground
    street_tree_prob: float = 0.9
    street_tree_spacing_m: tuple[float, float] = (8.0, 14.0)
    park_tree_density_per_m2: float = 0.006
    far_tree_factor: float = 0.3  # street trees beyond the car area are scenery: fewer
    yard_tree_prob: float = 0.5
    lot_tree_prob: float = 0.3
    parking_road_prob: float = 0.6
    parked_occupancy: float = 0.3
    lot_occupancy: float = 0.5
    car_speed_range_mps: tuple[float, float] = (6.0, 13.0)
    car_gap_min_m: float = 6.0
    car_gap_mean_m: float = 35.0
    # rendering
    ground_res_m: float = 0.15
    coarse_res_m: float = 0.6
    shadows: bool = True
    sensor_noise: bool = True
    # visibility rule (native 800 x 450 pixels)
    min_visible_px: int = 30
    min_visible_fraction: float = 0.3

    def __post_init__(self) -> None:
        if self.n_uavs < 1 or self.n_uavs > 5:
            raise ValueError(f"WorldConfig.n_uavs must be 1..5, got {self.n_uavs}")
        lo, hi = self.altitude_range_m
        if not (0 < lo <= hi):
            raise ValueError(f"WorldConfig.altitude_range_m must be 0 < lo <= hi, got {self.altitude_range_m}")
        if self.building_max_m >= lo:
            raise ValueError(f"buildings ({self.building_max_m} m) must stay below the UAVs ({lo} m)")
        unknown = set(self.formations) - set(_FORMATIONS)
        if unknown:
            raise ValueError(f"unknown formations {sorted(unknown)}; known: {sorted(_FORMATIONS)}")
        if len(self.block_kind_p) != 5:
            raise ValueError("block_kind_p needs 5 weights: dense, houses, park, lot, plaza")

    def replace(self, **kw) -> WorldConfig:
        names = {f.name for f in fields(self)}
        bad = set(kw) - names
        if bad:
            raise ValueError(f"unknown WorldConfig fields {sorted(bad)}")
        return WorldConfig(**{**{n: getattr(self, n) for n in names}, **kw})


@dataclass(frozen=True)
class Lighting:
    sun_dir: F64  # unit vector towards the sun, world
    ambient: float
    diffuse: float
    gain_bgr: F64  # exposure x white balance
    noise_sigma: float
    blur: bool

    def shade(self, normals: F64, lit: NDArray[np.bool_] | None = None) -> F64:
        """Sky + Lambert sun term per face normal (F, 3) -> (F,); faces with lit False get the sky only."""
        sky = self.ambient * (0.7 + 0.3 * np.clip(normals[:, 2], 0, 1))
        sun = self.diffuse * np.clip(normals @ self.sun_dir, 0, None)
        return sky + (sun if lit is None else sun * lit)

    @property
    def ground_shade(self) -> float:
        return float(self.ambient + self.diffuse * max(self.sun_dir[2], 0.0))

    @property
    def shadow_factor(self) -> float:
        return float(self.ambient / self.ground_shade)


def draw_lighting(rng: np.random.Generator, cfg: WorldConfig) -> Lighting:
    elev = np.deg2rad(rng.uniform(25, 70))
    az = rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    ambient = rng.uniform(0.35, 0.55)
    diffuse = (1.05 - ambient) / max(np.sin(elev), 0.4)
    gain = rng.uniform(0.85, 1.15) * (1.0 + rng.normal(0, 0.04, 3))
    noise = rng.uniform(1.0, 5.0) if cfg.sensor_noise else 0.0
    blur = bool(cfg.sensor_noise and rng.random() < 0.3)
    return Lighting(sun, float(ambient), float(diffuse), gain, float(noise), blur)


def _scene_rng(seed: int, scene_index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(scene_index), stream]))


def car_faceset(boxes_world: F64, colours: F64, obj: NDArray[np.integer]) -> FaceSet:
    """Body box + cabin with sloped windscreen (the front/back cue) for each car box."""
    b = np.asarray(boxes_world, np.float64).reshape(-1, 7)
    if b.shape[0] == 0:
        return concat_facesets([])
    L, W, H, yaw = b[:, 3], b[:, 4], b[:, 5], b[:, 6]
    z_bot = b[:, 2] - H / 2
    hb = 0.55 * H
    body = rect_xy(b[:, :2], L, W, yaw)
    # cabin: bottom from -0.40 L to +0.22 L, roof from -0.30 L to +0.02 L (long windscreen at the front)
    cab_bot = rect_xy(b[:, :2], 0.62 * L, 0.94 * W, yaw, offset_x=-0.09 * L)
    cab_top = rect_xy(b[:, :2], 0.32 * L, 0.80 * W, yaw, offset_x=-0.14 * L)
    col = np.asarray(colours, np.float64)
    # rect_xy edge order: 0 left side, 1 rear, 2 right side, 3 front; then top, bottom
    body_c = np.stack([col, col * 0.9, col, col * 0.55, col, col], axis=1)
    glass_side = np.broadcast_to(np.array([58, 52, 48.0]), col.shape)
    glass_rear = np.broadcast_to(np.array([66, 60, 56.0]), col.shape)
    windscreen = np.broadcast_to(np.array([52, 38, 30.0]), col.shape)
    cab_c = np.stack([glass_side, glass_rear, glass_side, windscreen, col * 0.92, col], axis=1)
    obj = np.asarray(obj, np.int32)
    return concat_facesets([
        prisms_faceset(body, body, z_bot, z_bot + hb, obj, body_c),
        prisms_faceset(cab_bot, cab_top, z_bot + hb, z_bot + H, obj, cab_c),
    ])


def _solids_faceset(s: Solids, obj: int, R2: F64, n: int) -> FaceSet:
    if len(s) == 0:
        return concat_facesets([])
    bot = np.stack(s.bottom_xy) @ R2.T
    top = np.stack(s.top_xy) @ R2.T
    return prisms_faceset(bot, top, np.array(s.z0), np.array(s.z1), np.full(len(s), obj), np.stack(s.colour))


def _grid_to_world_boxes(boxes_g: F64, alpha: float) -> F64:
    out = boxes_g.copy()
    c, s = np.cos(alpha), np.sin(alpha)
    out[:, 0] = c * boxes_g[:, 0] - s * boxes_g[:, 1]
    out[:, 1] = s * boxes_g[:, 0] + c * boxes_g[:, 1]
    out[:, 6] = (boxes_g[:, 6] + alpha + np.pi) % (2 * np.pi) - np.pi
    return out


def _solid_shadows(s: Solids, sun_dir: F64) -> list[F64]:
    """Ground shadows (z = 0) of prisms as convex hulls of their projected end polygons (grid xy)."""
    out = []
    for bot, top, z0, z1 in zip(s.bottom_xy, s.top_xy, s.z0, s.z1, strict=True):
        pts = np.concatenate([bot - z0 / sun_dir[2] * sun_dir[:2], top - z1 / sun_dir[2] * sun_dir[:2]])
        out.append(cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64))
    return out


# the scene length a town and a flight are planned for (UAV3D: 20 keyframes at 2 Hz); a
# shorter scene is the start of the full one
SCENE_FRAMES = 20


class SceneWorld:
    """One scene's world, deterministic in (seed, scene_index): town, traffic, flight, light.

    :func:`generate_scene` builds one and reads frames from it; tests and tools may
    build their own to inspect what a frame was made of (``boxes_at(k)``,
    ``faces_at(k, boxes)``, ``ground()``, ``cars_lit(boxes)``, ``light``,
    ``world_from_body[k, u]``).
    """

    def __init__(self, scene_index: int, seed: int, n_frames: int, cfg: WorldConfig):
        n_frames = max(n_frames, SCENE_FRAMES)  # plan the full scene whatever is asked
        self.cfg = cfg
        rng = _scene_rng(seed, scene_index, 0)
        self.seed, self.scene_index = seed, scene_index
        dt_s = FRAME_DT_US / 1e6
        T = (n_frames - 1) * dt_s
        self.alpha = float(rng.uniform(-np.pi, np.pi))  # world_from_grid rotation
        speed = rng.uniform(*cfg.uav_speed_range_mps)
        spacing = rng.uniform(*cfg.formation_spacing_range_m)
        pattern = _FORMATIONS[str(rng.choice(list(cfg.formations)))][: cfg.n_uavs]
        offs = np.array(pattern, np.float64) * spacing + rng.uniform(-0.15, 0.15, (cfg.n_uavs, 2)) * spacing
        offs[0] = 0.0
        x_start = rng.uniform(-30, 30)
        path_x = (x_start + offs[:, 0].min() - 20, x_start + speed * T + offs[:, 0].max() + 20)
        self.town: Town = build_town(rng, cfg, path_x, n_frames, dt_s)
        self.light = draw_lighting(rng, cfg)
        # flight: formation along the main road (grid +x, y = 0), heading along the flight
        alt = rng.uniform(*cfg.altitude_range_m, cfg.n_uavs)
        drift_phase = rng.uniform(0, 2 * np.pi, cfg.n_uavs)
        self.world_from_body = np.zeros((n_frames, cfg.n_uavs, 4, 4))
        jit = np.deg2rad(np.clip(rng.normal(0, cfg.attitude_jitter_deg, (n_frames, cfg.n_uavs, 3)), -2.0, 2.0))
        c, s = np.cos(self.alpha), np.sin(self.alpha)
        for k in range(n_frames):
            t = k * dt_s
            for u in range(cfg.n_uavs):
                gx, gy = x_start + speed * t + offs[u, 0], offs[u, 1]
                z = float(np.clip(alt[u] + 0.8 * np.sin(0.3 * t + drift_phase[u]), *cfg.altitude_range_m))
                R = rot_z(self.alpha) @ euler_zyx_to_matrix(jit[k, u, 0], jit[k, u, 1], jit[k, u, 2])
                self.world_from_body[k, u] = make_transform(R, [c * gx - s * gy, s * gx + c * gy, z])
        # static solids in the world frame
        R2 = np.array([[c, -s], [s, c]])
        t = self.town
        self.parked_world = _grid_to_world_boxes(t.parked, self.alpha)
        self.moving_start_world = _grid_to_world_boxes(t.moving_start, self.alpha)
        self.moving_vel_world = t.moving_vel @ R2.T
        n_parked = len(self.parked_world)
        self.n_cars = n_parked + len(self.moving_start_world)
        self.car_colours = np.concatenate([t.parked_colour, t.moving_colour]).reshape(-1, 3)
        self.static = concat_facesets([
            _solids_faceset(t.buildings, OBJ_BUILDING, R2, 4),
            _solids_faceset(t.canopies, OBJ_CANOPY, R2, 8),
            _solids_faceset(t.trunks, OBJ_TRUNK, R2, 4),
            car_faceset(self.parked_world, t.parked_colour, np.arange(n_parked)),
        ])
        self._ground: GroundModel | None = None
        self._shadow_key: int | None = None
        self._shadow: tuple[F64, NDArray[np.int64]] = (np.zeros((0, 2)), np.zeros(0, np.int64))
        self._cache_key: int | None = None
        self._cache_fids: list[NDArray[np.int32]] | None = None

    # -- per frame -------------------------------------------------------------------
    def boxes_at(self, k: int) -> F64:
        t = k * FRAME_DT_US / 1e6
        mv = self.moving_start_world.copy()
        mv[:, :2] += t * self.moving_vel_world
        return np.concatenate([self.parked_world, mv]).reshape(-1, 7)

    def moving_shadows(self, k: int, moving: FaceSet) -> tuple[F64, NDArray[np.int64]]:
        """Shadow hull points (world xy, z = 0) of frame k's moving cars, concatenated, and hull starts."""
        if self._shadow_key != k:
            hulls = _car_shadows(moving, self.light.sun_dir)
            if hulls:
                starts = np.cumsum([0] + [len(h) for h in hulls[:-1]]).astype(np.int64)
                self._shadow = (np.concatenate(hulls), starts)
            else:
                self._shadow = (np.zeros((0, 2)), np.zeros(0, np.int64))
            self._shadow_key = k
        return self._shadow

    def faces_at(self, k: int, boxes: F64) -> tuple[FaceSet, FaceSet]:
        n_parked = len(self.parked_world)
        moving = car_faceset(boxes[n_parked:], self.town.moving_colour, np.arange(n_parked, self.n_cars))
        return concat_facesets([self.static, moving]), moving

    # -- ground ----------------------------------------------------------------------
    def ground(self) -> GroundModel:
        """The scene's ground textures (built on the first render: stats-only users never pay for them)."""
        if self._ground is None:
            rng = _scene_rng(self.seed, self.scene_index, 1)
            t = self.town
            sun_g = rot_z(-self.alpha) @ self.light.sun_dir  # grid = R^T world
            shadows: list[F64] = []
            if self.cfg.shadows:
                shadows = _solid_shadows(t.buildings, sun_g) + _solid_shadows(t.canopies, sun_g)
                if len(t.parked):
                    shadows += _car_shadows(car_faceset(t.parked, t.parked_colour, np.arange(len(t.parked))), sun_g)
            x0, y0, x1, y1 = t.extent
            m = 250.0
            lv = []
            for (ax0, ay0, ax1, ay1), res, fine in (
                ((x0 - m, y0 - m, x1 + m, y1 + m), self.cfg.coarse_res_m, False),
                ((x0 + self.cfg.town_margin_m - self.cfg.car_margin_m - 40, -self.cfg.car_margin_m - 40,
                  x1 - self.cfg.town_margin_m + self.cfg.car_margin_m + 40, self.cfg.car_margin_m + 40),
                 self.cfg.ground_res_m, True),
            ):
                g, shape = gnd.make_level(ax0, ay0, ax1, ay1, res)
                img, mask = gnd.draw_town(t, g, shape, rng, shadows, self.light.shadow_factor, fine)
                lv.append(gnd.TextureLevel(img, g, mask if fine else None))
            c, s = np.cos(self.alpha), np.sin(self.alpha)
            self._ground = GroundModel(tuple(lv), np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
        return self._ground

    def cars_lit(self, boxes_world: F64) -> NDArray[np.bool_]:
        """(N,) False for cars standing in a baked static shadow (building / tree / parked car)."""
        if not self.cfg.shadows:
            return np.ones(len(boxes_world), bool)
        c, s = np.cos(self.alpha), np.sin(self.alpha)
        xy_g = boxes_world[:, :2] @ np.array([[c, -s], [s, c]])  # grid = R^T world
        return ~self.ground().levels[-1].in_shadow(xy_g)


def _car_shadows(fs: FaceSet, sun_dir: F64) -> list[F64]:
    """Shadow hulls of cars: body and cabin faces of car i are grouped by obj id."""
    out = []
    if fs.n_faces == 0:
        return out
    v = fs.verts_world
    proj = v[:, :2] - v[:, 2:3] / sun_dir[2] * sun_dir[:2]
    order = np.argsort(fs.obj, kind="stable")
    objs = fs.obj[order]
    starts = np.flatnonzero(np.r_[True, objs[1:] != objs[:-1]])
    ends = np.r_[starts[1:], len(objs)]
    for a, b in zip(starts, ends, strict=True):
        idx = np.unique(fs.faces[order[a:b]])
        out.append(cv2.convexHull(proj[idx].astype(np.float32)).reshape(-1, 2).astype(np.float64))
    return out


@dataclass(frozen=True)
class GroundModel:
    """Ground texture levels (coarse first; later ones overwrite where they have texels)."""

    levels: tuple[gnd.TextureLevel, ...]
    world_from_grid_plane: F64  # 3x3 on z = 0: grid (x, y, 1) -> world (x, y, 1)


def face_colours(fs: FaceSet, light: Lighting, lit: NDArray[np.bool_] | None = None) -> NDArray[np.float32]:
    """Shaded face colours before sensor noise, (F, 3) float32 BGR (round + clip to get the pixels)."""
    return (fs.albedo * light.shade(fs.normals, lit)[:, None] * light.gain_bgr[None]).astype(np.float32)


def render_image(
    fs: FaceSet,
    cam: Camera,
    light: Lighting,
    ground: GroundModel,
    *,
    fid: NDArray[np.int32] | None = None,
    lit: NDArray[np.bool_] | None = None,
    shadow_hulls: tuple[F64, NDArray[np.int64]] | None = None,
    noise_rng: np.random.Generator | None = None,
    blur: bool = False,
) -> NDArray[np.uint8]:
    """One BGR image: ground warped by the exact plane homography, z-buffered solids, shadows, noise.

    fid: the face buffer if already rasterised at this camera's size; lit: per-face
    sun flag (see :func:`face_colours`); shadow_hulls: (points (P, 2) world xy on z = 0,
    start index of each convex hull) of shadows drawn on visible ground only.
    """
    W, H = cam.width_px, cam.height_px
    if fid is None:
        fid, _ = rasterize(fs, cam.K, cam.world_from_cam, W, H)
    cam_from_world = invert_transform(cam.world_from_cam)
    # plane z = 0: image ~ K [r1 r2 t] (x, y, 1)
    image_from_grid = cam.K @ cam_from_world[:3, [0, 1, 3]] @ ground.world_from_grid_plane
    img = gnd.warp_level(ground.levels[0], image_from_grid, W, H, None)
    for level in ground.levels[1:]:
        gnd.warp_level(level, image_from_grid, W, H, img)
    out = img.astype(np.float32) * (np.float32(light.ground_shade) * light.gain_bgr.astype(np.float32))
    on_ground = fid < 0
    if shadow_hulls is not None and len(shadow_hulls[0]):
        pts, starts = shadow_hulls
        mask = np.zeros((H, W), np.uint8)
        uv, z = cam.project(np.concatenate([pts, np.zeros((len(pts), 1))], axis=1))
        ends = np.r_[starts[1:], len(pts)]
        ok_pt = (z > 0.5) & np.isfinite(uv).all(axis=1)
        inx = (uv[:, 0] > -1) & (uv[:, 0] < W) & (uv[:, 1] > -1) & (uv[:, 1] < H) & ok_pt
        sel = np.logical_and.reduceat(ok_pt, starts) & np.logical_or.reduceat(inx, starts)
        for a, b in zip(starts[sel], ends[sel], strict=True):
            cv2.fillConvexPoly(mask, np.round(uv[a:b] * 8).astype(np.int32), 1, lineType=cv2.LINE_8, shift=3)
        out[(mask > 0) & on_ground] *= np.float32(light.shadow_factor)
    if fs.n_faces:
        cols = face_colours(fs, light, lit)
        obj_px = ~on_ground
        out[obj_px] = cols[fid[obj_px]]
    if blur:
        out = cv2.GaussianBlur(out, (3, 3), 0.7)
    if noise_rng is not None and light.noise_sigma > 0:
        out += noise_rng.standard_normal(out.shape, dtype=np.float32) * np.float32(light.noise_sigma)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _hull_area_in_image(uv: F64, W: int, H: int) -> float:
    hull = cv2.convexHull(uv.astype(np.float32))
    rect = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]], np.float32)
    area, _ = cv2.intersectConvexConvex(hull, rect)
    return float(area)


def object_id_buffer(fs: FaceSet, fid: NDArray[np.int32]) -> NDArray[np.int32]:
    """Object ids (H, W) from a face buffer: car row >= 0, OBJ_* < 0 for occluders, NO_OBJECT for ground."""
    return np.where(fid >= 0, fs.obj[np.maximum(fid, 0)], NO_OBJECT).astype(np.int32)


def camera_visibility(fs: FaceSet, boxes: F64, cam: Camera, cfg: WorldConfig) -> tuple[
        NDArray[np.bool_], NDArray[np.int32], NDArray[np.int32]]:
    """(visible (N,), visible_px (N,), face buffer (H, W)) for one camera at its own size.

    The rule (module docstring): centre in the image and showing this car in the id
    buffer, at least ``min_visible_px`` pixels, and at least ``min_visible_fraction``
    of the car's unoccluded in-image footprint.
    """
    N = boxes.shape[0]
    W, H = cam.width_px, cam.height_px
    fid, _ = rasterize(fs, cam.K, cam.world_from_cam, W, H)
    obj_buf = object_id_buffer(fs, fid)
    obj = obj_buf[obj_buf >= 0]
    vis_px = np.bincount(obj, minlength=N)[:N].astype(np.int32)
    visible = np.zeros(N, bool)
    cand = np.flatnonzero(vis_px >= cfg.min_visible_px)
    if cand.size == 0:
        return visible, vis_px, fid
    uv_c, z_c = cam.project(boxes[cand, :3])
    col, row = np.round(uv_c[:, 0]).astype(np.int64), np.round(uv_c[:, 1]).astype(np.int64)
    inside = (z_c > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    cand, col, row = cand[inside], col[inside], row[inside]
    cand = cand[obj_buf[row, col] == cand]  # the centre pixel shows this very car
    if cand.size == 0:
        return visible, vis_px, fid
    uv, z = cam.project(_car_hull_points(boxes[cand]))
    for i, n in enumerate(cand):
        # a car whose centre is in view lies wholly in front of these cameras (they are
        # far above the cars), so the hull of its projected vertices is its footprint
        area = _hull_area_in_image(uv[i], W, H) if np.all(z[i] > 0.05) else float(vis_px[n])
        visible[n] = vis_px[n] >= cfg.min_visible_fraction * area
    return visible, vis_px, fid


def _car_hull_points(b: F64) -> F64:
    """Body bottom corners + body top + roof corners: the car's silhouette hull points (n, 12, 3)."""
    L, W, H, yaw = b[:, 3], b[:, 4], b[:, 5], b[:, 6]
    z0 = b[:, 2] - H / 2
    body = rect_xy(b[:, :2], L, W, yaw)
    roof = rect_xy(b[:, :2], 0.32 * L, 0.80 * W, yaw, offset_x=-0.14 * L)
    pts = []
    for xy, z in ((body, z0), (body, z0 + 0.55 * H), (roof, z0 + H)):
        pts.append(np.concatenate([xy, np.broadcast_to(z[:, None, None], (len(b), 4, 1))], axis=-1))
    return np.concatenate(pts, axis=1)



def generate_scene(
    scene_index: int,
    seed: int,
    n_frames: int = 20,
    image_size: tuple[int, int] = NATIVE_SIZE_PX,
    config: WorldConfig | None = None,
) -> Iterator[SynthFrame]:
    """Yield the keyframes of one synthetic scene.

    ``image_size`` = (width, height) of the rendered images; the cameras in each
    SynthUav are calibrated for that size (K scaled from the native 800 x 450 with
    ``scale_intrinsics``). ``visible`` / ``visible_px`` are always counted at native size.
    Images render lazily through ``SynthUav.render``. A scene is planned for at least
    :data:`SCENE_FRAMES` keyframes, so a shorter request yields the first frames of the
    same scene (a 4-frame preview shows the world of the full 20-frame scene).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    w, h = int(image_size[0]), int(image_size[1])
    if w < 8 or h < 8:
        raise ValueError(f"image_size must be at least 8 x 8, got {image_size}")
    cfg = config or WorldConfig()
    state = SceneWorld(scene_index, seed, n_frames, cfg)
    native = (w, h) == NATIVE_SIZE_PX
    for k in range(n_frames):
        boxes = state.boxes_at(k)
        fs, _ = state.faces_at(k, boxes)
        N = boxes.shape[0]
        visible = np.zeros((N, cfg.n_uavs, len(CAMERA_NAMES)), bool)
        visible_px = np.zeros((N, cfg.n_uavs, len(CAMERA_NAMES)), np.int32)
        fids: list[NDArray[np.int32]] = []
        uavs = []
        for u in range(cfg.n_uavs):
            wfb = state.world_from_body[k, u]
            native_cams = uav_cameras(wfb, NATIVE_SIZE_PX, cfg.side_pitch_deg)
            for c, cam in enumerate(native_cams):
                vis, px, fid = camera_visibility(fs, boxes, cam, cfg)
                visible[:, u, c], visible_px[:, u, c] = vis, px
                if native:
                    fids.append(fid)
            cams = native_cams if native else uav_cameras(wfb, (w, h), cfg.side_pitch_deg)
            uavs.append(SynthUav(u, wfb.copy(), cams, _renderer(state, k, u, boxes.copy(), cams)))
        state._cache_key, state._cache_fids = (k, fids) if native else (None, None)
        yield SynthFrame(
            scene_index=scene_index,
            frame_index=k,
            timestamp_us=SCENE_EPOCH_US + scene_index * 3_600_000_000 + k * FRAME_DT_US,
            boxes_world=boxes,
            instance_ids=np.arange(N, dtype=np.int64),
            category_names=(CAR_CATEGORY,) * N,
            uavs=tuple(uavs),
            visible=visible,
            visible_px=visible_px,
        )


def _renderer(state: SceneWorld, k: int, u: int, boxes: F64, cams: tuple[Camera, ...]):
    """The lazy render of one UAV's 5 images; rebuilds the frame's faces so a kept frame stays small."""

    def render() -> tuple[NDArray[np.uint8], ...]:
        fs, moving = state.faces_at(k, boxes)
        ground = state.ground()
        lit_car = state.cars_lit(boxes)
        lit = np.where(fs.obj >= 0, lit_car[np.maximum(fs.obj, 0)], True)
        hulls = state.moving_shadows(k, moving) if state.cfg.shadows else None
        out = []
        for c, cam in enumerate(cams):
            fid = None
            if state._cache_key == k and state._cache_fids:
                fid = state._cache_fids[u * len(CAMERA_NAMES) + c]
            noise = None
            if state.cfg.sensor_noise:  # one stream per image: any render order gives the same pixels
                noise = _scene_rng(state.seed, state.scene_index, 1000 + (k * 8 + u) * 8 + c)
            out.append(render_image(fs, cam, state.light, ground, fid=fid, lit=lit, shadow_hulls=hulls,
                                    noise_rng=noise, blur=state.light.blur))
        return tuple(out)

    return render
