"""The command lines of ``lif bench bandwidth`` and ``lif bench robust`` (no torch here: it loads on use)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

DOC = ("Communication benchmarks on the val split, every UAV as the ego: real signed MAVLink packets under a "
       "per-frame byte budget, the radio emulator's link model, the shipped ONNX fusion models "
       "(needs the [train] extra for the stage-1 cache).")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", default="export/weights/default", type=Path)
    p.add_argument("--onnx", default="edge/models/default", type=Path)
    p.add_argument("--cache", default=None, type=Path, help="folder for the rendered val examples (kept)")
    p.add_argument("--scenes", type=int, default=4,
                   help="first N val scenes (default 4: 400 ego-frames; the preset has 10)")
    p.add_argument("--json", default=None, type=Path)
    p.add_argument("--figure", default=None, type=Path, help="PNG of the curves")


def _bandwidth(args: argparse.Namespace) -> int:
    from lif.bench_comm import bandwidth_main

    return bandwidth_main(args)


def _robust(args: argparse.Namespace) -> int:
    from lif.bench_comm import robust_main

    return robust_main(args)


def register_bandwidth(sub: Any) -> None:
    """``bandwidth``: mAP/NDS vs measured wire bytes per agent-frame, sweeping the budget."""
    p = sub.add_parser("bandwidth", help="mAP/NDS vs measured wire bytes per agent-frame (needs [train])",
                       description=DOC)
    _common(p)
    p.add_argument("--budgets", default="500,1000,2000,4000,0", help="bytes per agent-frame; 0 = none")
    p.set_defaults(func=_bandwidth)


def register_robust(sub: Any) -> None:
    """``robust``: LIF full vs Late vs No fusion under pose noise, latency and packet loss."""
    p = sub.add_parser("robust", help="LIF vs Late vs No fusion under pose noise, latency, loss (needs [train])",
                       description=DOC)
    _common(p)
    p.set_defaults(func=_robust)
