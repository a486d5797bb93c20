"""No fusion and LIF full with the exported ONNX models (FP32, INT8) against torch, on one split.

    lif export --weights export/weights/default --out out/onnx --int8
    python -m lif.bench_precision --weights export/weights/default --onnx out/onnx [--cache runs/cache]

The edge runs the ONNX files; this prints what that costs in accuracy: the same
protocol, split and code path as :mod:`lif.bench_methods`, with the encoder and the
LIF-full fusion head run by onnxruntime.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from edge.results import decode_boxes_world
from export.config import load_config
from export.models import LifEncoder, LifFusion
from export.stage2 import build_cache, received
from export.train import cached_examples, grid_of, split_scenes
from lif.bench_methods import COLUMNS, format_table
from lifcore.metrics.detection import in_bev_range, protocol_view, score_by_ego
from lifcore.raster import received_rasters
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
    grid = grid_of(cfg.data)
    enc = LifEncoder(cfg.model).eval()
    enc.load_state_dict(torch.load(weights / "stage1.pt", map_location="cpu", weights_only=False)["model"])
    st = torch.load(weights / "stage2.pt", map_location="cpu", weights_only=False)
    fusion = LifFusion(cfg.model, st["use_vpe"], st["use_bobev"], st["bobev_layout"]).eval()
    fusion.load_state_dict(st["model"])
    backends = {"torch": (enc, fusion),
                "onnxruntime FP32": (OrtModel(onnx_dir / "encoder.onnx"), OrtModel(onnx_dir / "fusion_full.onnx"))}
    if (onnx_dir / "encoder_int8.onnx").exists():
        backends["onnxruntime INT8"] = (OrtModel(onnx_dir / "encoder_int8.onnx"),
                                        OrtModel(onnx_dir / "fusion_full_int8.onnx"))
    examples = cached_examples(cfg, split, cache_dir, stream=stream_samples)
    if scenes:  # the first scenes of the split's cached examples (no new rendering)
        keep = set(split_scenes(cfg.data, split)[:scenes])
        examples = [e for e in examples if int(e["key"][0]) in keep]
    table = {}
    for name, (e_model, f_model) in backends.items():
        cache = build_cache(e_model, cfg, split, examples=examples)
        n_uavs = 1 + max(k[2] for k in cache)
        rng = np.random.default_rng(0)
        gts, no, lif = {}, {}, {}
        for key, e in tqdm(sorted(cache.items()), desc=f"fusion ({name})", unit="ego-frame"):
            gts[key] = e.gt_boxes_world[in_bev_range(e.gt_boxes_world, e.origin_xy)]
            no[key] = protocol_view(e.results.boxes_world, e.results.box_scores, e.origin_xy)
            pb, ps, pp, pc, _ = received(cache, key, n_uavs, grid, None, rng)
            vpe, bobev = received_rasters(pb, ps, pp, pc, e.origin_xy, grid, fusion.bobev_layout)
            heat, reg = f_model(torch.from_numpy(e.bev_feat.astype(np.float32))[None], torch.from_numpy(vpe)[None],
                                torch.from_numpy(bobev)[None])
            lif[key] = protocol_view(*decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), grid, e.origin_xy),
                                     e.origin_xy)
        for method, preds in (("No fusion", no), ("LIF full", lif)):
            table[f"{method}, {name}"] = score_by_ego(gts, preds, n_uavs)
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
