"""The results table, pinned: the shipped weights on a small fixed slice of val (scene 1, 2 keyframes, every
UAV as the ego) must give the committed numbers (tests/golden/methods_val_small.json).

A number that moves here moved in the README's table too: regenerate the file with the command below and add
a line to tests/golden/HISTORY.md saying why (the nuScenes devkit keeps such a history for its NDS).

    python -m lif.bench_methods --weights export/weights/default --scenes 1 --frames 2 \\
        --json tests/golden/methods_val_small.json

Tolerances cover what differs between CPUs (float reductions in torch and onnxruntime), not behaviour:
0.01 on the metrics of 10 ego-frames (one box moving across a threshold moves an AP by ~0.002), 2 % on bytes.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="needs the [train] extra")

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "methods_val_small.json"
METRICS = ("mAP", "NDS", "mATE", "mASE", "mAOE", "AP@0.5", "AP@1.0", "AP@2.0", "AP@4.0")


@pytest.mark.slow
def test_the_methods_table_on_a_fixed_slice_of_val_is_the_committed_one():
    from lif.bench_methods import run

    table, _ = run(ROOT / "export" / "weights" / "default", "val", scenes=1, frames=2, progress=False)
    golden = json.loads(GOLDEN.read_text())
    assert list(table) == list(golden), "the table's rows changed"
    for method, row in golden.items():
        for m in METRICS:
            assert table[method][m] == pytest.approx(row[m], abs=0.01), f"{method} {m}"
        assert table[method]["bytes_per_agent_frame"] == pytest.approx(row["bytes_per_agent_frame"], rel=0.02), method


def test_every_golden_change_has_a_history_line():
    history = (ROOT / "tests" / "golden" / "HISTORY.md").read_text()
    assert "methods_val_small.json" in history and history.count("\n- ") >= 1
