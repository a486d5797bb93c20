"""``lif gcs``: run the ground station (``run``), export its store (``export``), score its aggregate (``score``)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gcs import export as gexport
from gcs import store as gstore
from gcs.station import FRAME_WAIT_MS
from gcs.stores import open_store
from lif.errors import CliError
from lifcore.geodesy import DEFAULT_ORIGIN, GeoOrigin

if TYPE_CHECKING:
    from gcs.web import LiveServer


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="gcs_command", metavar="GCS_COMMAND")
    p = sub.add_parser("run", help="receive every UAV's fused results, aggregate, store, serve the live page",
                       description="The ground station: signed LIF messages in, an aggregated world picture per "
                                   "instant into its store (SQLite or PostgreSQL) and onto a live web page.")
    p.add_argument("--listen", default=None,
                   help="link URL (udpin:HOST:PORT, or udpout:HOST:PORT to a radio emulator / router; default "
                        "udpin:0.0.0.0:14550, or the shard's listen of --shards)")
    p.add_argument("--key", default="", help="32-byte signing key file of the swarm (lif mavlink keygen)")
    p.add_argument("--db", default="out/gcs.sqlite", metavar="FILE|URL",
                   help="the store, created or resumed: an SQLite file (default out/gcs.sqlite), or a PostgreSQL "
                        "URL postgresql://[user@]host[:port]/dbname[?schema=NAME] (README, the station's database)")
    p.add_argument("--http-port", type=int, default=None,
                   help="port of the live page (0 = none; default 8765, or the shard's http_port of --shards)")
    p.add_argument("--http-host", default="127.0.0.1",
                   help="address of the live page (default loopback only; to reach it from elsewhere use an SSH "
                        "tunnel or a TLS reverse proxy: README, live page, 'Who may see it')")
    p.add_argument("--http-token-file", default="", metavar="FILE",
                   help="the live page's access token, one line (mode 0600; created with a fresh token if missing); "
                        "default: a new token each start, printed with the URL")
    p.add_argument("--http-allow-host", action="append", default=[], metavar="NAME",
                   help="one more Host name the live page answers to, e.g. a reverse proxy's public name "
                        "(repeatable; loopback names and the bound address always are)")
    p.add_argument("--sse-stream-s", type=float, default=30.0,
                   help="seconds an SSE stream lasts before the page reconnects (headless screenshots want ~1)")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to run (0 = until SIGTERM/SIGINT)")
    p.add_argument("--frame-wait-ms", type=int, default=FRAME_WAIT_MS,
                   help=f"deadline of an instant after its first packet (default {FRAME_WAIT_MS})")
    p.add_argument("--dataset", default="", help="UAV3D-format dataset being replayed: its GT on the live page")
    p.add_argument("--split", default="val")
    p.add_argument("--scene", default="", help="the replayed scene (with --dataset)")
    p.add_argument("--shards", default="", metavar="FILE",
                   help="the shard layout (deploy/scale/shards.toml): run as one shard of it (with --shard); --db is "
                        "then the shards' PostgreSQL database, without schema= (the layout names each schema)")
    p.add_argument("--shard", default="", metavar="NAME", help="this station's shard in --shards")
    p.set_defaults(func=_run)
    register_export(sub)
    m = sub.add_parser("migrate", help="create a store or bring it to this version's schema (what run does first)",
                       description="Create the store, or apply the schema versions it lacks (one transaction), and "
                                   "say its version: for setting up a PostgreSQL schema before the stations start.")
    m.add_argument("--db", required=True, metavar="FILE|URL", help="an SQLite file or a postgresql://... URL")
    m.set_defaults(func=_cmd_migrate)
    register_score(sub)
    pl = sub.add_parser("plot", help="draw a swarm-wide export (lif gcs export --shards ... --format jsonl) as a PNG",
                        description="The world plane of a sharded run: each object's centres over time, one colour "
                                    "per swarm-wide track id, one marker per shard that stored it, the shards' "
                                    "borders and handover bands.")
    pl.add_argument("--jsonl", required=True, metavar="FILE",
                    help="the export (lif gcs export --shards --format jsonl)")
    pl.add_argument("--shards", required=True, metavar="FILE", help="the layout it was run with")
    pl.add_argument("--out", required=True, metavar="PNG")
    pl.set_defaults(func=_cmd_plot)


def _cmd_plot(args: argparse.Namespace) -> int:
    import json

    from gcs.shards import LayoutError, load_layout, plot_swarm

    try:
        layout = load_layout(args.shards)
        lines = Path(args.jsonl).read_text(encoding="utf-8").splitlines()
        records = [json.loads(line) for line in lines if line.strip()]
        if records and "shard" not in records[0]:
            raise ValueError(f"{args.jsonl} has no shard column: export it with --shards")
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        n = plot_swarm(records, layout, args.out)
    except (LayoutError, OSError, ValueError) as exc:
        raise CliError(f"lif gcs plot: {exc}") from None
    print(f"lif gcs plot: {n} tracks, {len(records)} records drawn into {args.out}", file=sys.stderr)
    return 0


def gt_provider(dataset: str, split: str, scene: str) -> Any:
    """GT boxes of the keyframe whose UAV positions best match the UAVs' reported origins (a replay's truth)."""
    from edge.camera import ReplayCameraSource
    from gcs.score import nearest_keyframe

    src = ReplayCameraSource(dataset, split, scene, 0)
    frames = [src.sample(k) for k in src.frame_indices]
    pos = np.stack([[u.ground_point_world[:2] for u in s.uavs] for s in frames])  # (K, U, 2)

    def gt_at(origins: dict[int, tuple[float, float]]) -> list:
        return list(frames[nearest_keyframe(pos, origins)].boxes_world)

    return gt_at


def _start_live(args: argparse.Namespace) -> LiveServer:
    """The live page's server, started, its URL printed (with the token unless it came from a file)."""
    from gcs.web import LiveServer, read_token_file, write_token_file

    token = None
    if args.http_token_file:
        path = Path(args.http_token_file)
        token = read_token_file(path) if path.exists() else write_token_file(path)
    try:
        live = LiveServer(args.http_host, args.http_port, token=token, allowed_hosts=args.http_allow_host,
                          max_stream_s=args.sse_stream_s).start()
    except ValueError as exc:
        raise CliError(f"--http-allow-host: {exc}") from None
    except OSError as exc:
        raise CliError(f"cannot serve the live page on {args.http_host}:{args.http_port}: "
                       f"{exc.strerror or exc}") from None
    # a token from a file stays out of the console (it may be logged); a fresh one must be shown to be used
    where = (live.page_url if token is None
             else f"{live.url} (token in {args.http_token_file}: open {live.url}?token=TOKEN)")
    print(f"lif gcs: live page at {where}", file=sys.stderr, flush=True)
    return live


def _run(args: argparse.Namespace) -> int:
    from gcs.station import GCS_COMPID, GCS_SYSID, GroundStation
    from lif.errors import CliError
    from lifcore.mavlink.secure_link import REJECT_REASONS, KeyFileError, SecureLink, load_key
    from lifcore.mavlink.transport import open_transport

    if not args.key:
        raise CliError("--key is required: the ground station accepts only signed LIF messages")
    shard = _shard_role(args)
    if args.listen is None:
        args.listen = shard.spec.listen if shard is not None and shard.spec.listen else "udpin:0.0.0.0:14550"
    if args.http_port is None:
        args.http_port = shard.spec.http_port if shard is not None else 8765
    try:
        key = load_key(args.key)
    except KeyFileError as exc:
        raise CliError(str(exc)) from None
    if not gstore.is_postgres_url(args.db):
        Path(args.db).parent.mkdir(parents=True, exist_ok=True)
    try:
        link = SecureLink(open_transport(args.listen), key, 250, GCS_SYSID, GCS_COMPID)
    except (OSError, ValueError) as exc:
        raise CliError(f"cannot open {args.listen}: {exc}") from None
    try:
        live = _start_live(args) if args.http_port else None
    except BaseException:
        link.close()
        raise
    try:
        store = open_store(args.db)
    except gstore.StoreError as exc:
        if live is not None:
            live.close()
        link.close()
        raise CliError(str(exc)) from None
    gt = gt_provider(args.dataset, args.split, args.scene) if args.dataset and args.scene else None
    station = GroundStation(link, store, live, frame_wait_ms=args.frame_wait_ms, gt_at=gt, shard=shard,
                            idle_upkeep=True)
    if station.counters["resumed"]:
        print(f"lif gcs: resumed {store.path} after t = {station.last_t_us} us", file=sys.stderr, flush=True)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    try:
        station.run(args.duration if args.duration > 0 else float("inf"), stop.is_set)
    finally:
        c = station.link_counters()
        # every reason, zeros too (/state's names with spaces); accepted counts frames, rejected datagrams
        reasons = ", ".join(f"{k.replace('_', ' ')} {c[k]}" for k in REJECT_REASONS)
        print(f"lif gcs: {station.counters['frames']} frames stored in {store.path}; accepted {c['accepted']}, "
              f"rejected {c['rejected']} ({reasons}), late {station.counters['late']}", file=sys.stderr, flush=True)
        store.close()
        link.close()
        if shard is not None:
            shard.close()
        if live is not None:
            live.close()
    return 0


def _shard_role(args: argparse.Namespace) -> Any:
    """The station's :class:`gcs.shards.ShardRole` (None without --shard); ``args.db`` becomes its schema's URL."""
    if bool(args.shards) != bool(args.shard):
        raise CliError("--shards FILE and --shard NAME go together")
    if not args.shard:
        return None
    from gcs.shards import LayoutError, ShardRole, load_layout, shard_url

    try:
        layout = load_layout(args.shards)
        spec = layout.shard(args.shard)
        base = args.db
        args.db = shard_url(base, spec.pg_schema, layout.global_schema)
    except (LayoutError, ValueError) as exc:
        raise CliError(f"--shards/--shard/--db: {exc}") from None
    return ShardRole(layout, spec.name,
                     lambda nb: shard_url(base, nb.pg_schema, layout.global_schema, strict=False))


# --- lif gcs export ---------------------------------------------------------------------------------------------

def parse_origin(text: str) -> GeoOrigin:
    """``LAT,LON`` or ``LAT,LON,ALT`` (degrees, degrees, metres) -> GeoOrigin; argparse type."""
    parts = [p.strip() for p in text.split(",")]
    try:
        if len(parts) not in (2, 3):
            raise ValueError("expected LAT,LON or LAT,LON,ALT")
        return GeoOrigin(*(float(p) for p in parts))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"bad --origin {text!r}: {exc}") from exc


def parse_bbox(text: str) -> tuple[float, float, float, float]:
    """``X_MIN,Y_MIN,X_MAX,Y_MAX`` (world ENU metres) -> a checked area; argparse type."""
    from gcs.footprint import check_bbox

    try:
        return check_bbox([float(p) for p in text.split(",")])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"bad --bbox {text!r}: {exc}") from exc


def _format_of(args: argparse.Namespace) -> str:
    if args.format:
        return str(args.format)
    suffix = Path(args.out).suffix.lower().lstrip(".") if args.out != "-" else ""
    guess = {"json": "geojson", "ndjson": "jsonl"}.get(suffix, suffix)
    if guess in gexport.FORMATS:
        return guess
    raise CliError(f"give --format ({', '.join(gexport.FORMATS)}): it cannot be told from --out {args.out!r}")


def _cmd_export(args: argparse.Namespace) -> int:
    fmt = _format_of(args)
    try:
        layout = None
        if args.shards:
            from gcs.shards import load_layout

            layout = load_layout(args.shards)
        n = gexport.export(args.db, fmt, args.out, args.origin, since_t_us=args.since_us, bbox=args.bbox,
                           layout=layout)
    except (gstore.StoreError, ValueError, OSError) as exc:
        raise CliError(str(exc)) from exc
    where = "stdout" if args.out == "-" else args.out
    shown = parse_url_shown(args.db)
    area = "" if args.bbox is None else " in x,y [{}, {}] x [{}, {}] m".format(*args.bbox[0::2], *args.bbox[1::2])
    whose = f"every shard of {args.shards} in " if args.shards else ""
    print(f"lif gcs export: {n} object records{area} from {whose}{shown} written to {where} as {fmt}",
          file=sys.stderr)
    return 0


def parse_url_shown(db: str) -> str:
    """The store's name for messages: a PostgreSQL URL without its password, a file path as it is."""
    if gstore.is_postgres_url(db):
        from gcs.store_pg import parse_url

        try:
            return parse_url(db)[2]
        except ValueError:
            return "the PostgreSQL store"
    return db


def _cmd_migrate(args: argparse.Namespace) -> int:
    try:
        with open_store(args.db) as store:
            extra = (", PostGIS footprints" if getattr(store, "postgis", False) else "")
            print(f"lif gcs migrate: {store.path} is at store version {store.schema_version}{extra}",
                  file=sys.stderr)
    except gstore.StoreError as exc:
        raise CliError(str(exc)) from exc
    return 0


def register_export(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``export`` to the ``lif gcs`` subcommands (``subparsers`` from ``parser.add_subparsers()``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "export", help="export the stored aggregated objects as JSON lines, CSV or GeoJSON",
        description="Export every aggregated object of every stored frame (one record per object per frame).")
    p.add_argument("--db", required=True, metavar="FILE|URL",
                   help="the ground-station store: an SQLite file or a postgresql://...[?schema=NAME] URL")
    p.add_argument("--format", choices=gexport.FORMATS, help="output format (default: from --out's extension)")
    p.add_argument("--out", default="-", metavar="FILE", help="output file (default: stdout)")
    p.add_argument("--origin", type=parse_origin, default=DEFAULT_ORIGIN, metavar="LAT,LON[,ALT]",
                   help="geodetic origin of the world frame, degrees and metres (default "
                   f"{DEFAULT_ORIGIN.lat_deg},{DEFAULT_ORIGIN.lon_deg},{DEFAULT_ORIGIN.alt_m})")
    p.add_argument("--since-us", type=int, default=None, metavar="T",
                   help="only frames with t_us >= T (Unix microseconds)")
    p.add_argument("--bbox", type=parse_bbox, default=None, metavar="X_MIN,Y_MIN,X_MAX,Y_MAX",
                   help="only objects whose ground footprint meets this rectangle (world ENU metres; in SQL with "
                        "PostGIS)")
    p.add_argument("--shards", default="", metavar="FILE",
                   help="the swarm-wide export: every shard of this layout (deploy/scale/shards.toml) in the "
                        "PostgreSQL database --db (no schema=), each object once (the shard that owns it), with a "
                        "shard column")
    p.set_defaults(func=_cmd_export)
    return p


# --- lif gcs score ----------------------------------------------------------------------------------------------

def register_score(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``score`` to the ``lif gcs`` subcommands."""
    from edge.swarm import DEFAULT_MODELS

    p: argparse.ArgumentParser = subparsers.add_parser(
        "score", help="score the station's aggregate and tracks against a dataset's truth, next to every node's",
        description="The station's aggregate (UAV3D protocol, every score kept) next to every node's fused boxes on "
                    "the same GT, and its tracks' MOTA / IDF1 / HOTA (TrackEval). Without --db: a lockstep swarm "
                    "over the dataset (as lif edge swarm) reports through a real ground station in this process.")
    p.add_argument("--dataset", required=True, help="UAV3D-format dataset (e.g. data/val4)")
    p.add_argument("--split", default="val", choices=("train", "val", "test"))
    p.add_argument("--db", default="", metavar="FILE",
                   help="score this station database (a real run, e.g. out/demo/gcs.sqlite) instead; needs --scene")
    p.add_argument("--scene", default="", help="the scene replayed into --db (e.g. 1)")
    p.add_argument("--uavs", default="full,full,full,full,full", help="one detector per UAV (lif edge swarm --uavs)")
    p.add_argument("--models", default=str(DEFAULT_MODELS), help="folder of `lif export` models")
    p.add_argument("--scenes", type=int, default=None, help="first N scenes only")
    p.add_argument("--frames", type=int, default=None, help="first N keyframes of each scene only")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    g = p.add_argument_group("the station's aggregation (without --db; defaults: what lif gcs run does)")
    g.add_argument("--merge-radius", type=float, default=None, metavar="M", help="merge radius, metres (2)")
    g.add_argument("--duplicate-factor", type=float, default=None, metavar="F",
                   help="soft-NMS factor for an object within the radius of a better one (1 = off)")
    g.add_argument("--score-memory", type=float, default=None, metavar="M",
                   help="share of a track's previous score in its new one (0 = the detection's own)")
    g.add_argument("--still-m-s", type=float, default=None, metavar="V",
                   help="tracks slower than this are predicted where they were (0 = constant velocity always)")
    g.add_argument("--any-boxes-per-object", action="store_true",
                   help="let one object take several boxes of one UAV (the merge before issue 15's fix)")
    p.add_argument("--track-min-scores", default="", metavar="S,S",
                   help="also score the tracks shown from these scores up (comma-separated; default: the live "
                        "page's cut only)")
    p.add_argument("--json", default="", metavar="FILE", help="also write the scores here")
    p.set_defaults(func=_cmd_score)
    return p


def _aggregator_factory(args: argparse.Namespace) -> Callable[[], Any]:
    """A fresh station aggregator per scene with ``lif gcs score``'s aggregation options (ValueError if bad)."""
    from gcs.aggregate import DUPLICATE_FACTOR, MERGE_RADIUS_M, SCORE_MEMORY, STILL_M_S, Aggregator, Tracker

    radius = MERGE_RADIUS_M if args.merge_radius is None else args.merge_radius
    dup = DUPLICATE_FACTOR if args.duplicate_factor is None else args.duplicate_factor
    mem = SCORE_MEMORY if args.score_memory is None else args.score_memory
    still = STILL_M_S if args.still_m_s is None else args.still_m_s

    def make() -> Aggregator:
        return Aggregator(radius, tracker=Tracker(score_memory=mem, still_m_s=still),
                          duplicate_factor=dup, one_box_per_uav=not args.any_boxes_per_object)

    make()  # the options' errors before the swarm runs
    return make


def _score_list(text: str) -> list[float]:
    """``--track-min-scores``: comma-separated scores in [0, 1]; ValueError naming the bad item."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        try:
            v = float(item)
        except ValueError:
            raise ValueError(f"--track-min-scores: {item!r} is not a number") from None
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"--track-min-scores: {v:g} is not a score in [0, 1]")
        out.append(v)
    return out


def _cmd_score(args: argparse.Namespace) -> int:
    import json

    from gcs.score import format_score, format_tracks, score_instants, track_metrics
    from lif.gcs_score import instants_from_run, instants_from_store

    try:
        cuts = _score_list(args.track_min_scores)
        if args.db:
            if not args.scene:
                raise CliError("--db needs --scene: the scene that was replayed into it")
            instants = instants_from_store(args.db, args.dataset, args.split, args.scene)
        else:
            from edge.swarm import run_swarm

            make_aggregator = _aggregator_factory(args)
            specs = [s.strip() for s in args.uavs.split(",") if s.strip()]
            run = run_swarm(args.dataset, args.split, specs, args.models, scenes=args.scenes, frames=args.frames,
                            threads=args.threads)
            instants = instants_from_run(run, args.dataset, args.split, make_aggregator)
        if not instants:
            raise CliError("nothing to score: no instant with fused boxes" + (f" in {args.db}" if args.db else ""))
        det = score_instants(instants)
        mot = track_metrics(instants)
        more = [track_metrics(instants, c) for c in cuts if c != mot["min_score"]]
    except (FileNotFoundError, ValueError, gstore.StoreError, ImportError) as exc:
        raise CliError(str(exc)) from None
    print(format_score(det, mot))
    for m in more:
        print(format_tracks(m))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"detection": det, "tracking": mot, "tracking_at": more}, indent=2,
                                              default=float) + "\n")
    return 0
