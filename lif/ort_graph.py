"""What onnxruntime makes of the shipped models on this CPU: the operators before and after its graph optimisation.

    python -m lif.ort_graph [--models edge/models/default] [--json FILE]

Each model is opened with the node's own session settings (:func:`edge.detector.ort_session`: every graph
optimisation, 2 threads) and the graph onnxruntime optimised is written and read back. The table says, per
model: the convolutions before; after, how many run as float NCHWc (blocked layout: ``Conv`` between
``ReorderInput``/``ReorderOutput``), as ``FusedConv`` (activation fused, plain layout) and as ``QLinearConv``
(int8); the layout changes it inserted (reorders, transposes: INT8's ``QLinearConv`` runs NHWC); the
``QuantizeLinear``/``DequantizeLinear`` left (the float islands of an INT8 model) and the ops that stay float
around them. The optimised graph depends on the CPU (NCHWc block size, kernels), so the table names the machine.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

from lifcore.machine import machine_info

DEFAULT_MODELS = Path(__file__).resolve().parent.parent / "edge" / "models" / "default"
COLUMNS = ("conv", "nchwc_conv", "fused_conv", "qlinear_conv", "float_conv", "reorders", "transposes", "quantize",
           "dequantize", "nodes_before", "nodes_after")


NCHWC, MS = "com.microsoft.nchwc", "com.microsoft"


def op_counts(path: str | Path) -> Counter[str]:
    """Operator -> count of the nodes in an ONNX file's main graph: ``op_type`` for the standard domain,
    ``domain:op_type`` for the others (onnxruntime's ``com.microsoft.nchwc:Conv`` is the blocked-layout conv,
    ``com.microsoft:QLinearConv`` the NHWC int8 one)."""
    import onnx

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such ONNX file (lif export writes them)")
    return Counter(n.op_type if n.domain in ("", "ai.onnx") else f"{n.domain}:{n.op_type}"
                   for n in onnx.load(str(p)).graph.node)


def graph_report(path: str | Path, threads: int = 2) -> dict[str, Any]:
    """One model's row (:data:`COLUMNS`) plus ``ops_after``: the optimised graph's op counts."""
    from edge.detector import ort_session

    before = op_counts(path)
    with tempfile.TemporaryDirectory(prefix="lif-ort-graph-") as tmp:
        out = Path(tmp) / "optimized.onnx"
        ort_session(path, threads=threads, optimized_path=out)
        after = op_counts(out)
    def both(op: str) -> int:  # the standard op and onnxruntime's own of the same name
        return after[op] + after[f"{MS}:{op}"]

    nchwc, fused = after[f"{NCHWC}:Conv"], after[f"{MS}:FusedConv"]
    return {"conv": before["Conv"], "nchwc_conv": nchwc, "fused_conv": fused, "qlinear_conv": both("QLinearConv"),
            "float_conv": after["Conv"] + nchwc + fused,
            "reorders": after[f"{NCHWC}:ReorderInput"] + after[f"{NCHWC}:ReorderOutput"],
            "transposes": after["Transpose"], "quantize": both("QuantizeLinear"),
            "dequantize": both("DequantizeLinear"), "nodes_before": sum(before.values()),
            "nodes_after": sum(after.values()), "ops_after": dict(after)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lif.ort_graph", description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=DEFAULT_MODELS, help="folder of .onnx files (default: shipped)")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    a = ap.parse_args(argv)
    files = sorted(a.models.glob("*.onnx"))
    if not files:
        ap.error(f"{a.models}: no .onnx files (lif export writes them)")
    rows = {f.name: graph_report(f) for f in files}
    head = f"{'model':<24}" + "".join(f"{c:>13}" for c in COLUMNS)
    print(head + "\n" + "-" * len(head))
    for name, r in rows.items():
        print(f"{name:<24}" + "".join(f"{r[c]:>13}" for c in COLUMNS))
    import onnxruntime as ort

    m = machine_info()
    print(f"\nafter = onnxruntime {ort.__version__}'s optimised graph with the node's session settings "
          "(edge.detector.ort_session); nchwc_conv: float convs in the blocked layout; qlinear_conv: int8 convs; "
          f"quantize / dequantize: the Q/DQ nodes left\nmachine: {m['cpu']}, {m['cores']} cores")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"machine": m, "onnxruntime": ort.__version__, "models": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
