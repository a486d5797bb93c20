"""Ground-station shards by area: the layout (deploy/scale/shards.toml), the area filter and the handover of
track identities between neighbouring shards. deploy/scale/SCALE.md, "Sharding by area", explains the layout.

    lif gcs run --shards deploy/scale/shards.toml --shard a --db 'postgresql://lif@/lif?host=/run/postgresql' ...

Everything is in the swarm's **world frame** (local ENU metres, x east, y north); rectangles are half-open,
``[x_min, x_max) x [y_min, y_max)``; times are Unix microseconds.

A shard **owns** the objects whose merged centre lies in its core: only those are stored as its objects and drawn
as its own on the live page, so the shards' stores together hold every object once. It **follows** more: every
detection within ``handover_m`` of its core is tracked (the band), so a car that drives across a border already
has a track in the shard it enters. Identities are swarm-wide: a shard's tracker takes new track ids from the
store (:meth:`gcs.store.Store.allocate_track_ids`: one PostgreSQL sequence for the whole swarm), and each
committed instant writes, in the same transaction, a **handover** row for every reported track inside a
neighbour's band (its id, centre, velocity, and whether this shard owns it). Before committing an instant a
shard reads its neighbours' recent handover rows (their own schemas: every shard stays the single writer of its
tables) and relabels (:meth:`gcs.aggregate.Tracker.relabel`):

* a track of its own whose centre is in a neighbour's core takes the id of the neighbour's owned track that it
  matches (position predicted with the row's velocity to this instant, within :data:`MATCH_GATE_M` plus
  :data:`MATCH_SPEED_M_S` per second of age): the owner names the object;
* a track that **enters** its own core near a neighbour (new, or not owned by this shard in the last
  :data:`BIRTH_WINDOW_S`) takes the id of the matching neighbour track of that window, owned rows first: the
  object that the neighbour had keeps its identity when it crosses in, also when the neighbour's rows came too
  late to name it in the band, or this shard (re)started after the neighbour had it.

Neither depends on which shard commits an instant first: a shard that has not seen its neighbour's row for an
instant keeps its own id for that track, which it does not store while the neighbour owns the object, and takes
the owner's at the next instant or when the object crosses in. Nor on when the neighbour came up: its store is
opened on first use and, while it is not there, looked for again every :data:`REOPEN_PERIOD_S` -- and at once
at an instant where an object enters this shard's core from its band, the instant that stores its name. A
restarted shard resumes its tracks and their ids from its store, so a kill -9 changes no id: the newest tracker
snapshot, then the instants after it replayed (:meth:`ShardRole.replay`: each track takes the id that the
instant's stored rows give it, none is drawn).
"""

from __future__ import annotations

import math
import time
import tomllib
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs.aggregate import AggregatedFrame, Tracker
from gcs.store import HandoverRow, Store, StoreError
from lifcore.errors import LifError

__all__ = ["BIRTH_WINDOW_S", "HANDOVER_M", "Layout", "LayoutError", "Rect", "ShardRole", "ShardSpec", "load_layout",
           "shard_url"]

HANDOVER_M = 20.0  # default band around a core in which a shard follows tracks (shards.toml handover_m)
GLOBAL_SCHEMA = "lif_global"  # default schema of the swarm-wide sequence and views (shards.toml [store])
MATCH_GATE_M = 2.0  # a neighbour's track matches ours within this (the merge radius) ...
MATCH_SPEED_M_S = 2.0  # ... plus this much per second between its row and our instant
OWNER_WINDOW_S = 1.0  # rows of the owner this old at most name a track in its core
BIRTH_WINDOW_S = 2.0  # rows this old at most name a track born in our core near the border
FUTURE_US = 100_000  # a neighbour's instant this much after ours is the same capture (the slot tolerance)
REMOTE_PERIOD_S = 0.5  # the live page's copy of the neighbours' objects is this fresh at most
REOPEN_PERIOD_S = 0.5  # a neighbour whose store cannot be opened (not started yet) is tried again this often
REPLAY_MATCH_M = 0.01  # a replayed object is the stored one at its centre (same boxes; the stores keep doubles)


class LayoutError(LifError):
    """The shard layout file is unreadable or inconsistent (named in the message)."""


@dataclass(frozen=True)
class Rect:
    """A half-open world rectangle ``[x_min, x_max) x [y_min, y_max)``, metres."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def contains(self, xy: Any) -> np.ndarray:
        """(N,) bool: which of the points (N, 2) lie inside."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return (p[:, 0] >= self.x_min) & (p[:, 0] < self.x_max) & (p[:, 1] >= self.y_min) & (p[:, 1] < self.y_max)

    def grown(self, m: float) -> Rect:
        return Rect(self.x_min - m, self.x_max + m, self.y_min - m, self.y_max + m)

    def meets(self, other: Rect) -> bool:
        return (self.x_min < other.x_max and other.x_min < self.x_max and self.y_min < other.y_max
                and other.y_min < self.y_max)

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max): the order of ``--bbox`` and :mod:`gcs.footprint`."""
        return (self.x_min, self.y_min, self.x_max, self.y_max)


@dataclass(frozen=True)
class ShardSpec:
    """One ``[[shard]]`` of the layout: its name, core, PostgreSQL schema, link and live-page port."""

    name: str
    core: Rect
    pg_schema: str
    listen: str = ""
    http_port: int = 0


@dataclass(frozen=True)
class Layout:
    """The shards of a swarm (``shards.toml``): ``margin_m`` the BEV range (area filter of UAV frames),
    ``handover_m`` the band a shard follows tracks in, ``global_schema`` the swarm-wide schema."""

    shards: tuple[ShardSpec, ...]
    margin_m: float
    handover_m: float = HANDOVER_M
    global_schema: str = GLOBAL_SCHEMA

    def shard(self, name: str) -> ShardSpec:
        for s in self.shards:
            if s.name == name:
                return s
        raise LayoutError(f"no shard {name!r} in the layout (shards: {', '.join(s.name for s in self.shards)})")

    def owner(self, x: float, y: float) -> str | None:
        """The shard whose core holds (x, y); None outside every core."""
        for s in self.shards:
            if s.core.contains((x, y))[0]:
                return s.name
        return None

    def neighbours(self, name: str) -> list[ShardSpec]:
        """The shards whose band reaches into ``name``'s band (tracks can pass between them)."""
        me = self.shard(name).core.grown(self.handover_m)
        return [s for s in self.shards if s.name != name and s.core.grown(self.handover_m).meets(me)]


def _rect(table: dict[str, Any], where: str) -> Rect:
    try:
        (x0, x1), (y0, y1) = table["core_x_m"], table["core_y_m"]
        r = Rect(float(x0), float(x1), float(y0), float(y1))
    except (KeyError, TypeError, ValueError):
        raise LayoutError(f"{where}: core_x_m and core_y_m must be two numbers each, [min, max]") from None
    if not (r.x_min < r.x_max and r.y_min < r.y_max and all(map(math.isfinite, (r.x_min, r.x_max, r.y_min, r.y_max)))):
        raise LayoutError(f"{where}: the core {r} is empty or not finite")
    return r


def load_layout(path: str | Path) -> Layout:
    """The shard layout of a ``shards.toml``; LayoutError naming the file and what is wrong (overlapping cores,
    a missing key, duplicate names or schemas)."""
    where = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise LayoutError(f"cannot read the shard layout {where}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise LayoutError(f"{where} is not TOML: {exc}") from None
    tables = doc.get("shard")
    if not isinstance(tables, list) or not tables:
        raise LayoutError(f"{where} has no [[shard]] tables")
    shards = []
    for i, t in enumerate(tables):
        w = f"{where} [[shard]] #{i + 1}"
        if not isinstance(t.get("name"), str) or not isinstance(t.get("pg_schema"), str):
            raise LayoutError(f"{w}: needs name and pg_schema (strings)")
        shards.append(ShardSpec(t["name"], _rect(t, f"{w} ({t['name']})"), t["pg_schema"], str(t.get("listen", "")),
                                int(t.get("http_port", 0))))
    for key in ("name", "pg_schema"):
        values = [getattr(s, key) for s in shards]
        if len(set(values)) != len(values):
            raise LayoutError(f"{where}: two shards share a {key} ({values})")
    for a, b in ((a, b) for i, a in enumerate(shards) for b in shards[i + 1:]):
        if a.core.meets(b.core):
            raise LayoutError(f"{where}: the cores of shards {a.name} and {b.name} overlap (an object would have "
                              "two owners)")
    world = doc.get("world", {})
    store = doc.get("store", {})
    try:
        margin = float(world.get("margin_m", 0.0))
        band = float(doc.get("handover_m", world.get("handover_m", HANDOVER_M)))
    except (TypeError, ValueError):
        raise LayoutError(f"{where}: [world] margin_m and handover_m must be numbers") from None
    if not (margin >= 0 and band > 0):
        raise LayoutError(f"{where}: margin_m must be >= 0 and handover_m > 0 metres, got {margin}, {band}")
    return Layout(tuple(shards), margin, band, str(store.get("global_schema", GLOBAL_SCHEMA)))


def shard_url(db: str, schema: str, global_schema: str | None = None, *, strict: bool = True) -> str:
    """The store URL ``db`` (postgresql://...) with ``schema=`` set to the shard's schema (and ``global=``):
    ValueError if ``db`` is not a PostgreSQL URL (the shards share one database: their ids come from one
    sequence in it) or, when ``strict``, already names another schema."""
    if not db.startswith(("postgresql://", "postgres://")):
        raise ValueError(f"sharded stations need a PostgreSQL store (postgresql://...), got {db!r}: the shards share "
                         "one database, and the swarm-wide track ids come from one sequence in it")
    parts = urllib.parse.urlsplit(db)
    query = urllib.parse.parse_qsl(parts.query, keep_blank_values=True)
    named = [v for k, v in query if k == "schema"]
    if strict and named and named[-1] != schema:
        raise ValueError(f"the store URL names schema={named[-1]}, the layout gives this shard {schema}: leave "
                         "schema= out of --db (each shard's schema comes from the layout)")
    query = [(k, v) for k, v in query if k not in ("schema", "global")] + [("schema", schema)]
    if global_schema:
        query.append(("global", global_schema))
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, parts.path,
                                    urllib.parse.urlencode(query, quote_via=urllib.parse.quote), parts.fragment))


# --- matching --------------------------------------------------------------------------------------------------

def latest_rows(rows: Sequence[tuple[Any, ...]]) -> dict[int, tuple[Any, ...]]:
    """{track_id: its newest row} of handover rows ``(t_us, track_id, x, y, vx, vy, owned)``."""
    out: dict[int, tuple[Any, ...]] = {}
    for r in rows:
        cur = out.get(int(r[1]))
        if cur is None or r[0] > cur[0]:
            out[int(r[1])] = r
    return out


def match_rows(t_us: int, xy: np.ndarray, rows: Sequence[tuple[Any, ...]]) -> list[tuple[int, int]]:
    """Pairs (index into ``xy`` (N, 2), track id of a row) of our centres at ``t_us`` and the rows' tracks
    predicted to ``t_us`` with their velocity, closest first, each side once, within the gate."""
    if not len(xy) or not rows:
        return []
    ids = np.array([int(r[1]) for r in rows], dtype=np.int64)
    dt_s = (t_us - np.array([r[0] for r in rows], dtype=np.float64)) * 1e-6
    pred = np.array([(r[2], r[3]) for r in rows]) + np.array([(r[4], r[5]) for r in rows]) * dt_s[:, None]
    d = np.hypot(xy[:, None, 0] - pred[None, :, 0], xy[:, None, 1] - pred[None, :, 1])  # (N, R)
    gate = MATCH_GATE_M + MATCH_SPEED_M_S * np.abs(dt_s)
    ii, jj = np.nonzero(d <= gate[None, :])
    out, used_i, used_j = [], set(), set()
    for k in np.lexsort((ids[jj], ii, d[ii, jj])).tolist():
        i, j = int(ii[k]), int(jj[k])
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            out.append((i, int(ids[j])))
    return out


# --- the shard at run time -------------------------------------------------------------------------------------

class ShardRole:
    """What makes a :class:`gcs.station.GroundStation` one shard of a layout: the area filter, the identity
    handover with the neighbours and their objects for the live page. ``neighbour_db(spec)`` gives the store URL
    of a neighbour (opened read-only, lazily: it may start later than this one)."""

    def __init__(self, layout: Layout, name: str, neighbour_db: Any) -> None:
        self.layout = layout
        self.spec = layout.shard(name)
        self.hear_area = self.spec.core.grown(layout.margin_m)
        self.track_area = self.spec.core.grown(layout.handover_m)
        self.neighbours = layout.neighbours(name)
        self._neighbour_db = neighbour_db
        self._stores: dict[str, Store] = {}
        self._next_try: dict[str, float] = {}
        self._remote: list[dict[str, Any]] = []
        self._remote_at = -math.inf
        self._owned: dict[int, int] = {}  # track id -> last instant (t_us) this shard stored it as its own
        self.counters: dict[str, int] = {"handover_adopted": 0, "handover_conflicts": 0, "outside_area_frames": 0,
                                         "neighbour_errors": 0}

    def hears(self, origin_xy_world_m: tuple[float, float]) -> bool:
        """Whether a UAV frame with this ground point can report on this shard's core (SCALE.md, area filter)."""
        return bool(self.hear_area.contains(origin_xy_world_m)[0])

    def resume(self, store: Store) -> None:
        """Remember which tracks this shard's ``store`` holds as its own in the last :data:`BIRTH_WINDOW_S` before
        its newest instant: what :meth:`resolve` had kept when the last run stopped (after a restart, a track of
        its own is not taken for one entering the core)."""
        ref = store.newest_frame()
        if ref is None:
            return
        owned: dict[int, int] = {}
        for f in store.iter_frames(ref[1] - int(BIRTH_WINDOW_S * 1e6)):  # by id = by time: the newest t wins
            owned.update((o.track_id, f.t_us) for o in store.objects_of(f.id))
        self._owned = owned

    def replay(self, agg: AggregatedFrame, tracker: Tracker, store: Store, frame_id: int) -> AggregatedFrame:
        """Instant ``frame_id`` of this shard's ``store``, aggregated again after a restart (``agg``; ``tracker``
        drawing placeholder ids, not the swarm's sequence): its tracks take the ids that the instant's stored
        objects and handover rows hold, matched by centre (the replay computes the same boxes), then the owned
        objects are kept as :meth:`resolve` kept them. The neighbours' rows are not read again: they may hold
        more now than then, and the stored ids already say what they gave."""
        ids = agg.track_ids.tolist()
        xy = agg.boxes_world[:, :2]
        stored = {o.track_id: (o.x, o.y) for o in store.objects_of(frame_id)}
        stored.update((r[1], (r[2], r[3])) for r in store.handover_rows(agg.t_us, agg.t_us, self.track_area.bbox))
        mapping: dict[int, int] = {}
        if len(ids) and stored:
            sxy = np.array(list(stored.values()), dtype=np.float64)
            d = np.hypot(xy[:, None, 0] - sxy[None, :, 0], xy[:, None, 1] - sxy[None, :, 1])  # (N, S)
            for j, tid in enumerate(stored):
                i = int(np.argmin(d[:, j]))
                if d[i, j] <= REPLAY_MATCH_M and ids[i] != tid:
                    mapping[ids[i]] = tid
        done = tracker.relabel(mapping) if mapping else {}
        if done:
            agg = agg.with_track_ids(np.array([done.get(i, i) for i in ids], dtype=np.int64))
        return self._keep_owned(agg)

    def _store(self, spec: ShardSpec, now: bool = False) -> Store | None:
        """The neighbour's store, opened on first use; None while it cannot be (not started yet), looked for again
        :data:`REOPEN_PERIOD_S` after a failed look, or at once with ``now`` (an object is about to be stored
        under the name its rows give: a neighbour that came up since the last look must not be missed)."""
        from gcs.stores import open_store

        st = self._stores.get(spec.name)
        if st is None and (now or time.monotonic() >= self._next_try.get(spec.name, 0.0)):
            self._next_try[spec.name] = time.monotonic() + REOPEN_PERIOD_S
            try:
                st = self._stores[spec.name] = open_store(self._neighbour_db(spec), create=False)
            except StoreError:
                return None  # not started yet: its tracks are ours to name until it is
        return st

    def _rows(self, spec: ShardSpec, t0_us: int, t1_us: int, now: bool = False) -> list[tuple[Any, ...]]:
        st = self._store(spec, now)
        if st is None:
            return []
        try:
            return st.handover_rows(t0_us, t1_us, self.track_area.bbox)
        except StoreError:
            self.counters["neighbour_errors"] += 1
            return []

    def resolve(self, agg: AggregatedFrame, tracker: Tracker) -> tuple[AggregatedFrame, list[HandoverRow]]:
        """Name this instant's tracks as the neighbours do (module docstring), then keep the owned objects; the
        handover rows to commit with the instant."""
        t = agg.t_us
        ids = agg.track_ids.tolist()
        xy = agg.boxes_world[:, :2]
        own = self.spec.core.contains(xy)
        taken: dict[int, int] = {}  # object index -> id
        for nb in self.neighbours:
            cand = np.flatnonzero(nb.core.contains(xy))  # in its core: the owner's rows name them
            # in our core near it (none of cand, so the owner pass below takes none of these)
            entering = np.flatnonzero(own & nb.core.grown(self.layout.handover_m).contains(xy))
            entering = np.array([i for i in entering.tolist() if i not in taken and ids[i] not in self._owned],
                                dtype=np.int64)
            if not len(cand) and not len(entering):
                continue  # nothing here that its rows could name
            # an entering object is stored under the name given now: look for a neighbour store not open yet
            # at once, not REOPEN_PERIOD_S after the last look (a neighbour that binds its port before it
            # creates its store is not there at our first instant, and its cars may cross within that period)
            rows = self._rows(nb, t - int(BIRTH_WINDOW_S * 1e6), t + FUTURE_US, now=len(entering) > 0)
            if not rows:
                continue
            owner_rows = [r for r in latest_rows([r for r in rows if r[6] and r[0] >= t - OWNER_WINDOW_S * 1e6])
                          .values()]
            for i, tid in match_rows(t, xy[cand], owner_rows):
                taken[int(cand[i])] = tid
            latest = latest_rows(rows)
            for owned_pass in (True, False):  # the owner's rows name an object before the rows of a follower
                left = np.array([i for i in entering.tolist() if i not in taken], dtype=np.int64)
                cands = [r for r in latest.values() if r[6] == owned_pass]
                for i, tid in match_rows(t, xy[left], cands):
                    taken[int(left[i])] = tid
        mapping = {ids[i]: tid for i, tid in taken.items() if ids[i] != tid}
        if mapping:
            done = tracker.relabel(mapping)
            self.counters["handover_adopted"] += len(done)
            self.counters["handover_conflicts"] += len(mapping) - len(done)
            if done:
                agg = agg.with_track_ids(np.array([done.get(i, i) for i in ids], dtype=np.int64))
        bands = [nb.core.grown(self.layout.handover_m).contains(xy) for nb in self.neighbours]
        band = np.flatnonzero(np.logical_or.reduce(bands)) if bands else np.zeros(0, dtype=np.int64)
        # the few objects near a border, one row each, from the columns
        rows = [HandoverRow(tid, x, y, vx, vy, o)
                for tid, (x, y), (vx, vy), o in zip(agg.track_ids[band].tolist(), agg.boxes_world[band, :2].tolist(),
                                                    agg.velocities_xy_m_s[band].tolist(), own[band].tolist(),
                                                    strict=True)]
        return self._keep_owned(agg), rows

    def _keep_owned(self, agg: AggregatedFrame) -> AggregatedFrame:
        """The instant with only the objects (named as they are stored) whose centres lie in the core, by track id,
        remembered as owned at this instant."""
        keep = np.flatnonzero(self.spec.core.contains(agg.boxes_world[:, :2]))
        kept = agg.take(keep[np.argsort(agg.track_ids[keep], kind="stable")])
        horizon = agg.t_us - int(BIRTH_WINDOW_S * 1e6)
        self._owned = {k: v for k, v in self._owned.items() if v >= horizon} | dict.fromkeys(kept.track_ids.tolist(),
                                                                                            agg.t_us)
        return kept

    def remote_objects(self, min_score: float) -> list[dict[str, Any]]:
        """The neighbours' owned objects of their newest instants, for the live page (refreshed at most every
        :data:`REMOTE_PERIOD_S`), each with its ``shard``."""
        now = time.monotonic()
        if now - self._remote_at < REMOTE_PERIOD_S:
            return self._remote
        self._remote_at = now
        out = []
        for nb in self.neighbours:
            st = self._store(nb)
            if st is None:
                continue
            try:
                ref = st.newest_frame()
                objs = [] if ref is None else st.objects_of(ref[0])
            except StoreError:
                self.counters["neighbour_errors"] += 1
                continue
            xy = np.array([(o.x, o.y) for o in objs], dtype=np.float64).reshape(-1, 2)
            for o, mine in zip(objs, nb.core.contains(xy).tolist(), strict=True):
                if mine and o.score >= min_score:
                    out.append({"id": o.track_id, "x": o.x, "y": o.y, "l": o.l, "w": o.w, "yaw": o.yaw,
                                "score": o.score, "seen_by": list(o.seen_by), "shard": nb.name})
        self._remote = out
        return out

    def close(self) -> None:
        for st in self._stores.values():
            st.close()
        self._stores.clear()


# --- the swarm-wide picture ------------------------------------------------------------------------------------

def plot_swarm(records: Sequence[dict[str, Any]], layout: Layout, out_png: str | Path, title: str = "") -> int:
    """Draw a swarm-wide export (``lif gcs export --shards ... --format jsonl`` records) in the world plane: every
    object's centres over time, one colour per swarm-wide track id, one marker per shard that stored it, the
    cores' borders (solid) and handover bands (dashed). Returns the number of tracks drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not records:
        raise ValueError("nothing to draw: the export holds no objects")
    xy = np.array([(r["x_m"], r["y_m"]) for r in records], dtype=np.float64)
    lo, hi = xy.min(axis=0) - 15.0, xy.max(axis=0) + 15.0
    fig, ax = plt.subplots(figsize=(9, 5.2), dpi=110)
    markers = dict(zip([s.name for s in layout.shards], "o^sDvP*X", strict=False))
    for s in layout.shards:
        for x in (s.core.x_min, s.core.x_max):
            if lo[0] <= x <= hi[0]:
                ax.axvline(x, color="black", lw=1.5)
        for x in (s.core.x_min - layout.handover_m, s.core.x_max + layout.handover_m):
            if lo[0] <= x <= hi[0]:
                ax.axvline(x, color="grey", lw=0.8, ls="--")
        cx = min(max((s.core.x_min + s.core.x_max) / 2, lo[0] + 10), hi[0] - 10)
        ax.text(cx, hi[1] - 3, f"shard {s.name} core", ha="center", va="top", fontsize=10)
    ids = sorted({int(r["track_id"]) for r in records})
    cmap = plt.get_cmap("tab10")
    for n, tid in enumerate(ids):
        mine = sorted((r for r in records if int(r["track_id"]) == tid), key=lambda r: r["t_us"])
        pts = np.array([(r["x_m"], r["y_m"]) for r in mine])
        ax.plot(pts[:, 0], pts[:, 1], color=cmap(n % 10), lw=1, alpha=0.6)
        for shard in sorted({r["shard"] for r in mine}):
            sel = np.array([(r["x_m"], r["y_m"]) for r in mine if r["shard"] == shard])
            ax.scatter(sel[:, 0], sel[:, 1], color=cmap(n % 10), marker=markers.get(shard, "o"), s=28,
                       label=f"track {tid}, shard {shard}")
        ax.annotate(f"id {tid}", pts[-1], textcoords="offset points", xytext=(4, 6), fontsize=9, color=cmap(n % 10))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m, world frame)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title or f"swarm-wide export: {len(ids)} tracks, {len(records)} object records "
                 "(marker = the shard that stored it)", fontsize=10)
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)
    return len(ids)
