"""``lif edge``: the on-drone node (``run``) and the lockstep swarm evaluation (``swarm``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_AUTOPILOT_SILENT = 3  # not 2: systemd's unit retries this one (RestartPreventExitStatus=2)


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="edge_command", metavar="EDGE_COMMAND")
    p = sub.add_parser("run", help="run one UAV's node in real time (config file + overrides)",
                       description="Run one UAV's LIF node: autopilot pose, cameras, exchange with peers, fusion, "
                                   "results to the ground station. See edge/deploy/edge.example.toml.")
    p.add_argument("--config", default=None, help="TOML config file (default: built-in defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value, e.g. --set exchange.budget_bytes=1500 (repeatable)")
    p.add_argument("--print-config", action="store_true", help="print the effective config and exit")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    p.set_defaults(func=_run)

    from edge import swarm

    register_swarm(sub.add_parser("swarm", help="a swarm of nodes in lockstep over a dataset: mAP per UAV",
                                  description=(swarm.__doc__ or "").split("\n\n")[0]))


def _run(args: argparse.Namespace) -> int:
    from edge.checks import StartupError
    from edge.config import ConfigError, config_to_toml, load_config, parse_overrides
    from lif.errors import CliError

    try:
        cfg = load_config(args.config, parse_overrides(args.overrides))
    except (ConfigError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    if args.print_config:
        print(config_to_toml(cfg), end="")
        return 0
    from edge.run import run_from_config

    try:
        s = run_from_config(cfg, args.duration, args.frames)
    except StartupError as exc:
        if exc.what == "autopilot":
            print(f"lif edge: error: {exc}", file=sys.stderr)
            return EXIT_AUTOPILOT_SILENT
        raise CliError(str(exc)) from None
    print(f"lif edge: {s.frames} frames in {s.wall_s:.1f} s ({s.reason}), {s.late} late; dropped "
          f"{s.dropped or 'none'}; "
          f"link {s.link}; inbox {s.inbox}", file=sys.stderr)
    ap = s.autopilot
    rejects = {k: v for k, v in ap.items() if k.startswith("rejected_") or k in ("foreign_source", "pose_too_old")}
    print(f"lif edge: autopilot clock {ap.get('clock_source')}, locked to {ap.get('locked_source')}; "
          f"rejected {rejects or 'none'}", file=sys.stderr)
    return 0


def register_swarm(parser: argparse.ArgumentParser) -> None:
    """``lif edge swarm``'s options."""
    from edge.swarm import DEFAULT_MODELS, HETEROGENEOUS, VARIANTS

    parser.add_argument("--dataset", required=True, help="UAV3D-format dataset folder (e.g. from `lif data synth`)")
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--uavs", default=HETEROGENEOUS,
                        help=f"one detector per UAV, comma-separated (default {HETEROGENEOUS}); "
                             f"each <variant>[-int8], variant in {', '.join(VARIANTS)}")
    parser.add_argument("--models", default=str(DEFAULT_MODELS), help="folder of `lif export` models")
    parser.add_argument("--scenes", type=int, default=None, help="first N scenes only")
    parser.add_argument("--frames", type=int, default=None, help="first N keyframes of each scene only")
    parser.add_argument("--budget-bytes", type=int, default=0, help="per-frame bytes to peers (0 = no limit)")
    parser.add_argument("--ranking", default="uncertainty", choices=("uncertainty", "objectness"))
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--json", default=None, help="also write the scores to this file")
    parser.set_defaults(func=_swarm)


def _swarm(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from edge.exchange import ExchangeConfig
    from edge.swarm import format_scores, run_swarm, score_run
    from lif.errors import CliError

    specs = [s.strip() for s in args.uavs.split(",") if s.strip()]
    exchange = replace(ExchangeConfig(), budget_bytes=args.budget_bytes, ranking=args.ranking)
    try:
        run = run_swarm(args.dataset, args.split, specs, args.models, exchange, args.scenes, args.frames,
                        args.threads)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    scores = score_run(run)
    print(format_scores(scores))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"specs": specs, "budget_bytes": args.budget_bytes,
                                               "ranking": args.ranking, **scores}, indent=2) + "\n")
    return 0
