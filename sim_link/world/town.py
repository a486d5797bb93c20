"""Procedural town: road grid, blocks, buildings, trees, parked and moving cars.

Everything here lives in the *grid frame* (g): right-handed, metres, z up, roads
parallel to its x and y axes, the formation's main road along +x at y = 0. The scene
rotates the grid into the world by a random angle (``world_from_grid``) so car and
UAV headings are not tied to the world axes.

Traffic drives on the right: on a road along +x the +x lanes are at y < centre.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

LANE_W_M = 3.5
PARK_W_M = 2.4
SIDEWALK_W_M = 3.0


@dataclass(frozen=True)
class Road:
    axis: int  # 0: along grid x (centre is a y), 1: along grid y (centre is an x)
    center_m: float
    lanes_each_way: int
    parking: bool

    @property
    def half_carriage_m(self) -> float:
        return self.lanes_each_way * LANE_W_M + (PARK_W_M if self.parking else 0.0)

    @property
    def half_width_m(self) -> float:
        return self.half_carriage_m + SIDEWALK_W_M


@dataclass(frozen=True)
class Block:
    x0: float
    y0: float
    x1: float
    y1: float
    kind: str  # "dense", "houses", "park", "lot", "plaza"


@dataclass
class Solids:
    """Prisms to mesh later (grid frame): one row per solid."""

    bottom_xy: list[F64] = field(default_factory=list)  # each (n, 2)
    top_xy: list[F64] = field(default_factory=list)
    z0: list[float] = field(default_factory=list)
    z1: list[float] = field(default_factory=list)
    colour: list[F64] = field(default_factory=list)  # (n + 2, 3) BGR per face

    def add(self, bottom: F64, top: F64, z0: float, z1: float, colour: F64) -> None:
        self.bottom_xy.append(bottom)
        self.top_xy.append(top)
        self.z0.append(z0)
        self.z1.append(z1)
        self.colour.append(colour)

    def __len__(self) -> int:
        return len(self.z0)


@dataclass
class Town:
    extent: tuple[float, float, float, float]  # x0, y0, x1, y1 of the built area (grid)
    roads: list[Road]
    blocks: list[Block]
    buildings: Solids  # 4-gon prisms
    canopies: Solids  # 8-gon prisms
    trunks: Solids  # 4-gon prisms
    lot_bays: list[tuple[F64, F64]]  # painted bay lines (segment ends, grid xy)
    parked: F64  # (P, 7) boxes in the grid frame (geometric centre)
    parked_colour: F64  # (P, 3) BGR body colours
    moving_start: F64  # (M, 7) boxes at t = 0, grid frame
    moving_vel: F64  # (M, 2) grid-frame velocity m/s (along the lane)
    moving_colour: F64  # (M, 3)


CAR_PALETTE_BGR = np.array(
    [
        [228, 228, 228],  # white
        [32, 32, 34],  # black
        [172, 172, 170],  # silver
        [108, 110, 112],  # grey
        [40, 40, 185],  # red
        [150, 75, 30],  # blue
        [85, 40, 20],  # dark blue
        [60, 110, 45],  # green
        [40, 185, 220],  # yellow
        [150, 180, 205],  # beige
        [30, 90, 200],  # orange
    ],
    dtype=np.float64,
)
CAR_COLOUR_P = np.array([0.22, 0.18, 0.14, 0.12, 0.08, 0.07, 0.05, 0.04, 0.03, 0.04, 0.03])
WALL_PALETTE_BGR = np.array(
    [[170, 182, 192], [125, 132, 140], [70, 92, 150], [205, 205, 208], [150, 162, 172], [105, 118, 160],
     [95, 100, 104]],
    dtype=np.float64,
)
ROOF_PALETTE_BGR = np.array([[95, 98, 100], [120, 122, 124], [70, 75, 85], [140, 140, 135], [60, 80, 120]], np.float64)


def road_positions(rng: np.random.Generator, lo: float, hi: float, pitch: tuple[float, float]) -> list[float]:
    """Road centres from 0 outwards in both directions, random pitch, covering [lo, hi]."""
    out = [0.0]
    p = 0.0
    while p < hi:
        p += rng.uniform(*pitch)
        out.append(p)
    p = 0.0
    while p > lo:
        p -= rng.uniform(*pitch)
        out.append(p)
    return sorted(out)


def _face_colours(wall: F64, roof: F64, n: int) -> F64:
    return np.concatenate([np.repeat(wall[None], n, axis=0), roof[None], roof[None]])


def _rect(x0: float, y0: float, x1: float, y1: float) -> F64:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)  # CCW


def _split(rng: np.random.Generator, a: float, b: float, min_len: float, max_len: float) -> list[tuple[float, float]]:
    """Split [a, b] into pieces of roughly [min_len, max_len]."""
    n = max(1, round((b - a) / rng.uniform(min_len, max_len)))
    cuts = np.sort(rng.uniform(0.25, 0.75, n - 1) / n + np.arange(1, n) / n) if n > 1 else np.zeros(0)
    edges = [a, *(a + (b - a) * cuts), b]
    return list(itertools.pairwise(edges))


def build_town(rng: np.random.Generator, cfg, path_x: tuple[float, float], n_frames: int, dt_s: float) -> Town:
    """Lay out roads, blocks, buildings, trees and cars around the formation path (grid frame).

    The steps in order (each draws from ``rng`` in turn, so a seed gives one town): the road grid, the blocks
    between its roads, what stands on each block, the kerbs of each road (street trees, parked cars), the
    moving cars, the car colours.
    """
    extent, roads = _road_grid(rng, cfg, path_x)
    xroads = [r for r in roads if r.axis == 0]
    yroads = [r for r in roads if r.axis == 1]
    blocks = _blocks(rng, cfg, xroads, yroads)
    site = _Site(rng, cfg)
    for b in blocks:
        site.fill_block(b)
    for r in roads:
        site.line_kerbs(r, yroads if r.axis == 0 else xroads, extent, path_x)
    parked = _in_region(_boxes_from_rows(site.parked), path_x, cfg.car_margin_m)
    moving, vel = _moving_cars(rng, cfg, roads, xroads, yroads, path_x, n_frames, dt_s)
    parked_colour = _car_colours(rng, len(parked))
    return Town(
        extent=extent, roads=roads, blocks=blocks, buildings=site.buildings, canopies=site.canopies,
        trunks=site.trunks, lot_bays=site.lot_bays, parked=parked, parked_colour=parked_colour,
        moving_start=moving, moving_vel=vel, moving_colour=_car_colours(rng, len(moving)),
    )


def _road_grid(rng: np.random.Generator, cfg, path_x: tuple[float, float]
               ) -> tuple[tuple[float, float, float, float], list[Road]]:
    """The built area (x0, y0, x1, y1) around the path and its roads: those along x (the main road at y = 0,
    always two lanes each way), then those along y (shifted together by up to 20 m)."""
    bx0, bx1 = path_x[0] - cfg.town_margin_m, path_x[1] + cfg.town_margin_m
    by0, by1 = -cfg.town_margin_m, cfg.town_margin_m
    xs = road_positions(rng, bx0, bx1, cfg.block_pitch_range_m)
    ys = road_positions(rng, by0, by1, cfg.block_pitch_range_m)
    x_off = rng.uniform(-20, 20)
    xs = [x + x_off for x in xs]
    roads: list[Road] = []
    for y in ys:
        main = y == 0.0
        roads.append(Road(0, y, 2 if (main or rng.random() < 0.25) else 1, bool(rng.random() < cfg.parking_road_prob)))
    for x in xs:
        roads.append(Road(1, x, 2 if rng.random() < 0.25 else 1, bool(rng.random() < cfg.parking_road_prob)))
    return (bx0, by0, bx1, by1), roads


def _blocks(rng: np.random.Generator, cfg, xroads: list[Road], yroads: list[Road]) -> list[Block]:
    """The blocks between neighbouring roads (inside their sidewalks), each of a random kind; slivers dropped."""
    kinds = np.array(["dense", "houses", "park", "lot", "plaza"])
    kind_p = np.asarray(cfg.block_kind_p, np.float64)
    kind_p = kind_p / kind_p.sum()
    blocks: list[Block] = []
    for ra, rb in itertools.pairwise(xroads):
        for ca, cb in itertools.pairwise(yroads):
            b = Block(ca.center_m + ca.half_width_m, ra.center_m + ra.half_width_m,
                      cb.center_m - cb.half_width_m, rb.center_m - rb.half_width_m, str(rng.choice(kinds, p=kind_p)))
            if b.x1 - b.x0 > 8 and b.y1 - b.y0 > 8:
                blocks.append(b)
    return blocks


@dataclass
class _Site:
    """What :func:`build_town` places on its blocks and kerbs, as it places it (grid frame)."""

    rng: np.random.Generator
    cfg: Any
    buildings: Solids = field(default_factory=Solids)
    canopies: Solids = field(default_factory=Solids)
    trunks: Solids = field(default_factory=Solids)
    lot_bays: list[tuple[F64, F64]] = field(default_factory=list)
    parked: list[list[float]] = field(default_factory=list)  # [x, y, z, l, w, h, yaw] rows

    def add_tree(self, x: float, y: float, r: float | None = None) -> None:
        """An octagonal canopy (radius ``r``, random if None) on a square trunk."""
        rng, cfg = self.rng, self.cfg
        r = rng.uniform(*cfg.canopy_radius_range_m) if r is None else r
        base = rng.uniform(*cfg.canopy_base_range_m)
        top = base + rng.uniform(1.0, 1.6) * r
        green = np.array([40, 105, 55]) * rng.uniform(0.75, 1.2) + rng.normal(0, 6, 3)
        rot = rng.uniform(0, np.pi / 4)
        c, s = np.cos(rot), np.sin(rot)
        unit = np.array([[c, -s], [s, c]]) @ _octagon().T
        ring = lambda k: (k * r * unit.T) + [x, y]  # noqa: E731
        self.canopies.add(ring(1.0), ring(0.6), base, top, _face_colours(green, green * 1.1, 8))
        tw = 0.35
        trunk = np.array([40, 62, 92], np.float64)
        sq = _rect(x - tw / 2, y - tw / 2, x + tw / 2, y + tw / 2)
        self.trunks.add(sq, sq, 0.0, base + 0.3, _face_colours(trunk, trunk, 4))

    def add_building(self, x0: float, y0: float, x1: float, y1: float, hmin: float, hmax: float) -> None:
        """A box on the footprint (now and then a tower), or a podium with a tower on it when tall and wide."""
        rng, cfg = self.rng, self.cfg
        h = float(np.clip(rng.uniform(hmin, hmax) * (1.6 if rng.random() < cfg.tower_prob else 1.0), 3.0,
                          cfg.building_max_m))
        wall = WALL_PALETTE_BGR[rng.integers(len(WALL_PALETTE_BGR))] * rng.uniform(0.85, 1.1)
        roof = ROOF_PALETTE_BGR[rng.integers(len(ROOF_PALETTE_BGR))] * rng.uniform(0.85, 1.15)
        fp = _rect(x0, y0, x1, y1)
        if h > 18 and rng.random() < 0.4 and min(x1 - x0, y1 - y0) > 14:
            # podium + tower: two convex solids
            hp = rng.uniform(4, 8)
            self.buildings.add(fp, fp, 0.0, hp, _face_colours(wall, roof, 4))
            m = rng.uniform(0.15, 0.3)
            dx, dy = (x1 - x0) * m, (y1 - y0) * m
            t = _rect(x0 + dx, y0 + dy, x1 - dx, y1 - dy)
            self.buildings.add(t, t, hp, h, _face_colours(wall * 0.95, roof, 4))
        else:
            self.buildings.add(fp, fp, 0.0, h, _face_colours(wall, roof, 4))

    def fill_block(self, b: Block) -> None:
        """What stands on a block of each kind: buildings, houses and yards, trees, a parking lot."""
        rng, cfg = self.rng, self.cfg
        if b.kind == "dense":
            for xa, xb in _split(rng, b.x0, b.x1, 18, 35):
                for ya, yb in _split(rng, b.y0, b.y1, 18, 35):
                    sb = rng.uniform(0.5, 3.0, 4)
                    if rng.random() < 0.1:  # an empty lot: a courtyard with a tree
                        self.add_tree((xa + xb) / 2, (ya + yb) / 2)
                        continue
                    self.add_building(xa + sb[0], ya + sb[1], xb - sb[2], yb - sb[3], *cfg.building_height_range_m)
        elif b.kind == "houses":
            for xa, xb in _split(rng, b.x0, b.x1, 14, 22):
                for ya, yb in _split(rng, b.y0, b.y1, 14, 22):
                    cx, cy = (xa + xb) / 2, (ya + yb) / 2
                    hw, hh = (xb - xa) * rng.uniform(0.25, 0.36), (yb - ya) * rng.uniform(0.25, 0.36)
                    self.add_building(cx - hw, cy - hh, cx + hw, cy + hh, 4.0, 9.0)
                    if rng.random() < cfg.yard_tree_prob:
                        self.add_tree(xa + 2.5 + rng.uniform(0, 2), yb - 2.5 - rng.uniform(0, 2), rng.uniform(2.0, 3.5))
        elif b.kind == "park":
            n = int((b.x1 - b.x0) * (b.y1 - b.y0) * cfg.park_tree_density_per_m2)
            for _ in range(n):
                self.add_tree(rng.uniform(b.x0 + 3, b.x1 - 3), rng.uniform(b.y0 + 3, b.y1 - 3))
        elif b.kind == "lot":
            _parking_lot(rng, cfg, b, self.parked, self.lot_bays, self.add_tree)
        elif b.kind == "plaza":
            for _ in range(int(rng.integers(2, 7))):
                self.add_tree(rng.uniform(b.x0 + 3, b.x1 - 3), rng.uniform(b.y0 + 3, b.y1 - 3))

    def line_kerbs(self, r: Road, cross: list[Road], extent: tuple[float, float, float, float],
                   path_x: tuple[float, float]) -> None:
        """Both kerbs of a road, side by side: street trees (fewer far from the path), then the cars parked on
        its parking strips (if it has them), none near a crossing road."""
        rng, cfg = self.rng, self.cfg
        bx0, by0, bx1, by1 = extent
        lo, hi = (bx0, bx1) if r.axis == 0 else (by0, by1)
        for side in (-1.0, 1.0):
            off = side * (r.half_carriage_m + 0.9)
            s = lo + rng.uniform(0, 10)
            while s < hi:
                far = abs(s if r.axis == 1 else r.center_m) > cfg.car_margin_m or not (
                    path_x[0] - cfg.car_margin_m < (s if r.axis == 0 else r.center_m) < path_x[1] + cfg.car_margin_m)
                p_tree = cfg.street_tree_prob * (cfg.far_tree_factor if far else 1.0)
                if not _near_crossing(s, cross, 4.0) and rng.random() < p_tree:
                    x, y = (s, r.center_m + off) if r.axis == 0 else (r.center_m + off, s)
                    self.add_tree(x, y)
                s += rng.uniform(*cfg.street_tree_spacing_m)
            if not r.parking:
                continue
            off = side * (r.lanes_each_way * LANE_W_M + PARK_W_M / 2)
            s = lo
            while s < hi:
                L = rng.uniform(4.2, 5.0)
                if not _near_crossing(s, cross, 6.0) and rng.random() < cfg.parked_occupancy:
                    yaw = (0.0 if side < 0 else np.pi) if r.axis == 0 else (np.pi / 2 if side > 0 else -np.pi / 2)
                    if rng.random() < 0.15:
                        yaw += np.pi  # parked against the flow now and then
                    yaw += rng.normal(0, np.deg2rad(2.0))
                    lat = rng.normal(0, 0.15)
                    x, y = (s, r.center_m + off + lat) if r.axis == 0 else (r.center_m + off + lat, s)
                    self.parked.append([x, y, *_car_size(rng, L), yaw])
                s += L + rng.uniform(1.0, 3.0)


def _octagon() -> F64:
    a = 2.0 * np.pi * (np.arange(8) + 0.5) / 8
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def _car_size(rng: np.random.Generator, length: float | None = None) -> list[float]:
    L = rng.uniform(4.2, 5.0) if length is None else length
    h = rng.uniform(1.4, 1.7)
    return [h / 2.0, L, rng.uniform(1.8, 2.1), h]


def _boxes_from_rows(rows: list[list[float]]) -> F64:
    return np.array(rows, np.float64).reshape(-1, 7)


def _car_colours(rng: np.random.Generator, n: int) -> F64:
    idx = rng.choice(len(CAR_PALETTE_BGR), size=n, p=CAR_COLOUR_P)
    return np.clip(CAR_PALETTE_BGR[idx] * rng.uniform(0.9, 1.08, (n, 1)) + rng.normal(0, 4, (n, 3)), 0, 255)


def _near_crossing(s: float, cross: list[Road], margin: float) -> bool:
    return any(abs(s - c.center_m) < c.half_carriage_m + margin for c in cross)


def _in_region(boxes: F64, path_x: tuple[float, float], margin: float) -> F64:
    keep = (boxes[:, 0] > path_x[0] - margin) & (boxes[:, 0] < path_x[1] + margin) & (np.abs(boxes[:, 1]) < margin)
    return boxes[keep]


def _parking_lot(rng, cfg, b: Block, parked: list, bays: list, add_tree) -> None:
    """Rows of perpendicular bays along the block's long axis, aisles between them, trees on islands."""
    along_x = (b.x1 - b.x0) >= (b.y1 - b.y0)
    a0, a1 = (b.x0, b.x1) if along_x else (b.y0, b.y1)
    c0, c1 = (b.y0, b.y1) if along_x else (b.x0, b.x1)
    bay_w, bay_l, aisle = 2.6, 5.2, 6.5
    c = c0 + 1.0
    row = 0
    while c + bay_l < c1 - 1.0:
        facing = 1.0 if row % 2 == 0 else -1.0  # cars point into the aisle side alternately
        s = a0 + 2.0
        while s + bay_w < a1 - 2.0:
            p0 = np.array([s, c]) if along_x else np.array([c, s])
            p1 = np.array([s, c + bay_l]) if along_x else np.array([c + bay_l, s])
            bays.append((p0, p1))
            if rng.random() < cfg.lot_occupancy:
                L = rng.uniform(4.2, 5.0)
                mid = c + bay_l / 2
                u = s + bay_w / 2 + rng.normal(0, 0.1)
                x, y = (u, mid) if along_x else (mid, u)
                yaw = (np.pi / 2 if along_x else 0.0) + (0.0 if facing > 0 else np.pi) + rng.normal(0, np.deg2rad(3))
                if rng.random() < 0.3:
                    yaw += np.pi
                parked.append([x, y, *_car_size(rng, L), yaw])
            elif rng.random() < cfg.lot_tree_prob:
                x, y = (s + bay_w / 2, c + bay_l / 2) if along_x else (c + bay_l / 2, s + bay_w / 2)
                add_tree(x, y, rng.uniform(2.5, 4.0))
            s += bay_w
        c += bay_l + (aisle if row % 2 == 0 else 0.6)
        row += 1


def _moving_cars(rng, cfg, roads, xroads, yroads, path_x, n_frames: int, dt_s: float) -> tuple[F64, F64]:
    """Cars on every lane near the path; same speed within a lane; crossing conflicts dropped."""
    T = (n_frames - 1) * dt_s
    lo_x, hi_x = path_x[0] - cfg.car_margin_m, path_x[1] + cfg.car_margin_m
    lo_y, hi_y = -cfg.car_margin_m, cfg.car_margin_m
    cands: list[tuple[list[float], list[float]]] = []
    for r in roads:
        for direction in (1.0, -1.0):
            for k in range(r.lanes_each_way):
                v = rng.uniform(*cfg.car_speed_range_mps) * direction
                off = (k + 0.5) * LANE_W_M
                if r.axis == 0:
                    lat = r.center_m - direction * off
                    lo, hi = lo_x, hi_x
                else:
                    lat = r.center_m + direction * off
                    lo, hi = lo_y, hi_y
                if not (lo_y - 10 < lat < hi_y + 10 if r.axis == 0 else lo_x - 10 < lat < hi_x + 10):
                    continue
                # start positions spread over the lane including the stretch cars drive in from
                s = lo - abs(v) * T + rng.uniform(0, 20)
                while s < hi + abs(v) * T:
                    L = rng.uniform(4.2, 5.0)
                    size = _car_size(rng, L)
                    if r.axis == 0:
                        yaw = 0.0 if direction > 0 else np.pi
                    else:
                        yaw = np.pi / 2 if direction > 0 else -np.pi / 2
                    x, y = (s, lat) if r.axis == 0 else (lat, s)
                    vel = [v, 0.0] if r.axis == 0 else [0.0, v]
                    cands.append(([x, y, *size, yaw], vel))
                    s += L + cfg.car_gap_min_m + rng.exponential(cfg.car_gap_mean_m)
    if not cands:
        return np.zeros((0, 7)), np.zeros((0, 2))
    boxes = np.array([c[0] for c in cands])
    vel = np.array([c[1] for c in cands])
    t = np.arange(n_frames) * dt_s
    xy = boxes[None, :, :2] + t[:, None, None] * vel[None]  # (T, M, 2)
    inside = ((xy[..., 0] > lo_x) & (xy[..., 0] < hi_x) & (np.abs(xy[..., 1]) < hi_y)).any(axis=0)
    boxes, vel, xy = boxes[inside], vel[inside], xy[:, inside]
    # half extents of the axis-aligned footprint (moving cars are aligned with the grid)
    along_x = np.abs(np.cos(boxes[:, 6])) > 0.5
    hx = np.where(along_x, boxes[:, 3], boxes[:, 4]) / 2 + 0.4
    hy = np.where(along_x, boxes[:, 4], boxes[:, 3]) / 2 + 0.4
    order = rng.permutation(len(boxes))
    accepted: list[int] = []
    for i in order:
        if accepted:
            a = np.array(accepted)
            dx = np.abs(xy[:, a, 0] - xy[:, i:i + 1, 0]) < hx[a] + hx[i]
            dy = np.abs(xy[:, a, 1] - xy[:, i:i + 1, 1]) < hy[a] + hy[i]
            if np.any(dx & dy):
                continue
        accepted.append(int(i))
    acc = np.sort(np.array(accepted, dtype=np.int64))
    return boxes[acc], vel[acc]
