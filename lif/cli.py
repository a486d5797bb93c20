"""``lif``: one entry point, one subcommand per stage of the stack.

Each subcommand lives beside the code it drives and exposes
``register(parser: argparse.ArgumentParser) -> None``, which adds its own
sub-subcommands and sets ``func`` on them. Those modules keep heavy imports
(torch, onnxruntime, cv2) inside their functions so ``lif --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from lif import __version__
from lif.errors import CliError  # noqa: F401 (the commands' error, re-exported)
from lifcore.errors import LifError

# (subcommand, module with register(), one-line help); a module that is not
# there yet is listed as "not available in this build" instead of crashing --help.
SUBCOMMANDS: list[tuple[str, str, str]] = [
    ("data", "lif.data_cli", "UAV3D-format datasets: synthesise, inspect, show"),
    ("sim", "lif.sim_cli", "replay a dataset as MAVLink autopilots; the radio emulator"),
    ("mavlink", "lif.mavlink_cli", "the LIF MAVLink dialect: generate bindings, payload sizes"),
    ("train", "lif.train_cli", "train the LIF models (needs the [train] extra)"),
    ("export", "lif.export_cli", "export trained models to ONNX (needs the [train] extra)"),
    ("eval", "lif.eval_cli", "evaluate predictions with the UAV3D protocol"),
    ("edge", "lif.edge_cli", "run the on-drone node"),
    ("gcs", "lif.gcs_cli", "run the ground station"),
    ("demo", "lif.demo", "the one-command swarm demo"),
    ("bench", "lif.bench", "benchmarks that print tables"),
]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every available subcommand registered."""
    parser = argparse.ArgumentParser(prog="lif", description="LIF edge stack for collaborative UAV perception")
    parser.add_argument("--version", action="version", version=f"lif {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name, help_text in SUBCOMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if not exc.name or not module_name.startswith(exc.name):
                raise
            continue  # stage not built yet: leave it out of the listing
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.register(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``lif``; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        # a command group without its sub-subcommand: show what it offers
        target = parser
        if args.command:
            target = parser._subparsers._group_actions[0].choices[args.command]
        target.print_help()
        return 0 if args.command is None else 2
    try:
        rc = func(args)
    except LifError as exc:  # any package's user-facing error (CliError among them)
        print(f"lif {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
