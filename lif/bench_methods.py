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

What the peers send is what the node's exchange sends (export.stage2.received: requests,
uncertainty-driven answers, the codec), so every row that shares results gets the same,
quantised, selected items; bytes are real signed MAVLink 2 frames of one peer's answer per
frame, counted for the parts a method uses (boxes for Late fusion and LIF base, centres for
VPE only, both for LIF full); ``log2 paper`` is the LIF paper's volume, log2(12 K + 32 K̂)
for K centres and K̂ boxes as float32 (H·W·C·4 bytes for Intermediate, the JPEG bytes for
Early), averaged per frame.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from edge.results import decode_boxes_world
from export.baselines import EARLY_CKPT, INTERMEDIATE_CKPT, IntermediateFusion, early_fusion, peer_features
from export.config import load_config
from export.models import LifEncoder, LifFusion
from export.stage2 import FUSION_VARIANTS, build_cache, received
from export.train import cached_examples, grid_of
from lifcore.mavlink.sizes import frame_wire_bytes
from lifcore.merge import late_fusion
from lifcore.metrics.detection import in_bev_range, protocol_view, score_by_ego
from lifcore.raster import received_rasters
from sim_link.synth import stream_samples

JPEG_QUALITY = 90
LATE, EARLY, INTER = "Late fusion", "Early fusion (trained)", "Intermediate (max, trained)"
METHOD_ROWS = ("No fusion", LATE, EARLY, INTER, *(v.row for v in FUSION_VARIANTS.values()))
COLUMNS = ("mAP", "NDS", "mATE", "mASE", "mAOE", "AP@0.5", "AP@1.0", "AP@2.0", "AP@4.0", "bytes_per_agent_frame",
           "paper_log2_bytes")

Key = tuple[str, int, int]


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
        progress: bool = True) -> tuple[dict[str, dict[str, float]], dict]:
    """(table {method: metrics}, predictions {method: {key: (boxes, scores)}} with the GT under "GT").

    Every row that shares results (Late fusion, the LIF variants) receives what the node's exchange
    delivers (:func:`export.stage2.received`: requests, uncertainty-driven selection, the codec); bytes are
    the signed MAVLink frames of what each peer sends per frame, counted for the parts a method uses.
    """
    cfg = load_config(config or weights / "config.toml")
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
    gts: dict[Key, np.ndarray] = {}
    preds: dict[str, dict[Key, tuple[np.ndarray, np.ndarray]]] = {m: {} for m in METHOD_ROWS}
    sent: list[tuple[int, int, int]] = []  # per (ego, peer) answer: (centres, boxes, signed wire bytes)
    for key, e in tqdm(sorted(cache.items()), desc="methods", unit="ego-frame", disable=not progress):
        gts[key] = e.gt_boxes_world[in_bev_range(e.gt_boxes_world, e.origin_xy)]
        r = e.results
        preds["No fusion"][key] = protocol_view(r.boxes_world, r.box_scores, e.origin_xy)
        pb, ps, pp, pc, sels = received(cache, key, n_uavs, grid, None, rng)
        sent += [(len(q.centre_indices), len(q.box_indices), q.wire_bytes) for q in sels]
        preds[LATE][key] = protocol_view(*late_fusion(r.boxes_world, r.box_scores, pb, ps), e.origin_xy)
        if key in early:
            preds[EARLY][key] = protocol_view(*early[key], e.origin_xy)
        feat = torch.from_numpy(e.bev_feat.astype(np.float32))[None]
        if inter is not None:
            heat, reg = inter(feat, peer_features(cache, key, n_uavs, grid, None, rng)[None])
            preds[INTER][key] = protocol_view(*decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), grid,
                                                                 e.origin_xy), e.origin_xy)
        rasters: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for row, (m, v) in fusions.items():
            if v.bobev_layout not in rasters:
                rasters[v.bobev_layout] = received_rasters(pb, ps, pp, pc, e.origin_xy, grid, v.bobev_layout)
            vpe, bobev = rasters[v.bobev_layout]
            heat, reg = m(feat, torch.from_numpy(vpe)[None], torch.from_numpy(bobev)[None])
            preds[row][key] = protocol_view(*decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), grid,
                                                                e.origin_xy), e.origin_xy)
    k2d, k3d, wire = (np.array(c, dtype=np.float64) for c in zip(*sent, strict=True))
    boxes_only = np.array([frame_wire_bytes(0, int(n)) for n in k3d], dtype=np.float64)
    centres_only = np.array([frame_wire_bytes(int(n), 0) for n in k2d], dtype=np.float64)
    C, (H, W) = cfg.model.bev_channels, grid.shape
    bytes_per = {"No fusion": 0.0, LATE: float(boxes_only.mean()), EARLY: jpeg, INTER: float(C * H * W * 2)}
    paper = {"No fusion": 0.0, LATE: _paper_log2(32 * k3d), EARLY: float(np.log2(jpeg)),
             INTER: float(np.log2(C * H * W * 4))}
    for v in FUSION_VARIANTS.values():
        bytes_per[v.row] = float((wire if v.use_vpe and v.use_bobev else centres_only if v.use_vpe
                                  else boxes_only).mean())
        paper[v.row] = _paper_log2(12 * k2d * v.use_vpe + 32 * k3d * v.use_bobev)
    table: dict[str, dict[str, float]] = {}
    for method, by_key in preds.items():
        if not by_key:
            continue
        table[method] = {**score_by_ego(gts, by_key, n_uavs), "bytes_per_agent_frame": bytes_per[method],
                         "paper_log2_bytes": paper[method]}
    preds["GT"] = {k: (g, np.ones(len(g))) for k, g in gts.items()}
    preds["origin"] = {k: e.origin_xy for k, e in cache.items()}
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
    a = ap.parse_args(argv)
    table, preds = run(a.weights, a.split, a.config, a.cache)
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
