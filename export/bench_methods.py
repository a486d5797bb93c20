"""Score every fusion method on one split with the UAV3D protocol, every UAV in turn as the ego.

    python -m export.bench_methods --weights export/weights/default [--split val] [--json T.json]
                                   [--figure docs/fig3_bev.jpg] [--cache runs/cache]

Prints the paper's Table I: mAP, NDS, mATE, mASE, mAOE, AP per threshold and the
bytes one peer sends per frame, for

==========================  ================================================================
No fusion                   the ego's stage-1 head
Late fusion                 ego boxes + peers' boxes, circle NMS (2 m) in the world frame
Early fusion                all 25 cameras into the ego's BEV (the stage-1 network, which
                            averages every camera that sees a cell), bytes = 5 JPEGs
Intermediate (max)          peers' F warped into the ego grid, per-cell max with the ego's F,
                            the stage-1 head on top; bytes = F as float16
VPE only / LIF base / full  the stage-2 fusion variants (``lif train --variants``)
==========================  ================================================================

Late fusion, LIF base and LIF full count real signed MAVLink 2 frames of what the peer
sends (boxes with score >= 0.2, plus projected 2D centres for VPE and LIF full);
``log2 paper`` is the LIF paper's volume, log2(12 K + 32 K̂) for K centres and K̂ boxes
as float32 (H·W·C·4 bytes for Intermediate, the JPEG bytes for Early), averaged per frame.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from edge.preprocess import slot_geometry
from edge.results import decode_boxes_world
from export.config import TrainConfig, load_config
from export.models import LifEncoder, LifFusion
from export.stage2 import FUSION_VARIANTS, CacheEntry, build_cache, peer_messages
from export.train import cached_examples, grid_of
from lifcore.bev_grid import BevGrid
from lifcore.bev_sampling import bev_sampling_grid
from lifcore.boxes import translate_boxes
from lifcore.camera import Camera
from lifcore.merge import late_fusion
from lifcore.metrics.detection import in_bev_range, protocol_view, score_by_ego
from lifcore.raster import received_rasters

SHARE_MIN_SCORE = 0.2
JPEG_QUALITY = 90
METHOD_ROWS = ("No fusion", "Late fusion", "Early fusion", "Intermediate (max)", "VPE only", "LIF base", "LIF full")
VARIANT_ROWS = {"vpe": "VPE only", "bobev": "LIF base", "full": "LIF full"}
COLUMNS = ("mAP", "NDS", "mATE", "mASE", "mAOE", "AP@0.5", "AP@1.0", "AP@2.0", "AP@4.0", "bytes_per_agent_frame",
           "paper_log2_bytes")

Key = tuple[str, int, int]


def signed_wire_bytes(msgs: list, key: bytes = b"\x01" * 32) -> int:
    """Bytes of messages packed as signed MAVLink 2 frames (what the radio carries)."""
    from lifcore.mavlink.bindings import new_mavlink

    mav = new_mavlink(1, 191)
    mav.signing.secret_key, mav.signing.link_id, mav.signing.sign_outgoing = key, 0, True
    mav.signing.timestamp = 1
    return sum(len(m.pack(mav)) for m in msgs)


def shared_counts(entry: CacheEntry) -> tuple[int, int]:
    """(2D centres, 3D boxes) a peer shares in one frame (score >= SHARE_MIN_SCORE)."""
    r = entry.results
    return int((r.centre_scores >= SHARE_MIN_SCORE).sum()), int((r.box_scores >= SHARE_MIN_SCORE).sum())


def peer_frame_bytes(entry: CacheEntry, with_boxes: bool, with_centres: bool) -> int:
    """Signed MAVLink bytes of one peer frame carrying its boxes and/or projected 2D centres."""
    from lifcore.mavlink.codec import encode_frame

    r = entry.results
    kb, kc = r.box_scores >= SHARE_MIN_SCORE, r.centre_scores >= SHARE_MIN_SCORE
    if not with_boxes:
        kb = np.zeros_like(kb)
    if not with_centres:
        kc = np.zeros_like(kc)
    origin = np.array([*entry.origin_xy, 0.0])
    boxes_bev = translate_boxes(r.boxes_world[kb], -origin)
    boxes_bev[:, :2] = np.clip(boxes_bev[:, :2], -163.8, 163.8)
    pts = np.clip(r.centres_xy_world[kc] - entry.origin_xy, -163.8, 163.8)
    return signed_wire_bytes(encode_frame(boxes_bev, r.box_scores[kb], pts, r.centre_scores[kc], entry.origin_xy,
                                          0, 0))


def warp_to_ego(feat: torch.Tensor, peer_origin_xy: np.ndarray, ego_origin_xy: np.ndarray,
                grid: BevGrid) -> torch.Tensor:
    """A peer's BEV features (C, H, W) resampled onto the ego's grid (zeros outside the peer's).

    Both BEV frames have the world's axes, so the warp is the translation between origins.
    """
    d = (np.asarray(ego_origin_xy, dtype=np.float64) - np.asarray(peer_origin_xy, dtype=np.float64))[:2]
    H, W = grid.shape
    # ego cell centre -> peer grid, in grid_sample's normalised coordinates (align_corners=False)
    xs = (np.arange(W) + 0.5 + d[0] / grid.cell_m) / W * 2.0 - 1.0
    ys = (np.arange(H) + 0.5 + d[1] / grid.cell_m) / H * 2.0 - 1.0
    g = np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1).astype(np.float32)  # (H, W, 2)
    return torch.nn.functional.grid_sample(feat[None], torch.from_numpy(g)[None], mode="bilinear",
                                           padding_mode="zeros", align_corners=False)[0]


@torch.no_grad()
def early_fusion(encoder: LifEncoder, examples: list[dict], cfg: TrainConfig,
                 progress: bool = True) -> dict[Key, tuple[np.ndarray, np.ndarray]]:
    """Every ego's boxes (world frame) from all cameras of its keyframe in one BEV."""
    from sim_link.uav3d.layout import scene_name

    grid = grid_of(cfg.data)
    w, h = cfg.model.image_width_px, cfg.model.image_height_px
    frames: dict[tuple[int, int], list[dict]] = {}
    for ex in examples:
        frames.setdefault((int(ex["key"][0]), int(ex["key"][1])), []).append(ex)
    out: dict[Key, tuple[np.ndarray, np.ndarray]] = {}
    encoder.eval()
    for (scene, frame), exs in tqdm(sorted(frames.items()), desc="early fusion", unit="frame", disable=not progress):
        exs = sorted(exs, key=lambda e: int(e["key"][2]))
        images = torch.from_numpy(np.concatenate([e["images"] for e in exs])).float() / 255.0
        f4, _, _ = encoder.image_features(images)
        cams = [Camera(K, T, w, h) for e in exs for K, T in zip(e["cam_K"], e["cam_world_from_cam"], strict=True)]
        for e in exs:
            slot_grid, count = slot_geometry(*bev_sampling_grid(cams, grid, e["origin_xy"]), h)
            _, heat, reg = encoder.bev_from_features(f4[None], torch.from_numpy(slot_grid)[None],
                                                     torch.from_numpy(count)[None])
            out[(scene_name(scene), frame, int(e["key"][2]))] = decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(),
                                                                                  grid, e["origin_xy"])
    return out


def jpeg_bytes_per_frame(examples: list[dict], n: int = 50) -> float:
    """Mean bytes of one UAV's camera images as JPEG at the network's input size (first ``n`` frames)."""
    import cv2

    sizes = []
    for ex in examples[:n]:
        sizes.append(sum(len(cv2.imencode(".jpg", np.ascontiguousarray(img.transpose(1, 2, 0)),
                                          [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]) for img in ex["images"]))
    return float(np.mean(sizes))


@torch.no_grad()
def run(weights: Path, split: str = "val", config: Path | None = None, cache_dir: Path | None = None,
        progress: bool = True) -> tuple[dict[str, dict[str, float]], dict]:
    """(table {method: metrics}, predictions {method: {key: (boxes, scores)}} with the GT under "GT")."""
    cfg = load_config(config or weights / "config.toml")
    grid = grid_of(cfg.data)
    enc = LifEncoder(cfg.model).eval()
    enc.load_state_dict(torch.load(weights / "stage1.pt", map_location="cpu", weights_only=False)["model"])
    fusions: dict[str, LifFusion] = {}
    for v, (name, use_vpe, use_bobev) in FUSION_VARIANTS.items():
        if (weights / f"{name}.pt").exists():
            m = LifFusion(cfg.model, use_vpe, use_bobev).eval()
            m.load_state_dict(torch.load(weights / f"{name}.pt", map_location="cpu", weights_only=False)["model"])
            fusions[VARIANT_ROWS[v]] = m
    examples = cached_examples(cfg, split, cache_dir, progress=progress)
    cache = build_cache(enc, cfg, split, progress=progress, examples=examples)
    early = early_fusion(enc, examples, cfg, progress)
    jpeg = jpeg_bytes_per_frame(examples)
    del examples
    n_uavs = 1 + max(k[2] for k in cache)
    rng = np.random.default_rng(0)
    gts: dict[Key, np.ndarray] = {}
    preds: dict[str, dict[Key, tuple[np.ndarray, np.ndarray]]] = {m: {} for m in METHOD_ROWS}
    nbytes: dict[str, list[int]] = {"Late fusion": [], "VPE only": [], "LIF full": []}
    counts = []  # (K centres, K̂ boxes) per peer frame, for the paper's log2(12 K + 32 K̂)
    feats = {k: torch.from_numpy(e.bev_feat.astype(np.float32)) for k, e in cache.items()}
    for key, e in tqdm(sorted(cache.items()), desc="methods", unit="ego-frame", disable=not progress):
        gts[key] = e.gt_boxes_world[in_bev_range(e.gt_boxes_world, e.origin_xy)]
        r = e.results
        preds["No fusion"][key] = protocol_view(r.boxes_world, r.box_scores, e.origin_xy)
        pb, ps, pp, pc = peer_messages(cache, key, n_uavs, None, rng, SHARE_MIN_SCORE, SHARE_MIN_SCORE)
        preds["Late fusion"][key] = protocol_view(*late_fusion(r.boxes_world, r.box_scores, pb, ps), e.origin_xy)
        preds["Early fusion"][key] = protocol_view(*early[key], e.origin_xy)
        fused = feats[key]
        for j in range(n_uavs):
            pk = (key[0], key[1], j)
            if j != key[2] and pk in cache:
                fused = torch.maximum(fused, warp_to_ego(feats[pk], cache[pk].origin_xy, e.origin_xy, grid))
        heat, reg = enc.head(fused[None])
        preds["Intermediate (max)"][key] = protocol_view(*decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), grid,
                                                                            e.origin_xy), e.origin_xy)
        if fusions:
            vpe, bobev = received_rasters(pb, ps, pp, pc, e.origin_xy, grid)
            args = (feats[key][None], torch.from_numpy(vpe)[None], torch.from_numpy(bobev)[None])
            for row, m in fusions.items():
                heat, reg = m(*args)
                preds[row][key] = protocol_view(*decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), grid,
                                                                    e.origin_xy), e.origin_xy)
        nbytes["Late fusion"].append(peer_frame_bytes(e, True, False))
        nbytes["VPE only"].append(peer_frame_bytes(e, False, True))
        nbytes["LIF full"].append(peer_frame_bytes(e, True, True))
        counts.append(shared_counts(e))
    C, (H, W) = cfg.model.bev_channels, grid.shape
    bytes_per = {"No fusion": 0.0, "Late fusion": float(np.mean(nbytes["Late fusion"])), "Early fusion": jpeg,
                 "Intermediate (max)": float(C * H * W * 2), "VPE only": float(np.mean(nbytes["VPE only"])),
                 "LIF base": float(np.mean(nbytes["Late fusion"])), "LIF full": float(np.mean(nbytes["LIF full"]))}
    k2d, k3d = (np.array(c, dtype=np.float64) for c in zip(*counts, strict=True))
    paper = {"No fusion": 0.0, "Late fusion": float(np.mean(np.log2(32 * k3d + 1e-9).clip(0))),
             "Early fusion": float(np.log2(jpeg)), "Intermediate (max)": float(np.log2(C * H * W * 4)),
             "VPE only": float(np.mean(np.log2(12 * k2d + 1e-9).clip(0))),
             "LIF base": float(np.mean(np.log2(32 * k3d + 1e-9).clip(0))),
             "LIF full": float(np.mean(np.log2(12 * k2d + 32 * k3d + 1e-9).clip(0)))}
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
    from sim_link.uav3d.layout import scene_number_of, token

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
