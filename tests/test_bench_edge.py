"""Smoke test of ``lif bench edge``: it runs on 2 frames and writes valid JSON (no timing assertions), and its
``--busy-cores`` load is really there and reported apart from the others' load."""

import json
import time
from pathlib import Path

from lif.bench_edge import STAGES, BusyCores, _cpu_snapshot, busy_cores, others_cores
from lif.cli import main


def test_bench_edge_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    rc = main(["bench", "edge", "--frames", "2", "--warmup", "0", "--backends", "ort-fp32,ort-int8",
               "--busy-cores", "1", "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert {"machine", "inputs", "gflop", "backends", "ratios"} <= set(doc)
    assert {"cpu", "cores", "onnxruntime", "torch"} <= set(doc["machine"])
    assert doc["inputs"]["cameras"] == 5 and doc["inputs"]["frames"] == 2 and doc["inputs"]["busy_cores"] == 1
    assert doc["gflop"]["encoder"] > 0 and doc["gflop"]["fusion"] > 0
    assert set(doc["backends"]) == {"ort-fp32", "ort-int8"}
    for name, row in doc["backends"].items():
        assert "error" not in row, (name, row)
        assert {"median_ms", "p90_ms", "hz", "stages", "peak_rss_mib", "gflops_per_s"} <= set(row)
        assert row["median_ms"] > 0 and row["peak_rss_mib"] > 0
        assert row["busy_cores"] > 0.0, (name, row["busy_cores"])  # the spinning process ran while it measured
        assert set(row["stages"]) == set(STAGES)
        for stage, s in row["stages"].items():
            assert s["median_ms"] > 0, (name, stage)
    assert doc["ratios"]["ort_fp32_over_ort_int8"] > 0
    assert doc["ratios"]["torch_over_ort_fp32"] is None


def test_bench_edge_missing_models_is_a_clear_error(tmp_path: Path, capsys) -> None:
    rc = main(["bench", "edge", "--models", str(tmp_path / "nope"), "--backends", "ort-fp32"])
    assert rc == 2
    assert "models folder" in capsys.readouterr().err


def test_busy_cores_spin_while_held_and_are_not_counted_as_others() -> None:
    with BusyCores(1) as load:
        start = _cpu_snapshot(load)
        t_end = time.monotonic() + 30.0
        # a shared machine: wait for 0.5 s of its CPU (/proc counts 10 ms ticks: over 0.05 s, one tick more read as
        # 1.18 cores busy)
        while (load.cpu_s() or 0.0) - start[3] < 0.5 and time.monotonic() < t_end:
            time.sleep(0.05)
        end = _cpu_snapshot(load)
        procs = list(load.procs)
    assert all(p.poll() is not None for p in procs), "stopped on leaving the block"
    assert end[3] - start[3] >= 0.05, "the busy process spun"
    added, others = busy_cores(start, end), others_cores(start, end)
    assert added is not None and 0.0 < added <= 1.05  # one core at most
    # its CPU is in /proc/stat's total, and "others" is that total less this process and the busy one
    total = ((end[1] - start[1]) - (end[2] - start[2])) / (end[0] - start[0])
    assert others == max(0.0, total - added)
    assert busy_cores(_cpu_snapshot(), _cpu_snapshot()) == 0.0
