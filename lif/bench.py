"""``lif bench``: benchmarks that print tables (and write them as JSON).

    lif bench edge [--models DIR] [--weights DIR] [--dataset DIR --split val] [--frames 30] [--warmup 3]
                   [--threads 2] [--backends ort-fp32,ort-int8,torch] [--busy-cores 0] [--json FILE]

    lif bench gcs [--uavs 10,50,100,200,500] [--store sqlite,postgresql] [--db URL]
                  [--rate-hz 10] [--duration 10] [--warmup 2] [--json FILE]

    lif bench gcs --flood 4000,47000,max [--flood-kind mix] [--flood-ports 4] [--uavs 4] [--duration 3]

    lif bench gcs --instant-costs [--uavs 10,50,200,500] [--store sqlite,postgresql] [--instants 20] [--json FILE]

``edge``: one UAV's full LIF frame (perceive, request, answer selection, fusion) per runtime backend:
latency per stage, Hz, peak memory and achieved GFLOP/s (see :mod:`lif.bench_edge`).
``gcs``: the ground station on one core against N simulated UAVs sending signed fused results over loopback:
ingest rate, arrival-to-commit p50/p99, CPU, kernel drops, where it falls behind (see :mod:`lif.bench_gcs`).
``gcs --flood``: a live ``lif gcs run`` flooded with unsigned, junk or forged datagrams at each rate while a few
UAVs send signed frames: genuine frames stored of those sent, and the rate at which loss starts
(see :mod:`lif.bench_gcs_flood`).
``gcs --instant-costs``: one station in process fed whole instants of N UAVs: CPU ms per instant per stage
(receive, join, merge, track, rows, store, trails), per store (see :func:`lif.bench_gcs.run_instant_costs`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gcs.station import FRAME_WAIT_MS
from lif.bench_edge import BACKENDS as _BACKENDS  # numpy and the edge modules only (no torch, no onnxruntime)
from lif.bench_edge import DEFAULT_MODELS as _DEFAULT_MODELS
from lif.bench_edge import DEFAULT_WEIGHTS as _DEFAULT_WEIGHTS
from lif.bench_edge import ORT_FILES as _ORT_FILES


def register(parser: argparse.ArgumentParser) -> None:
    """Add the ``lif bench`` sub-subcommands (``edge``, ``gcs``, ``bandwidth``, ``robust``)."""
    from lif.bench_comm_cli import register_bandwidth, register_robust  # torch loads only when they run

    sub = parser.add_subparsers(dest="bench_command", metavar="BENCH_COMMAND")
    register_bandwidth(sub)
    register_robust(sub)
    p = sub.add_parser("edge", help="the edge runtime: one UAV frame per backend (ms, Hz, RSS, GFLOP/s)",
                       description="One UAV's full LIF frame (5 cameras, both stages, decoding) per runtime "
                                   "backend, each in its own process: latency per stage, Hz, peak memory, "
                                   "achieved GFLOP/s.")
    p.add_argument("--models", default=str(_DEFAULT_MODELS), help="folder of `lif export` ONNX models "
                   "(encoder.onnx, fusion_full.onnx and their _int8 files)")
    p.add_argument("--weights", default=str(_DEFAULT_WEIGHTS),
                   help="run folder of torch weights for the torch backend (config.toml, stage1.pt, stage2.pt)")
    p.add_argument("--dataset", default=None, help="UAV3D-format dataset: its split's first keyframe (default: "
                   "render one synthetic keyframe, val scene 1 at 400x225, no data needed)")
    p.add_argument("--split", default="val", choices=("train", "val", "test"))
    p.add_argument("--frames", type=int, default=30, help="measured frames per backend (default 30)")
    p.add_argument("--warmup", type=int, default=3, help="unmeasured frames first (default 3)")
    p.add_argument("--threads", type=int, default=2, help="compute threads per backend (default 2)")
    p.add_argument("--backends", default=",".join(_BACKENDS),
                   help=f"comma-separated, from {', '.join(_BACKENDS)} (default all)")
    p.add_argument("--busy-cores", type=int, default=0, metavar="N",
                   help="keep N other cores busy (one spinning process each) while each backend measures: "
                        "the frame under load (default 0)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.set_defaults(func=edge_main)
    g = sub.add_parser("gcs", help="the ground station on one core against N simulated UAVs (msgs/s, p99, CPU)",
                       description="N simulated UAVs at --rate-hz send signed fused results (2 LIF_FUSED_BOXES "
                                   "parts per frame + 1 LIF_NODE_STATUS/s) over loopback to a ground station "
                                   "pinned to one core: ingest rate, arrival-to-commit p50/p99, station CPU, "
                                   "kernel drops and whether it falls behind, per UAV count.")
    g.add_argument("--uavs", default=None,
                   help="comma-separated UAV counts (default 10,50,100,200,500; with --flood one count, default 4)")
    g.add_argument("--store", default="sqlite,postgresql",
                   help="the stores to measure, comma-separated (default sqlite,postgresql; PostgreSQL on a "
                        "throw-away cluster unless --db names a server)")
    g.add_argument("--db", default=None, metavar="postgresql://...",
                   help="the PostgreSQL server for the postgresql rows (a fresh schema per row)")
    g.add_argument("--rate-hz", type=float, default=10.0, help="frames per second per UAV (default 10)")
    g.add_argument("--duration", type=float, default=None,
                   help="measured seconds per UAV count (default 10; with --flood: genuine seconds per rate, "
                        "default 3)")
    g.add_argument("--warmup", type=float, default=2.0, help="unmeasured seconds first (default 2)")
    g.add_argument("--boxes", type=int, default=30, help="boxes per UAV frame (default 30: 2 packets)")
    g.add_argument("--spread-ms", type=float, default=10.0,
                   help="UAVs send each aligned instant U(0, spread) ms after it (default 10)")
    g.add_argument("--frame-wait-ms", type=int, default=FRAME_WAIT_MS,
                   help=f"the station's deadline per instant (default {FRAME_WAIT_MS}, as lif gcs run)")
    g.add_argument("--profile", default=None, help="run the station under cProfile; write station_N.prof/.txt here")
    g.add_argument("--flood", default=None, metavar="RATE[,RATE...]",
                   help="instead: flood a live `lif gcs run` with unsigned/junk/forged datagrams at each rate "
                        "(datagrams/s, or max) while --uavs UAVs send signed frames; genuine frames stored per rate")
    g.add_argument("--flood-kind", default="mix", choices=("unsigned", "junk", "forged", "mix", "packed", "big"),
                   help="what the flood sends (default mix: 40%% unsigned frames, 40%% random bytes, 20%% frames "
                        "signed with a wrong key; packed: ~1400-byte datagrams of small frames back to back; big: "
                        "random 65000-byte datagrams)")
    g.add_argument("--flood-ports", type=int, default=4, help="source ports the flood comes from (default 4)")
    g.add_argument("--instant-costs", action="store_true",
                   help="instead: one station in process, fed whole instants of --uavs UAVs; a table of CPU ms per "
                        "instant per stage (receive, join, merge, track, rows, store, trails) per store")
    g.add_argument("--instants", type=int, default=20,
                   help="with --instant-costs: instants per row (default 20; the first 3 are not counted)")
    g.add_argument("--json", default=None, help="also write the results to this JSON file")
    g.set_defaults(func=gcs_main)


def _check_paths(args: argparse.Namespace, backends: list[str]) -> None:
    from lif.errors import CliError

    unknown = [b for b in backends if b not in _BACKENDS]
    if unknown or not backends:
        raise CliError(f"--backends: unknown {', '.join(unknown) or '(none given)'}; choose from "
                       f"{', '.join(_BACKENDS)}")
    if args.frames < 1 or args.warmup < 0 or args.threads < 1:
        raise CliError(f"need --frames >= 1, --warmup >= 0, --threads >= 1 (got {args.frames}, {args.warmup}, "
                       f"{args.threads})")
    models = Path(args.models)
    if not models.is_dir():
        raise CliError(f"models folder {models} not found: export one with `lif export` or use the shipped "
                       f"{_DEFAULT_MODELS}")
    # the FP32 pair is always needed: it computes the peers' messages every backend fuses
    need = {*_ORT_FILES["ort-fp32"], *(f for b in backends for f in _ORT_FILES.get(b, ()))}
    missing = sorted(f for f in need if not (models / f).is_file())
    if missing:
        raise CliError(f"{models} has no {', '.join(missing)} (run `lif export` with --int8 for the _int8 files, "
                       "or drop that backend from --backends)")
    if "torch" in backends:
        w = Path(args.weights)
        if not w.is_dir():
            raise CliError(f"weights folder {w} not found (the torch backend needs it; drop torch from "
                           "--backends to skip it)")
        missing = [f for f in ("config.toml", "stage1.pt", "stage2.pt") if not (w / f).is_file()]
        if missing:
            raise CliError(f"{w} has no {', '.join(missing)}: not a finished `lif train` run (the torch backend "
                           "needs stage 1 and the full stage-2 checkpoint)")
    if args.dataset is not None and not Path(args.dataset).is_dir():
        raise CliError(f"dataset folder {args.dataset} not found: make one with `lif data synth`, or leave "
                       "--dataset out to render one synthetic keyframe")


def edge_main(args: argparse.Namespace) -> int:
    """``lif bench edge``: run :func:`lif.bench_edge.run_bench`, print its table, write its JSON.

    Exit status 1 when a requested backend failed (other than torch not being installed).
    """
    from edge.camera import CameraSourceError
    from lif.bench_edge import TORCH_MISSING, format_table, run_bench
    from lif.errors import CliError

    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    _check_paths(args, backends)
    try:
        doc = run_bench(backends, args.models, args.weights, args.dataset, args.split, args.frames, args.warmup,
                        args.threads, busy=args.busy_cores)
    except (CameraSourceError, FileNotFoundError, ValueError) as exc:  # ModelFileError is a ValueError
        raise CliError(str(exc)) from None
    print(format_table(doc))
    if args.json:
        _write_json(Path(args.json), doc)
    failed = [b for b, r in doc["backends"].items() if r.get("error") not in (None, TORCH_MISSING)]
    return 1 if failed else 0


def _write_json(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")


def gcs_main(args: argparse.Namespace) -> int:
    """``lif bench gcs``: run :func:`lif.bench_gcs.run_bench`, print its table, write its JSON."""
    from lif.bench_gcs import format_instant_costs, format_table, run_bench, run_instant_costs
    from lif.errors import CliError

    if args.flood is not None:
        return gcs_flood_main(args)
    try:
        uavs = [int(n) for n in (args.uavs or "10,50,100,200,500").split(",") if n.strip()]
    except ValueError:
        raise CliError(f"--uavs: expected comma-separated integers, got {args.uavs!r}") from None
    if not uavs or any(not 1 <= n <= 64770 for n in uavs):
        raise CliError(f"--uavs: counts must be in 1..64770 (254 sysids x 255 component ids), got {args.uavs!r}")
    stores = [x.strip() for x in args.store.split(",") if x.strip()]
    if args.db is not None and not args.db.startswith(("postgresql://", "postgres://")):
        raise CliError(f"--db: a postgresql:// URL (the SQLite rows use a temporary file), got {args.db!r}")
    try:
        if args.instant_costs:
            doc = run_instant_costs(uavs, stores, args.instants, args.boxes, args.db)
        else:
            doc = run_bench(uavs, args.rate_hz, 10.0 if args.duration is None else args.duration, args.warmup,
                            args.boxes, args.spread_ms, args.frame_wait_ms, args.profile, stores=stores, db=args.db)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from None
    print(format_instant_costs(doc) if args.instant_costs else format_table(doc))
    if args.json:
        _write_json(Path(args.json), doc)
    return 0


def gcs_flood_main(args: argparse.Namespace) -> int:
    """``lif bench gcs --flood RATES``: run :func:`lif.bench_gcs_flood.run_flood`, print its table, write its JSON."""
    from lif.bench_gcs_flood import format_flood_table, parse_rates, run_flood
    from lif.errors import CliError

    try:
        uavs = int(args.uavs) if args.uavs else 4
    except ValueError:
        raise CliError(f"--uavs with --flood: one UAV count, got {args.uavs!r}") from None
    try:
        doc = run_flood(parse_rates(args.flood), args.flood_kind, args.flood_ports, uavs,
                        3.0 if args.duration is None else args.duration, args.rate_hz)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from None
    print(format_flood_table(doc))
    if args.json:
        _write_json(Path(args.json), doc)
    return 0
