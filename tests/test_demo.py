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
                            stderr=subprocess.PIPE, text=True)
    t_end = time.monotonic() + 60
    while len(_pids(out)) < 7 and time.monotonic() < t_end:  # radio, gcs, 5 nodes started
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err
    time.sleep(0.5)
    assert len(_pids(out)) >= 7 and not [p for p in _pids(out) if _alive(p)]
