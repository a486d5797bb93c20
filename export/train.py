"""``lif train``: stage 1 (single-agent detector) and stage 2 (LIF fusion) on UAV3D-format data.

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
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from edge.preprocess import slot_geometry
from export.augment import augmented_example
from export.config import DataConfig, StageConfig, TrainConfig, config_to_dict
from export.data import uav_example
from export.losses import detection_losses
from export.models import LifEncoder
from lifcore.bev_grid import BevGrid
from lifcore.bev_sampling import stack_slot_grids
from lifcore.uav3d.records import Sample

BATCH_KEYS_FLOAT = ("images", "heatmap", "bev_reg", "bev_mask", "det2d_heat",
                    "det2d_reg", "det2d_mask")
BATCH_KEYS_INT = ("bev_cells", "det2d_cells")
EXAMPLE_FORMAT = 2  # bump when an example's arrays change (2: 9 regression channels, gt_seen)

SampleStream = Callable[..., Iterator[Sample]]
"""What ``data.source = "stream"`` reads: ``stream(seed, scenes, n_frames, image_size, split=...)`` renders
synthetic keyframes. The simulator has one (``sim_link.synth.stream_samples``) and the command line passes it
in, so training never imports the simulator."""


def grid_of(cfg: DataConfig) -> BevGrid:
    """The BEV grid of a data config (UAV3D range, configurable cell)."""
    return BevGrid(cell_m=cfg.bev_cell_m)


def iter_samples(cfg: DataConfig, split: str, scenes: list[int] | None = None,
                 stream: SampleStream | None = None) -> Iterator[Sample]:
    """Samples of one split from the configured source (``scenes``: stream scene numbers to use)."""
    if cfg.source == "stream":
        if stream is None:
            raise ValueError('data.source = "stream" renders the synthetic world: pass stream= '
                             '(sim_link.synth.stream_samples), or set data.source = "disk"')
        n_frames = cfg.n_frames if split == "train" else cfg.eval_frames
        yield from stream(cfg.seed, scenes if scenes is not None else cfg.scenes, n_frames,
                                  (cfg.render_width_px, cfg.render_height_px), split=split)
    else:
        from lifcore.uav3d.reader import Uav3dDataset

        ds = Uav3dDataset(cfg.dataset_dir, split)
        names = None if scenes is None else {f"scene_{s:04d}" for s in scenes}
        for i in range(len(ds)):
            if names is None or ds._entries[i][1] in names:
                yield ds[i]


def split_scenes(cfg: DataConfig, split: str) -> list[int]:
    """Scene numbers of a split (disk: those in the folder).

    Stream: train keeps the train scenes among 0..scenes-1; val and test take the first
    ``eval_scenes`` numbers of their split (1, 3, 5, 21, ... for val), so the evaluation
    set does not shrink with a small training preset.
    """
    from lifcore.uav3d import layout

    if cfg.source == "stream":
        if split == "train":
            return [s for s in range(cfg.scenes) if layout.split_of_scene(s) == split]
        return layout.first_scenes_of_split(split, cfg.eval_scenes)
    from lifcore.uav3d.reader import Uav3dDataset

    return [layout.scene_number_of(n) for n in Uav3dDataset(cfg.dataset_dir, split).scene_names]


def _scene_examples(job: tuple[TrainConfig, str, int, SampleStream | None]) -> list[dict[str, np.ndarray]]:
    cfg, split, scene, stream = job
    grid = grid_of(cfg.data)
    wh = (cfg.model.image_width_px, cfg.model.image_height_px)
    out = []
    for sample in iter_samples(cfg.data, split, [scene], stream):
        for u, view in enumerate(sample.uavs):
            ex = uav_example(sample, u, grid, wh)
            ex["images"] = np.round(ex["images"] * 255.0).astype(np.uint8)  # compact: exact for uint8 input
            # what stage 2 needs to decode this frame's results without rendering it again
            ex["key"] = np.array([scene, sample.frame_index, u])
            cams = [cv.camera.resized(*wh) for cv in view.cameras]
            ex["cam_K"] = np.stack([c.K for c in cams])
            ex["cam_world_from_cam"] = np.stack([c.world_from_cam for c in cams])
            ex["origin_xy"] = view.ground_point_world[:2].copy()
            ex["gt_boxes_world"] = sample.boxes_world.copy()
            # the cars this UAV's cameras show (stage 1's clean targets, export.augment)
            ex["gt_seen"] = (sample.visible[:, u, :].any(axis=1) if sample.visible is not None
                             else np.ones(len(sample.boxes_world), bool))
            out.append(ex)
    return out


def build_examples(cfg: TrainConfig, split: str, rank: int = 0, world: int = 1, progress: bool = True,
                   stream: SampleStream | None = None) -> list[dict[str, np.ndarray]]:
    """Every (sample, UAV) example of a split as compact numpy arrays, scenes prepared in parallel."""
    import multiprocessing as mp

    from tqdm import tqdm

    jobs = [(cfg, split, s, stream) for s in split_scenes(cfg.data, split)]
    out: list[dict[str, np.ndarray]] = []
    bar = tqdm(total=len(jobs), desc=f"examples ({split})", unit="scene", disable=not progress)
    if cfg.data.workers > 1 and len(jobs) > 1:
        with mp.get_context("fork").Pool(min(cfg.data.workers, len(jobs))) as pool:
            for exs in pool.imap(_scene_examples, jobs):
                out.extend(exs)
                bar.update(1)
    else:
        for job in jobs:
            out.extend(_scene_examples(job))
            bar.update(1)
    bar.close()
    out = [e for k, e in enumerate(out) if k % world == rank]
    if not out:
        raise ValueError(f"no {split} examples: check data.scenes / data.dataset_dir")
    return out


def cached_examples(cfg: TrainConfig, split: str, cache_dir: Path | None, progress: bool = True,
                    stream: SampleStream | None = None) -> list[dict[str, np.ndarray]]:
    """:func:`build_examples`, kept in ``cache_dir`` under a key of everything they depend on.

    Examples depend only on the data config and the network's input size, so stage 1,
    stage 2 and the benchmark of one preset can share them (1.3 MB per UAV frame).
    """
    if cache_dir is None:
        return build_examples(cfg, split, progress=progress, stream=stream)
    import hashlib
    import json
    import pickle

    d = config_to_dict(cfg.data)
    for k in ("workers", "scenes", "eval_scenes") + (("eval_frames",) if split == "train" else ("n_frames",)):
        d.pop(k)  # the scene list below says which scenes; workers do not change the files
    key = json.dumps([EXAMPLE_FORMAT, d, cfg.model.image_width_px, cfg.model.image_height_px,
                      split_scenes(cfg.data, split)], sort_keys=True)
    path = Path(cache_dir) / f"examples_{split}_{hashlib.sha256(key.encode()).hexdigest()[:12]}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    out = build_examples(cfg, split, progress=progress, stream=stream)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL))
    os.replace(tmp, path)
    return out


def collate(examples: list[dict[str, np.ndarray]], device: torch.device) -> dict[str, torch.Tensor]:
    """Stack examples into a batch on ``device`` (uint8 images back to [0, 1]).

    Examples keep the per-camera sampling grids (``sample_grid`` (N, D·H, W, 2), ``sample_valid``);
    the batch holds the network's slot form (``sample_grid`` (B, S·D·H, W, 2), ``sample_count``),
    made by the same function the edge calls (:func:`edge.preprocess.slot_geometry`).
    """
    batch: dict[str, torch.Tensor] = {}
    slots = [slot_geometry(e["sample_grid"], e["sample_valid"], e["images"].shape[-2]) for e in examples]
    batch["sample_grid"] = torch.from_numpy(stack_slot_grids([g for g, _ in slots])).to(device)
    batch["sample_count"] = torch.from_numpy(np.stack([c for _, c in slots])).to(device)
    for key in BATCH_KEYS_FLOAT + BATCH_KEYS_INT:
        arr = np.stack([e[key] for e in examples])
        t = torch.from_numpy(arr)
        if key == "images":
            t = t.float() / 255.0
        batch[key] = t.to(device)
    return batch


def _device() -> torch.device:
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
    """Load a run's checkpoint into model and optimiser if there is one; returns it ({} if none)."""
    if not ckpt.exists():
        return {}
    state = torch.load(ckpt, map_location=device, weights_only=False)
    model.load_state_dict(state["model"])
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
    return _device(), np.random.default_rng(seed), random.Random(seed)


def _lr_at(step: int, stage: StageConfig) -> float:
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
    device = _device()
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
    if state:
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
            g["lr"] = _lr_at(step, cfg.stage1)
        picked = rng.sample(examples, min(cfg.stage1.batch_size, len(examples)))
        batch = collate([augmented_example(e, cfg.stage1_augment, grid, np_rng) for e in picked], device)
        _, heat, reg, h2, r2 = net(batch["images"], batch["sample_grid"], batch["sample_count"])
        losses = detection_losses({"heatmap": heat, "reg": reg, "det2d_heat": h2, "det2d_reg": r2}, batch)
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
