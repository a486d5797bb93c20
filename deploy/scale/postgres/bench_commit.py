"""Time ``commit_frame`` of one demo-sized instant on both stores, in one run (README, "The station's database").

    PYTHONPATH=. python deploy/scale/postgres/bench_commit.py [--frames 300] [--objects 295] [--messages 65]

SQLite: a file in a temporary folder (WAL, synchronous=FULL). PostgreSQL: a throw-away local server that this
script starts (tests/pg_helpers.py: initdb, unix socket; as root it runs as the ``postgres`` user), the store with
PostGIS footprints where the server has them, the default ``synchronous_commit = on``. Prints per-commit median
and p99 in ms for each store and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from gcs.store import MessageRow, ObjectRow, Store
from gcs.stores import open_store
from tests.pg_helpers import pg_cluster, skip_reason

T0_US = 1_800_000_000_000_000


def _instant(k: int, n_obj: int, n_msg: int) -> tuple:
    rng = np.random.default_rng(k)
    xy = rng.uniform(-100, 100, (n_obj, 2)).tolist()
    objs = [ObjectRow(k * 1000 + i, xy[i][0], xy[i][1], 0.8, 4.5, 1.9, 1.6, 0.3, 0.7, (1, 2, 3), 1.0, 0.5)
            for i in range(n_obj)]
    msgs = [MessageRow(T0_US + k * 100_000 + j, 1 + j % 5, "fused_boxes", bytes(rng.integers(0, 256, 276, np.uint8)),
                       T0_US + k * 100_000, k, j, n_msg, 23) for j in range(n_msg)]
    state = {"next_track": (k + 1) * 1000, "tracks": [[float(v) for v in row] for row in rng.normal(size=(40, 8))]}
    return msgs, T0_US + k * 100_000, objs, [1, 2, 3, 4, 5], state


def _time(store: Store, name: str, frames: int, n_obj: int, n_msg: int) -> list[float]:
    ms = []
    for k in tqdm(range(frames), desc=name, unit="commit"):
        args = _instant(k, n_obj, n_msg)
        t = time.perf_counter()
        store.commit_frame(*args)
        ms.append(1e3 * (time.perf_counter() - t))
    return ms


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--objects", type=int, default=295, help="objects per instant (a demo instant: ~295)")
    ap.add_argument("--messages", type=int, default=65, help="messages per instant (a demo instant: ~65)")
    a = ap.parse_args()
    reason = skip_reason()
    if reason:
        print(f"bench_commit: {reason}", file=sys.stderr)
        return 2
    rows = {}
    with tempfile.TemporaryDirectory() as tmp, pg_cluster() as cluster:
        for name, db in (("sqlite", str(Path(tmp) / "g.sqlite")), ("postgresql", cluster.url("bench"))):
            with open_store(db) as store:
                extra = " + PostGIS" if getattr(store, "postgis", False) else ""
                ms = _time(store, name + extra, a.frames, a.objects, a.messages)
            rows[name + extra] = (float(np.median(ms)), float(np.percentile(ms, 99)))
    for name, (p50, p99) in rows.items():
        print(f"{name:>22}: commit of {a.objects} objects + {a.messages} messages: median {p50:.2f} ms, "
              f"p99 {p99:.2f} ms ({a.frames} commits)")
    (lite, _), (pg, _) = rows.values()
    print(f"{'ratio':>22}: PostgreSQL median / SQLite median = {pg / lite:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
