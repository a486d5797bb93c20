"""No fusion and LIF full with the exported ONNX models (FP32, INT8) against torch, on one split.

    lif export --weights export/weights/default --out out/onnx --int8
    python -m lif.bench_precision --weights export/weights/default --onnx out/onnx [--cache runs/cache]

The edge runs the ONNX files; this prints what that costs in accuracy: the same
protocol, split and engine as :mod:`lif.bench_methods` (the node's steps over the recorded
split, :func:`export.replay.replay`), with the encoder and the LIF-full fusion network run
by torch or onnxruntime.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from edge.detector import onnx_runner, ort_session
from edge.model_files import FUSION_INPUTS
from export.cache import build_cache
from export.config import load_config
from export.data import cached_examples, split_scenes
from export.models import LifEncoder, LifFusion
from export.onnx_export import model_metadata
from export.replay import replay, score_replay
from export.torch_runner import TorchRunner
from lif.bench_methods import COLUMNS, format_table
from sim_link.synth import stream_samples


class OrtModel:
    """An ONNX model (batch 1) called like the torch module it was exported from."""

    def __init__(self, path: Path, threads: int = 2) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        self.sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.sess.get_inputs()]

    def __call__(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs = []
        for b in range(args[0].shape[0]):
            feeds = {n: a[b : b + 1].numpy().astype(np.float32) for n, a in zip(self.inputs, args, strict=True)}
            outs.append(self.sess.run(None, feeds))
        return tuple(torch.from_numpy(np.concatenate([o[k] for o in outs])) for k in range(len(outs[0])))


@torch.no_grad()
def run(weights: Path, onnx_dir: Path, split: str = "val", cache_dir: Path | None = None,
        scenes: int | None = None) -> dict:
    """No fusion and LIF full per backend on ``split`` (its first ``scenes`` scenes; None: the config's)."""
    cfg = load_config(weights / "config.toml")
    enc = LifEncoder(cfg.model).eval()
    enc.load_state_dict(torch.load(weights / "stage1.pt", map_location="cpu", weights_only=False)["model"])
    st = torch.load(weights / "stage2.pt", map_location="cpu", weights_only=False)
    fusion = LifFusion(cfg.model, st["use_vpe"], st["use_bobev"], st["bobev_layout"]).eval()
    fusion.load_state_dict(st["model"])
    backends = {"torch": (enc, TorchRunner(fusion, FUSION_INPUTS)),
                "onnxruntime FP32": (OrtModel(onnx_dir / "encoder.onnx"),
                                     onnx_runner(ort_session(onnx_dir / "fusion_full.onnx")))}
    if (onnx_dir / "encoder_int8.onnx").exists():
        backends["onnxruntime INT8"] = (OrtModel(onnx_dir / "encoder_int8.onnx"),
                                        onnx_runner(ort_session(onnx_dir / "fusion_full_int8.onnx")))
    examples = cached_examples(cfg, split, cache_dir, stream=stream_samples)
    if scenes:  # the first scenes of the split's cached examples (no new rendering)
        keep = set(split_scenes(cfg.data, split)[:scenes])
        examples = [e for e in examples if int(e["key"][0]) in keep]
    meta = model_metadata(cfg, "encoder")
    table = {}
    for name, (e_model, f_runner) in backends.items():
        cache = build_cache(e_model, cfg, split, examples=examples)
        s = score_replay(replay(cache, meta, f_runner, fusion.bobev_layout, f"LIF full, {name}", progress=True))
        table[f"No fusion, {name}"] = s["single"]
        table[f"LIF full, {name}"] = s["fused"]
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--onnx", type=Path, required=True, help="folder written by lif export")
    ap.add_argument("--split", default="val", choices=("val", "test", "train"))
    ap.add_argument("--cache", type=Path)
    ap.add_argument("--scenes", type=int, help="only the split's first N scenes (default: the config's eval_scenes)")
    a = ap.parse_args(argv)
    print(format_table(run(a.weights, a.onnx, a.split, a.cache, a.scenes), COLUMNS[:9]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
