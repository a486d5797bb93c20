"""Smoke test of ``lif bench gcs``: 5 UAVs for 2 s against the station on each store, valid JSON (no speed
assertions); 256 UAVs share sysids as the bench documents."""

import json
from pathlib import Path

from lif.cli import main


def test_bench_gcs_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "gcs.json"
    rc = main(["bench", "gcs", "--uavs", "5", "--duration", "2", "--warmup", "1", "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert {"stores", "skipped", "machine", "settings"} <= set(doc)
    assert {"cpu", "cores", "usable_cores"} <= set(doc["machine"])
    assert set(doc["stores"]) | set(doc["skipped"]) == {"sqlite", "postgresql"}
    for store, d in doc["stores"].items():
        assert d["counts"]["5"]["store"] == store and "target_met" in d["verdict"]
    row = doc["stores"]["sqlite"]["counts"]["5"]
    assert {"msgs_per_s", "p50_ms", "p99_ms", "cpu_percent", "offered_msgs_per_s", "cpu_ms_per_1000_msgs",
            "kernel_drops", "behind", "capture_p99_ms", "frames", "load"} <= set(row)
    assert row["offered_msgs_per_s"] == 5 * (2 * 10 + 1)  # 30 boxes -> 2 parts at 10 Hz, 1 status/s
    assert row["msgs_per_s"] > 0 and row["frames"] > 0 and row["p50_ms"] is not None
    assert row["load"]["sent_window"] > 0
    assert row["link_rejects"] == {}  # every packet the swarm signed was accepted


def test_bench_gcs_bad_uav_count_is_a_clear_error(capsys) -> None:
    assert main(["bench", "gcs", "--uavs", "0"]) == 2
    assert "--uavs" in capsys.readouterr().err


def test_bench_gcs_above_254_uavs_shares_sysids_and_stores_every_uav(tmp_path: Path) -> None:
    out = tmp_path / "gcs.json"
    rc = main(["bench", "gcs", "--uavs", "256", "--store", "sqlite", "--duration", "1", "--warmup", "1",
               "--rate-hz", "2", "--json", str(out)])
    assert rc == 0
    row = json.loads(out.read_text(encoding="utf-8"))["stores"]["sqlite"]["counts"]["256"]
    assert row["link_rejects"] == {} and row["offered_msgs_per_s"] == 256 * (2 * 2 + 1)
    assert row["station_counters"].get("duplicate_parts", 0) == 0  # the sysid-sharers' frames are their own


def test_bench_gcs_instant_costs_prints_a_stage_table_per_store(tmp_path: Path, capsys) -> None:
    out = tmp_path / "instant.json"
    rc = main(["bench", "gcs", "--instant-costs", "--uavs", "3,7", "--store", "sqlite", "--instants", "5",
               "--json", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "receive" in table and "trails" in table and "sqlite" in table
    doc = json.loads(out.read_text(encoding="utf-8"))
    rows = doc["stores"]["sqlite"]
    assert set(rows) == {"3", "7"} and doc["settings"]["instants"] == 5
    for n, r in rows.items():
        assert r["boxes_per_instant"] == int(n) * 30 and r["objects_per_instant"] == 20 * (int(n) - 1) + 30
        assert set(r["cpu_ms"]) == {"receive", "join", "merge", "track", "shard", "rows", "store", "trails"}
        assert r["instants"] == 2 and r["cpu_ms_total"] > 0


def test_bench_gcs_instant_costs_needs_more_instants_than_its_warmup(capsys) -> None:
    assert main(["bench", "gcs", "--instant-costs", "--uavs", "3", "--store", "sqlite", "--instants", "2"]) == 2
    assert "instants" in capsys.readouterr().err
