"""Exports of a ground-station store: JSON lines, CSV and GeoJSON (``lif gcs export``, :mod:`lif.gcs_cli`).

    lif gcs export --db gcs.db --format geojson [--out objects.geojson] [--origin LAT,LON[,ALT]] [--since-us T]
                   [--bbox X_MIN,Y_MIN,X_MAX,Y_MAX]     (--db: an SQLite file or a postgresql://...?schema=S URL)

One record per aggregated object per frame, oldest frame first, objects by track id. jsonl and csv carry the
same columns (:data:`COLUMNS`): world ENU metres around the geodetic origin (box centre, size with l along the
heading), yaw radians CCW from +x (east) and degrees, velocity m/s, and the centre's WGS-84 lat/lon/alt through
the origin (:func:`lifcore.geodesy.geodetic_from_enu`). In csv ``seen_by`` is the sysids joined by ``;``.
GeoJSON (RFC 7946): a FeatureCollection, one Feature per object per frame whose geometry is the Polygon of the
box footprint ([lon, lat] positions, exterior ring counter-clockwise and closed); the origin is a foreign member.

A file export is written to a temporary name and renamed when complete, so a failed export leaves no half file.
Exporting an older-schema db migrates it (one transaction, see :mod:`gcs.store`). ``--bbox`` keeps the objects
whose ground footprint meets the rectangle (world ENU metres, :mod:`gcs.footprint`). ``--shards FILE`` exports
the swarm: every shard's owned objects (:mod:`gcs.shards`), each object once, with a ``shard`` column.
"""

from __future__ import annotations

import csv
import heapq
import json
import math
import os
import sys
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from gcs.footprint import BBox, check_bbox, footprint_enu
from gcs.shards import Layout, ShardSpec, shard_url
from gcs.store import FrameRecord, ObjectRow, Store, StoreError, is_postgres_url
from gcs.stores import open_store
from lifcore.geodesy import DEFAULT_ORIGIN, GeoOrigin, geodetic_from_enu

FORMATS = ("jsonl", "csv", "geojson")
COLUMNS = ("frame_id", "t_us", "track_id", "x_m", "y_m", "z_m", "l_m", "w_m", "h_m", "yaw_rad", "yaw_deg",
           "score", "seen_by", "vx_mps", "vy_mps", "lat_deg", "lon_deg", "alt_m")
_DEG_DIGITS = 9  # 1e-9 deg ~ 0.1 mm


SWARM_COLUMNS = ("shard", *COLUMNS)
Records = Iterator[tuple[str | None, FrameRecord, list[ObjectRow]]]  # (shard or None, frame, its objects)


def _records(store: Store, since_t_us: int | None, bbox: BBox | None, shard: ShardSpec | None = None) -> Records:
    """The frames of one store with their objects; of a shard's store only the objects it owns (centre in its
    core), so that the shards' records together hold each object once."""
    for frame in store.iter_frames(since_t_us):
        if frame.n_objects:
            objs = store.objects_of(frame.id, bbox)
            if shard is not None:
                mine = shard.core.contains(np.array([(o.x, o.y) for o in objs]).reshape(-1, 2)).tolist()
                objs = [o for o, m in zip(objs, mine, strict=True) if m]
            if objs:
                yield (None if shard is None else shard.name), frame, objs


def swarm_records(stores: list[tuple[ShardSpec, Store]], since_t_us: int | None = None,
                  bbox: BBox | None = None) -> Records:
    """Every shard's owned objects, instant by instant over all shards (by ``t_us``, then shard name): the
    swarm-wide picture, each object once, with its swarm-wide track id (:mod:`gcs.shards`)."""
    return heapq.merge(*(_records(st, since_t_us, bbox, spec) for spec, st in stores),
                       key=lambda r: (r[1].t_us, r[0]))


def _row(shard: str | None, frame: FrameRecord, o: ObjectRow, geo: NDArray[np.float64]) -> dict[str, Any]:
    return {
        **({} if shard is None else {"shard": shard}),
        "frame_id": frame.id, "t_us": frame.t_us, "track_id": o.track_id,
        "x_m": o.x, "y_m": o.y, "z_m": o.z, "l_m": o.l, "w_m": o.w, "h_m": o.h,
        "yaw_rad": o.yaw, "yaw_deg": math.degrees(o.yaw), "score": o.score, "seen_by": list(o.seen_by),
        "vx_mps": o.vx, "vy_mps": o.vy,
        "lat_deg": round(float(geo[0]), _DEG_DIGITS), "lon_deg": round(float(geo[1]), _DEG_DIGITS),
        "alt_m": float(geo[2]),
    }


def _write_jsonl(records: Records, f: IO[str], origin: GeoOrigin, swarm: bool) -> int:
    n = 0
    for shard, frame, objs in records:
        geo = geodetic_from_enu([(o.x, o.y, o.z) for o in objs], origin)
        for o, g in zip(objs, geo, strict=True):
            f.write(json.dumps(_row(shard, frame, o, g), allow_nan=False) + "\n")
            n += 1
    return n


def _write_csv(records: Records, f: IO[str], origin: GeoOrigin, swarm: bool) -> int:
    w = csv.DictWriter(f, fieldnames=SWARM_COLUMNS if swarm else COLUMNS, lineterminator="\n")
    w.writeheader()
    n = 0
    for shard, frame, objs in records:
        geo = geodetic_from_enu([(o.x, o.y, o.z) for o in objs], origin)
        for o, g in zip(objs, geo, strict=True):
            row = _row(shard, frame, o, g)
            row["seen_by"] = ";".join(str(s) for s in o.seen_by)
            w.writerow(row)
            n += 1
    return n


def _write_geojson(records: Records, f: IO[str], origin: GeoOrigin, swarm: bool) -> int:
    head = {"type": "FeatureCollection",
            "lif_origin": {"lat_deg": origin.lat_deg, "lon_deg": origin.lon_deg, "alt_m": origin.alt_m}}
    f.write(json.dumps(head)[:-1] + ', "features": [')
    n = 0
    for shard, frame, objs in records:
        corners = footprint_enu(objs)  # (N, 4, 2)
        xyz = np.concatenate([corners, np.zeros(corners.shape[:-1] + (1,))], axis=-1)
        geo = geodetic_from_enu(xyz, origin)  # (N, 4, 3) lat, lon, alt
        centre = geodetic_from_enu([(o.x, o.y, o.z) for o in objs], origin)
        for o, g, c in zip(objs, geo, centre, strict=True):
            ring = [[round(float(lon), _DEG_DIGITS), round(float(lat), _DEG_DIGITS)] for lat, lon, _ in g]
            ring.append(list(ring[0]))
            feature = {
                "type": "Feature",
                "id": f"{frame.id}:{o.track_id}" if shard is None else f"{shard}:{frame.id}:{o.track_id}",
                "geometry": {"type": "Polygon", "coordinates": [ring]},
                "properties": {
                    **({} if shard is None else {"shard": shard}),
                    "frame_id": frame.id, "t_us": frame.t_us, "track_id": o.track_id, "score": o.score,
                    "seen_by": list(o.seen_by), "yaw_deg": math.degrees(o.yaw), "size": [o.l, o.w, o.h],
                    "z_m": o.z, "alt_m": float(c[2]), "vx_mps": o.vx, "vy_mps": o.vy,
                    "center": [round(float(c[1]), _DEG_DIGITS), round(float(c[0]), _DEG_DIGITS)],
                },
            }
            f.write(("\n" if n == 0 else ",\n") + json.dumps(feature, allow_nan=False))
            n += 1
    f.write("\n]}\n")
    return n


_WRITERS = {"jsonl": _write_jsonl, "csv": _write_csv, "geojson": _write_geojson}


def export(db_path: str | Path, fmt: str, out_path: str | Path, origin: GeoOrigin = DEFAULT_ORIGIN,
           *, since_t_us: int | None = None, bbox: BBox | None = None, layout: Layout | None = None) -> int:
    """Write every aggregated object of every frame (``t_us >= since_t_us``) of the store ``db_path`` (an SQLite
    file or a ``postgresql://`` URL: :func:`gcs.stores.open_store`) as ``fmt`` to ``out_path`` (``"-"``: stdout);
    with ``bbox`` (x_min, y_min, x_max, y_max, world ENU metres) only the objects whose footprint meets that area
    (:mod:`gcs.footprint`; in SQL on a PostGIS store). Returns the number of object records written.

    With ``layout`` (:func:`gcs.shards.load_layout`), the swarm-wide export instead: ``db_path`` is the shards'
    database (postgresql://..., no ``schema=``), and the records are every shard's owned objects, instant by
    instant (:func:`swarm_records`), each with a ``shard`` column; a shard whose schema does not exist yet is
    left out (its name goes to stderr).

    Raises ValueError for an unknown format or a malformed area, StoreError for a missing / foreign / too-new
    store, OSError for I/O.
    """
    if fmt not in _WRITERS:
        raise ValueError(f"unknown export format {fmt!r}; choose from {', '.join(FORMATS)}")
    writer = _WRITERS[fmt]
    area = None if bbox is None else check_bbox(bbox)
    with ExitStack() as stack:
        if layout is None:
            store = stack.enter_context(open_store(db_path, create=False))
            records = _records(store, since_t_us, area)
        else:
            stores = []
            for spec in layout.shards:
                try:
                    st = open_store(shard_url(str(db_path), spec.pg_schema, layout.global_schema), create=False)
                except StoreError as exc:
                    print(f"lif gcs export: shard {spec.name} left out: {exc}", file=sys.stderr)
                    continue
                stores.append((spec, stack.enter_context(st)))
            if not stores:
                raise StoreError(f"no shard of the layout has a store in {db_path}")
            records = swarm_records(stores, since_t_us, area)
        if str(out_path) == "-":
            n = writer(records, sys.stdout, origin, layout is not None)
            sys.stdout.flush()
            return n
        out = Path(out_path)
        if not is_postgres_url(db_path) and out.resolve() == Path(db_path).resolve():
            raise ValueError(f"refusing to overwrite the database {db_path} with the export")
        tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
        try:
            with open(tmp, "w", encoding="utf-8", newline="") as f:
                n = writer(records, f, origin, layout is not None)
            os.replace(tmp, out)
        finally:
            if tmp.exists():
                tmp.unlink()
    return n
