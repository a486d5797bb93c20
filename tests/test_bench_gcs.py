"""Smoke test of ``lif bench gcs``: 5 UAVs for 2 s against the station, valid JSON (no speed assertions)."""

import json
from pathlib import Path

from lif.cli import main


def test_bench_gcs_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "gcs.json"
    rc = main(["bench", "gcs", "--uavs", "5", "--duration", "2", "--warmup", "1", "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert {"counts", "machine", "settings", "verdict"} <= set(doc)
    assert {"cpu", "cores", "usable_cores"} <= set(doc["machine"])
    row = doc["counts"]["5"]
    assert {"msgs_per_s", "p50_ms", "p99_ms", "cpu_percent", "offered_msgs_per_s", "cpu_ms_per_1000_msgs",
            "kernel_drops", "behind", "capture_p99_ms", "frames", "load"} <= set(row)
    assert row["offered_msgs_per_s"] == 5 * (2 * 10 + 1)  # 30 boxes -> 2 parts at 10 Hz, 1 status/s
    assert row["msgs_per_s"] > 0 and row["frames"] > 0 and row["p50_ms"] is not None
    assert row["load"]["sent_window"] > 0
    assert row["link_rejects"] == {}  # every packet the swarm signed was accepted


def test_bench_gcs_bad_uav_count_is_a_clear_error(capsys) -> None:
    assert main(["bench", "gcs", "--uavs", "0"]) == 2
    assert "--uavs" in capsys.readouterr().err
