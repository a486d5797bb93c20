"""The trained bounds of the results table: Early fusion (25 cameras) and Intermediate (feature) fusion.

**Early fusion** (raw data shared): every camera of the keyframe — 5 UAVs × 5 = 25 — goes
into the ego's BEV through the same view transform (the mean over the cameras that see a
cell). The network is the stage-1 encoder; its image backbone stays as stage 1 trained it
(frozen: it sees single images either way), and its BEV part (lift, BEV block, head) is
trained on 25-camera inputs, targets every car in the ego's range (with ``FusionAugment.unseen_ignored``:
those one of the 25 cameras shows, the rest ignored, as stage 2's), with the BEV symmetries
of :mod:`export.augment`. One step = one keyframe: the 25 images' features once, then the
BEV of every UAV as the ego. Bytes: the 5 images as JPEG.

**Intermediate fusion** (features shared, DiscoNet/V2VNet-style without the learned edge
weights): each peer's F is warped onto the ego's grid (a translation: every BEV frame has
the world's axes), the peers are merged by a per-cell max, and a trained block reads
concat(F_ego, max_j F_j) into the fused head (the same :class:`~export.models.FusionBlock`
and head as LIF, the head starting from stage 1's). Trained like stage 2 (peer dropout and
latency from the same augmentation) on the stage-1 cache. Bytes: F as float16.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge.preprocess import slot_geometry
from edge.results import decode_boxes_world
from export.augment import random_symmetry, stage1_targets, transform_boxes_bev, transform_cells
from export.config import StageConfig, TrainConfig, config_to_dict
from export.data import grid_of
from export.losses import detection_losses
from export.models import CenterHead, FusionBlock, LifEncoder, ModelConfig
from export.train import lr_at, optimise, resume, save_checkpoint, seeded
from lifcore.bev_grid import BevGrid
from lifcore.bev_sampling import bev_sampling_grid, stack_slot_grids
from lifcore.box_coding import encode_targets
from lifcore.camera import Camera
from lifcore.uav3d.layout import scene_name

Key = tuple[str, int, int]
EARLY_CKPT = "early.pt"
INTERMEDIATE_CKPT = "intermediate.pt"


# --- Early fusion -------------------------------------------------------------------------------


def keyframes(examples: list[dict]) -> list[list[dict]]:
    """Examples grouped by keyframe (scene, frame), each group sorted by UAV index."""
    frames: dict[tuple[int, int], list[dict]] = {}
    for ex in examples:
        frames.setdefault((int(ex["key"][0]), int(ex["key"][1])), []).append(ex)
    return [sorted(v, key=lambda e: int(e["key"][2])) for _, v in sorted(frames.items())]


def keyframe_cameras(exs: list[dict], cfg: TrainConfig) -> list[Camera]:
    """The keyframe's 25 cameras at the network's input size."""
    w, h = cfg.model.image_width_px, cfg.model.image_height_px
    return [Camera(K, T, w, h) for e in exs for K, T in zip(e["cam_K"], e["cam_world_from_cam"], strict=True)]


def early_geometry(cams: list[Camera], origin_xy_world_m: np.ndarray, grid: BevGrid, image_height_px: int,
                   sym: tuple[bool, bool, bool] = (False, False, False)) -> tuple[np.ndarray, np.ndarray]:
    """Slot sampling grid and counts of ``cams`` around one ego origin, under a BEV symmetry."""
    g, valid = bev_sampling_grid(cams, grid, origin_xy_world_m)
    if any(sym):
        n, dh, w, _ = g.shape
        d = valid.shape[1]
        g5 = np.moveaxis(transform_cells(np.moveaxis(g.reshape(n, d, dh // d, w, 2), -1, 0), *sym), 0, -1)
        g = np.ascontiguousarray(g5).reshape(n, dh, w, 2)
        valid = np.ascontiguousarray(transform_cells(valid, *sym))
    return slot_geometry(g, valid, image_height_px)


def early_targets(ex: dict, seen: np.ndarray | None, grid: BevGrid, sym: tuple[bool, bool, bool]
                  ) -> dict[str, np.ndarray]:
    """Early fusion's targets for one ego (``ex``) under a BEV symmetry: the keyframe's cars in range, or with
    ``seen`` (G,) bool only those it marks, the other cars in range as ``heat_ignore``."""
    boxes = np.array(ex["gt_boxes_world"], dtype=np.float64, copy=True).reshape(-1, 7)
    boxes[:, :2] -= ex["origin_xy"][:2]
    in_range = grid.contains(boxes[:, :2])
    t = stage1_targets(transform_boxes_bev(boxes[in_range if seen is None else in_range & seen], *sym), grid,
                       len(ex["bev_mask"]))
    if seen is not None:
        t["heat_ignore"] = encode_targets(transform_boxes_bev(boxes[in_range & ~seen], *sym), grid)[0][None]
    return t


def train_early(cfg: TrainConfig, out_dir: Path, stage1_ckpt: Path, examples: list[dict], steps: int,
                progress: bool = True) -> Path:
    """Train Early fusion's BEV part on 25-camera keyframes (see the module docstring)."""
    from tqdm import tqdm

    device, rng, pyrng = seeded(cfg.seed)
    grid = grid_of(cfg.data)
    ckpt = out_dir / EARLY_CKPT
    model = LifEncoder(cfg.model).to(device)
    model.load_state_dict(torch.load(stage1_ckpt, map_location=device, weights_only=False)["model"])
    for p in list(model.backbone.parameters()) + list(model.head2d.parameters()):
        p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.stage2.lr, weight_decay=cfg.stage2.weight_decay)
    start = int(resume(ckpt, model, opt, device).get("step", 0))
    if start >= steps:
        return ckpt
    frames = keyframes(examples)
    sched = StageConfig(steps=steps, lr=cfg.stage2.lr)
    model.train()
    model.backbone.eval()  # frozen, BatchNorm statistics included
    t0 = time.perf_counter()
    bar = tqdm(range(start, steps), desc="early fusion", unit="step", initial=start, total=steps,
               disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, sched)
        exs = pyrng.choice(frames)
        images = torch.from_numpy(np.concatenate([e["images"] for e in exs])).float().to(device) / 255.0
        with torch.no_grad():
            f4, _, _ = model.image_features(images)
        cams = keyframe_cameras(exs, cfg)
        # the fused heads' target rule (FusionAugment.unseen_ignored): the cars one of the 25 cameras shows are
        # positives, the other cars in range are ignored
        seen = (np.logical_or.reduce([np.asarray(e["gt_seen"], bool) for e in exs])
                if cfg.augment.unseen_ignored else None)
        grids, counts, targets = [], [], []
        for e in exs:
            sym = random_symmetry(rng, cfg.stage1_augment.bev_reflections)
            sg, sc = early_geometry(cams, e["origin_xy"], grid, cfg.model.image_height_px, sym)
            grids.append(sg)
            counts.append(sc)
            targets.append(early_targets(e, seen, grid, sym))
        batch = {k: torch.from_numpy(np.stack([t[k] for t in targets])).to(device) for k in targets[0]}
        n = len(exs)
        feat = f4[None].expand(n, *f4.shape)
        _, heat, reg = model.bev_from_features(feat, torch.from_numpy(stack_slot_grids(grids)).to(device),
                                               torch.from_numpy(np.stack(counts)).to(device))
        losses = detection_losses({"heatmap": heat, "reg": reg}, batch)
        optimise(opt, params, losses["total"])
        if step % cfg.stage2.log_every == 0:
            bar.set_postfix(loss=f"{losses['total'].item():.3f}",
                            frames_s=f"{(step + 1 - start) / (time.perf_counter() - t0):.2f}")
        if (step + 1) % cfg.stage2.checkpoint_every == 0 or step + 1 == steps:
            save_checkpoint(ckpt, {"stage": "early", "step": step + 1, "model": model.state_dict(),
                                   "opt": opt.state_dict(), "config": config_to_dict(cfg),
                                   "seconds": time.perf_counter() - t0})
    return ckpt


@torch.no_grad()
def early_fusion(encoder: LifEncoder, examples: list[dict], cfg: TrainConfig,
                 progress: bool = True) -> dict[Key, tuple[np.ndarray, np.ndarray]]:
    """Every ego's boxes (world frame) from all cameras of its keyframe in one BEV."""
    from tqdm import tqdm

    grid = grid_of(cfg.data)
    out: dict[Key, tuple[np.ndarray, np.ndarray]] = {}
    encoder.eval()
    for exs in tqdm(keyframes(examples), desc="early fusion", unit="frame", disable=not progress):
        images = torch.from_numpy(np.concatenate([e["images"] for e in exs])).float() / 255.0
        f4, _, _ = encoder.image_features(images)
        cams = keyframe_cameras(exs, cfg)
        for e in exs:
            slot_grid, count = early_geometry(cams, e["origin_xy"], grid, cfg.model.image_height_px)
            _, heat, reg = encoder.bev_from_features(f4[None], torch.from_numpy(slot_grid)[None],
                                                     torch.from_numpy(count)[None])
            key = (scene_name(int(e["key"][0])), int(e["key"][1]), int(e["key"][2]))
            out[key] = decode_boxes_world(heat[0, 0].numpy(), reg[0].numpy(), grid, e["origin_xy"])
    return out


# --- Intermediate fusion ------------------------------------------------------------------------


def warp_to_ego(feat: torch.Tensor, peer_origin_xy_world_m: np.ndarray, ego_origin_xy_world_m: np.ndarray,
                grid: BevGrid) -> torch.Tensor:
    """A peer's BEV features (C, H, W) resampled onto the ego's grid (zeros outside the peer's).

    Both BEV frames have the world's axes, so the warp is the translation between origins.
    """
    d = (np.asarray(ego_origin_xy_world_m, dtype=np.float64) - np.asarray(peer_origin_xy_world_m, dtype=np.float64))[:2]
    H, W = grid.shape
    # ego cell centre -> peer grid, in grid_sample's normalised coordinates (align_corners=False)
    xs = (np.arange(W) + 0.5 + d[0] / grid.cell_m) / W * 2.0 - 1.0
    ys = (np.arange(H) + 0.5 + d[1] / grid.cell_m) / H * 2.0 - 1.0
    g = np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1).astype(np.float32)  # (H, W, 2)
    return torch.nn.functional.grid_sample(feat[None], torch.from_numpy(g)[None], mode="bilinear",
                                           padding_mode="zeros", align_corners=False)[0]


class IntermediateFusion(nn.Module):
    """concat(F_ego, max over peers of warped F) -> residual block -> fused head (starts as stage 1's)."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ModelConfig()
        self.block = FusionBlock(2 * cfg.bev_channels, cfg.bev_channels, cfg.bev_mid_channels)
        self.head = CenterHead(cfg.bev_channels, cfg.head_channels)

    def init_from_encoder(self, encoder: LifEncoder) -> None:
        self.head.load_state_dict(encoder.head.state_dict())

    def forward(self, bev_feat: torch.Tensor, peer_feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """bev_feat, peer_feat (B, C, H, W) -> heatmap (B, 1, H, W), reg (B, 9, H, W)."""
        return self.head(bev_feat + self.block(torch.cat([bev_feat, peer_feat], dim=1)))


def peer_features(cache: dict, key: Key, n_uavs: int, grid: BevGrid, aug, rng: np.random.Generator) -> torch.Tensor:
    """Per-cell max of the peers' F warped onto the ego's grid (zeros with no peer), after dropout/latency."""
    scene, frame, ego = key
    e = cache[key]
    out = None
    for j in range(n_uavs):
        if j == ego or (aug is not None and rng.random() < aug.peer_dropout):
            continue
        f = frame - 1 if (aug is not None and frame > 0 and rng.random() < aug.latency_prob) else frame
        p = cache.get((scene, f, j))
        if p is None:
            continue
        w = warp_to_ego(torch.from_numpy(p.bev_feat.astype(np.float32)), p.origin_xy_world_m, e.origin_xy_world_m, grid)
        out = w if out is None else torch.maximum(out, w)
    return out if out is not None else torch.zeros(e.bev_feat.shape)


def train_intermediate(cfg: TrainConfig, out_dir: Path, stage1_ckpt: Path, cache: dict, steps: int,
                       progress: bool = True) -> Path:
    """Train the Intermediate fusion block and head on the stage-1 cache (see the module docstring)."""
    from tqdm import tqdm

    device, rng, pyrng = seeded(cfg.seed)
    grid = grid_of(cfg.data)
    ckpt = out_dir / INTERMEDIATE_CKPT
    enc = LifEncoder(cfg.model)
    enc.load_state_dict(torch.load(stage1_ckpt, map_location="cpu", weights_only=False)["model"])
    model = IntermediateFusion(cfg.model).to(device)
    model.init_from_encoder(enc)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.stage2.lr, weight_decay=cfg.stage2.weight_decay)
    start = int(resume(ckpt, model, opt, device).get("step", 0))
    if start >= steps:
        return ckpt
    keys = sorted(cache)
    n_uavs = 1 + max(k[2] for k in keys)
    sched = StageConfig(steps=steps, lr=cfg.stage2.lr)
    model.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start, steps), desc="intermediate", unit="step", initial=start, total=steps,
               disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, sched)
        picked = pyrng.sample(keys, min(cfg.stage2.batch_size, len(keys)))
        feats = torch.stack([torch.from_numpy(cache[k].bev_feat.astype(np.float32)) for k in picked]).to(device)
        peers = torch.stack([peer_features(cache, k, n_uavs, grid, cfg.augment, rng) for k in picked]).to(device)
        batch = {k: torch.from_numpy(np.stack([cache[p].targets[k] for p in picked])).to(device)
                 for k in cache[picked[0]].targets}
        heat, reg = model(feats, peers)
        losses = detection_losses({"heatmap": heat, "reg": reg}, batch)
        optimise(opt, model.parameters(), losses["total"])
        if step % cfg.stage2.log_every == 0:
            bar.set_postfix(loss=f"{losses['total'].item():.3f}")
        if (step + 1) % cfg.stage2.checkpoint_every == 0 or step + 1 == steps:
            save_checkpoint(ckpt, {"stage": "intermediate", "step": step + 1, "model": model.state_dict(),
                                   "opt": opt.state_dict(), "config": config_to_dict(cfg),
                                   "seconds": time.perf_counter() - t0})
    return ckpt
