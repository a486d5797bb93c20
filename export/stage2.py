"""Stage 2: train the LIF fusion on what the peers' nodes really send, over the stage-1 cache (:mod:`export.cache`).

A training example for ego u rasterises (:func:`lifcore.raster.received_rasters`)
what u's node received, in a lockstep run of every UAV's node over the cache
(:func:`export.replay.received_pass`: the uncertainty requests, each peer's selection, the codec,
signed links, the inbox -- the drone's own steps), after augmentation: each packet may be lost
(``peer_dropout``), a peer's pose is off (a rigid 2D error about its own position), or what it
sends is its previous keyframe's view. The fused head's targets are
every car in the ego's range (what the peers add is the point), or with ``FusionAugment.unseen_ignored``
the cars some UAV's cameras show, the rest ignored (:func:`export.cache.fused_targets`); stage 1's are the
cars it sees.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from edge.exchange import ExchangeConfig
from edge.inbox import PeerData
from export.cache import CacheEntry, build_cache
from export.config import TrainConfig, config_to_dict
from export.data import SampleStream, grid_of
from export.losses import detection_losses, gate_loss
from export.models import FUSION_VARIANTS, LifEncoder, LifFusion
from export.onnx_export import model_metadata
from export.replay import received_pass
from export.train import lr_at, optimise, resume, save_checkpoint, seeded
from lifcore.bev_grid import BevGrid
from lifcore.raster import received_rasters


def fusion_inputs(entry: CacheEntry, peers: PeerData, grid: BevGrid, bobev_layout: str) -> dict[str, np.ndarray]:
    """One stage-2 example: the ego's F, the rasters of what its node received, and its targets (the cache
    entry's: :func:`export.cache.fused_targets`)."""
    vpe, bobev = received_rasters(peers.boxes_world, peers.box_scores, peers.centres_xy_world_m,
                                  peers.centre_confidences, entry.origin_xy_world_m, grid, bobev_layout)
    return {"bev_feat": entry.bev_feat.astype(np.float32), "vpe_map": vpe, "bobev": bobev, **entry.targets}


def train_stage2(cfg: TrainConfig, out_dir: Path, stage1_ckpt: Path, variant: str = "full",
                 cache: dict | None = None, progress: bool = True, examples: list[dict] | None = None,
                 stream: SampleStream | None = None) -> Path:
    """Train a fusion head (LIF full by default; the other variants give the ablations)."""
    from tqdm import tqdm

    device, _, _ = seeded(cfg.seed)
    grid = grid_of(cfg.data)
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
    bs = min(cfg.stage2.batch_size, len(keys))
    steps_per_pass = max(1, len(keys) // bs)
    meta = model_metadata(cfg, "encoder")
    xcfg = ExchangeConfig()
    received, order, current = {}, np.arange(0), -1
    model.train()
    supervised = cfg.stage2.gate_weight > 0  # only a gate-supervised run pays for the gate's parts
    run = model.forward_parts if supervised else lambda *x: (*model(*x), {})
    t0 = time.perf_counter()
    bar = tqdm(range(start, steps), desc=f"stage 2 ({name})", unit="step", initial=start,
               total=steps, disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, stage)
        # one pass = one lockstep run of the nodes over the cache (fresh augmentation), then its egos in a
        # shuffled order; both follow from the seed and the pass number, so a resumed run continues exactly
        n_pass, i = divmod(step, steps_per_pass)
        if n_pass != current:
            received = received_pass(cache, meta, xcfg, cfg.augment, seed=cfg.seed * 1_000_003 + n_pass)
            order = np.random.default_rng([cfg.seed, n_pass]).permutation(len(keys))
            current = n_pass
        exs = [fusion_inputs(cache[keys[j]], received[keys[j]], grid, v.bobev_layout)
               for j in order[i * bs : (i + 1) * bs]]
        batch = {k: torch.from_numpy(np.stack([e[k] for e in exs])).to(device) for k in exs[0]}
        heat, reg, parts = run(batch["bev_feat"], batch["vpe_map"], batch["bobev"])
        losses = detection_losses({"heatmap": heat, "reg": reg}, batch, cfg.stage2.neighbour_reg_weight)
        if supervised and parts:
            losses["gate"] = cfg.stage2.gate_weight * gate_loss(parts, batch)
            losses["total"] = losses["total"] + losses["gate"]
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

