"""Smoke test of ``lif bench edge``: it runs on 2 frames and writes valid JSON (no timing assertions)."""

import json
from pathlib import Path

from lif.bench_edge import STAGES
from lif.cli import main


def test_bench_edge_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    rc = main(["bench", "edge", "--frames", "2", "--warmup", "0", "--backends", "ort-fp32,ort-int8",
               "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert {"machine", "inputs", "gflop", "backends", "ratios"} <= set(doc)
    assert {"cpu", "cores", "onnxruntime", "torch"} <= set(doc["machine"])
    assert doc["inputs"]["cameras"] == 5 and doc["inputs"]["frames"] == 2
    assert doc["gflop"]["encoder"] > 0 and doc["gflop"]["fusion"] > 0
    assert set(doc["backends"]) == {"ort-fp32", "ort-int8"}
    for name, row in doc["backends"].items():
        assert "error" not in row, (name, row)
        assert {"median_ms", "p90_ms", "hz", "stages", "peak_rss_mib", "gflops_per_s"} <= set(row)
        assert row["median_ms"] > 0 and row["peak_rss_mib"] > 0
        assert set(row["stages"]) == set(STAGES)
        for stage, s in row["stages"].items():
            assert s["median_ms"] > 0, (name, stage)
    assert doc["ratios"]["ort_fp32_over_ort_int8"] > 0
    assert doc["ratios"]["torch_over_ort_fp32"] is None


def test_bench_edge_missing_models_is_a_clear_error(tmp_path: Path, capsys) -> None:
    rc = main(["bench", "edge", "--models", str(tmp_path / "nope"), "--backends", "ort-fp32"])
    assert rc == 2
    assert "models folder" in capsys.readouterr().err
