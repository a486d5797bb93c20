"""``lif demo`` end to end (short), its consistency with ``lif eval``, and its clean shutdown."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lifcore.mavlink.transport import free_udp_base_port


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by init) is not running
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _pids(out: Path) -> list[int]:
    f = out / "logs" / "pids"
    return [int(line.split()[1]) for line in f.read_text().splitlines()] if f.is_file() else []


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    base = tmp_path_factory.mktemp("demo")
    out, data = base / "out", base / "data"
    port = free_udp_base_port(1, start=41000)
    r = subprocess.run([sys.executable, "-m", "lif", "demo", "--out", str(out), "--dataset", str(data),
                        "--frames", "4", "--http-port", str(port)], capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, data, r.stdout, json.loads((out / "report.json").read_text())


@pytest.mark.slow
def test_demo_fuses_stores_rejects_intruders_and_reports(demo):
    out, _data, stdout, report = demo
    e = report["edge"]
    assert e["ego_frames"] >= 10
    assert e["fused"]["mAP"] > e["single"]["mAP"]  # LIF fusion helps on the demo scene too
    assert report["gcs"]["frames"] >= 2 and report["gcs"]["mAP"] > 0
    store = report["gcs_store"]
    assert store["frames"] >= 2 and store["objects"] > 0 and store["intruder_messages_stored"] == 0
    assert "(unsigned 1, bad signature 1," in report["gcs_summary"]
    for u in report["uavs"].values():
        assert u["frames"] >= 2 and 0 < u["wire_bytes_per_frame"] < u["paper_bytes_per_frame"]
    assert (out / "bev.png").stat().st_size > 10_000 and (out / "gcs.sqlite").is_file()
    assert "LIF fused mAP" in stdout and "ground station aggregate" in stdout
    if Path("/usr/bin/chromium").exists():  # the live page during the replay, in real headless Chromium
        drawn = report["live_page_drawn"]
        assert drawn.get("objects", 0) > 0 and drawn.get("uavs") == 5 and drawn.get("gt", 0) > 0, drawn
        assert (out / "live.png").stat().st_size > 10_000
    assert not [p for p in _pids(out) if _alive(p)]  # nothing left running


@pytest.mark.slow
def test_demo_report_matches_lif_eval_on_the_same_frames(demo):
    from lif.eval_cli import evaluate_submission
    from lifcore.metrics.submission import read_submission

    _out, data, _, report = demo
    r = evaluate_submission(read_submission(report["edge"]["submissions"]["fused"]), data, "val")
    assert abs(r["mean"]["mAP"] - report["edge"]["fused"]["mAP"]) < 2e-3
    assert abs(r["mean"]["NDS"] - report["edge"]["fused"]["NDS"]) < 2e-3


@pytest.mark.slow
def test_a_failing_process_stops_the_demo_with_a_clear_message_and_nothing_left(demo, tmp_path):
    _, data, _, _ = demo
    out = tmp_path / "out"
    blocker = __import__("socket").socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    busy = blocker.getsockname()[1]  # the live page's port is taken: the ground station cannot start
    try:
        r = subprocess.run([sys.executable, "-m", "lif", "demo", "--out", str(out), "--dataset", str(data),
                            "--frames", "4", "--http-port", str(busy)], capture_output=True, text=True, timeout=200)
    finally:
        blocker.close()
    assert r.returncode == 2
    assert "stopped every process: gcs exited with status" in r.stderr
    time.sleep(0.5)
    assert not [p for p in _pids(out) if _alive(p)]


@pytest.mark.slow
def test_ctrl_c_stops_every_process(demo, tmp_path):
    _, data, _, _ = demo
    out = tmp_path / "out"
    port = free_udp_base_port(1, start=43000)
    proc = subprocess.Popen([sys.executable, "-m", "lif", "demo", "--out", str(out), "--dataset", str(data),
                             "--frames", "4", "--http-port", str(port)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            # as from a terminal: a suite run as a background job would pass SIGINT on ignored
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t_end = time.monotonic() + 60
    while len(_pids(out)) < 7 and time.monotonic() < t_end:  # radio, gcs, 5 nodes started
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err
    time.sleep(0.5)
    assert len(_pids(out)) >= 7 and not [p for p in _pids(out) if _alive(p)]


# --- the report a newcomer reads (no processes: its functions on hand-made inputs) ---------------------------------


def test_report_names_uavs_by_sysid_and_does_not_call_ignored_traffic_a_drop():
    from lif.demo import classify_counters, format_report, uav_line

    counters = {"dropped_no_pose": 1, "frames_dropped": 1, "inbox_fused_for_gcs": 350, "rx_bad_signature": 1,
                "rx_unsigned": 1, "inbox_stale": 2}
    c = classify_counters(counters)
    assert c == {"rejected": {"bad_signature": 1, "unsigned": 1}, "not_processed": {"no_pose": 1},
                 "discarded": {"stale": 2}, "ignored": {"fused_for_gcs": 350}}
    u = {"sysid": 1, "frames": 8, "keyframes": 10, "wire_bytes_per_frame": 1687.0, "paper_bytes_per_frame": 3964.0, **c}
    line = uav_line(u)
    assert line.startswith("UAV 1: 8 frames of 10 keyframes, 1,687 B vs paper 3,964 B")
    assert "not processed: no pose 1" in line and "packets rejected: bad signature 1, unsigned 1" in line
    assert "peer messages discarded: stale 2" in line
    assert "350" not in line and "{" not in line and "fused_for_gcs" not in line
    text = format_report({"wall_s": 30.0, "uavs": {"uav1": u}, "latency_ms": {}, "bev_picture": "", "database": "",
                          "report": ""})
    assert "350 messages, and ignored them" in text and "not a loss" in text and "uav0" not in text


def test_node_exit_summary_gives_the_frames_after_its_last_log_line():
    from lif.demo import frames_not_processed

    log = ("node 1 running\nlif edge: 8 frames in 17.5 s (stopped); dropped {'no_pose': 2}; link {'accepted': 778}; "
           "inbox {'fused_for_gcs': 433}\n")
    assert frames_not_processed(log) == {"no_pose": 2}
    assert frames_not_processed("lif edge: 9 frames in 1.0 s (stopped); dropped none; link {}; inbox {}") is None
    assert frames_not_processed("killed before its summary") is None


def test_a_run_without_chromium_says_the_screenshot_was_skipped_and_how_to_get_it():
    from lif.demo import format_report

    r = {"wall_s": 30.0, "uavs": {}, "latency_ms": {}, "bev_picture": "", "database": "", "report": "",
         "live_page": "http://127.0.0.1:8765/", "live_page_drawn": {"skipped": "/usr/bin/chromium is not installed"}}
    skipped = [ln for ln in format_report(r).splitlines() if "screenshot" in ln]
    assert len(skipped) == 1 and "skipped: /usr/bin/chromium is not installed" in skipped[0]
    assert "apt-get install chromium" in skipped[0] and "lif demo" in skipped[0]
    r["live_page_drawn"] = {"objects": 3, "uavs": 5, "gt": 4, "screenshot": "out/demo/live.png"}
    assert "skipped" not in format_report(r)


def test_the_progress_bar_ends_at_100_percent_of_what_the_nodes_did():
    import io

    from tqdm import tqdm

    from lif.demo import finish_bar

    sink = io.StringIO()
    bar = tqdm(total=50, file=sink, desc="swarm frames")
    bar.update(40)  # the first and last keyframes of each of 5 UAVs had no pose
    finish_bar(bar, 40, 50)
    bar.close()
    last = sink.getvalue().replace("\r", "\n").strip().splitlines()[-1]
    assert "100%" in last and "40/40" in last and "10 of 50 not processed" in last


def test_demo_help_says_how_long_it_takes_here():
    from lif.cli import build_parser
    from lif.demo import DEMO_TIME

    sub = build_parser()._subparsers._group_actions[0].choices["demo"]
    text = sub.format_help()
    assert "1-3 min" not in text and DEMO_TIME.split(",")[0] in " ".join(text.split())


@pytest.mark.slow
def test_demo_runs_from_outside_the_checkout_after_a_plain_install(tmp_path):
    """Issue 14 item 7: a non-editable install, run from a directory that is not the checkout, finds its shipped
    models and static files in the installed package (it once looked for edge/models/default in the working dir)."""
    root = Path(__file__).resolve().parents[1]
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target",
                    str(site), str(root)], check=True, capture_output=True, timeout=600)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}  # the installed copy first; its dependencies from this venv
    where = subprocess.run([sys.executable, "-c", "import lif, edge.model_files as m; print(lif.__file__); "
                            "print(m.SHIPPED_MODELS)"], cwd=elsewhere, env=env, capture_output=True, text=True,
                           check=True).stdout.split()
    assert all(Path(p).is_relative_to(site) for p in where), where
    port = free_udp_base_port(1, start=43000)
    r = subprocess.run([sys.executable, "-m", "lif", "demo", "--frames", "4", "--http-port", str(port)],
                       cwd=elsewhere, env=env, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "ground station aggregate" in r.stdout and (elsewhere / "out" / "demo" / "report.json").is_file()
