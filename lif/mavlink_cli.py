"""``lif mavlink ...``: the LIF dialect's bindings, payload sizes and decoder fuzzing.

    lif mavlink generate [--out DIR]        regenerate lifcore/mavlink/generated/ from lif.xml
    lif mavlink sizes [--json FILE]         payload and wire sizes, and the bandwidth table
    lif mavlink fuzz [--cases N] [--seed S] fuzz the LIF decoders with random and mutated frames
    lif mavlink keygen PATH                 write a fresh 32-byte signing key, mode 0600
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(parser: argparse.ArgumentParser) -> None:
    """Add the ``generate``, ``sizes``, ``fuzz`` and ``keygen`` sub-subcommands."""
    sub = parser.add_subparsers(dest="mavlink_command", metavar="SUBCOMMAND")

    p = sub.add_parser("generate", help="generate the Python bindings of lif.xml with mavgen (wire protocol 2.0)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: lifcore/mavlink/generated)")
    p.add_argument("--xml", type=Path, default=None, help="dialect XML (default: lifcore/mavlink/lif.xml)")
    p.set_defaults(func=_generate)

    p = sub.add_parser("sizes", help="per-message payload sizes and per-frame bytes on the wire vs the paper")
    p.add_argument("--xml", type=Path, default=None, help="dialect XML (default: lifcore/mavlink/lif.xml)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the numbers as JSON")
    p.add_argument("--markdown", action="store_true", help="print only the per-frame markdown table")
    p.set_defaults(func=_sizes)

    p = sub.add_parser("fuzz", help="fuzz the LIF decoders with random and mutated frames")
    p.add_argument("--cases", type=int, default=10_000, help="number of packets (default 10000)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_fuzz)

    p = sub.add_parser("keygen", help="write a fresh 32-byte MAVLink signing key file (mode 0600)")
    p.add_argument("path", type=Path)
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=_keygen)


def _keygen(args: argparse.Namespace) -> int:
    from lif.errors import CliError
    from lifcore.mavlink.secure_link import generate_key_file

    try:
        generate_key_file(args.path, overwrite=args.force)
    except FileExistsError:  # the library's message names its own overwrite=True; here the switch is --force
        raise CliError(f"key file {args.path} exists; pass --force to replace it (every vehicle and the ground "
                       "station then need the new file)") from None
    except OSError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {args.path} (mode 0600); copy it to every vehicle and the ground station of this swarm")
    return 0


def _generate(args: argparse.Namespace) -> int:
    from lif.errors import CliError
    from lifcore.mavlink.generate import DIALECT_XML, GENERATED_DIR, GenerationError, generate_bindings

    try:
        path = generate_bindings(args.out or GENERATED_DIR, args.xml or DIALECT_XML)
    except (GenerationError, ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {path}")
    return 0


def _sizes(args: argparse.Namespace) -> int:
    from lif.errors import CliError
    from lifcore.mavlink import sizes

    xml = args.xml or sizes.DEFAULT_XML
    try:
        report = sizes.sizes_report(xml)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.markdown:
        rows = [sizes.FrameRow(f["n_centers"], f["n_boxes"], f["wire_b"], f["wire_unsigned_b"], f["paper_b"])
                for f in report["frames"]]
        print(sizes.markdown_frame_table(rows))
    else:
        print(sizes.format_sizes_report(report))
    if args.json:
        try:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=1), encoding="utf-8")
        except OSError as exc:
            raise CliError(f"cannot write {args.json}: {exc}") from None
    return 0


def _fuzz(args: argparse.Namespace) -> int:
    from lif.errors import CliError
    from lifcore.mavlink.fuzz import format_report, run_fuzz

    if args.cases < 1:
        raise CliError(f"--cases must be >= 1, got {args.cases}")
    report = run_fuzz(args.cases, seed=args.seed, progress=True)
    print(format_report(report))
    return 0 if report.crashes == 0 and report.unaccounted == 0 else 1
