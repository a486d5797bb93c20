"""``python -m lif.cross_arch``: does the node compute the same frame on another CPU (aarch64, another x86)?

    python -m lif.cross_arch record --out DIR     # on the reference machine: the frame's inputs and what it computed
    python -m lif.cross_arch check DIR            # on the other machine (edge install only): the same, compared

``record`` renders the benchmark's keyframe (``lif bench edge``'s: val scene 1, UAV 0 as the ego, its 4 peers'
FP32 detections replayed by their nodes) and runs the ego's node through it with the FP32 and the INT8 models,
keeping what the node fed each network and what each network returned. ``check`` runs the same node on the same
recorded inputs here and compares, per backend:

* **numpy steps** -- the network inputs this machine's node made itself (images, sampling geometry; the BoBEV and
  VPE rasters of what it received through its own signing, codec and inbox), against the recorded ones;
* **encoder, fusion** -- this machine's onnxruntime on the *recorded* inputs, against the recorded outputs: every
  output and every decoded box (:func:`export.onnx_export.compare_outputs`, the export's parity rule);
* **node** -- the fused outputs of this machine's node end to end (its own inputs, its own networks).

FP32 must pass the export's parity tolerance (1e-4 on every output and decoded box; a box may differ only where
a heatmap peak sits on a decision boundary). INT8's outputs are reported, not held to that (its integer kernels
differ between CPUs: x86 without VNNI saturates u8 x s8 pair sums in 16 bits, ARM's dot-product instructions do
not); what is held is its distance from FP32: the mean |INT8 - FP32| of each network's heatmap on the same inputs
may be at most 2x the recording machine's. Exit status 1 when a judged check fails.

``edge/deploy/arm64_emulated.sh`` runs ``check`` on aarch64 under qemu-user: correctness, not speed (an
emulated CPU says nothing about a real one's frame time). This module does not import torch.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.detector import LifOnnxDetector, Runner, grid_from_metadata
from edge.exchange import ExchangeConfig
from edge.model_files import ENCODER_OUTPUTS, FUSION_OUTPUTS
from lif.bench_edge import DEFAULT_MODELS, ORT_FILES, machine_info, measure, prepare_inputs, synthetic_frames

BACKENDS = ("ort-fp32", "ort-int8")
FRAMES = 2  # the node's first frame and one more (the measured one: the second)
NUMPY_ATOL = 1e-6  # the node's own network inputs: float32 images in [0, 1], grid in [-1, 1], rasters
INPUTS_FILE = "inputs.npz"
INT8_ERROR_RATIO = 2.0  # INT8 here may depart from FP32 by up to this many times what it did where recorded

Outputs = dict[str, np.ndarray]


def _recording(runner: Runner, names: Sequence[str], log: list[tuple[Outputs, Outputs]]) -> Runner:
    def run(feeds: dict[str, np.ndarray]) -> Sequence[np.ndarray]:
        outs = runner(feeds)
        log.append(({k: np.array(v, copy=True) for k, v in feeds.items()},
                    {n: np.array(v, copy=True) for n, v in zip(names, outs, strict=True)}))
        return outs
    return run


def node_frame(model_dir: str | Path, inputs: dict[str, np.ndarray], backend: str,
               threads: int = 2) -> tuple[LifOnnxDetector, dict[str, tuple[Outputs, Outputs]]]:
    """The ego node's last frame of :data:`FRAMES` on ``inputs`` (:func:`lif.bench_edge.measure`): for the
    encoder and the fusion network, (the inputs the node fed it, its outputs)."""
    det = LifOnnxDetector(model_dir, *ORT_FILES[backend], threads=threads, name=backend)
    if det.fusion is None:
        raise ValueError(f"{model_dir}: {ORT_FILES[backend][1]} is not a fusion model")
    logs: dict[str, list[tuple[Outputs, Outputs]]] = {"encoder": [], "fusion": []}
    det.encoder = _recording(det.encoder, ENCODER_OUTPUTS, logs["encoder"])
    det.fusion = _recording(det.fusion, FUSION_OUTPUTS, logs["fusion"])
    measure(det, inputs, FRAMES, 0, ExchangeConfig())
    if any(len(v) != FRAMES for v in logs.values()):
        raise RuntimeError(f"the node ran its networks {[len(v) for v in logs.values()]} times in {FRAMES} frames")
    return det, {role: log[-1] for role, log in logs.items()}


def _save(path: Path, frame: dict[str, tuple[Outputs, Outputs]]) -> None:
    arrays = {f"{role}/{side}/{k}": v for role, (feeds, outs) in frame.items()
              for side, d in (("in", feeds), ("out", outs)) for k, v in d.items()}
    np.savez_compressed(path, **arrays)


def _load(path: Path) -> dict[str, tuple[Outputs, Outputs]]:
    frame: dict[str, tuple[Outputs, Outputs]] = {}
    with np.load(path) as z:
        for key in z.files:
            role, side, name = key.split("/", 2)
            frame.setdefault(role, ({}, {}))[0 if side == "in" else 1][name] = z[key]
    return frame


def machine() -> dict[str, Any]:
    """Where a record or a check ran: the benchmark's machine record plus the architecture."""
    return {**machine_info(), "machine": platform.machine()}


def record(out: Path, model_dir: Path = DEFAULT_MODELS, threads: int = 2) -> dict[str, Any]:
    """Write the keyframe's node inputs and, per backend, what the node fed its networks and got back."""
    out.mkdir(parents=True, exist_ok=True)
    frames, source = synthetic_frames()
    inputs = prepare_inputs(frames, model_dir, threads)
    np.savez_compressed(out / INPUTS_FILE, **inputs)
    for backend in BACKENDS:
        _, frame = node_frame(model_dir, inputs, backend, threads)
        _save(out / f"{backend}.npz", frame)
    doc = {"source": source, "recorded_on": machine(), "backends": list(BACKENDS)}
    (out / "record.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return doc


def _max_abs(a: Outputs, b: Outputs) -> tuple[float, bool]:
    """The largest difference over the arrays both hold (shapes must agree), and whether all are bit-identical."""
    if sorted(a) != sorted(b):
        raise ValueError(f"different arrays: {sorted(a)} vs {sorted(b)}")
    worst, same = 0.0, True
    for k, x in a.items():
        y = b[k]
        if x.shape != y.shape:
            raise ValueError(f"{k}: shape {y.shape} here, {x.shape} recorded")
        worst = max(worst, float(np.abs(x.astype(np.float64) - y.astype(np.float64)).max(initial=0.0)))
        same = same and np.array_equal(x, y)
    return worst, same


def _parity_row(backend: str, what: str, ref: Outputs, got: Outputs, grid: Any, judged: bool) -> dict[str, Any]:
    from export.onnx_export import PARITY_ATOL, compare_outputs  # torch-free (torch only for torch models)

    p = compare_outputs(what, [(ref, got)], grid, PARITY_ATOL)
    return {"backend": backend, "check": what, "max_abs": max(p.max_abs.values()), "boxes": list(p.n_boxes),
            "paired_max_abs": p.box_max_abs, "unpaired": p.n_unpaired,
            "bit_identical": all(np.array_equal(ref[k], got[k]) for k in ref), "ok": p.ok() if judged else None}


def _int8_error_row(backend: str, role: str, model_dir: Path, recorded: tuple[Outputs, Outputs], got: Outputs,
                    threads: int) -> dict[str, Any]:
    """Mean |INT8 heatmap - FP32 heatmap| on the recorded inputs, here and on the recording machine (FP32 run
    here: it agrees with the recording machine's to ~1e-5, far below INT8's error)."""
    from edge.detector import ort_session
    from export.onnx_export import run_model

    fp32 = ort_session(Path(model_dir) / ORT_FILES["ort-fp32"][0 if role == "encoder" else 1], threads)
    ref_hm = run_model(fp32, recorded[0])["heatmap"]
    here = float(np.abs(got["heatmap"] - ref_hm).mean())
    there = float(np.abs(recorded[1]["heatmap"] - ref_hm).mean())
    return {"backend": backend, "check": f"{role} heatmap error vs FP32 (mean |diff|)", "max_abs": here,
            "bit_identical": False, "note": f"recording machine {there:.1e}",
            "ok": here <= INT8_ERROR_RATIO * there + 1e-4}


def check(folder: Path, model_dir: Path = DEFAULT_MODELS, threads: int = 2,
          progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Compare this machine's node with the recording in ``folder`` (see the module docstring)."""
    doc = json.loads((folder / "record.json").read_text(encoding="utf-8"))
    with np.load(folder / INPUTS_FILE) as z:
        inputs = {k: z[k] for k in z.files}
    rows = []
    for backend in doc["backends"]:
        if progress:
            progress(backend)
        ref = _load(folder / f"{backend}.npz")
        det, here = node_frame(model_dir, inputs, backend, threads)
        grid = grid_from_metadata(det.meta)
        judged = backend == "ort-fp32"
        for role in ("encoder", "fusion"):
            made = [k for k in ref[role][0] if k != "bev_feat"]  # F is the encoder's, not a numpy step's
            worst, same = _max_abs({k: ref[role][0][k] for k in made}, {k: here[role][0][k] for k in made})
            rows.append({"backend": backend, "check": f"numpy steps -> {', '.join(made)}", "max_abs": worst,
                         "bit_identical": same, "ok": worst <= NUMPY_ATOL})
            runner = det.encoder if role == "encoder" else det.fusion
            assert runner is not None
            got = dict(zip(ref[role][1], runner(ref[role][0]), strict=True))
            rows.append(_parity_row(backend, f"{role} on the recorded inputs", ref[role][1], got, grid, judged))
            if not judged:  # INT8: is it as close to FP32 here as on the recording machine?
                rows.append(_int8_error_row(backend, role, model_dir, ref[role], got, threads))
        rows.append(_parity_row(backend, "node end to end (fused outputs)", ref["fusion"][1], here["fusion"][1], grid,
                                judged))
    return {"recorded_on": doc["recorded_on"], "checked_on": machine(), "rows": rows,
            "ok": all(r["ok"] is not False for r in rows)}


def format_table(result: dict[str, Any]) -> str:
    """The check as a text table, with both machines."""
    lines = [f"{'backend':<9} {'check':<50} {'max |diff|':>10} {'bits':>5} {'boxes ref/here':>14} "
             f"{'paired max':>10} {'unpaired':>8}  verdict", "-" * 150]
    for r in result["rows"]:
        boxes = "/".join(map(str, r["boxes"])) if "boxes" in r else ""
        paired = f"{r['paired_max_abs']:.1e}" if "paired_max_abs" in r else ""
        unpaired = str(r["unpaired"]) if "unpaired" in r else ""
        verdict = {True: "same (within tolerance)", False: "DIFFERENT", None: "reported"}[r["ok"]]
        if "note" in r:
            verdict = {True: "as close", False: "FARTHER", None: "reported"}[r["ok"]] + f" ({r['note']})"
        bits = "same" if r["bit_identical"] else ""
        lines.append(f"{r['backend']:<9} {r['check']:<50} {r['max_abs']:>10.1e} {bits:>5} {boxes:>14} {paired:>10} "
                     f"{unpaired:>8}  {verdict}")
    a, b = result["recorded_on"], result["checked_on"]
    lines.append(f"recorded on {a['machine']} (numpy {a['numpy']}, onnxruntime {a['onnxruntime']}); "
                 f"checked on {b['machine']} (numpy {b['numpy']}, onnxruntime {b['onnxruntime']}, {b['platform']})")
    lines.append(f"tolerances: numpy steps {NUMPY_ATOL:g}; FP32 networks and decoded boxes 1e-4 (the export's "
                 f"parity rule); INT8's outputs reported, its heatmap error vs FP32 within {INT8_ERROR_RATIO:g}x the "
                 "recording machine's")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lif.cross_arch", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="on the reference machine: write the frame's inputs and outputs")
    r.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("check", help="on the other machine: run the same frame and compare")
    c.add_argument("folder", type=Path)
    c.add_argument("--json", type=Path, help="also write the result here")
    for p in (r, c):
        p.add_argument("--models", type=Path, default=DEFAULT_MODELS)
        p.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    if a.cmd == "record":
        doc = record(a.out, a.models, a.threads)
        print(f"recorded {', '.join(doc['backends'])} on {doc['recorded_on']['machine']} into {a.out}")
        return 0
    if not (a.folder / "record.json").is_file():
        print(f"python -m lif.cross_arch: {a.folder} holds no record.json (run `record --out {a.folder}` first)",
              file=sys.stderr)
        return 2
    result = check(a.folder, a.models, a.threads, lambda b: print(f"checking {b} ...", file=sys.stderr))
    print(format_table(result))
    if a.json:
        a.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
