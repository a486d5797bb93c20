"""Stage 2: cache every UAV's stage-1 results, then train the LIF fusion on the peers' real outputs.

Cache entry per (scene, frame, UAV): the ego's BEV features F (float16), its decoded
boxes and projected 2D centres in the world frame (:class:`edge.results.FrameResults`),
and its targets. A training example for ego u rasterises (:func:`lifcore.raster.received_rasters`)
what the other UAVs of the same keyframe send it through the node's own exchange
(:func:`stage2.received`: every UAV's uncertainty request, each peer's selection, the codec's
quantisation), after augmentation: a peer drops out, its pose is off (a rigid 2D
error about its own position), or its message is one frame old. The fused head's targets are
every car in the ego's range (what the peers add is the point); stage 1's are the cars it sees.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from edge.exchange import ExchangeConfig, Selection, decoded_answer, decoded_request
from edge.results import FrameResults, single_agent_results
from export.config import FusionAugment, TrainConfig, config_to_dict
from export.losses import detection_losses
from export.models import LifEncoder, LifFusion
from export.train import (
    SampleStream,
    _lr_at,
    build_examples,
    collate,
    grid_of,
    optimise,
    resume,
    save_checkpoint,
    seeded,
)
from lifcore.bev_grid import BevGrid
from lifcore.boxes import YAW
from lifcore.raster import received_rasters
from lifcore.rotations import wrap_angle


@dataclass
class CacheEntry:
    """Stage-1 outputs and targets of one UAV frame."""

    key: tuple[str, int, int]  # (scene name, frame index, uav index)
    origin_xy: np.ndarray
    bev_feat: np.ndarray  # (C, H, W) float16
    results: FrameResults
    targets: dict[str, np.ndarray]
    gt_boxes_world: np.ndarray


@torch.no_grad()
def build_cache(encoder: LifEncoder, cfg: TrainConfig, split: str, progress: bool = True,
                examples: list[dict] | None = None, batch_size: int = 4, stream: SampleStream | None = None) -> dict:
    """Run the frozen encoder over a split's examples: {(scene name, frame, uav): CacheEntry}.

    ``examples`` are stage 1's (:func:`export.train.build_examples`); built here if not given.
    """
    from tqdm import tqdm

    from lifcore.camera import Camera
    from lifcore.uav3d.layout import scene_name

    if examples is None:
        examples = build_examples(cfg, split, progress=progress, stream=stream)
    is_torch = isinstance(encoder, torch.nn.Module)  # or any callable with its signature (an ONNX session)
    device = next(encoder.parameters()).device if is_torch else torch.device("cpu")
    grid = grid_of(cfg.data)
    w, h = cfg.model.image_width_px, cfg.model.image_height_px
    if is_torch:
        encoder.eval()
    cache: dict[tuple[str, int, int], CacheEntry] = {}
    for i in tqdm(range(0, len(examples), batch_size), desc=f"stage-1 cache ({split})", unit="batch",
                  disable=not progress):
        chunk = examples[i : i + batch_size]
        batch = collate(chunk, device)
        f, heat, reg, h2, r2 = encoder(batch["images"], batch["sample_grid"], batch["sample_count"])
        for j, ex in enumerate(chunk):
            cams = [Camera(K, T, w, h) for K, T in zip(ex["cam_K"], ex["cam_world_from_cam"], strict=True)]
            res = single_agent_results(heat[j].cpu().numpy(), reg[j].cpu().numpy(), h2[j].cpu().numpy(),
                                       r2[j].cpu().numpy(), cams, grid, ex["origin_xy"])
            scene, frame, u = (int(v) for v in ex["key"])
            key = (scene_name(scene), frame, u)
            targets = {k: ex[k] for k in ("heatmap", "bev_cells", "bev_reg", "bev_mask")}
            cache[key] = CacheEntry(key, ex["origin_xy"], f[j].cpu().numpy().astype(np.float16), res, targets,
                                    ex["gt_boxes_world"])
    return cache


def perturb_pose(boxes_world: np.ndarray, centres_xy: np.ndarray, about_xy: np.ndarray, rng: np.random.Generator,
                 sigma_m: float, sigma_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Apply one random rigid 2D error (Gaussian x, y, yaw) about a peer's position to all it sends."""
    dx, dy = rng.normal(0.0, sigma_m, 2) if sigma_m > 0 else (0.0, 0.0)
    th = np.deg2rad(rng.normal(0.0, sigma_deg)) if sigma_deg > 0 else 0.0
    c, s = np.cos(th), np.sin(th)
    R = np.array([[c, -s], [s, c]])
    b = boxes_world.copy()
    b[:, :2] = (b[:, :2] - about_xy) @ R.T + about_xy + [dx, dy]
    b[:, YAW] = wrap_angle(b[:, YAW] + th)
    p = (centres_xy - about_xy) @ R.T + about_xy + [dx, dy]
    return b, p


def _cat(parts: list[np.ndarray], empty_shape: tuple[int, ...]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(empty_shape)


def peer_results(cache: dict, key: tuple[str, int, int], n_uavs: int, aug: FusionAugment | None,
                 rng: np.random.Generator) -> list[tuple[int, FrameResults, np.ndarray, int]]:
    """The other UAVs of ``key``'s keyframe as (uav, their results, their BEV origin, the frame sent), after
    augmentation: a peer drops out, its message is one frame old, or its pose is off (one rigid error)."""
    scene, frame, ego = key
    out = []
    for j in range(n_uavs):
        if j == ego:
            continue
        if aug is not None and rng.random() < aug.peer_dropout:
            continue
        f = frame - 1 if (aug is not None and frame > 0 and rng.random() < aug.latency_prob) else frame
        e = cache.get((scene, f, j))
        if e is None:
            continue
        r = e.results
        if aug is not None and (aug.pose_noise_m > 0 or aug.pose_noise_deg > 0):
            b, p = perturb_pose(r.boxes_world, r.centres_xy_world, e.origin_xy, rng, aug.pose_noise_m,
                                aug.pose_noise_deg)
            r = dataclasses.replace(r, boxes_world=b, centres_xy_world=p)
        out.append((j, r, e.origin_xy, f))
    return out


def received(cache: dict, key: tuple[str, int, int], n_uavs: int, grid: BevGrid, aug: FusionAugment | None,
             rng: np.random.Generator, xcfg: ExchangeConfig | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[Selection]]:
    """What the ego of ``key`` receives from its peers through the node's exchange, as in a lockstep swarm:
    every UAV of the keyframe broadcasts its request, each peer answers every request it heard
    (:func:`edge.exchange.decoded_answer`). Returns (boxes_world, scores, centres_xy_world, confidences,
    each peer's selection), selected by the requests and quantised by the codec."""
    xcfg = xcfg or ExchangeConfig()
    requests: dict[tuple[str, int], list] = {}  # (scene, frame) -> [(uav, request, bytes)]

    def requests_at(scene: str, frame: int) -> list:
        if (scene, frame) not in requests:
            requests[(scene, frame)] = [(j, *decoded_request(cache[(scene, frame, j)].results.heatmap, grid,
                                                            cache[(scene, frame, j)].origin_xy, xcfg))
                                        for j in range(n_uavs) if (scene, frame, j) in cache]
        return requests[(scene, frame)]

    boxes, scores, pts, confs, sels = [], [], [], [], []
    for j, results, origin, frame in peer_results(cache, key, n_uavs, aug, rng):
        heard = requests_at(key[0], frame)
        own = [nb for u, _, nb in heard if u == j]
        b, s, p, c, sel = decoded_answer(results, origin, [r for u, r, _ in heard if u != j], grid, xcfg,
                                         own[0] if own else 0)
        boxes.append(b)
        scores.append(s)
        pts.append(p)
        confs.append(c)
        sels.append(sel)
    return _cat(boxes, (0, 7)), _cat(scores, (0,)), _cat(pts, (0, 2)), _cat(confs, (0,)), sels


def fusion_inputs(cache: dict, key: tuple, n_uavs: int, cfg: TrainConfig, aug: FusionAugment | None,
                  rng: np.random.Generator, bobev_layout: str) -> dict[str, np.ndarray]:
    """One stage-2 example: the ego's F, the received rasters and the ego's targets (every car in range)."""
    e = cache[key]
    grid = grid_of(cfg.data)
    b, s, p, c, _ = received(cache, key, n_uavs, grid, aug, rng)
    vpe, bobev = received_rasters(b, s, p, c, e.origin_xy, grid, bobev_layout)
    return {"bev_feat": e.bev_feat.astype(np.float32), "vpe_map": vpe, "bobev": bobev, **e.targets}


@dataclass(frozen=True)
class FusionVariant:
    """One fusion network ``lif train`` trains: its checkpoint, inputs, BoBEV layout and table row."""

    checkpoint: str
    use_vpe: bool
    use_bobev: bool
    bobev_layout: str
    row: str


FUSION_VARIANTS: dict[str, FusionVariant] = {
    "full": FusionVariant("stage2", True, True, "offset", "LIF full (ours, 10-ch BoBEV)"),
    "vpe": FusionVariant("stage2_vpe", True, False, "offset", "VPE only"),
    "bobev": FusionVariant("stage2_bobev", False, True, "offset", "LIF base (ours, 10-ch BoBEV)"),
    "paper": FusionVariant("stage2_paper", True, True, "paper", "LIF full (paper's 5-ch BoBEV)"),
}


def train_stage2(cfg: TrainConfig, out_dir: Path, stage1_ckpt: Path, variant: str = "full",
                 cache: dict | None = None, progress: bool = True, examples: list[dict] | None = None,
                 stream: SampleStream | None = None) -> Path:
    """Train a fusion head (LIF full by default; the other variants give the ablations)."""
    from tqdm import tqdm

    device, rng, pyrng = seeded(cfg.seed)
    v = FUSION_VARIANTS[variant]
    name = v.checkpoint
    steps = cfg.stage2_steps(variant)
    stage = dataclasses.replace(cfg.stage2, steps=steps)
    ckpt = out_dir / f"{name}.pt"
    enc = LifEncoder(cfg.model).to(device)
    enc.load_state_dict(torch.load(stage1_ckpt, map_location=device, weights_only=False)["model"])
    model = LifFusion(cfg.model, v.use_vpe, v.use_bobev, v.bobev_layout).to(device)
    model.init_from_encoder(enc)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.stage2.lr, weight_decay=cfg.stage2.weight_decay)
    start = int(resume(ckpt, model, opt, device).get("step", 0))
    if start >= steps:
        return ckpt
    if cache is None:
        cache = build_cache(enc, cfg, "train", progress, examples=examples, stream=stream)
    keys = sorted(cache)
    n_uavs = 1 + max(k[2] for k in keys)
    model.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start, steps), desc=f"stage 2 ({name})", unit="step", initial=start,
               total=steps, disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, stage)
        exs = [fusion_inputs(cache, k, n_uavs, cfg, cfg.augment, rng, v.bobev_layout)
               for k in pyrng.sample(keys, min(cfg.stage2.batch_size, len(keys)))]
        batch = {k: torch.from_numpy(np.stack([e[k] for e in exs])).to(device) for k in exs[0]}
        heat, reg = model(batch["bev_feat"], batch["vpe_map"], batch["bobev"])
        losses = detection_losses({"heatmap": heat, "reg": reg}, batch)
        optimise(opt, model.parameters(), losses["total"])
        if step % cfg.stage2.log_every == 0:
            rate = (step + 1 - start) * cfg.stage2.batch_size / (time.perf_counter() - t0)
            bar.set_postfix(loss=f"{losses['total'].item():.3f}", ex_s=f"{rate:.1f}")
        if (step + 1) % cfg.stage2.checkpoint_every == 0 or step + 1 == steps:
            save_checkpoint(ckpt, {"stage": 2, "step": step + 1, "model": model.state_dict(),
                                   "opt": opt.state_dict(), "use_vpe": v.use_vpe, "use_bobev": v.use_bobev,
                                   "bobev_layout": v.bobev_layout,
                                   "config": config_to_dict(cfg), "seconds": time.perf_counter() - t0})
    return ckpt

