"""``lif train``: stage 1 (single-agent detector) and stage 2 (LIF fusion) on UAV3D-format data.

This module is the training loop and what every loop shares (device, seeding, the learning-rate schedule,
the optimiser step, checkpoints); the examples it trains on come from :mod:`export.data`.

Stage 1 trains :class:`~export.models.LifEncoder` (BEV head + 2D head) on every
(sample, UAV) pair of the train split. Stage 2 freezes it, caches every UAV's
stage-1 results (as the LIF authors do) and trains :class:`~export.models.LifFusion`
on the peers' *real* predictions with peer dropout, pose noise and latency.

CPU by default, CUDA when present; ``torchrun --nproc_per_node=K -m lif.cli train …``
trains stage 1 data-parallel (DDP: every rank draws its own batches, gradients are averaged;
gloo on CPU, NCCL on GPUs), then rank 0 trains stage 2 and the baselines.
"""

from __future__ import annotations

import os
import random
import time
from pathlib import Path

import numpy as np
import torch

from export.augment import augmented_example
from export.config import StageConfig, TrainConfig, config_to_dict
from export.data import SampleStream, build_examples, collate, grid_of
from export.losses import detection_losses
from export.models import LifEncoder


def pick_device() -> torch.device:
    """CUDA (this rank's GPU under torchrun) when present, else the CPU."""
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return torch.device("cuda", local)
    return torch.device("cpu")


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return (torch.distributed.get_rank(), world) if world > 1 else (0, 1)


def save_checkpoint(path: Path, payload: dict) -> None:
    """Write atomically (a killed run never leaves a half-written checkpoint)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def resume(ckpt: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, device: torch.device) -> dict:
    """Load a run's checkpoint into model and optimiser if there is one; returns it ({} if none).

    A shipped (slim) checkpoint has no optimiser state (``lif.ship``): the run then continues from its weights
    and step with a fresh optimiser, so that a longer preset can start from the shipped weights."""
    if not ckpt.exists():
        return {}
    state = torch.load(ckpt, map_location=device, weights_only=False)
    model.load_state_dict(state["model"])
    if "opt" in state:
        opt.load_state_dict(state["opt"])
    return state


def optimise(opt: torch.optim.Optimizer, params, loss: torch.Tensor, max_grad_norm: float = 10.0) -> None:
    """One optimiser step of every training loop: zero the gradients, backpropagate, clip, step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    opt.step()


def seeded(seed: int) -> tuple[torch.device, np.random.Generator, random.Random]:
    """The device and the seeded generators of a training loop (torch's global seed set too)."""
    torch.manual_seed(seed)
    return pick_device(), np.random.default_rng(seed), random.Random(seed)


def lr_at(step: int, stage: StageConfig) -> float:
    """The learning rate of a stage at ``step``: a linear warm-up over the first 5 %, then a cosine to 0."""
    warm = max(1, stage.steps // 20)
    if step < warm:
        return stage.lr * (step + 1) / warm
    t = (step - warm) / max(1, stage.steps - warm)
    return stage.lr * 0.5 * (1.0 + np.cos(np.pi * t))


def train_stage1(cfg: TrainConfig, out_dir: Path, examples: list[dict] | None = None,
                 progress: bool = True, stream: SampleStream | None = None) -> Path:
    """Train the single-agent detector; returns the checkpoint path (resumes if one exists)."""
    from tqdm import tqdm

    rank, world = _dist()
    device = pick_device()
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = out_dir / "stage1.pt"
    torch.manual_seed(cfg.seed + rank)
    rng = random.Random(cfg.seed + rank)
    np_rng = np.random.default_rng(cfg.seed + rank)
    grid = grid_of(cfg.data)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    model = LifEncoder(cfg.model).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.stage1.lr, weight_decay=cfg.stage1.weight_decay)
    state = resume(ckpt, model, opt, device)
    start = int(state.get("step", 0))
    if "py_rng" in state:  # a shipped checkpoint has none (resume): its run continues on fresh draws
        rng.setstate(state["py_rng"])
        if "np_rng" in state:
            np_rng.bit_generator.state = state["np_rng"]
    if start >= cfg.stage1.steps:
        return ckpt
    if examples is None:  # callers that train stage 2 next pass their own list to reuse it
        examples = build_examples(cfg, "train", rank, world, progress=progress and rank == 0, stream=stream)
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    net.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.stage1.steps), desc="stage 1", unit="step", initial=start,
               total=cfg.stage1.steps, disable=not progress or rank != 0)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg.stage1)
        picked = rng.sample(examples, min(cfg.stage1.batch_size, len(examples)))
        batch = collate([augmented_example(e, cfg.stage1_augment, grid, np_rng) for e in picked], device)
        _, heat, reg, h2, r2 = net(batch["images"], batch["sample_grid"], batch["sample_count"])
        losses = detection_losses({"heatmap": heat, "reg": reg, "det2d_heat": h2, "det2d_reg": r2}, batch,
                                  cfg.stage1.neighbour_reg_weight)
        optimise(opt, model.parameters(), losses["total"])
        if step % cfg.stage1.log_every == 0:
            rate = (step + 1 - start) * cfg.stage1.batch_size * world / (time.perf_counter() - t0)
            bar.set_postfix(loss=f"{losses['total'].item():.3f}", bev=f"{losses['bev_heat'].item():.3f}",
                            dir=f"{losses['bev_dir'].item():.3f}", ex_s=f"{rate:.1f}")
        last = step + 1 == cfg.stage1.steps
        if rank == 0 and ((step + 1) % cfg.stage1.checkpoint_every == 0 or last):
            save_checkpoint(ckpt, {"stage": 1, "step": step + 1, "model": model.state_dict(),
                                   "opt": opt.state_dict(), "py_rng": rng.getstate(),
                                   "np_rng": np_rng.bit_generator.state,
                                   "config": config_to_dict(cfg), "seconds": time.perf_counter() - t0,
                                   "world_size": world})
    return ckpt
