"""``lif sim``: replay a dataset as MAVLink autopilots; the loopback radio emulator.

    lif sim replay --dataset data/uav3d --scene 1 [--speed 1] [--base-port 14540]
    lif sim radio --uavs 5 --gcs --latency-ms 20 --loss 0.05 --burst 3 --rate-kbps 250
    lif sim radio --uavs 5 --intruder --gcs        # node k at BASE_PORT + k: uav1..uav5, intruder, gcs
    lif sim pose-accuracy [--rate-hz 50]
"""

from __future__ import annotations

import argparse
import math
import signal
import threading
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lifcore.geodesy import GeoOrigin


def register(parser: argparse.ArgumentParser) -> None:
    """Add ``replay``, ``radio`` and ``pose-accuracy`` to ``lif sim``."""
    sub = parser.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")

    p = sub.add_parser("replay", help="play a scene's UAV poses as PX4-like MAVLink vehicles",
                       description="One emulated vehicle per UAV (system id = UAV index + 1), sending to "
                                   "HOST:BASE_PORT + index (PX4's onboard-link convention) at PX4 onboard rates.")
    p.add_argument("--dataset", required=True, help="UAV3D-layout dataset folder")
    p.add_argument("--scene", required=True, help="scene name or number (scene_0001, 0001, 1)")
    p.add_argument("--split", default=None, choices=("train", "val", "test"),
                   help="split holding the scene (default: from the scene number)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed; 0 holds the first keyframe")
    p.add_argument("--host", default="127.0.0.1", help="where the vehicles send (default 127.0.0.1)")
    p.add_argument("--base-port", type=int, default=14540, help="UDP port of UAV 0 (default 14540)")
    p.add_argument("--loop", action="store_true", help="start over at the end of the scene")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds to run (default: the scene's length + 2 s, or 600 s with --loop / --speed 0)")
    p.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                   help="geodetic point of the world origin for GLOBAL_POSITION_INT (default 47.397742,8.545594,488)")
    p.set_defaults(func=cmd_replay)

    r = sub.add_parser("radio", help="loopback UDP radio mesh with latency, loss, bursts and a rate cap",
                       description="Node k sends to and receives from 127.0.0.1:BASE_PORT + k (vehicles first, "
                                   "then the intruder, then the GCS); every packet reaches every other node "
                                   "through its link model.")
    r.add_argument("--uavs", type=int, default=5, help="number of vehicles (default 5)")
    r.add_argument("--intruder", action="store_true",
                   help="add a node named intruder after the vehicles (an attacker's radio, for tests and the demo)")
    r.add_argument("--gcs", action="store_true", help="add a ground-station node after the vehicles (and intruder)")
    r.add_argument("--base-port", type=int, default=15600, help="emulator port of node 0 (default 15600)")
    r.add_argument("--latency-ms", type=float, default=5.0)
    r.add_argument("--jitter-ms", type=float, default=0.0)
    r.add_argument("--loss", type=float, default=0.0, help="long-run packet loss rate, 0..1")
    r.add_argument("--burst", type=float, default=1.0,
                   help="mean loss burst length in packets (1 = independent losses; >1 = Gilbert-Elliott)")
    r.add_argument("--duplicate", type=float, default=0.0, help="duplication probability")
    r.add_argument("--reorder", type=float, default=0.0, help="probability a packet is held back and overtaken")
    r.add_argument("--reorder-delay-ms", type=float, default=10.0)
    r.add_argument("--rate-kbps", type=float, default=0.0, help="per-link byte-rate cap in kbit/s (0 = none)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--duration", type=float, default=600.0, help="seconds to run (default 600)")
    r.set_defaults(func=cmd_radio)

    a = sub.add_parser("pose-accuracy", help="pose interpolation error over the MAVLink path on a turning flight")
    a.add_argument("--rate-hz", type=float, default=50.0, help="telemetry rate (default 50 Hz)")
    a.add_argument("--duration", type=float, default=20.0, help="seconds of flight (default 20)")
    a.set_defaults(func=cmd_pose_accuracy)


def _origin(text: str | None) -> GeoOrigin:
    from lif.errors import CliError
    from lifcore.geodesy import DEFAULT_ORIGIN, GeoOrigin

    if text is None:
        return DEFAULT_ORIGIN
    try:
        parts = [float(x) for x in text.split(",")]
        if len(parts) != 3:
            raise ValueError("expected three numbers")
        return GeoOrigin(*parts)
    except ValueError as exc:
        raise CliError(f"--origin {text!r}: {exc} (use LAT,LON,ALT in degrees and metres)") from None


def _missing_scene(dataset: str, scene: str, split: str, shown: int = 8) -> str:
    """Why ``--scene`` is not playable, with the scenes the dataset does hold (in every split: the scene number
    picks the split, so the split searched alone often has none)."""
    from lifcore.uav3d.reader import scenes_by_split

    found = scenes_by_split(dataset)
    if not found:
        return f"scene {scene!r} is not in {dataset}: it holds no scene in any split (write one with `lif data synth`)"
    names = sorted(f"{name} ({sp})" for sp, in_split in found.items() for name in in_split)
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return (f"scene {scene!r} is not in the {split} split of {dataset}; the scenes it holds: "
            f"{', '.join(names[:shown])}{more}")


def cmd_replay(args: argparse.Namespace) -> int:
    from lif.errors import CliError
    from lifcore.uav3d import layout
    from lifcore.uav3d.layout import scene_aliases
    from lifcore.uav3d.reader import Uav3dDataset
    from sim_link.replay.swarm import ReplaySwarm, scene_samples, tracks_from_samples

    if args.speed < 0 or not math.isfinite(args.speed):
        raise CliError(f"--speed {args.speed}: must be >= 0")
    origin = _origin(args.origin)
    split = args.split
    if split is None:
        numbers = [layout.scene_number_of(n) for n in scene_aliases(args.scene)]
        numbers = [n for n in numbers if n is not None]
        if not numbers:
            raise CliError(f"--scene {args.scene!r}: not a scene name or number; give --split too")
        split = layout.split_of_scene(numbers[0])
    try:
        ds = Uav3dDataset(args.dataset, split)
    except FileNotFoundError as exc:
        if not Path(args.dataset).is_dir():
            raise CliError(str(exc)) from None
        raise CliError(_missing_scene(args.dataset, args.scene, split)) from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    samples = scene_samples(ds, args.scene)
    if not samples:
        raise CliError(_missing_scene(args.dataset, args.scene, split))
    tracks = tracks_from_samples(samples)
    swarm = ReplaySwarm(tracks, host=args.host, base_port=args.base_port, speed=args.speed, loop=args.loop,
                        origin=origin)
    duration = args.duration
    if duration is None:
        duration = 600.0 if (args.loop or args.speed == 0) else swarm.playback_s + 2.0
    ports = ", ".join(f"sysid {v.sysid} -> {args.host}:{args.base_port + v.sysid - 1}" for v in swarm.vehicles)
    print(f"replaying {samples[0].scene_name}: {len(samples)} keyframes, {len(tracks)} vehicles ({ports})")
    try:
        swarm.run(duration, progress=True)
    finally:
        swarm.close()
    sent = sum(sum(v.sent.values()) for v in swarm.vehicles)
    print(f"sent {sent} messages")
    return 0


def cmd_radio(args: argparse.Namespace) -> int:
    from lif.errors import CliError
    from lifcore.link_model import LinkParams
    from sim_link.radio.emulator import RadioEmulator

    # vehicles are named by their system id (uav1 = sysid 1), as the live page and the demo's report name them
    names = [f"uav{k + 1}" for k in range(args.uavs)] + (["intruder"] if args.intruder else []) + \
        (["gcs"] if args.gcs else [])
    rate = math.inf if args.rate_kbps <= 0 else args.rate_kbps * 1000.0 / 8.0
    common = dict(latency_ms=args.latency_ms, jitter_ms=args.jitter_ms, duplicate=args.duplicate,
                  reorder=args.reorder, reorder_delay_ms=args.reorder_delay_ms, rate_bytes_s=rate)
    try:
        if args.burst > 1.0:
            params = LinkParams.bursty(args.loss, args.burst, **common)
        else:
            params = LinkParams(loss=args.loss, **common)
        emu = RadioEmulator(names, base_port=args.base_port, params=params, seed=args.seed)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    if threading.current_thread() is threading.main_thread():
        # both stop it, set before the slots are printed (whoever reads them may signal at once): a process a
        # shell starts in the background inherits SIGINT ignored, and the demo's SIGINT then did nothing
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: emu.stop())
    for name, port in zip(names, emu.ports, strict=True):
        print(f"{name}: send to and receive from udp 127.0.0.1:{port} (udpout:127.0.0.1:{port})", flush=True)
    try:
        emu.run(args.duration)
    finally:
        emu.close()
        print(emu.table(), flush=True)
    return 0


def cmd_pose_accuracy(args: argparse.Namespace) -> int:
    from lif.pose_accuracy import measure_pose_interpolation

    r = measure_pose_interpolation(rate_hz=args.rate_hz, duration_s=args.duration)
    print(f"pose interpolation on a banked turn, telemetry at {r['rate_hz']:g} Hz, {int(r['queries'])} camera times:")
    print(f"  position error max {r['pos_err_max_m'] * 100:.4f} cm, rms {r['pos_err_rms_m'] * 100:.4f} cm")
    print(f"  attitude error max {r['att_err_max_deg']:.6f} deg, rms {r['att_err_rms_deg']:.6f} deg")
    return 0
