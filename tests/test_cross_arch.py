"""``python -m lif.cross_arch``: a record checked on the machine that made it is the same to the bit, and a
check finds a recorded output or network input that another machine would have computed differently."""

import json
from pathlib import Path

import numpy as np
import pytest

from lif.cross_arch import main


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("xa")
    assert main(["record", "--out", str(out)]) == 0
    return out


def _rows(doc: dict) -> dict[tuple[str, str], dict]:
    return {(r["backend"], r["check"]): r for r in doc["rows"]}


def test_a_record_checked_where_it_was_made_is_the_same_to_the_bit(recorded: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "check.json"
    assert main(["check", str(recorded), "--json", str(out)]) == 0
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["ok"] and len(doc["rows"]) == 12
    for r in doc["rows"]:
        if "note" in r:  # the INT8 error rows: INT8 vs FP32, the same here as where recorded
            assert r["ok"] and r["max_abs"] > 0 and f"{r['max_abs']:.1e}" in r["note"], r
        else:
            assert r["bit_identical"] and r["max_abs"] == 0.0, r
        if "boxes" in r:
            assert r["boxes"][0] == r["boxes"][1] > 0 and r["unpaired"] == 0, r
    assert "recorded on" in capsys.readouterr().out


def _perturbed(recorded: Path, tmp_path: Path, backend: str, key: str, delta: float) -> Path:
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in recorded.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    with np.load(copy / f"{backend}.npz") as z:
        arrays = {k: z[k].copy() for k in z.files}
    arrays[key].flat[0] += delta
    np.savez_compressed(copy / f"{backend}.npz", **arrays)
    return copy


def test_an_fp32_output_off_by_more_than_the_parity_tolerance_fails_the_check(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "check.json"
    folder = _perturbed(recorded, tmp_path, "ort-fp32", "fusion/out/reg", 1e-3)
    assert main(["check", str(folder), "--json", str(out)]) == 1
    rows = _rows(json.loads(out.read_text(encoding="utf-8")))
    assert rows[("ort-fp32", "fusion on the recorded inputs")]["ok"] is False
    assert rows[("ort-fp32", "node end to end (fused outputs)")]["ok"] is False
    assert rows[("ort-fp32", "encoder on the recorded inputs")]["ok"] is True


def test_a_network_input_the_numpy_steps_make_differently_fails_the_check(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "check.json"
    folder = _perturbed(recorded, tmp_path, "ort-int8", "encoder/in/sample_grid", 1e-4)
    assert main(["check", str(folder), "--json", str(out)]) == 1
    rows = _rows(json.loads(out.read_text(encoding="utf-8")))
    bad = [k for k, r in rows.items() if r["ok"] is False]
    assert bad == [("ort-int8", "numpy steps -> images, sample_grid, sample_count")]


def test_check_of_a_folder_without_a_record_says_what_to_run(tmp_path: Path, capsys) -> None:
    assert main(["check", str(tmp_path)]) == 2
    assert "record --out" in capsys.readouterr().err
