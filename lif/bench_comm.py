"""Communication benchmarks: accuracy vs measured bytes (``lif bench bandwidth``), robustness (``lif bench robust``).

Every UAV of every val keyframe is in turn the ego (the protocol of the results table). Each sweep point is
one run of the one engine (:func:`export.replay.replay` over :func:`edge.swarm.run_lockstep`): the val
split's recorded stage-1 perceptions replayed through one :class:`~edge.node.EdgeNode` per UAV, which
requests, answers under the byte budget with real signed MAVLink packets, receives at its deadlines and
fuses with the shipped ONNX fusion models, exactly as on the drone. Every directed link follows the radio
emulator's model (:mod:`lifcore.link_model`: loss, independent or bursty), requests included. Bytes are
what each node's link sent its peers (request + answer, signed); the paper's formula (12 B per 2D centre
+ 32 B per 3D box) is shown beside them.

Methods: LIF full (boxes + centres, ``fusion_full``), LIF base (boxes only, ``fusion_bobev``), Late fusion
(boxes only, circle NMS with the ego's own), and the Intermediate baseline in its bandwidth-limited form:
the sender's BEV feature cells ranked by its heatmap, as many as fit the budget at float16 + a 4-byte
cell index (not MAVLink: feature maps are not what the dialect carries), max-fused and decoded by the
stage-1 head.

Robustness perturbs what the peers send: pose noise (one Gaussian rigid error in x, y and yaw per peer
frame, about the peer's position, :func:`export.cache.perturb_pose`), latency (each peer box and centre
moved back along its car's ground-truth velocity by the latency: the peer saw the car that long ago; parked
cars do not move) and packet loss through the link model.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from edge.detector import onnx_runner, ort_session
from edge.exchange import (
    ExchangeConfig,
)
from edge.model_files import read_metadata
from edge.results import FrameResults, decode_boxes_world
from export.baselines import warp_to_ego
from export.cache import CacheEntry, build_cache, perturb_pose
from export.config import load_config
from export.data import cached_examples, grid_of
from export.models import LifEncoder
from export.replay import KEYFRAME_US, replay, score_replay
from lifcore.link_model import LinkParams
from lifcore.metrics.detection import in_bev_range, protocol_view, score_by_ego
from sim_link.synth import stream_samples

Key = tuple[str, int, int]
BUDGETS = (500, 1000, 2000, 4000, 0)  # bytes per agent-frame; 0 = no limit
FEATURE_CELL_B = 64 * 2 + 4  # one BEV cell of F at float16 + its index
BOX_ONLY = dict(min_centre_score=1.01)  # centres are never sent (scores are <= 1)


@dataclass
class Setup:
    """Everything the sweeps share: the val split's stage-1 outputs, the fusion models, GT velocities."""

    cache: dict[Key, CacheEntry]
    grid: Any
    n_uavs: int
    fusion: dict[str, Any]  # variant -> onnxruntime session
    head: Any  # the stage-1 CenterHead (torch), for the Intermediate baseline
    velocity: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # GT xy, v
    bobev_layout: dict[str, str] = field(default_factory=dict)  # variant -> its fusion model's BoBEV layout
    meta: dict[str, Any] = field(default_factory=dict)  # the encoder's export metadata (grid, thresholds)


def gt_velocities(cfg: Any, scenes: Sequence[int]) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """Per (scene, keyframe): GT car centres (N, 2) and their velocities (N, 2) in m/s, from the stream's
    instance tokens across neighbouring keyframes (no image is rendered)."""
    from sim_link.synth import stream_samples

    d = cfg.data
    by_scene: dict[str, list] = {}
    for s in stream_samples(d.seed, scenes, d.eval_frames, (d.render_width_px, d.render_height_px), split="val"):
        by_scene.setdefault(s.scene_name, []).append(s)
    out = {}
    for scene, samples in by_scene.items():
        pos = [{t: b[:2] for t, b in zip(s.instance_tokens, s.boxes_world, strict=True)} for s in samples]
        for k, s in enumerate(samples):
            a, b = max(0, k - 1), min(len(samples) - 1, k + 1)
            dt = (b - a) * KEYFRAME_US / 1e6
            v = np.zeros((len(s.boxes_world), 2))
            for i, t in enumerate(s.instance_tokens):
                if dt > 0 and t in pos[a] and t in pos[b]:
                    v[i] = (pos[b][t] - pos[a][t]) / dt
            out[(scene, s.frame_index)] = (s.boxes_world[:, :2].copy(), v)
    return out


def prepare(weights: Path, onnx_dir: Path, cache_dir: Path | None, scenes: int | None = None) -> Setup:
    """Stage-1 outputs of the val split (torch encoder over the cached examples) and the ONNX fusion models."""
    from export.data import split_scenes

    cfg = load_config(weights / "config.toml")
    if scenes:
        cfg = replace(cfg, data=replace(cfg.data, eval_scenes=scenes))
    enc = LifEncoder(cfg.model).eval()
    enc.load_state_dict(torch.load(weights / "stage1.pt", map_location="cpu", weights_only=False)["model"])
    examples = cached_examples(cfg, "val", cache_dir, stream=stream_samples)
    cache = build_cache(enc, cfg, "val", examples=examples)
    del examples
    fusion = {v: ort_session(onnx_dir / f"fusion_{v}.onnx") for v in ("full", "bobev")}
    layouts = {v: read_metadata(onnx_dir / f"fusion_{v}.onnx").get("bobev_layout", "paper") for v in fusion}
    return Setup(cache, grid_of(cfg.data), 1 + max(k[2] for k in cache), fusion, enc.head,
                 gt_velocities(cfg, split_scenes(cfg.data, "val")), layouts, read_metadata(onnx_dir / "encoder.onnx"))


@dataclass(frozen=True)
class Condition:
    """One sweep point: what the link and the peers' poses do."""

    budget_bytes: int = 0
    ranking: str = "uncertainty"
    pose_sigma: float = 0.0  # metres and degrees
    latency_ms: float = 0.0
    loss: float = 0.0
    mean_burst: float = 1.0  # packets; 1 = independent losses

    def link(self) -> LinkParams:
        if self.mean_burst > 1.0:
            return LinkParams.bursty(self.loss, self.mean_burst)
        return LinkParams(loss=self.loss)


def _perturbed(setup: Setup, key: Key, cond: Condition, rng: np.random.Generator) -> FrameResults:
    """What UAV ``key[2]`` sends from, after the condition's pose error and latency."""
    e = setup.cache[key]
    r = e.results
    boxes, centres = r.boxes_world, r.centres_xy_world_m
    if cond.latency_ms > 0:
        gt_xy, v = setup.velocity.get((key[0], key[1]), (np.zeros((0, 2)), np.zeros((0, 2))))

        def back(xy: np.ndarray) -> np.ndarray:
            if not len(xy) or not len(gt_xy):
                return xy
            d = np.hypot(xy[:, None, 0] - gt_xy[None, :, 0], xy[:, None, 1] - gt_xy[None, :, 1])
            j = d.argmin(axis=1)
            moving = d[np.arange(len(xy)), j] < 2.0
            return xy - np.where(moving[:, None], v[j], 0.0) * cond.latency_ms / 1e3

        boxes = boxes.copy()
        boxes[:, :2] = back(boxes[:, :2])
        centres = back(centres)
    if cond.pose_sigma > 0:
        boxes, centres = perturb_pose(boxes, centres, e.origin_xy_world_m, rng, cond.pose_sigma, cond.pose_sigma)
    return dataclasses.replace(r, boxes_world=boxes, centres_xy_world_m=centres)


def run_lif_like(setup: Setup, method: str, cond: Condition, seed: int = 0,
                 progress: bool = False) -> dict[str, Any]:
    """mAP/NDS and bytes of one message-based method (LIF full, LIF base, Late fusion) under one condition:
    the recorded val split through the lockstep swarm of nodes (:func:`export.replay.replay`)."""
    box_only = method != "LIF full"
    xcfg = ExchangeConfig(budget_bytes=cond.budget_bytes, ranking=cond.ranking, **(BOX_ONLY if box_only else {}))
    variant = None if method == "Late fusion" else "full" if method == "LIF full" else "bobev"
    rng = np.random.default_rng(seed)
    shared = None
    if cond.pose_sigma > 0 or cond.latency_ms > 0:
        def shared(key: Key, e: CacheEntry) -> FrameResults:
            return _perturbed(setup, key, cond, rng)
    run = replay(setup.cache, setup.meta, onnx_runner(setup.fusion[variant]) if variant else None,
                 setup.bobev_layout.get(variant or "", "offset"), method, xcfg, cond.link(), seed, shared, progress)
    s = score_replay(run)
    return {**s["fused"], "wire_bytes": s["wire_bytes"], "paper_bytes": s["paper_bytes"]}


@torch.no_grad()
def run_intermediate(setup: Setup, budget_bytes: int) -> dict[str, Any]:
    """The Intermediate baseline with its features cut to the budget (the most confident cells first)."""
    H, W = setup.grid.shape
    n_cells = H * W if budget_bytes <= 0 else max(0, budget_bytes // FEATURE_CELL_B)
    gts, preds, nbytes = {}, {}, []
    for key, e in setup.cache.items():
        fused = torch.from_numpy(e.bev_feat.astype(np.float32))
        for j in range(setup.n_uavs):
            pk = (key[0], key[1], j)
            if j == key[2] or pk not in setup.cache:
                continue
            p = setup.cache[pk]
            f = torch.from_numpy(p.bev_feat.astype(np.float32))
            if n_cells < H * W:  # keep the cells where the sender's own heatmap is highest
                keep = np.argsort(-p.results.heatmap.ravel(), kind="stable")[:n_cells]
                mask = np.zeros(H * W, np.float32)
                mask[keep] = 1.0
                f = f * torch.from_numpy(mask.reshape(1, H, W))
            fused = torch.maximum(fused, warp_to_ego(f, p.origin_xy_world_m, e.origin_xy_world_m, setup.grid))
        nbytes.append(min(n_cells, H * W) * FEATURE_CELL_B)
        heat, reg = setup.head(fused[None])
        gts[key] = e.gt_boxes_world[in_bev_range(e.gt_boxes_world, e.origin_xy_world_m)]
        preds[key] = protocol_view(*decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), setup.grid,
                                                       e.origin_xy_world_m), e.origin_xy_world_m)
    return {**score_by_ego(gts, preds, setup.n_uavs), "wire_bytes": float(np.mean(nbytes)),
            "paper_bytes": float(min(n_cells, H * W) * 64 * 4)}


def no_fusion(setup: Setup) -> dict[str, Any]:
    gts = {k: e.gt_boxes_world[in_bev_range(e.gt_boxes_world, e.origin_xy_world_m)] for k, e in setup.cache.items()}
    preds = {k: protocol_view(e.results.boxes_world, e.results.box_scores, e.origin_xy_world_m)
             for k, e in setup.cache.items()}
    return {**score_by_ego(gts, preds, setup.n_uavs), "wire_bytes": 0.0, "paper_bytes": 0.0}


# --- the two benchmarks ----------------------------------------------------------------------------


def bandwidth(setup: Setup, budgets: Sequence[int] = BUDGETS) -> dict[str, list[dict[str, Any]]]:
    """mAP/NDS vs bytes per agent-frame, per method, sweeping the budget."""
    rows: dict[str, list[dict[str, Any]]] = {"No fusion": [no_fusion(setup)]}
    runs = [("LIF full", "uncertainty"), ("LIF full", "objectness"), ("LIF base", "uncertainty"),
            ("Late fusion", "uncertainty")]
    for b in tqdm(budgets, desc="bandwidth sweep", unit="budget"):
        for method, ranking in runs:
            name = method if ranking == "uncertainty" else f"{method} (objectness)"
            rows.setdefault(name, []).append({"budget_bytes": b, **run_lif_like(setup, method, Condition(b, ranking))})
        rows.setdefault("Intermediate (sparse features)", []).append({"budget_bytes": b,
                                                                      **run_intermediate(setup, b)})
    return rows


ROBUST_GRID: dict[str, list[Condition]] = {
    "pose noise (m, deg)": [Condition(pose_sigma=s) for s in (0.0, 0.2, 0.4, 0.6)],
    "latency (ms)": [Condition(latency_ms=t) for t in (0.0, 100.0, 200.0, 400.0)],
    "packet loss, independent": [Condition(loss=p) for p in (0.0, 0.1, 0.3, 0.5)],
    "packet loss, bursty (mean 4)": [Condition(loss=p, mean_burst=4.0 if p > 0 else 1.0) for p in (0.0, 0.1, 0.3, 0.5)],
}
ROBUST_VALUE = {"pose noise (m, deg)": "pose_sigma", "latency (ms)": "latency_ms",
                "packet loss, independent": "loss", "packet loss, bursty (mean 4)": "loss"}


def robust(setup: Setup) -> dict[str, Any]:
    """LIF full vs Late fusion vs No fusion on each axis of the robustness grid."""
    base = no_fusion(setup)
    out: dict[str, Any] = {"No fusion": base, "axes": {}}
    done: dict[tuple[str, Condition], dict] = {}
    for axis, conds in tqdm(ROBUST_GRID.items(), desc="robustness", unit="axis"):
        rows = []
        for c in conds:
            row = {"value": getattr(c, ROBUST_VALUE[axis])}
            for method in ("LIF full", "Late fusion"):
                if (method, c) not in done:
                    done[(method, c)] = run_lif_like(setup, method, c)
                row[method] = done[(method, c)]
            rows.append(row)
        out["axes"][axis] = rows
    return out


# --- output ----------------------------------------------------------------------------------------


def format_bandwidth(rows: dict[str, list[dict]]) -> str:
    lines = [f"{'method':<34}{'budget B':>9}{'mAP':>8}{'NDS':>8}{'wire B/agent-frame':>20}{'paper formula B':>17}"]
    for name, pts in rows.items():
        for p in pts:
            b = p.get("budget_bytes", 0)
            lines.append(f"{name:<34}{('none' if b == 0 else b):>9}{p['mAP']:>8.3f}{p['NDS']:>8.3f}"
                         f"{p['wire_bytes']:>20,.0f}{p['paper_bytes']:>17,.0f}")
    return "\n".join(lines)


def format_robust(r: dict[str, Any]) -> str:
    lines = [f"No fusion: mAP {r['No fusion']['mAP']:.3f}, NDS {r['No fusion']['NDS']:.3f}"]
    for axis, rows in r["axes"].items():
        lines.append(f"{axis:<30}{'LIF full mAP':>14}{'Late mAP':>10}{'LIF NDS':>9}{'Late NDS':>10}")
        for row in rows:
            lines.append(f"  {row['value']:<28g}{row['LIF full']['mAP']:>14.3f}{row['Late fusion']['mAP']:>10.3f}"
                         f"{row['LIF full']['NDS']:>9.3f}{row['Late fusion']['NDS']:>10.3f}")
    return "\n".join(lines)


def plot_bandwidth(rows: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, metric in zip(axes, ("mAP", "NDS"), strict=True):
        for name, pts in rows.items():
            if name == "No fusion":
                ax.axhline(pts[0][metric], color="grey", ls=":", label="No fusion")
                continue
            pts = sorted(pts, key=lambda p: p["wire_bytes"])
            ax.plot([max(p["wire_bytes"], 1) for p in pts], [p[metric] for p in pts], marker="o", label=name)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("bytes per agent-frame on the wire (log2)")
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_robust(r: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(r["axes"]), figsize=(4 * len(r["axes"]), 3.4))
    for ax, (axis, rows) in zip(np.atleast_1d(axes), r["axes"].items(), strict=True):
        x = [row["value"] for row in rows]
        for method in ("LIF full", "Late fusion"):
            ax.plot(x, [row[method]["mAP"] for row in rows], marker="o", label=method)
        ax.axhline(r["No fusion"]["mAP"], color="grey", ls=":", label="No fusion")
        ax.set_title(axis, fontsize=9)
        ax.set_ylabel("mAP")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bandwidth_main(args: argparse.Namespace) -> int:
    setup = prepare(args.weights, args.onnx, args.cache, args.scenes)
    rows = bandwidth(setup, [int(b) for b in args.budgets.split(",")])
    print(format_bandwidth(rows))
    _write(args, rows, plot_bandwidth)
    return 0


def robust_main(args: argparse.Namespace) -> int:
    setup = prepare(args.weights, args.onnx, args.cache, args.scenes)
    r = robust(setup)
    print(format_robust(r))
    _write(args, r, plot_robust)
    return 0


def _write(args: argparse.Namespace, data: Any, plot: Any) -> None:
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(data, indent=2, default=float) + "\n")
    if args.figure:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        plot(data, args.figure)
