"""Score every fusion method on one split with the UAV3D protocol, every UAV in turn as the ego.

    python -m lif.bench_methods --weights export/weights/default [--split val] [--json T.json]
                                   [--figure docs/fig3_bev.jpg] [--cache runs/cache]

Prints the paper's Table I: mAP, NDS, mATE, mASE, mAOE, AP per threshold and the
bytes one peer sends per frame, for

============================  ================================================================
No fusion                     the ego's stage-1 head
Late fusion                   ego boxes + the boxes the peers' answers carry, circle NMS (2 m)
Early fusion (trained)        all 25 cameras into the ego's BEV, the BEV part trained on them
                              (export.baselines); bytes = 5 JPEGs
Intermediate (max, trained)   peers' F warped into the ego grid, per-cell max, a trained block
                              and head (export.baselines); bytes = F as float16
VPE only / LIF base / full    the stage-2 fusion variants (``lif train --variants``), LIF full
                              also with the paper's 5-channel BoBEV
============================  ================================================================

Every row that shares results (Late fusion and the LIF variants) is a run of the one engine
(:func:`export.replay.replay`): the split's recorded stage-1 perceptions through one node per UAV
(:class:`edge.node.EdgeNode`: request, uncertainty-driven answer under the budget, signed MAVLink on
in-memory links, receive at the deadlines, fuse) with that row's fusion network and what its nodes
share: boxes only for Late fusion and LIF base, centres only for VPE only, both for LIF full. Bytes
are what a node's link sent its peers per frame (its request and its answer, signed MAVLink 2);
``log2 paper`` is the LIF paper's volume, log2(12 K + 32 K̂) for the K centres and K̂ boxes a node
sent as float32 (H·W·C·4 bytes for Intermediate, the JPEG bytes for Early), averaged per frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from edge.exchange import ExchangeConfig
from edge.model_files import FUSION_INPUTS
from edge.results import decode_boxes_world
from edge.swarm import protocol_views
from export.baselines import EARLY_CKPT, INTERMEDIATE_CKPT, IntermediateFusion, early_fusion, peer_features
from export.cache import build_cache
from export.config import load_config
from export.data import cached_examples, grid_of
from export.models import FUSION_VARIANTS, LifEncoder, LifFusion
from export.onnx_export import model_metadata
from export.replay import replay
from export.torch_runner import TorchRunner
from lifcore.mavlink.sizes import paper_bytes
from lifcore.metrics.detection import in_bev_range, protocol_view, score_by_ego
from sim_link.synth import stream_samples

JPEG_QUALITY = 90
LATE, EARLY, INTER = "Late fusion", "Early fusion (trained)", "Intermediate (max, trained)"
METHOD_ROWS = ("No fusion", LATE, EARLY, INTER, *(v.row for v in FUSION_VARIANTS.values()))
COLUMNS = ("mAP", "NDS", "mATE", "mASE", "mAOE", "AP@0.5", "AP@1.0", "AP@2.0", "AP@4.0", "bytes_per_agent_frame",
           "paper_log2_bytes")

Key = tuple[str, int, int]
# what a row's nodes share (scores are <= 1, so a threshold above 1 never sends that part)
BOXES_ONLY = {"min_centre_score": 1.01}
CENTRES_ONLY = {"min_box_score": 1.01}


def jpeg_bytes_per_frame(examples: list[dict], n: int = 50) -> float:
    """Mean bytes of one UAV's camera images as JPEG at the network's input size (first ``n`` frames)."""
    import cv2

    sizes = []
    for ex in examples[:n]:
        sizes.append(sum(len(cv2.imencode(".jpg", np.ascontiguousarray(img.transpose(1, 2, 0)),
                                          [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]) for img in ex["images"]))
    return float(np.mean(sizes))


def _load(path: Path, model: torch.nn.Module) -> torch.nn.Module:
    model.load_state_dict(torch.load(path, map_location="cpu", weights_only=False)["model"])
    return model.eval()


def _paper_log2(n_bytes: np.ndarray) -> float:
    return float(np.mean(np.log2(n_bytes + 1e-9).clip(0)))


@torch.no_grad()
def run(weights: Path, split: str = "val", config: Path | None = None, cache_dir: Path | None = None,
        progress: bool = True, scenes: int | None = None, frames: int | None = None
        ) -> tuple[dict[str, dict[str, float]], dict]:
    """(table {method: metrics}, predictions {method: {key: (boxes, scores)}} with the GT under "GT").

    Every row that shares results (Late fusion, the LIF variants) is a lockstep run of the node's steps
    (:func:`export.replay.replay`); bytes are what each node sent its peers per frame.
    """
    cfg = load_config(config or weights / "config.toml")
    if scenes or frames:  # a smaller evaluation set (the golden test's): the split's first scenes / keyframes
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, eval_scenes=scenes or cfg.data.eval_scenes,
                                                                eval_frames=frames or cfg.data.eval_frames))
    grid = grid_of(cfg.data)
    enc = _load(weights / "stage1.pt", LifEncoder(cfg.model))
    fusions = {v.row: (_load(weights / f"{v.checkpoint}.pt", LifFusion(cfg.model, v.use_vpe, v.use_bobev,
                                                                       v.bobev_layout)), v)
               for v in FUSION_VARIANTS.values() if (weights / f"{v.checkpoint}.pt").exists()}
    early_enc = _load(weights / EARLY_CKPT, LifEncoder(cfg.model)) if (weights / EARLY_CKPT).exists() else None
    inter = (_load(weights / INTERMEDIATE_CKPT, IntermediateFusion(cfg.model))
             if (weights / INTERMEDIATE_CKPT).exists() else None)
    examples = cached_examples(cfg, split, cache_dir, progress=progress, stream=stream_samples)
    cache = build_cache(enc, cfg, split, progress=progress, examples=examples)
    early = early_fusion(early_enc, examples, cfg, progress) if early_enc is not None else {}
    jpeg = jpeg_bytes_per_frame(examples)
    del examples
    n_uavs = 1 + max(k[2] for k in cache)
    rng = np.random.default_rng(0)  # unused: no augmentation
    gts: dict[Key, np.ndarray] = {k: e.gt_boxes_world[in_bev_range(e.gt_boxes_world, e.origin_xy_world_m)]
                                  for k, e in cache.items()}
    preds: dict[str, dict[Key, tuple[np.ndarray, np.ndarray]]] = {m: {} for m in METHOD_ROWS}
    C, (H, W) = cfg.model.bev_channels, grid.shape
    bytes_per = {"No fusion": 0.0, EARLY: jpeg, INTER: float(C * H * W * 2)}
    paper = {"No fusion": 0.0, EARLY: float(np.log2(jpeg)), INTER: float(np.log2(C * H * W * 4))}
    for key, e in sorted(cache.items()):
        preds["No fusion"][key] = protocol_view(e.results.boxes_world, e.results.box_scores, e.origin_xy_world_m)
    if early:
        preds[EARLY] = {key: protocol_view(*early[key], cache[key].origin_xy_world_m) for key in sorted(cache)
                        if key in early}
    if inter is not None:
        for key, e in tqdm(sorted(cache.items()), desc=INTER, unit="ego-frame", disable=not progress):
            feat = torch.from_numpy(e.bev_feat.astype(np.float32))[None]
            heat, reg = inter(feat, peer_features(cache, key, n_uavs, grid, None, rng)[None])
            preds[INTER][key] = protocol_view(*decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), grid,
                                                                 e.origin_xy_world_m), e.origin_xy_world_m)
    # every row that shares results is a run of the node's steps over the recorded split (export.replay)
    meta = model_metadata(cfg, "encoder")
    sharing: list[tuple[str, LifFusion | None, str, dict]] = [(LATE, None, "offset", BOXES_ONLY)]
    sharing += [(row, m, v.bobev_layout, BOXES_ONLY if not v.use_vpe else CENTRES_ONLY if not v.use_bobev else {})
                for row, (m, v) in fusions.items()]
    for row, module, layout, parts in sharing:
        runner = TorchRunner(module, FUSION_INPUTS) if module is not None else None
        run_ = replay(cache, meta, runner, layout, row, ExchangeConfig(**parts), progress=progress)
        preds[row] = protocol_views(run_)
        recs = list(run_.records.values())
        bytes_per[row] = float(np.mean([r.bytes_to_peers for r in recs]))
        paper[row] = _paper_log2(np.array([paper_bytes(r.sent_centres, r.sent_boxes) for r in recs], np.float64))
    table: dict[str, dict[str, float]] = {}
    for method, by_key in preds.items():
        if not by_key:
            continue
        table[method] = {**score_by_ego(gts, by_key, n_uavs), "bytes_per_agent_frame": bytes_per[method],
                         "paper_log2_bytes": paper[method]}
    preds["GT"] = {k: (g, np.ones(len(g))) for k, g in gts.items()}
    preds["origin"] = {k: e.origin_xy_world_m for k, e in cache.items()}
    return table, preds


def method_slug(method: str) -> str:
    """File name of a method's submission: "LIF full" -> "lif_full"."""
    return "".join(c if c.isalnum() else "_" for c in method.lower()).strip("_").replace("__", "_")


def write_predictions(preds: dict, out_dir: Path, seed: int) -> list[Path]:
    """One submission file per method; keys are the streamed samples' tokens (the same as a
    ``lif data synth --split ...`` of the same seed writes), ``@uav<k>`` for the ego."""
    from lifcore.metrics.submission import ego_key, write_submission
    from lifcore.uav3d.layout import scene_number_of, token

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for method in METHOD_ROWS:
        if not preds.get(method):
            continue
        res = {ego_key(token(seed, "sample", scene_number_of(k[0]), k[1]), k[2]): v for k, v in preds[method].items()}
        paths.append(out_dir / f"{method_slug(method)}.json")
        write_submission(paths[-1], res, {"method": method})
    return paths


def format_table(table: dict[str, dict[str, float]], columns: tuple[str, ...] = COLUMNS) -> str:
    """The table as fixed-width text (mAP and friends to 3 decimals, bytes as integers)."""
    heads = {"bytes_per_agent_frame": "bytes/frame", "paper_log2_bytes": "log2 paper"}
    w = max(20, 2 + max(len(n) for n in table))
    lines = [f"{'method':<{w}}" + "".join(f"{heads.get(c, c):>12}" for c in columns)]
    for name, d in table.items():
        lines.append(f"{name:<{w}}" + "".join(f"{d[c]:>12.0f}" if c == "bytes_per_agent_frame" else
                                             f"{d[c]:>12.1f}" if c == "paper_log2_bytes" else f"{d[c]:>12.3f}"
                                             for c in columns))
    return "\n".join(lines)


def format_markdown(table: dict[str, dict[str, float]]) -> str:
    """The table as the README's markdown (the same numbers as :func:`format_table`)."""
    heads = {"bytes_per_agent_frame": "bytes / agent-frame", "paper_log2_bytes": "log2 (paper)"}
    lines = ["| method | " + " | ".join(heads.get(c, c) for c in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for name, d in table.items():
        cells = [f"{d[c]:,.0f}" if c == "bytes_per_agent_frame" else f"{d[c]:.1f}" if c == "paper_log2_bytes"
                 else f"{d[c]:.3f}" for c in COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True, help="folder with stage1.pt, stage2*.pt, config.toml")
    ap.add_argument("--config", type=Path, help="training config (default: WEIGHTS/config.toml)")
    ap.add_argument("--split", default="val", choices=("val", "test", "train"))
    ap.add_argument("--json", type=Path, help="write the table here")
    ap.add_argument("--markdown", action="store_true", help="also print the table as markdown")
    ap.add_argument("--figure", type=Path, help="write BEV pictures (GT green, predictions red) per method here")
    ap.add_argument("--cache", type=Path, help="keep the rendered examples of the split here and reuse them")
    ap.add_argument("--pred-dir", type=Path, help="write each method's predictions here as nuScenes submission "
                    "JSON (keys <sample_token>@uav<k>) for lif eval")
    ap.add_argument("--scenes", type=int, help="only the split's first N scenes (default: the config's eval_scenes)")
    ap.add_argument("--frames", type=int, help="only the first N keyframes of each scene (default: eval_frames)")
    a = ap.parse_args(argv)
    table, preds = run(a.weights, a.split, a.config, a.cache, scenes=a.scenes, frames=a.frames)
    print(format_table(table))
    if a.markdown:
        print(format_markdown(table))
    if a.json:
        a.json.write_text(json.dumps(table, indent=2))
    if a.pred_dir:
        write_predictions(preds, a.pred_dir, load_config(a.config or a.weights / "config.toml").data.seed)
    if a.figure:
        from export.figures import method_grid

        method_grid(preds, [m for m in METHOD_ROWS if preds.get(m)], a.figure, grid_of(load_config(
            a.config or a.weights / "config.toml").data))
        print(f"figure: {a.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
