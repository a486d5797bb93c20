"""World-frame aggregation at the ground station: merge every UAV's fused view, then track objects over time.

Everything here is in the **world frame** (local ENU around the geodetic origin, metres, z up; DESIGN.md §3).
Boxes are ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` (geometric centre, yaw radians counter-clockwise from +x),
scores ``(N,)``; times are Unix microseconds (``_us``).

Flow for one instant::

    UavFrame (one per UAV) --merge_views--> merged [(box, score, seen_by)] --Tracker.update--> [AggObject]

* :func:`merge_views` drops boxes under ``min_score`` and clusters all UAVs' boxes as
  :func:`lifcore.merge.weighted_merge` does (greedy distance gating around the best box, score-weighted
  fusion, in about O(n log n): thousands of boxes per instant at 100 UAVs), at most one box of each UAV per
  object; each merged object records the sysids of the UAVs whose boxes formed it.
* :class:`Tracker` keeps identities across instants: constant-velocity prediction of every moving track,
  greedy association by increasing predicted distance inside a gate, an exponential velocity filter,
  new tracks for unmatched detections (ids from 1, never reused) and an end for tracks missed too often.
  Its whole state is a plain JSON-able dict (:meth:`Tracker.state` / :meth:`Tracker.from_state`) so the
  station can persist it with each frame and resume after a crash.
* :class:`Aggregator` is the two steps together, one :class:`AggregatedFrame` per instant.

Gate (decided): a track predicted at ``p`` may take a detection within
``gate_m + speed_m_s * dt`` of ``p``, ``dt`` = seconds since the track's last detection. ``speed_m_s`` is
``speed_allowance_m_s`` (2 m/s: unmodelled acceleration) once the track has a velocity estimate, and
``new_track_speed_m_s`` (20 m/s, a fast urban car) while it has only one detection and so no velocity yet —
otherwise a car at 10 m/s seen every 0.5 s (5 m per frame) could never be picked up by its own track.
Tracks whose last detection is older than ``max_gap_s`` also end, so a long outage (station restart) does not
leave tracks with kilometre-wide gates.
"""

from __future__ import annotations

import base64
import binascii
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.boxes import BOX_DIM, YAW, as_boxes
from lifcore.merge import circle_nms, close_pairs, weighted_merge_flat

F64 = NDArray[np.float64]

# 2: the track table as columns, each the base64 of its little-endian bytes (a 200-UAV tracker, ~4,000 tracks, was
# 1.1 MB of JSON with a dict per track, 40-70 ms to write: longer than the station's idle time between instants);
# 1: a dict per track, still read (snapshots stored before)
STATE_VERSION = 2
# the numeric columns of a version-2 state: name, little-endian dtype, values per track
_STATE_COLUMNS = (("track_id", "<i8", 1), ("box_world", "<f8", BOX_DIM), ("score", "<f8", 1),
                  ("velocity_xy_m_s", "<f8", 2), ("t_us", "<i8", 1), ("age_frames", "<i8", 1), ("hits", "<i8", 1),
                  ("misses", "<i8", 1))
# the live page draws (and trails) objects from this score up, and the tracks are scored on those (lif gcs score);
# detection scoring keeps every score. 0.45: the best HOTA of 0.3 / 0.4 / 0.45 / 0.5 on val4 (README)
DISPLAY_MIN_SCORE = 0.45
STRONG_SCORE = 0.3  # the tracker's first association round takes detections and tracks from this score up
MOVING_M_S = 3.0  # a track this fast has a heading from its motion (velocity noise at 0.5 s keyframes: ~1 m/s)
MERGE_RADIUS_M = 2.0  # merge_views: centre distance under which boxes of different UAVs are one object
DUPLICATE_FACTOR = 0.5  # merge_views' soft-NMS: an object within the radius of a better one, its score times this
STILL_M_S = 2.5  # Tracker: slower tracks are predicted where they were (parked cars' jitter; 1.5 / 2.5 / 4 on val4)
SCORE_MEMORY = 0.3  # share of a track's previous score in its new one (Tracker; 0 / 0.3 / 0.5 probed on val4)
MergedBox = tuple[F64, float, tuple[int, ...]]  # (box_world (7,), score, seen_by sysids ascending)


def _readonly(a: F64) -> F64:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def _check_sysid(sysid: Any, what: str) -> int:
    if isinstance(sysid, bool) or not isinstance(sysid, int | np.integer) or not 1 <= int(sysid) <= 255:
        raise ValueError(f"{what} must be a MAVLink system id in 1..255, got {sysid!r}")
    return int(sysid)


def _check_time_us(t_us: Any, what: str) -> int:
    if isinstance(t_us, bool) or not isinstance(t_us, int | np.integer) or int(t_us) < 0:
        raise ValueError(f"{what} must be a non-negative integer (Unix microseconds), got {t_us!r}")
    return int(t_us)


def _one_box(box: ArrayLike, what: str) -> F64:
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (BOX_DIM,):
        raise ValueError(f"{what} must have shape (7,) [x, y, z, l, w, h, yaw], got {b.shape}")
    return as_boxes(b[None])[0]


def _finite(x: Any, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {v}")
    return v


# --- values ---------------------------------------------------------------------------------------------------

class _PartHeaderLike(Protocol):
    sender_sysid: int
    t_capture_us: int
    frame_seq: int
    origin_xy_world_m: tuple[float, float]


class _BoxesPartLike(Protocol):
    header: _PartHeaderLike
    boxes_world: F64
    scores: F64


@dataclass(frozen=True, eq=False)
class UavFrame:
    """One UAV's fused result for one instant: boxes (N, 7) and scores (N,) in the world frame.

    ``origin_xy_world_m``: the UAV's ground point (its BEV origin), world ENU metres. Arrays are stored as
    read-only float64 copies; bad shapes, NaN or non-positive sizes raise ValueError.
    """

    sysid: int
    t_capture_us: int
    origin_xy_world_m: tuple[float, float]
    boxes_world: F64
    scores: F64

    def __post_init__(self) -> None:
        _check_sysid(self.sysid, "UavFrame.sysid")
        _check_time_us(self.t_capture_us, "UavFrame.t_capture_us")
        o = np.asarray(self.origin_xy_world_m, dtype=np.float64).reshape(-1)
        if o.shape != (2,) or not np.all(np.isfinite(o)):
            raise ValueError(f"UavFrame.origin_xy_world_m must be two finite metres (x, y), got "
                             f"{self.origin_xy_world_m!r}")
        b = as_boxes(self.boxes_world)
        s = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if len(s) != len(b):
            raise ValueError(f"UavFrame from sysid {self.sysid}: {len(b)} boxes but {len(s)} scores")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"UavFrame from sysid {self.sysid}: scores contain NaN or infinite values")
        object.__setattr__(self, "sysid", int(self.sysid))
        object.__setattr__(self, "t_capture_us", int(self.t_capture_us))
        object.__setattr__(self, "origin_xy_world_m", (float(o[0]), float(o[1])))
        object.__setattr__(self, "boxes_world", _readonly(b))
        object.__setattr__(self, "scores", _readonly(s))

    @classmethod
    def from_parts(cls, parts: Sequence[_BoxesPartLike]) -> UavFrame:
        """Join the decoded packets (codec ``BoxesPart``, fused) of one UAV frame into one :class:`UavFrame`.

        All parts must share sender sysid, ``t_capture_us`` and ``frame_seq``; missing parts are allowed (a
        lost packet only loses its boxes). The origin is the first part's. Raises ValueError otherwise.
        """
        return cls.batch_from_parts([parts])[0]

    @classmethod
    def batch_from_parts(cls, groups: Sequence[Sequence[_BoxesPartLike]]) -> list[UavFrame]:
        """:meth:`from_parts` of each group (one UAV frame's parts), the values checked once over all of them:
        the frames' boxes and scores are read-only views of one array for the instant (the station joins ~400
        parts into ~200 frames per instant at 200 UAVs). Bad values go through the checking constructor frame by
        frame, which raises the ValueError :meth:`from_parts` raises."""
        heads = []
        for parts in groups:
            if not parts:
                raise ValueError("UavFrame.from_parts needs at least one part")
            h0 = parts[0].header
            key0 = (h0.sender_sysid, h0.t_capture_us, h0.frame_seq)
            for p in parts[1:]:
                h = p.header
                if (h.sender_sysid, h.t_capture_us, h.frame_seq) != key0:
                    raise ValueError(f"parts of different frames: (sysid, t_capture_us, frame_seq) = {key0} and "
                                     f"{(h.sender_sysid, h.t_capture_us, h.frame_seq)}")
            heads.append(h0)
        if not groups:
            return []
        box_arrays = [np.asarray(p.boxes_world, dtype=np.float64) for parts in groups for p in parts]
        score_arrays = [np.asarray(p.scores, dtype=np.float64).reshape(-1) for parts in groups for p in parts]
        try:
            origins = np.array([h.origin_xy_world_m for h in heads], dtype=np.float64)
        except (TypeError, ValueError):  # not pairs of numbers: the checking constructor names it
            origins = np.zeros((0, 2))
        ok = (all(b.ndim == 2 and b.shape[1] == BOX_DIM and len(b) == len(s)
                  for b, s in zip(box_arrays, score_arrays, strict=True))
              and all(type(h.sender_sysid) is int and 1 <= h.sender_sysid <= 255 and type(h.t_capture_us) is int
                      and h.t_capture_us >= 0 for h in heads) and origins.shape == (len(heads), 2))
        if ok:
            boxes, scores = np.concatenate(box_arrays), np.concatenate(score_arrays)
            ok = bool(np.isfinite(boxes).all() and np.isfinite(scores).all() and (boxes[:, 3:6] > 0).all()
                      and np.isfinite(origins).all())
        if not ok:
            return [cls._checked_from_parts(parts) for parts in groups]
        boxes.setflags(write=False)
        scores.setflags(write=False)
        ends = np.cumsum([sum(len(p.scores) for p in parts) for parts in groups]).tolist()
        out = []
        new = object.__new__
        start = 0
        for h, (ox, oy), end in zip(heads, origins.tolist(), ends, strict=True):
            f = new(cls)
            # what the frozen dataclass's own __init__ stores for these checked values, in one step
            f.__dict__.update(sysid=h.sender_sysid, t_capture_us=h.t_capture_us, origin_xy_world_m=(ox, oy),
                              boxes_world=boxes[start:end], scores=scores[start:end])
            out.append(f)
            start = end
        return out

    @classmethod
    def _checked_from_parts(cls, parts: Sequence[_BoxesPartLike]) -> UavFrame:
        """One frame through the checking constructor (ValueError naming what is wrong)."""
        h0 = parts[0].header
        boxes = np.concatenate([as_boxes(p.boxes_world) for p in parts])
        scores = np.concatenate([np.asarray(p.scores, dtype=np.float64).reshape(-1) for p in parts])
        return cls(h0.sender_sysid, h0.t_capture_us, tuple(h0.origin_xy_world_m), boxes, scores)


@dataclass(frozen=True, eq=False)
class AggObject:
    """One tracked object at one instant (world frame).

    ``box_world`` (7,) is the merged detection; ``score`` the track's score (its merged detection's best member
    score, with :attr:`Tracker.score_memory` of the track's previous score); ``seen_by`` the sysids
    (ascending) whose boxes formed it; ``velocity_xy_m_s`` (2,) the filtered ground velocity (zero until the
    track's second detection); ``age_frames`` tracker updates since the track began (1 at birth);
    ``hits`` updates in which it was detected.
    """

    track_id: int
    box_world: F64
    score: float
    seen_by: tuple[int, ...]
    velocity_xy_m_s: F64
    age_frames: int
    hits: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "box_world", _readonly(_one_box(self.box_world, "AggObject.box_world")))
        v = np.asarray(self.velocity_xy_m_s, dtype=np.float64).reshape(-1)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"AggObject.velocity_xy_m_s must be two finite m/s values, got {self.velocity_xy_m_s!r}")
        object.__setattr__(self, "velocity_xy_m_s", _readonly(v))
        object.__setattr__(self, "score", _finite(self.score, "AggObject.score"))
        object.__setattr__(self, "seen_by", tuple(_check_sysid(s, "AggObject.seen_by") for s in self.seen_by))

    @classmethod
    def _of_rows(cls, ids: NDArray[np.int64], boxes: F64, scores: F64, seen: Sequence[tuple[int, ...]], vel: F64,
                 age: NDArray[np.int64], hits: NDArray[np.int64]) -> list[AggObject]:
        """One object per row of checked columns (an :class:`AggregatedFrame`'s), without re-checking each one: the
        objects hold rows of the read-only ``boxes`` (N, 7) and ``vel`` (N, 2)."""
        out = []
        new = object.__new__
        for i, b, s, sb, v, a, h in zip(ids.tolist(), boxes, scores.tolist(), seen, vel, age.tolist(), hits.tolist(),
                                        strict=True):
            o = new(cls)
            # what the frozen dataclass's own __init__ stores, in one step (it sets the same instance dict)
            o.__dict__.update(track_id=i, box_world=b, score=s, seen_by=sb, velocity_xy_m_s=v, age_frames=a, hits=h)
            out.append(o)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (floats are exact through ``json``)."""
        return {"track_id": self.track_id, "box_world": self.box_world.tolist(), "score": self.score,
                "seen_by": list(self.seen_by), "velocity_xy_m_s": self.velocity_xy_m_s.tolist(),
                "age_frames": self.age_frames, "hits": self.hits}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AggObject:
        """Inverse of :meth:`to_dict`; ValueError on a missing key or bad value."""
        try:
            return cls(int(d["track_id"]), np.asarray(d["box_world"], dtype=np.float64), d["score"],
                       tuple(d["seen_by"]), np.asarray(d["velocity_xy_m_s"], dtype=np.float64),
                       int(d["age_frames"]), int(d["hits"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"bad AggObject dict: {e!r}") from None


class AggregatedFrame:
    """The ground station's world picture at ``t_us``: tracked objects, the UAVs that contributed
    (sysids ascending) and how many boxes they sent (before the ``min_score`` cut).

    The objects are held as read-only columns, one row per object in the tracker's report order (by track id):
    ``track_ids`` (N,), ``boxes_world`` (N, 7), ``scores`` (N,), ``seen_by`` (N tuples of sysids),
    ``velocities_xy_m_s`` (N, 2), ``ages`` (N,), ``hits`` (N,) -- what the station stores and draws, without an
    object per row (~4,000 per instant at 200 UAVs). :attr:`objects` makes the :class:`AggObject` of each row
    the first time it is asked for. Built from ``objects`` (the constructor) or from checked columns
    (:meth:`_of_columns`, the aggregator's).
    """

    __slots__ = ("_objects", "ages", "boxes_world", "hits", "n_input_boxes", "scores", "seen_by", "t_us",
                 "track_ids", "uavs", "velocities_xy_m_s")

    def __init__(self, t_us: int, objects: Sequence[AggObject], uavs: tuple[int, ...], n_input_boxes: int) -> None:
        objs = tuple(objects)
        for o in objs:
            if not isinstance(o, AggObject):
                raise ValueError(f"AggregatedFrame objects must be AggObject, got {type(o).__name__}")
        i64 = np.int64
        self._set(t_us, np.array([o.track_id for o in objs], dtype=i64),
                  np.array([o.box_world for o in objs], dtype=np.float64).reshape(-1, BOX_DIM),
                  np.array([o.score for o in objs], dtype=np.float64), [o.seen_by for o in objs],
                  np.array([o.velocity_xy_m_s for o in objs], dtype=np.float64).reshape(-1, 2),
                  np.array([o.age_frames for o in objs], dtype=i64), np.array([o.hits for o in objs], dtype=i64),
                  uavs, n_input_boxes, objs)

    def _set(self, t_us: int, ids: NDArray[np.int64], boxes: F64, scores: F64, seen: list[tuple[int, ...]],
             vel: F64, age: NDArray[np.int64], hits: NDArray[np.int64], uavs: tuple[int, ...], n_input_boxes: int,
             objects: tuple[AggObject, ...] | None) -> None:
        for a in (ids, boxes, scores, vel, age, hits):
            a.setflags(write=False)
        put = object.__setattr__
        for name, value in (("t_us", t_us), ("track_ids", ids), ("boxes_world", boxes), ("scores", scores),
                            ("seen_by", tuple(seen)), ("velocities_xy_m_s", vel), ("ages", age), ("hits", hits),
                            ("uavs", uavs), ("n_input_boxes", n_input_boxes), ("_objects", objects)):
            put(self, name, value)

    @classmethod
    def _of_columns(cls, t_us: int, ids: NDArray[np.int64], boxes: F64, scores: F64, seen: list[tuple[int, ...]],
                    vel: F64, age: NDArray[np.int64], hits: NDArray[np.int64], uavs: tuple[int, ...],
                    n_input_boxes: int) -> AggregatedFrame:
        """A frame of columns whose values are already checked (the tracker's report); the arrays become the
        frame's (read-only): the caller hands them over. A non-finite velocity -- the one value the tracker
        computes -- raises the checking constructor's ValueError."""
        if not np.isfinite(vel).all():
            k = int(np.argmax(~np.isfinite(vel).all(axis=1)))
            AggObject(int(ids[k]), boxes[k], float(scores[k]), seen[k], vel[k], int(age[k]), int(hits[k]))
        f = object.__new__(cls)
        f._set(t_us, ids, boxes, scores, seen, vel, age, hits, uavs, n_input_boxes, None)
        return f

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"AggregatedFrame is immutable (setting {name!r})")

    def __reduce__(self) -> tuple[Any, ...]:  # pickle / copy: rebuilt from its columns
        return (AggregatedFrame._of_columns, (self.t_us, self.track_ids, self.boxes_world, self.scores,
                                              list(self.seen_by), self.velocities_xy_m_s, self.ages, self.hits,
                                              self.uavs, self.n_input_boxes))

    @property
    def objects(self) -> tuple[AggObject, ...]:
        """The objects, one :class:`AggObject` per row (made once, on first use)."""
        if self._objects is None:
            object.__setattr__(self, "_objects", tuple(AggObject._of_rows(
                self.track_ids, self.boxes_world, self.scores, self.seen_by, self.velocities_xy_m_s, self.ages,
                self.hits)))
        return self._objects

    def __len__(self) -> int:
        """The number of objects."""
        return len(self.track_ids)

    def take(self, rows: NDArray[np.int64]) -> AggregatedFrame:
        """The frame with only the objects of ``rows`` (indices, in the order given)."""
        idx = np.asarray(rows, dtype=np.int64).reshape(-1)
        seen = self.seen_by
        return self._of_columns(self.t_us, self.track_ids[idx], self.boxes_world[idx], self.scores[idx],
                                [seen[i] for i in idx.tolist()], self.velocities_xy_m_s[idx], self.ages[idx],
                                self.hits[idx], self.uavs, self.n_input_boxes)

    def with_track_ids(self, track_ids: NDArray[np.int64]) -> AggregatedFrame:
        """The frame with its objects named ``track_ids`` (N,), row for row (a shard adopting a neighbour's ids)."""
        ids = np.array(track_ids, dtype=np.int64).reshape(-1)
        if ids.shape != self.track_ids.shape:
            raise ValueError(f"with_track_ids needs {len(self.track_ids)} ids, got {len(ids)}")
        return self._of_columns(self.t_us, ids, self.boxes_world, self.scores, list(self.seen_by),
                                self.velocities_xy_m_s, self.ages, self.hits, self.uavs, self.n_input_boxes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        return {"t_us": self.t_us, "uavs": list(self.uavs), "n_input_boxes": self.n_input_boxes,
                "objects": [o.to_dict() for o in self.objects]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AggregatedFrame:
        """Inverse of :meth:`to_dict`; ValueError on a missing key or bad value."""
        try:
            return cls(_check_time_us(d["t_us"], "t_us"), tuple(AggObject.from_dict(o) for o in d["objects"]),
                       tuple(int(u) for u in d["uavs"]), int(d["n_input_boxes"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"bad AggregatedFrame dict: {e!r}") from None

    def __repr__(self) -> str:
        return (f"AggregatedFrame(t_us={self.t_us}, {len(self)} objects, uavs={self.uavs}, "
                f"n_input_boxes={self.n_input_boxes})")


# --- merging --------------------------------------------------------------------------------------------------

def merge_views(frames: Sequence[UavFrame], radius_m: float = MERGE_RADIUS_M, min_score: float = 0.0,
                duplicate_factor: float = DUPLICATE_FACTOR, one_box_per_uav: bool = True) -> list[MergedBox]:
    """Merge the UAVs' boxes of one instant into objects: [(box_world (7,), score, seen_by)], best first.

    Boxes with score < ``min_score`` are dropped (default: none; a cut for display belongs to the display, and
    the protocol ranks by score); the rest are clustered by :func:`lifcore.merge.weighted_merge_flat` with
    ``radius_m`` (centre distance, metres), at most one box of each UAV per cluster unless ``one_box_per_uav`` is
    False (two boxes one UAV reported apart are two cars to it: parked cars stand ~2.5 m apart, inside the
    radius): score-weighted centre and size, the cluster's best score. The heading is :func:`merge_headings`'
    (not the circular mean of the members' yaws). An object within ``radius_m`` of a better one, among the
    objects whose seeds are chained to another's by within-radius boxes, has its score times
    ``duplicate_factor`` (soft-NMS; 1 = off). ``seen_by`` lists the distinct sysids of a cluster's members,
    ascending. The caller groups frames of the same instant.
    """
    out, out_s, seen = _merge_arrays(frames, radius_m, min_score, duplicate_factor, one_box_per_uav)
    return [(out[k], float(out_s[k]), seen[k]) for k in range(len(seen))]


def merge_headings(yaw_rad: F64, weights: F64, cluster: NDArray[np.int64], n_clusters: int) -> F64:
    """One heading per cluster from its members' yaws (radians; ``cluster[i]`` is member i's cluster).

    A detector's yaw is often right up to a half turn (a car's front and back look alike from above: ~20-30 %
    of the nodes' true positives in ``lif gcs score``), and the circular mean of yaw and yaw + pi points
    sideways. So the axis is the weighted mean of the doubled angles (blind to a half turn), and the direction
    along it is the weighted vote of the members: the side the better-scored members point to.
    """
    c2 = np.bincount(cluster, weights * np.cos(2 * yaw_rad), n_clusters)
    s2 = np.bincount(cluster, weights * np.sin(2 * yaw_rad), n_clusters)
    axis = 0.5 * np.arctan2(s2, c2)
    vote = np.bincount(cluster, weights * np.cos(yaw_rad - axis[cluster]), n_clusters)
    return _wrap(np.where(vote < 0, axis + np.pi, axis))


def _wrap(yaw_rad: F64) -> F64:
    """Angles to [-pi, pi)."""
    return (yaw_rad + np.pi) % (2 * np.pi) - np.pi


def _merge_arrays(frames: Sequence[UavFrame], radius_m: float, min_score: float,
                  duplicate_factor: float = DUPLICATE_FACTOR, one_box_per_uav: bool = True
                  ) -> tuple[F64, F64, list[tuple[int, ...]]]:
    """:func:`merge_views` as arrays: merged boxes (M, 7), scores (M,), seen_by per merged box."""
    radius_m = _finite(radius_m, "radius_m")
    if radius_m <= 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")
    duplicate_factor = _finite(duplicate_factor, "duplicate_factor")
    if not 0 <= duplicate_factor <= 1:
        raise ValueError(f"duplicate_factor must be in [0, 1], got {duplicate_factor}")
    min_score = _finite(min_score, "min_score")
    for f in frames:
        if not isinstance(f, UavFrame):
            raise ValueError(f"merge_views takes UavFrame objects, got {type(f).__name__}")
    empty = (np.zeros((0, BOX_DIM)), np.zeros(0), [])
    if not frames:
        return empty
    boxes = np.concatenate([f.boxes_world for f in frames])
    scores = np.concatenate([f.scores for f in frames])
    sysids = np.repeat(np.array([f.sysid for f in frames], dtype=np.int64), [len(f.scores) for f in frames])
    keep = scores >= min_score
    boxes, scores, sysids = boxes[keep], scores[keep], sysids[keep]
    if len(boxes) == 0:
        return empty
    out, out_s, flat, sizes, crowded = weighted_merge_flat(boxes, scores, radius_m,
                                                           sysids if one_box_per_uav else None)
    if np.any(sizes > 1):
        cl = np.repeat(np.arange(len(sizes)), sizes)
        out[:, YAW] = merge_headings(boxes[flat, YAW], np.maximum(scores[flat], 1e-6), cl, len(sizes))
    seen = _seen_by(flat, sizes, sysids)
    near = np.flatnonzero(crowded)  # objects whose seed is chained to another's (lifcore.merge._greedy_clusters)
    if duplicate_factor != 1.0 and len(near) > 1:
        # soft-NMS: an object within radius_m of a better one (what one UAV's decode kept apart and nothing else
        # confirmed: a car's echo more often than a second car) keeps its place in the ranking below it but
        # falls under the display cut; removing it would lose the cars that are real (mAP, README)
        beaten = np.ones(len(near), dtype=bool)
        beaten[circle_nms(out[near], out_s[near], radius_m)] = False
        if beaten.any():
            out_s = out_s.copy()
            out_s[near[beaten]] *= duplicate_factor
            order = np.argsort(-out_s, kind="stable")
            out, out_s, seen = out[order], out_s[order], [seen[i] for i in order.tolist()]
    return out, out_s, seen


def _seen_by(flat: NDArray[np.int64], sizes: NDArray[np.int64], sysids: NDArray[np.int64]
             ) -> list[tuple[int, ...]]:
    """Per cluster (its members ``flat``, cluster after cluster, ``sizes`` (M,) of them; indices into ``sysids``
    (N,) of 1..255), the distinct sysids ascending: one sort of (cluster, sysid) keys over the instant, not a set
    per cluster."""
    n = len(sizes)
    if not n:
        return []
    # by cluster, sysid, each once: sorted, then the repeats dropped (what np.unique gives, ~15x faster here than
    # its hash-based path in numpy 2)
    keys = np.sort(np.repeat(np.arange(n, dtype=np.int64), sizes) * 256 + sysids[flat])
    keys = keys[np.concatenate(([True], keys[1:] != keys[:-1]))]
    starts = np.searchsorted(keys, np.arange(n + 1, dtype=np.int64) * 256)
    count = np.diff(starts)
    ks = keys % 256
    # the tuples made in C, a count at a time (zip of the clusters' j-th sysids), not sliced one by one; then put
    # back in cluster order
    by_count = np.argsort(count, kind="stable")
    made: list[tuple[int, ...]] = []
    bounds = np.flatnonzero(np.diff(count[by_count])) + 1
    for group in np.split(by_count, bounds):
        first = starts[group]
        made.extend(zip(*(ks[first + j].tolist() for j in range(int(count[group[0]]))), strict=True))
    back = np.empty(n, dtype=np.int64)
    back[by_count] = np.arange(n)
    return [made[k] for k in back.tolist()]


# --- tracking -------------------------------------------------------------------------------------------------

def _detection_arrays(merged: Sequence[MergedBox]) -> tuple[F64, F64, list[tuple[int, ...]]]:
    """``[(box (7,), score, seen_by)]`` -> boxes (D, 7), scores (D,), seen_by tuples of checked sysids; ValueError
    naming the first item that is not of that form. The values are checked by :func:`_check_detection_values`."""
    boxes, scores, seen = [], [], []
    for i, item in enumerate(merged):
        try:
            box, score, seen_by = item
        except (TypeError, ValueError):
            raise ValueError(f"merged[{i}] must be (box (7,), score, seen_by), got {item!r}") from None
        b = np.asarray(box, dtype=np.float64)
        if b.shape != (BOX_DIM,):
            raise ValueError(f"merged[{i}] box must have shape (7,) [x, y, z, l, w, h, yaw], got {b.shape}")
        try:
            scores.append(float(score))
        except (TypeError, ValueError):
            raise ValueError(f"merged[{i}] score must be a number, got {score!r}") from None
        boxes.append(b)
        seen.append(tuple(_check_sysid(s, f"merged[{i}] seen_by") for s in seen_by))
    return (np.array(boxes, dtype=np.float64).reshape(-1, BOX_DIM), np.array(scores, dtype=np.float64), seen)


def _check_detection_values(boxes: F64, scores: F64) -> None:
    """Detections (D, 7) and (D,) checked in one vectorised pass; ValueError naming the first bad one."""
    bad = ~np.all(np.isfinite(boxes), axis=1) | np.any(boxes[:, 3:6] <= 0, axis=1) | ~np.isfinite(scores)
    if np.any(bad):
        k = int(np.argmax(bad))
        _one_box(boxes[k], f"merged[{k}] box")
        _finite(scores[k], f"merged[{k}] score")


@dataclass
class _Track:
    """Mutable tracker state of one object; position is the last detection's box at ``t_us``."""

    track_id: int
    box_world: F64  # (7,) last detection
    score: float
    seen_by: tuple[int, ...]
    velocity_xy_m_s: F64  # (2,)
    t_us: int  # time of the last detection
    age_frames: int
    hits: int
    misses: int  # consecutive updates without a detection

    def to_dict(self) -> dict[str, Any]:
        return {"track_id": self.track_id, "box_world": self.box_world.tolist(), "score": self.score,
                "seen_by": list(self.seen_by), "velocity_xy_m_s": self.velocity_xy_m_s.tolist(), "t_us": self.t_us,
                "age_frames": self.age_frames, "hits": self.hits, "misses": self.misses}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> _Track:
        v = np.asarray(d["velocity_xy_m_s"], dtype=np.float64)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"track velocity_xy_m_s must be two finite numbers, got {d['velocity_xy_m_s']!r}")
        t = cls(int(d["track_id"]), _one_box(d["box_world"], "track box_world"), _finite(d["score"], "track score"),
                tuple(_check_sysid(s, "track seen_by") for s in d["seen_by"]), v,
                _check_time_us(d["t_us"], "track t_us"), int(d["age_frames"]), int(d["hits"]), int(d["misses"]))
        if t.track_id < 1 or t.hits < 1 or t.age_frames < t.hits or t.misses < 0:
            raise ValueError(f"inconsistent track counters: {d!r}")
        return t


_TABLE_FIELDS = ("ids", "box", "score", "seen", "vel", "t_us", "age", "hits", "misses")  # _TrackTable's, in order


def _tuples(items: Sequence[tuple[int, ...]]) -> NDArray[np.object_]:
    """(N,) object array of the tuples ``items`` (np.array would make a 2-D array of equal-length tuples)."""
    return np.fromiter(items, dtype=object, count=len(items))


@dataclass
class _TrackTable:
    """Every live track of a :class:`Tracker`, one row each (a structure of arrays, so that an update at 100 UAVs
    -- ~2000 tracks -- is a few vectorised steps rather than a Python loop per track). Rows keep the tracker's
    track order; the values are those a list of :class:`_Track` would hold."""

    ids: NDArray[np.int64]
    box: F64  # (T, 7) last detection
    score: F64
    seen: NDArray[np.object_]  # (T,) tuples of sysids (an object array: rows are taken in C, not in a loop)
    vel: F64  # (T, 2)
    t_us: NDArray[np.int64]  # time of the last detection
    age: NDArray[np.int64]
    hits: NDArray[np.int64]
    misses: NDArray[np.int64]

    @classmethod
    def from_tracks(cls, tracks: Sequence[_Track]) -> _TrackTable:
        i64 = np.int64
        return cls(np.array([t.track_id for t in tracks], dtype=i64),
                   np.array([t.box_world for t in tracks], dtype=np.float64).reshape(-1, BOX_DIM),
                   np.array([t.score for t in tracks], dtype=np.float64), _tuples([tuple(t.seen_by) for t in tracks]),
                   np.array([t.velocity_xy_m_s for t in tracks], dtype=np.float64).reshape(-1, 2),
                   np.array([t.t_us for t in tracks], dtype=i64), np.array([t.age_frames for t in tracks], dtype=i64),
                   np.array([t.hits for t in tracks], dtype=i64), np.array([t.misses for t in tracks], dtype=i64))

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, idx: NDArray[np.int64]) -> _TrackTable:
        return _TrackTable(self.ids[idx], self.box[idx], self.score[idx], self.seen[idx],
                           self.vel[idx], self.t_us[idx], self.age[idx], self.hits[idx], self.misses[idx])

    def keep(self, mask: NDArray[np.bool_]) -> _TrackTable:
        """The rows where ``mask`` holds; this table itself when it holds everywhere (no copy: tables are never
        changed in place)."""
        return self if bool(mask.all()) else self.take(np.flatnonzero(mask))

    def by_id(self) -> _TrackTable:
        """The rows by track id (stable); this table itself when they already are."""
        ids = self.ids
        if len(ids) < 2 or bool((ids[1:] > ids[:-1]).all()):
            return self
        return self.take(np.argsort(ids, kind="stable"))

    def then(self, other: _TrackTable) -> _TrackTable:
        """These rows followed by ``other``'s."""
        return _TrackTable(*(np.concatenate([getattr(self, f), getattr(other, f)]) for f in _TABLE_FIELDS))

    def to_columns(self) -> dict[str, Any]:
        """The rows as a version-2 state holds them (:data:`STATE_VERSION`): ``n``, every numeric column of
        :data:`_STATE_COLUMNS` as the base64 of its little-endian bytes (exact), ``seen_by`` as lists."""
        arrays = (self.ids, self.box, self.score, self.vel, self.t_us, self.age, self.hits, self.misses)
        out: dict[str, Any] = {"n": len(self)}
        for (name, dtype, _), a in zip(_STATE_COLUMNS, arrays, strict=True):
            out[name] = base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")
        out["seen_by"] = self.seen.tolist()
        return out

    @classmethod
    def from_columns(cls, c: Mapping[str, Any]) -> _TrackTable:
        """:meth:`to_columns` read back; ValueError naming what is malformed or inconsistent."""
        n = c["n"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"tracker state: n must be a track count, got {n!r}")
        cols = []
        for name, dtype, width in _STATE_COLUMNS:
            try:
                raw = base64.b64decode(c[name], validate=True)
            except (binascii.Error, TypeError, ValueError) as exc:
                raise ValueError(f"tracker state: column {name} is not base64 ({exc})") from None
            if len(raw) != 8 * width * n:
                raise ValueError(f"tracker state: column {name} holds {len(raw)} bytes, {n} tracks need "
                                 f"{8 * width * n}")
            a = np.frombuffer(raw, dtype=dtype).astype(dtype[1:])  # native order, writable
            cols.append(a.reshape(n, width) if width > 1 else a)
        ids, box, score, vel, t_us, age, hits, misses = cols
        seen = c["seen_by"]
        if not isinstance(seen, list) or len(seen) != n:
            raise ValueError(f"tracker state: seen_by must be a list of {n} lists of sysids")
        seen_t = [tuple(_check_sysid(v, "track seen_by") for v in sb) for sb in seen]
        if n:
            as_boxes(box)  # finite, sizes > 0 (ValueError naming the box)
        if not (np.isfinite(score).all() and np.isfinite(vel).all()):
            raise ValueError("tracker state: track scores and velocities must be finite")
        if n and (ids.min() < 1 or hits.min() < 1 or (age < hits).any() or misses.min() < 0 or t_us.min() < 0):
            raise ValueError("tracker state: inconsistent track counters (ids >= 1, hits >= 1, age >= hits, "
                             "misses >= 0, t_us >= 0)")
        return cls(ids, box, score, _tuples(seen_t), vel, t_us, age, hits, misses)


class Tracker:
    """Multi-object tracker in the world frame (constant velocity, greedy gated association).

    ``gate_m``: base association radius (metres) around the predicted centre, widened by a speed allowance
    times the seconds since the track's last detection (module docstring). ``max_misses``: a track missed in
    more than this many consecutive updates ends. ``min_hits``: tracks are reported once detected this many
    times. ``alpha``: weight of the newest velocity measurement in the exponential filter. ``max_gap_s``:
    tracks not detected for longer than this end regardless of the update count. ``score_memory``: a detected
    track's score is ``(1 - score_memory) * detection score + score_memory * its previous score`` (a car seen
    strongly in the instants before keeps some of that confidence, a box that flickers up once does not; 0 = the
    detection's own score). ``still_m_s``: a track whose velocity estimate is below this is predicted at its
    last box (a parked car's boxes jitter by ~0.5 m, i.e. ~1 m/s over 0.5 s keyframes, and a prediction that
    drifts with it takes a neighbour's detection); 0 = constant velocity for every track. Both measured on val4 by
    ``lif gcs score``: README, "The station's aggregate".
    """

    def __init__(self, gate_m: float = 3.0, max_misses: int = 2, min_hits: int = 1, *, alpha: float = 0.5,
                 speed_allowance_m_s: float = 2.0, new_track_speed_m_s: float = 20.0,
                 max_gap_s: float = 5.0, first_score: float = STRONG_SCORE,
                 moving_m_s: float = MOVING_M_S, score_memory: float = SCORE_MEMORY,
                 still_m_s: float = STILL_M_S) -> None:
        self.gate_m = _finite(gate_m, "gate_m")
        self.score_memory = _finite(score_memory, "score_memory")
        self.still_m_s = _finite(still_m_s, "still_m_s")
        if not 0 <= self.score_memory < 1:
            raise ValueError(f"score_memory must be in [0, 1), got {self.score_memory}")
        if self.still_m_s < 0:
            raise ValueError(f"still_m_s must be >= 0 m/s, got {self.still_m_s}")
        self.first_score = _finite(first_score, "first_score")
        self.moving_m_s = _finite(moving_m_s, "moving_m_s")
        self.alpha = _finite(alpha, "alpha")
        self.speed_allowance_m_s = _finite(speed_allowance_m_s, "speed_allowance_m_s")
        self.new_track_speed_m_s = _finite(new_track_speed_m_s, "new_track_speed_m_s")
        self.max_gap_s = _finite(max_gap_s, "max_gap_s")
        if self.gate_m <= 0 or self.max_gap_s <= 0:
            raise ValueError(f"gate_m and max_gap_s must be > 0, got {self.gate_m}, {self.max_gap_s}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.speed_allowance_m_s < 0 or self.new_track_speed_m_s < 0:
            raise ValueError("speed allowances must be >= 0 m/s")
        if isinstance(max_misses, bool) or not isinstance(max_misses, int) or max_misses < 0:
            raise ValueError(f"max_misses must be an integer >= 0, got {max_misses!r}")
        if isinstance(min_hits, bool) or not isinstance(min_hits, int) or min_hits < 1:
            raise ValueError(f"min_hits must be an integer >= 1, got {min_hits!r}")
        self.max_misses = max_misses
        self.min_hits = min_hits
        self._tracks = _TrackTable.from_tracks([])
        self._next_id = 1
        self._last_t_us: int | None = None
        # where new tracks' ids come from: None = this tracker's counter (ids 1, 2, ...); a sharded station gives
        # its store's allocate_track_ids (swarm-wide ids: gcs.shards). Not part of the state: wiring, like a link.
        self.id_source: Callable[[int], Sequence[int]] | None = None

    @property
    def last_t_us(self) -> int | None:
        """Time of the last update (Unix µs), None before the first."""
        return self._last_t_us

    @property
    def n_live(self) -> int:
        """Live tracks, reported or not (coasting and not yet confirmed included)."""
        return len(self._tracks)

    def track_ids(self) -> list[int]:
        """The ids of the live tracks (reported or not)."""
        return self._tracks.ids.tolist()

    def relabel(self, mapping: Mapping[int, int]) -> dict[int, int]:
        """Give live tracks other ids ({old: new}, new >= 1): a shard adopting a neighbour's identity for an object
        (:mod:`gcs.shards`). A new id that another live track holds (and keeps) is refused, so ids stay distinct;
        returns what was done. Later ids drawn from the tracker's own counter stay above every id it holds."""
        ids = self._tracks.ids
        live = set(ids.tolist())
        held = live - set(mapping)
        done: dict[int, int] = {}
        for old, new in mapping.items():
            new = int(new)
            if old not in live or new < 1 or new in held:
                continue
            held.add(new)
            done[int(old)] = new
        if done:
            self._tracks.ids = np.array([done.get(i, i) for i in ids.tolist()], dtype=np.int64)
            self._next_id = max(self._next_id, max(done.values()) + 1)
        return done

    def update(self, t_us: int, merged: Sequence[MergedBox]) -> list[AggObject]:
        """Advance to ``t_us`` (Unix µs) with the instant's merged detections; the reported objects.

        Reported: tracks detected in this update with at least ``min_hits`` detections, by track id.
        ``t_us`` older than the last update raises ValueError and changes nothing (the station drops the
        frame); an equal ``t_us`` is accepted (dt = 0). Bad detections raise ValueError, also unchanged.
        """
        rep = self._update_arrays(t_us, *_detection_arrays(merged))
        return list(AggregatedFrame._of_columns(t_us, rep.ids, rep.box, rep.score, rep.seen.tolist(), rep.vel, rep.age,
                                                rep.hits, (), 0).objects)

    def _check_t(self, t_us: Any) -> int:
        t_us = _check_time_us(t_us, "t_us")
        if self._last_t_us is not None and t_us < self._last_t_us:
            raise ValueError(f"out-of-order update: t_us={t_us} is {(self._last_t_us - t_us) * 1e-3:.3f} ms older "
                             f"than the last update ({self._last_t_us}); drop this frame")
        return t_us

    def _update_arrays(self, t_us: int, boxes: F64, scores: F64, seen: list[tuple[int, ...]]) -> _TrackTable:
        """:meth:`update` with the detections as arrays (what :func:`_merge_arrays` gives): boxes (D, 7), scores
        (D,), seen_by per detection. The one check of their values, then the update proper; the reported rows
        (fresh arrays: the caller may keep them)."""
        t_us = self._check_t(t_us)
        _check_detection_values(boxes, scores)
        return self._advance(t_us, boxes, scores, seen)

    def _advance(self, t_us: int, det_boxes: F64, det_scores: F64, seen_by: list[tuple[int, ...]]) -> _TrackTable:
        """The update proper, with checked ``t_us`` and detections. Vectorised over all tracks with the per-track
        formulas, so the values are those of a per-track loop: predict, gate, pairs closest first (ties: track id,
        then detection index) taken greedily, the exponential velocity filter, new tracks for the detections
        left."""
        # the gap limit ends tracks before association
        max_gap_us = self.max_gap_s * 1e6
        tb = self._tracks
        lv = tb.keep((t_us - tb.t_us) <= max_gap_us)
        n, n_det = len(lv), len(det_boxes)
        det_xy = det_boxes[:, :2]
        dt_s = (t_us - lv.t_us) * 1e-6
        matched = np.full(n, -1, dtype=np.int64)  # live row -> its detection
        if n and n_det:
            speed = np.where(lv.hits > 1, self.speed_allowance_m_s, self.new_track_speed_m_s)
            gate = self.gate_m + speed * dt_s
            # each track's constant-velocity prediction at t_us; a track slower than still_m_s is predicted where
            # it was (a parked car's velocity estimate is its boxes' jitter over 0.5 s)
            moving_v = np.where((np.hypot(lv.vel[:, 0], lv.vel[:, 1]) >= self.still_m_s)[:, None], lv.vel, 0.0)
            pred = lv.box[:, :2] + moving_v * dt_s[:, None]
            ti, di, dist = close_pairs(det_xy, gate, pred)
            # strong detections (score >= first_score) and strong tracks (last detection so) are paired first
            # (ByteTrack's two rounds): a weak box next to a car cannot take the car's track, nor a track born of a
            # weak box the car's detection; within a round, closest pairs first
            weak = (det_scores[di] < self.first_score) | (lv.score[ti] < self.first_score)
            order = np.lexsort((di, lv.ids[ti], dist, weak))
            # a pair whose track and detection are in no other pair is taken whatever the order: only the pairs
            # that share a side go through the greedy loop (most pairs at 5 m between cars share none)
            alone = (np.bincount(ti, minlength=n)[ti] == 1) & (np.bincount(di, minlength=n_det)[di] == 1)
            matched[ti[alone]] = di[alone]
            order = order[~alone[order]]
            assigned: dict[int, int] = {}
            used: set[int] = set()
            for t, d in zip(ti[order].tolist(), di[order].tolist(), strict=True):
                if t in assigned or d in used:
                    continue
                assigned[t] = d
                used.add(d)
            if assigned:
                matched[list(assigned)] = list(assigned.values())
        m = matched >= 0
        mi = np.flatnonzero(m)
        dm = matched[mi]
        vel = lv.vel.copy()
        moving = mi[dt_s[mi] > 0]
        if len(moving):  # v = (new - old) / dt for a track's 2nd detection, else alpha v + (1 - alpha) v_old
            v_meas = (det_xy[matched[moving]] - lv.box[moving, :2]) / dt_s[moving][:, None]
            vel[moving] = np.where((lv.hits[moving] == 1)[:, None], v_meas,
                                   self.alpha * v_meas + (1 - self.alpha) * lv.vel[moving])
        box = lv.box.copy()
        box[mi] = det_boxes[dm]
        # a moving car points where it goes: its box's heading turned a half turn when it points backwards
        # (the boxes' yaw is kept otherwise: a parked car has no motion to tell)
        go = moving[np.hypot(vel[moving, 0], vel[moving, 1]) >= self.moving_m_s]
        if len(go):
            back = np.cos(box[go, YAW] - np.arctan2(vel[go, 1], vel[go, 0])) < 0
            box[go[back], YAW] = _wrap(box[go[back], YAW] + np.pi)
        score = lv.score.copy()
        score[mi] = (1 - self.score_memory) * det_scores[dm] + self.score_memory * lv.score[mi]
        det_seen = _tuples(seen_by)
        seen = lv.seen.copy()
        seen[mi] = det_seen[dm]
        t_new = lv.t_us.copy()
        t_new[mi] = t_us
        misses = np.where(m, 0, lv.misses + 1)
        upd = _TrackTable(lv.ids, box, score, seen, vel, t_new, lv.age + 1, lv.hits + m, misses)
        free = np.ones(n_det, dtype=bool)
        free[dm] = False
        fresh = np.flatnonzero(free)
        k = len(fresh)
        ones = np.ones(k, dtype=np.int64)
        if self.id_source is not None and k:
            new_ids = np.array(self.id_source(k), dtype=np.int64).reshape(-1)
            if len(new_ids) != k or len(set(new_ids.tolist()) | set(lv.ids.tolist())) != k + n:
                raise ValueError(f"the track id source gave {new_ids.tolist()} for {k} new tracks (must be {k} ids "
                                 "no live track holds)")
            self._next_id = max(self._next_id, int(new_ids.max()) + 1)
        else:
            new_ids = self._next_id + np.arange(k, dtype=np.int64)
            self._next_id += k
        born = _TrackTable(new_ids, det_boxes[fresh], det_scores[fresh],
                           det_seen[fresh], np.zeros((k, 2)), np.full(k, t_us, dtype=np.int64),
                           ones, ones.copy(), np.zeros(k, dtype=np.int64))
        self._tracks = upd.keep(m | (misses <= self.max_misses)).then(born)
        self._last_t_us = t_us
        rep = upd.keep(m).then(born).by_id()
        return rep.keep(rep.hits >= self.min_hits)

    def state(self) -> dict[str, Any]:
        """The whole tracker as a plain JSON-able dict (parameters, id counter, last time, live tracks)."""
        return self.state_later()()

    def state_later(self) -> Callable[[], dict[str, Any]]:
        """:meth:`state` as of now, built when the returned function is called (later updates do not change
        it). Why: building the dict costs ~10 ms at 200 UAVs; the station takes the state in an instant's
        commit and builds it when no instant waits. Holding the track table is free: an update never changes
        one in place, it makes a new one."""
        params = {"gate_m": self.gate_m, "max_misses": self.max_misses, "min_hits": self.min_hits,
                  "alpha": self.alpha, "speed_allowance_m_s": self.speed_allowance_m_s,
                  "new_track_speed_m_s": self.new_track_speed_m_s, "max_gap_s": self.max_gap_s,
                  "first_score": self.first_score, "moving_m_s": self.moving_m_s, "score_memory": self.score_memory,
                  "still_m_s": self.still_m_s}
        next_id, last_t_us, tracks = self._next_id, self._last_t_us, self._tracks
        return lambda: {"version": STATE_VERSION, "params": dict(params), "next_id": next_id,
                        "last_t_us": last_t_us, "tracks": tracks.to_columns()}

    @classmethod
    def from_state(cls, d: Mapping[str, Any]) -> Tracker:
        """Rebuild a tracker from :meth:`state`; the next update is the one the saved tracker would make.

        Raises ValueError for another state version or a malformed dict.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"tracker state must be a dict, got {type(d).__name__}")
        version = d.get("version")
        if version not in (1, STATE_VERSION):
            raise ValueError(f"tracker state version {version!r} is not supported (expected 1 or "
                             f"{STATE_VERSION})")
        try:
            p = d["params"]
            tr = cls(p["gate_m"], p["max_misses"], p["min_hits"], alpha=p["alpha"],
                     speed_allowance_m_s=p["speed_allowance_m_s"], new_track_speed_m_s=p["new_track_speed_m_s"],
                     max_gap_s=p["max_gap_s"], first_score=p.get("first_score", STRONG_SCORE),
                     moving_m_s=p.get("moving_m_s", MOVING_M_S),  # states saved before these parameters
                     score_memory=p.get("score_memory", 0.0),  # ... resume as they were saved
                     still_m_s=p.get("still_m_s", 0.0))
            if version == 1:
                table = _TrackTable.from_tracks([_Track.from_dict(t) for t in d["tracks"]])
            else:
                table = _TrackTable.from_columns(d["tracks"])
            next_id = int(d["next_id"])
            last = d["last_t_us"]
            last_t_us = None if last is None else _check_time_us(last, "last_t_us")
        except (KeyError, TypeError) as e:
            raise ValueError(f"malformed tracker state: {e!r}") from None
        ids = table.ids.tolist()
        if len(set(ids)) != len(ids) or any(i >= next_id for i in ids):
            raise ValueError(f"tracker state: track ids {ids[:20]} must be distinct and below next_id={next_id}")
        if len(table) and (last_t_us is None or int(table.t_us.max()) > last_t_us):
            raise ValueError("tracker state: a track is newer than last_t_us")
        tr._tracks, tr._next_id, tr._last_t_us = table, next_id, last_t_us
        return tr


# --- both -----------------------------------------------------------------------------------------------------

class Aggregator:
    """One instant's UAV frames -> :class:`AggregatedFrame` (:func:`merge_views` then :meth:`Tracker.update`)."""

    def __init__(self, radius_m: float = MERGE_RADIUS_M, min_score: float = 0.0, tracker: Tracker | None = None,
                 area: tuple[float, float, float, float] | None = None,
                 duplicate_factor: float = DUPLICATE_FACTOR, one_box_per_uav: bool = True) -> None:
        merge_views([], radius_m, min_score, duplicate_factor)  # validates the parameters
        self.one_box_per_uav = bool(one_box_per_uav)
        self.radius_m = float(radius_m)
        self.min_score = float(min_score)
        self.duplicate_factor = float(duplicate_factor)
        self.tracker = tracker if tracker is not None else Tracker()
        # (x_min, x_max, y_min, y_max), half-open, world metres: merged objects centred outside are not tracked
        # (a shard's core and its handover band: gcs.shards); None = everywhere
        self.area = area
        self.stage_ms: dict[str, float] = {}  # CPU ms of the last aggregate's steps (lif bench gcs --instant-costs)

    def aggregate(self, t_us: int, frames: Sequence[UavFrame]) -> AggregatedFrame:
        """Merge and track the frames of instant ``t_us`` (Unix µs). Out-of-order ``t_us`` -> ValueError,
        and the tracker is unchanged. :attr:`stage_ms` says what the merge and the track took (CPU ms)."""
        c0 = time.thread_time()
        boxes, scores, seen = _merge_arrays(frames, self.radius_m, self.min_score, self.duplicate_factor,
                                            self.one_box_per_uav)
        if self.area is not None and len(boxes):
            x0, x1, y0, y1 = self.area
            x, y = boxes[:, 0], boxes[:, 1]
            keep = np.flatnonzero((x >= x0) & (x < x1) & (y >= y0) & (y < y1))
            boxes, scores, seen = boxes[keep], scores[keep], [seen[i] for i in keep.tolist()]
        c1 = time.thread_time()
        rep = self.tracker._update_arrays(t_us, boxes, scores, seen)  # = tracker.update(t_us, merge_views(...))
        agg = AggregatedFrame._of_columns(int(t_us), rep.ids, rep.box, rep.score, rep.seen.tolist(), rep.vel, rep.age,
                                          rep.hits, tuple(sorted({f.sysid for f in frames})),
                                          int(sum(len(f.scores) for f in frames)))
        self.stage_ms = {"merge": 1e3 * (c1 - c0), "track": 1e3 * (time.thread_time() - c1)}
        return agg
