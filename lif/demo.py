"""``lif demo``: the whole swarm on this machine, end to end, on an embedded default scene.

    lif demo            # ~30 s (55 s the first time): writes out/demo/ (report.json, bev.png, gcs.sqlite, logs/)

What runs, each a separate process on loopback: the radio emulator (5 UAVs, one intruder slot and
the ground station), the ground station (``lif gcs run``: SQLite store and the live page), five edge
nodes (``lif edge run``, the shipped ONNX models) and the replay autopilots (``lif sim replay``) playing
a synthetic scene (written once to ``data/demo`` with ``lif data synth``'s renderer, then reused).
An intruder sends a forged and an unsigned LIF_FUSED_BOXES to the ground station meanwhile.

At the end, a report from the processes' own outputs: mAP/NDS of every UAV's single-agent and fused
boxes against the scene's ground truth (the nodes' prediction logs, every UAV as the ego), the ground
station's aggregate mAP next to the nodes' and its tracks' MOT metrics (its database, :mod:`gcs.score`),
bytes per UAV per frame on the wire vs the paper's formula, stage latencies, packets lost and rejected,
and BEV pictures. Ctrl-C, or any process failing, stops every process and says which one failed and why.

UAVs are named by their MAVLink system id wherever a person reads them (UAV 1..5: the report, the process and
log names ``uav1``..``uav5``, the radio's link table, the live page); ``node.uav_index`` is that id minus one.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lifcore.clock import now_us

if TYPE_CHECKING:
    from edge.camera import ReplayCameraSource
    from edge.swarm import SwarmRun

N_UAVS = 5
INTRUDER_SYSID = 77
DEMO_SCENE = 1
STOP_TIMEOUT_S = 8.0
CAPTURE_JOIN_S = 130.0  # chromium_capture's two Chromium runs, 60 s each at most
# measured for issue 14 on a 2-core machine (wall clock of `lif demo`): what `lif demo --help` says to expect
DEMO_TIME = "about 30 s on 2 cores once the scene is rendered, about 55 s the first time (it renders the scene)"


def uav_name(u: int) -> str:
    """The name people read for UAV index ``u``: its system id (``uav1`` for index 0), as the live page shows."""
    return f"uav{u + 1}"


class ChildFailedError(RuntimeError):
    """A process of the demo exited when it should not have."""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    must_succeed: bool = True

    def tail(self, n: int = 12) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


@dataclass
class Supervisor:
    """The demo's processes: started, watched, and all stopped on any exit path."""

    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, args: list[str], must_succeed: bool = True) -> Child:
        log = self.log_dir / f"{name}.log"
        f = open(log, "w", encoding="utf-8")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        proc = subprocess.Popen([sys.executable, "-m", "lif", *args], stdout=f, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)  # our own Ctrl-C handling stops them in order
        child = Child(name, proc, log, must_succeed)
        self.children.append(child)
        with open(self.log_dir / "pids", "a", encoding="utf-8") as pids:  # for whoever checks nothing is left
            pids.write(f"{name} {proc.pid}\n")
        return child

    def check(self) -> None:
        """Raise ChildFailedError if a process that must keep running has exited with an error."""
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None and rc != 0 and c.must_succeed:
                raise ChildFailedError(f"{c.name} exited with status {rc}; the end of {c.log}:\n{c.tail()}")

    def stop(self, child: Child, sig: int = signal.SIGTERM) -> int | None:
        if child.proc.poll() is None:
            try:
                child.proc.send_signal(sig)
                child.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(STOP_TIMEOUT_S)
        return child.proc.returncode

    def stop_all(self) -> None:
        for c in reversed(self.children):
            self.stop(c)


def ensure_dataset(root: Path, frames: int) -> Path:
    """The demo scene on disk (written once, then reused)."""
    from lifcore.uav3d.reader import Uav3dDataset

    try:
        ds = Uav3dDataset(root, "val")
        if len(ds) >= frames:
            return root
    except (FileNotFoundError, ValueError):
        pass
    from sim_link.synth import generate_dataset

    print(f"lif demo: rendering the demo scene ({frames} keyframes x 5 UAVs x 5 cameras) into {root}", flush=True)
    generate_dataset(root, scenes=[DEMO_SCENE], n_frames=frames, seed=0, image_size=(400, 225), progress=True)
    return root


def _send_intruder(port: int) -> None:
    """A forged (wrong key) and an unsigned LIF_FUSED_BOXES, from an intruder's radio slot."""
    from lifcore.mavlink import codec
    from lifcore.mavlink.bindings import new_mavlink
    from lifcore.mavlink.secure_link import SecureLink
    from lifcore.mavlink.transport import UdpTransport

    box = codec.encode_fused_boxes(np.array([[5.0, 5.0, 0.8, 4.5, 1.9, 1.6, 0.0]]), [0.99], (0.0, 0.0),
                                   now_us(), 1)[0]
    forged = SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port)), os.urandom(32), 9, INTRUDER_SYSID, 191)
    forged.send(box)
    forged.transport.send(bytes(box.pack(new_mavlink(INTRUDER_SYSID, 191))))
    forged.close()


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by a stop
    return out


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": float("nan"), "p90": float("nan")}
    return {"p50": float(np.percentile(values, 50)), "p90": float(np.percentile(values, 90))}


def swarm_run_of(src: ReplayCameraSource, preds: list[dict], logs: dict[int, list[dict]] | None = None) -> SwarmRun:
    """The nodes' prediction lines (with their log lines, by UAV index, where given) on the scene of ``src`` as
    the :class:`edge.swarm.SwarmRun` of a lockstep run: a record per line, GT within each ego's BEV range."""
    from edge.node import FrameRecord
    from edge.swarm import SwarmRun
    from lifcore.metrics.detection import in_bev_range

    logged = {(int(r["uav"]), int(r["frame_index"])): r for ls in (logs or {}).values() for r in ls}
    records, gts, origins = {}, {}, {}
    for p in preds:
        k, u = int(p["frame_index"]), int(p["uav"]) - 1
        s = src.sample(k)
        key = (s.scene_name, k, u)
        origins[key] = s.uavs[u].ground_point_world[:2]
        gts[key] = s.boxes_world[in_bev_range(s.boxes_world, origins[key])]
        log = logged.get((u + 1, k), {})
        records[key] = FrameRecord(
            u + 1, int(log.get("frame_seq", 0)), k, int(p["t_capture_us"]),
            np.array(p["single_boxes"]).reshape(-1, 7), np.array(p["single_scores"]),
            np.array(p["fused_boxes"]).reshape(-1, 7), np.array(p["fused_scores"]), p["method"],
            tuple(log.get("peers", ())), int(log.get("peer_boxes", 0)), int(log.get("peer_centres", 0)),
            int(log.get("sent_boxes", 0)), int(log.get("sent_centres", 0)), log.get("ranking", ""),
            dict(log.get("latency_ms", {})), dict(log.get("bytes_out", {})), float(log.get("capture_to_output_ms", 0)),
            int(log.get("bytes_in", 0)), dict(log.get("drops", {})))
    return SwarmRun(["full"] * N_UAVS, records, gts, origins, 0.0, [])


def write_submissions(src: ReplayCameraSource, run: SwarmRun, out: Path) -> dict[str, str]:
    """``pred_single.json`` and ``pred_fused.json`` in ``out``: a run's boxes as ``lif eval`` submissions."""
    from lifcore.metrics.detection import protocol_view
    from lifcore.metrics.submission import ego_key, write_submission

    files = {}
    for name in ("single", "fused"):
        res = {}
        for key, r in run.records.items():
            boxes, scores = ((r.single_boxes_world, r.single_scores) if name == "single"
                             else (r.fused_boxes_world, r.fused_scores))
            res[ego_key(src.sample(key[1]).token, key[2])] = protocol_view(boxes, scores, run.origins[key])
        files[name] = str(out / f"pred_{name}.json")
        write_submission(files[name], res, {"method": f"lif demo, {name}"})
    return files


def score_predictions(dataset: Path, preds: list[dict], out: Path | None = None,
                      logs: dict[int, list[dict]] | None = None) -> dict[str, Any]:
    """Single-agent and fused mAP/NDS of the nodes' prediction lines against the scene's GT (every UAV as ego),
    scored as a lockstep swarm is (:func:`edge.swarm.score_run`).

    With ``out``, also writes them as submissions (``pred_single.json``, ``pred_fused.json``) that
    ``lif eval --dataset DATASET --split val`` scores the same way.
    """
    from edge.camera import ReplayCameraSource
    from edge.swarm import score_run

    src = ReplayCameraSource(dataset, "val", str(DEMO_SCENE), 0)
    run = swarm_run_of(src, preds, logs)
    if not run.gts:
        return {}
    files = write_submissions(src, run, out) if out is not None else {}
    swarm = score_run(run)["swarm"]
    return {"single": swarm["single"], "fused": swarm["fused"], "ego_frames": len(run.gts), "submissions": files}


def score_gcs(dataset: Path, db: Path) -> dict[str, Any]:
    """The ground station's aggregate (its database) against the scene's GT, every score kept, next to the nodes'
    fused boxes as the station received them (:mod:`gcs.score`, what ``lif gcs score --db`` prints): over the union
    of the UAVs' ranges and on each UAV's range; and its tracks' MOT metrics (when TrackEval is installed)."""
    from gcs.score import score_instants, track_metrics
    from lif.gcs_score import instants_from_store

    if not db.is_file():
        return {}
    instants = instants_from_store(db, dataset, "val", str(DEMO_SCENE))
    if not instants:
        return {}
    det = score_instants(instants)
    out = {"mAP": det["union"]["station"]["mAP"], "NDS": det["union"]["station"]["NDS"], "frames": len(instants),
           "per_ego": det["station_mean"], "nodes_per_ego": det["node_mean"], "best_node": det["best_node"],
           "station_at_best_node": det["station_at_best_node"], "egos": det["egos"]}
    try:
        out["tracks"] = track_metrics(instants)
    except ImportError as exc:
        out["tracks_skipped"] = str(exc)
    return out


def draw_bev(dataset: Path, preds: list[dict], path: Path, n_frames: int = 3) -> Path | None:
    """A picture of a few keyframes: every UAV's fused boxes (red) over the ground truth (green), world frame."""
    import cv2

    from edge.camera import ReplayCameraSource
    from lifcore.boxes import bev_corners

    by_frame: dict[int, list[dict]] = {}
    for p in preds:
        by_frame.setdefault(int(p["frame_index"]), []).append(p)
    frames = sorted(k for k, v in by_frame.items() if len(v) == N_UAVS)
    if not frames:
        return None
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, min(n_frames, len(frames))).astype(int)]
    src = ReplayCameraSource(dataset, "val", str(DEMO_SCENE), 0)
    tiles = []
    px_m, size = 3.0, 720  # 3 px per metre: 240 m across

    def to_px(xy: np.ndarray, centre: np.ndarray) -> np.ndarray:
        return np.stack([(xy[..., 0] - centre[0]) * px_m + size / 2, size / 2 - (xy[..., 1] - centre[1]) * px_m],
                        -1).astype(np.int32)

    for k in picks:
        s = src.sample(k)
        centre = np.mean([u.ground_point_world[:2] for u in s.uavs], axis=0)

        img = np.full((size, size, 3), 255, np.uint8)
        for corners in bev_corners(s.boxes_world):
            cv2.polylines(img, [to_px(corners, centre)], True, (0, 160, 0), 2)
        for p in by_frame[k]:
            b, sc = np.array(p["fused_boxes"]).reshape(-1, 7), np.array(p["fused_scores"])
            for corners in bev_corners(b[sc >= 0.3]):
                cv2.polylines(img, [to_px(corners, centre)], True, (0, 0, 220), 1)
        for u in s.uavs:
            cv2.circle(img, tuple(int(v) for v in to_px(u.ground_point_world[:2], centre)), 5, (200, 100, 0), -1)
        cv2.putText(img, f"{s.scene_name} frame {k}: GT green, fused (all UAVs, score >= 0.3) red", (10, 22),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(img)
    cv2.imwrite(str(path), np.concatenate(tiles, axis=1))
    return path


def _wait_for(pred: Any, timeout_s: float, sup: Supervisor, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():  # bounded by t_end
        sup.check()
        if time.monotonic() > t_end:
            raise ChildFailedError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.1)


@dataclass(frozen=True)
class Ports:
    """The demo's loopback ports: the radio emulator's slots (the UAVs', the intruder's, the station's) from
    ``radio_base``, and the replay autopilots' from ``autopilot_base``."""

    radio_base: int
    autopilot_base: int

    @classmethod
    def free(cls) -> Ports:
        from lifcore.mavlink.transport import free_udp_base_port

        radio_base = free_udp_base_port(N_UAVS + 2)
        return cls(radio_base, free_udp_base_port(N_UAVS, start=radio_base + 100))

    @property
    def intruder(self) -> int:
        return self.radio_base + N_UAVS

    @property
    def gcs(self) -> int:
        return self.radio_base + N_UAVS + 1


def run_demo(out: Path, dataset: Path, frames: int, speed: float, http_port: int) -> dict[str, Any]:
    """Run everything, stop everything, return the report (also written to OUT/report.json)."""
    from gcs.web import write_token_file
    from lifcore.mavlink.secure_link import generate_key_file

    t_start = time.monotonic()
    logs = _fresh_logs(out)
    ensure_dataset(dataset, frames)
    key = out / "swarm.key"
    generate_key_file(key, overwrite=True)
    token_file = out / "live.token"  # the live page's token: the station reads it, the screenshot uses it
    token_file.unlink(missing_ok=True)
    live_token = write_token_file(token_file)
    ports = Ports.free()
    sup = Supervisor(logs)
    playback_s = frames * 0.5 / speed
    budget_s = playback_s + 45.0
    try:
        radio = sup.start("radio", ["sim", "radio", "--uavs", str(N_UAVS), "--intruder", "--gcs", "--base-port",
                                    str(ports.radio_base), "--duration", str(budget_s + 20)])
        gcs = sup.start("gcs", ["gcs", "run", "--listen", f"udpout:127.0.0.1:{ports.gcs}", "--key", str(key),
                                "--db", str(out / "gcs.sqlite"), "--http-port", str(http_port), "--dataset",
                                str(dataset), "--scene", str(DEMO_SCENE), "--duration", str(budget_s + 15),
                                "--sse-stream-s", "1", "--http-token-file", str(token_file)])
        nodes = [sup.start(uav_name(u), node_args(u, logs, dataset, key, ports, budget_s)) for u in range(N_UAVS)]
        _wait_for(lambda: all("ready:" in n.log.read_text(errors="replace") for n in nodes), 90, sup,
                  "the nodes to load their models")
        replay = sup.start("replay", ["sim", "replay", "--dataset", str(dataset), "--scene", str(DEMO_SCENE),
                                      "--base-port", str(ports.autopilot_base), "--speed", str(speed), "--duration",
                                      str(playback_s + 3)])
        live_capture = _follow_replay(sup, replay, logs, frames * N_UAVS, playback_s, ports, http_port, out,
                                      live_token)
        for n in nodes:
            sup.stop(n)
        time.sleep(1.0)  # the GCS closes its last instant
        sup.stop(gcs)
        sup.stop(radio, signal.SIGINT)  # SIGINT: it prints its link table
        sup.check()
    except KeyboardInterrupt:
        print(f"lif demo: interrupted: stopping {len(sup.children)} processes", file=sys.stderr, flush=True)
        raise
    finally:
        sup.stop_all()
    report = build_report(out, dataset, logs, sup, http_port, time.monotonic() - t_start, frames)
    report["live_page_drawn"] = live_capture or {}
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    return report


def _fresh_logs(out: Path) -> Path:
    """OUT/logs, emptied, and no database left from an earlier run."""
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for old in [*logs.glob("*"), out / "gcs.sqlite", out / "gcs.sqlite-wal", out / "gcs.sqlite-shm"]:
        old.unlink(missing_ok=True)
    return logs


def node_args(u: int, logs: Path, dataset: Path, key: Path, ports: Ports, budget_s: float) -> list[str]:
    """``lif edge run`` of UAV ``u``: the shipped models on the demo scene, its radio slot and autopilot."""
    sets = {"node.uav_index": u, "node.log_path": logs / f"{uav_name(u)}.jsonl",
            "node.predictions_path": logs / f"{uav_name(u)}_predictions.jsonl", "models.threads": 1,
            "camera.dataset": dataset, "camera.split": "val", "camera.scene": DEMO_SCENE,
            "radio.key_file": key, "radio.url": f"udpout:127.0.0.1:{ports.radio_base + u}",
            "autopilot.url": f"udpin:127.0.0.1:{ports.autopilot_base + u}", "autopilot.silent_timeout_s": 60,
            "timing.request_wait_ms": 500, "timing.deadline_ms": 900, "timing.max_age_ms": 3000}
    args = ["edge", "run", "--duration", str(budget_s)]
    for k, v in sets.items():
        args += ["--set", f"{k}={v}"]
    return args


def _frames_logged(logs: Path) -> int:
    """UAV-frames the nodes have finished so far (their log lines)."""
    return sum(len(_jsonl(logs / f"{uav_name(u)}.jsonl")) for u in range(N_UAVS))


def _follow_replay(sup: Supervisor, replay: Child, logs: Path, expected: int, playback_s: float, ports: Ports,
                   http_port: int, out: Path, live_token: str) -> dict[str, Any] | None:
    """Watch the nodes' logs until the replay is over and their frames are in (a progress bar); meanwhile the
    intruder sends once the first frames are done, and the live page is captured mid-replay (in a thread, so the
    bar keeps moving while Chromium loads the page)."""
    import threading

    from tqdm import tqdm

    bar = tqdm(total=expected, desc="swarm frames", unit="UAV-frame")
    done = 0
    sent_intruder = False
    captured: list[dict[str, Any]] = []  # the capture thread's result
    capture: threading.Thread | None = None
    url = f"http://127.0.0.1:{http_port}/?token={live_token}"

    def start_capture() -> threading.Thread:
        t = threading.Thread(target=lambda: captured.append(_capture_live(url, out)), daemon=True,
                             name="live-page capture")
        t.start()
        return t

    t_end = time.monotonic() + playback_s + 30
    try:
        while time.monotonic() < t_end:  # bounded by t_end
            sup.check()
            done = _advance(bar, done, _frames_logged(logs))
            if not sent_intruder and done >= N_UAVS:
                _send_intruder(ports.intruder)
                sent_intruder = True
            if capture is None and http_port and done >= 3 * N_UAVS:  # mid-replay: objects, trails, GT
                capture = start_capture()
            if replay.proc.poll() is not None and (done >= expected or time.monotonic() > t_end - 25):
                time.sleep(2.0)  # the last frames' deadlines
                break
            time.sleep(0.3)
        if capture is None and http_port and done:  # a short run: the page still shows its last instant
            capture = start_capture()
        if capture is not None and capture.is_alive():  # the station must serve the page until Chromium is done
            bar.set_postfix_str("waiting for the live page's screenshot")
            capture.join(CAPTURE_JOIN_S)
        done = _advance(bar, done, _frames_logged(logs))
        finish_bar(bar, done, expected)
    finally:
        bar.close()
    return captured[0] if captured else None


def _advance(bar: Any, done: int, n: int) -> int:
    """Move ``bar`` from ``done`` to ``n``; returns ``n``."""
    bar.update(n - done)
    return n


def finish_bar(bar: Any, done: int, expected: int) -> None:
    """End the bar at 100 % of what the run did: keyframes a node could not process (no pose for them: here the
    first and the last) are not coming, so the total becomes what the nodes did, and the bar says how many not."""
    if 0 < done < expected:
        bar.total = done
        bar.set_postfix_str(f"{expected - done} of {expected} not processed: see the report", refresh=False)
    else:
        bar.set_postfix_str("", refresh=False)
    bar.refresh()


def _capture_live(url: str, out: Path) -> dict[str, Any]:
    """What headless Chromium drew of the live page mid-replay, and a screenshot (``{}`` without Chromium)."""
    from gcs.web import CHROMIUM, chromium_capture

    if not CHROMIUM.exists():
        return {"skipped": f"{CHROMIUM} is not installed"}  # said in the report, with how to get it
    import tempfile

    try:
        with tempfile.TemporaryDirectory() as tmp:
            return chromium_capture(url, Path(tmp), out / "live.png")
    except RuntimeError as exc:
        return {"error": str(exc)}


# What a node's cumulative counters (edge.node.EdgeNode.drops: rx_*, inbox_*, dropped_*) mean to a person. A
# radio is shared, so each node hears the others' reports to the ground station and ignores them: normal work,
# not a loss, and printed apart from what was really refused or lost.
IGNORED_BY_DESIGN = frozenset({"inbox_fused_for_gcs", "inbox_own"})  # peers' LIF_FUSED_BOXES, our own echoes


def classify_counters(counters: dict[str, int]) -> dict[str, dict[str, int]]:
    """A node's drop counters by meaning: ``rejected`` packets (signed link, decoder), ``not_processed`` camera
    frames by reason, ``discarded`` peer messages (stale, duplicate, evicted, ...) and ``ignored`` messages that
    were never for this node (:data:`IGNORED_BY_DESIGN`)."""
    out: dict[str, dict[str, int]] = {"rejected": {}, "not_processed": {}, "discarded": {}, "ignored": {}}
    for k, v in sorted(counters.items()):
        if not v or k == "frames_dropped":  # frames_dropped: the sum of the dropped_* reasons
            continue
        if k in IGNORED_BY_DESIGN:
            out["ignored"][k.removeprefix("inbox_")] = v
        elif k.startswith("rx_"):
            out["rejected"][k.removeprefix("rx_")] = v
        elif k.startswith("dropped_"):
            out["not_processed"][k.removeprefix("dropped_")] = v
        else:
            out["discarded"][k.removeprefix("inbox_")] = v
    return out


_NODE_SUMMARY = re.compile(r"^lif edge: \d+ frames in .*?; dropped (\{[^}]*\})", re.MULTILINE)


def frames_not_processed(node_log: str) -> dict[str, int] | None:
    """The camera frames a node did not process, by reason, from its exit summary (``lif edge: N frames in ...;
    dropped {...}``): unlike its last frame log line, it counts the frames after its last processed one too."""
    found = _NODE_SUMMARY.findall(node_log)
    if not found:
        return None
    try:
        counts = ast.literal_eval(found[-1])
    except (ValueError, SyntaxError):
        return None
    return {str(k): int(v) for k, v in counts.items()} if isinstance(counts, dict) else None


def build_report(out: Path, dataset: Path, logs: Path, sup: Supervisor, http_port: int, wall_s: float,
                 keyframes: int = 0) -> dict:
    """The end-of-demo report from the processes' outputs (printed and written to OUT/report.json)."""
    from gcs.store import GcsStore
    from lifcore.mavlink.sizes import paper_bytes

    preds = [p for u in range(N_UAVS) for p in _jsonl(logs / f"{uav_name(u)}_predictions.jsonl")]
    lines = {u: _jsonl(logs / f"{uav_name(u)}.jsonl") for u in range(N_UAVS)}
    report: dict[str, Any] = {"wall_s": round(wall_s, 1), "edge": score_predictions(dataset, preds, out, lines),
                              "gcs": score_gcs(dataset, out / "gcs.sqlite")}
    per_uav = {}
    stages: dict[str, list[float]] = {}
    for u, ls in lines.items():
        wire = [r["bytes_out"].get("request", 0) + r["bytes_out"].get("answer", 0) for r in ls]
        paper = [paper_bytes(r["sent_centres"], r["sent_boxes"]) for r in ls]
        counters = dict(ls[-1]["drops"]) if ls else {}
        uav = {"sysid": u + 1, "frames": len(ls), "keyframes": keyframes,
               "wire_bytes_per_frame": float(np.mean(wire)) if wire else 0.0,
               "paper_bytes_per_frame": float(np.mean(paper)) if paper else 0.0, **classify_counters(counters)}
        node = next((c for c in sup.children if c.name == uav_name(u)), None)
        final = frames_not_processed(node.log.read_text(errors="replace")) if node else None
        if final is not None:  # the exit summary also has the frames after the last logged one
            uav["not_processed"] = final
        per_uav[uav_name(u)] = uav
        for r in ls:
            for k, v in r["latency_ms"].items():
                stages.setdefault(k, []).append(v)
            stages.setdefault("capture_to_output", []).append(r["capture_to_output_ms"])
    report["uavs"] = per_uav
    report["latency_ms"] = {k: _percentiles(v) for k, v in stages.items()}
    counts = {}
    db = out / "gcs.sqlite"
    if db.is_file():
        store = GcsStore(db)
        try:
            counts = store.counts()
            counts["intruder_messages_stored"] = store.count_messages_from(INTRUDER_SYSID)
        finally:
            store.close()
    gcs_log = next((c for c in sup.children if c.name == "gcs"), None)
    summary = [ln for ln in (gcs_log.log.read_text(errors="replace").splitlines() if gcs_log else [])
               if "frames stored" in ln]
    report["gcs_store"] = counts
    report["gcs_summary"] = summary[-1] if summary else ""
    radio_log = next((c for c in sup.children if c.name == "radio"), None)
    report["radio_table"] = radio_log.tail(60) if radio_log else ""
    report["live_page"] = f"http://127.0.0.1:{http_port}/" if http_port else ""
    report["bev_picture"] = str(draw_bev(dataset, preds, out / "bev.png") or "")
    report.update(dataset=str(dataset), database=str(out / "gcs.sqlite"), report=str(out / "report.json"))
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    return report


def format_report(r: dict[str, Any]) -> str:
    """The report as text."""
    rows = [f"lif demo: {r['wall_s']:.0f} s"]
    e = r.get("edge") or {}
    if e:
        rows.append(f"  edge ({e['ego_frames']} ego-frames, every UAV as the ego): single-agent mAP "
                    f"{e['single']['mAP']:.3f} NDS {e['single']['NDS']:.3f} -> LIF fused mAP {e['fused']['mAP']:.3f} "
                    f"NDS {e['fused']['NDS']:.3f}")
    g = r.get("gcs") or {}
    if g:
        rows.append(gcs_line(g))
    rows.append("  per UAV (UAV n: MAVLink system id n), frames processed, bytes to peers per frame on the wire "
                "(signed MAVLink) vs the paper's 12 K + 32 K^ formula:")
    rows += [f"    {uav_line(u)}" for u in r["uavs"].values()]
    if any(u.get("rejected") for u in r["uavs"].values()):
        rows.append("    (packets rejected: the demo's intruder sends one forged and one unsigned packet; every UAV "
                    "hears them as well as the station)")
    ignored = sorted(u["ignored"]["fused_for_gcs"] for u in r["uavs"].values()
                     if u.get("ignored", {}).get("fused_for_gcs"))
    if ignored:
        rows.append(f"    (each UAV also heard the others' reports to the ground station, {ignored[0]}-{ignored[-1]} "
                    "messages, and ignored them, as it should: not a loss)")
    lat = r["latency_ms"]
    rows.append("  latency ms (p50 / p90): " + ", ".join(
        f"{k} {v['p50']:.0f}/{v['p90']:.0f}" for k, v in lat.items() if k in (
            "encoder", "fusion", "rasterise", "geometry", "capture_to_output")))
    if r.get("gcs_summary"):
        rows.append("  " + r["gcs_summary"])
    if r.get("gcs_store"):
        names = {"uav_status": "UAV statuses", "intruder_messages_stored": "messages of the intruder"}
        rows.append("  store: " + ", ".join(f"{v} {names.get(k, k)}" for k, v in r["gcs_store"].items()))
    if e.get("submissions"):
        rows.append(f"  check: lif eval --pred {e['submissions']['fused']} --dataset {r['dataset']} --split val")
    rows.append(f"  BEV picture: {r['bev_picture']}; database: {r['database']}; report: {r['report']}")
    if r.get("live_page"):
        drawn = r.get("live_page_drawn") or {}
        seen = (f"; headless Chromium saw {drawn.get('objects')} objects, {drawn.get('uavs')} UAVs, "
                f"{drawn.get('gt')} GT boxes drawn ({drawn.get('screenshot')})") if "objects" in drawn else ""
        rows.append(f"  the live page was at {r['live_page']} (served while the demo ran){seen}")
        if "skipped" in drawn or "error" in drawn:
            rows.append("  " + screenshot_missing_line(drawn))
    return "\n".join(rows)


def gcs_line(g: dict[str, Any]) -> str:
    """The report's lines on the station's aggregate: union of the ranges, each UAV's range (as the nodes are
    scored, next to them), its tracks."""
    b, at = g["best_node"], g["station_at_best_node"]
    row = (f"  ground station aggregate ({g['frames']} instants, all scores kept): union of the UAVs' ranges mAP "
           f"{g['mAP']:.3f} NDS {g['NDS']:.3f}; on each UAV's range (as the nodes are scored) mAP "
           f"{g['per_ego']['mAP']:.3f} NDS {g['per_ego']['NDS']:.3f} vs the nodes' fused "
           f"{g['nodes_per_ego']['mAP']:.3f} / {g['nodes_per_ego']['NDS']:.3f}; best node UAV {b['sysid']} mAP "
           f"{b['mAP']:.3f}, the station on its range {at['mAP']:.3f}")
    t = g.get("tracks")
    if t:
        row += (f"\n  ground station tracks (TrackEval, score >= {t['min_score']:g}): MOTA {t['MOTA']:.3f} IDF1 "
                f"{t['IDF1']:.3f} HOTA {t['HOTA']:.3f} ID switches {t['IDSW']}")
    elif g.get("tracks_skipped"):
        row += f"\n  ground station tracks not scored: {g['tracks_skipped']}"
    return row


def _counts(c: dict[str, int]) -> str:
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in c.items())


def uav_line(u: dict[str, Any]) -> str:
    """One UAV's row of the report: frames, bytes, and what it refused or lost, by name (ignored traffic apart)."""
    of = f" of {u['keyframes']} keyframes" if u.get("keyframes") else ""
    row = (f"UAV {u['sysid']}: {u['frames']} frames{of}, {u['wire_bytes_per_frame']:,.0f} B vs paper "
           f"{u['paper_bytes_per_frame']:,.0f} B")
    for key, what in (("not_processed", "not processed"), ("rejected", "packets rejected"),
                      ("discarded", "peer messages discarded")):
        if u.get(key):
            row += f"; {what}: {_counts(u[key])}"
    return row


def screenshot_missing_line(drawn: dict[str, Any]) -> str:
    """Why there is no ``live.png``, and how to get one (the README's first command installs no browser)."""
    if "skipped" in drawn:
        return (f"live page screenshot skipped: {drawn['skipped']}; for live.png install Chromium (Debian: "
                "`sudo apt-get install chromium`; `bash tests/run.sh` does it when run as root) and run `lif demo` "
                "again")
    return f"live page screenshot failed: {drawn.get('error')}"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="folder for the report, pictures, database and logs")
    parser.add_argument("--dataset", default="data/demo", help="the demo scene (rendered there once if missing)")
    parser.add_argument("--frames", type=int, default=10, help="keyframes of the scene to play (0.5 s apart)")
    parser.add_argument("--speed", type=float, default=0.5, help="replay speed (the 5 nodes share 2 cores here)")
    parser.add_argument("--http-port", type=int, default=8765, help="port of the ground station's live page")
    parser.epilog = (f"Runs the radio emulator, the ground station, {N_UAVS} edge nodes and the replay autopilots on "
                     f"this machine and prints a report; {DEMO_TIME}.")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from lif.errors import CliError

    try:
        report = run_demo(Path(args.out), Path(args.dataset), args.frames, args.speed, args.http_port)
    except ChildFailedError as exc:
        raise CliError(f"stopped every process: {exc}") from None
    print(format_report(report))
    return 0
