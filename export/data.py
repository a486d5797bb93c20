"""The training data pipeline: UAV3D-format samples -> (sample, UAV) examples -> batches.

    samples (:func:`iter_samples`: the streamed world or a dataset on disk, by :func:`split_scenes`)
    -> one example per (sample, UAV) (:func:`uav_example`: network inputs + targets)
    -> every example of a split (:func:`build_examples`, kept on disk by :func:`cached_examples`)
    -> a batch on a device (:func:`collate`)

Inputs go through the edge's own preprocessing (:mod:`edge.preprocess`) and targets
through the shared box coding (:mod:`lifcore.box_coding`), so training sees exactly
what the drone computes. The loop that consumes the batches is :mod:`export.train`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from edge.preprocess import frame_geometry, preprocess_images, slot_geometry
from edge.results import FEATURE_STRIDE
from export.config import DataConfig, TrainConfig, config_to_dict
from lifcore.bev_grid import BevGrid
from lifcore.bev_sampling import stack_slot_grids
from lifcore.box_coding import N_REG, encode_targets, encode_targets_2d
from lifcore.boxes import box_corners
from lifcore.camera import CAR_HEIGHT_PRIOR_M, in_image
from lifcore.uav3d import layout
from lifcore.uav3d.reader import Uav3dDataset
from lifcore.uav3d.records import Sample

F32 = NDArray[np.float32]

BATCH_KEYS_FLOAT = ("images", "heatmap", "bev_reg", "bev_mask", "det2d_heat",
                    "det2d_reg", "det2d_mask")
BATCH_KEYS_INT = ("bev_cells", "det2d_cells")
EXAMPLE_FORMAT = 2  # bump when an example's arrays change (2: 9 regression channels, gt_seen)

SampleStream = Callable[..., Iterator[Sample]]
"""What ``data.source = "stream"`` reads: ``stream(seed, scenes, n_frames, image_size, split=...)`` renders
synthetic keyframes. The simulator has one (``sim_link.synth.stream_samples``) and the command line passes it
in, so training never imports the simulator."""


@dataclass(frozen=True)
class TargetLimits:
    """Padding sizes of the per-example target lists (objects beyond are dropped)."""

    max_bev_objects: int = 256
    max_2d_objects: int = 96


def projected_2d_boxes(boxes_world: NDArray[np.float64], camera) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Roof-centre pixels (K, 2) and projected 2D extents (K, 2) of boxes in one camera.

    The roof centre is the box axis at CAR_HEIGHT_PRIOR_M — the point the projector
    recovers exactly. Extents come from the 8 corners (clipped to the image). Rows of
    boxes behind the camera get NaN.
    """
    roof = boxes_world[:, :3].copy()
    roof[:, 2] = CAR_HEIGHT_PRIOR_M
    uv, z = camera.project(roof)
    corners = box_corners(boxes_world) if len(boxes_world) else np.zeros((0, 8, 3))
    cuv, cz = camera.project(corners)
    ok = (z > 0) & np.all(cz > 0, axis=1)
    lo = np.clip(cuv.min(axis=1), [0, 0], [camera.width_px - 1, camera.height_px - 1])
    hi = np.clip(cuv.max(axis=1), [0, 0], [camera.width_px - 1, camera.height_px - 1])
    wh = np.maximum(hi - lo, 1.0)
    uv[~ok] = np.nan
    wh[~ok] = np.nan
    return uv, wh


def _pad(rows: NDArray, n: int, width: int, dtype) -> tuple[NDArray, NDArray[np.float32]]:
    out = np.zeros((n, width), dtype=dtype)
    mask = np.zeros(n, dtype=np.float32)
    k = min(n, len(rows))
    out[:k] = rows[:k]
    mask[:k] = 1.0
    return out, mask


def uav_example(
    sample: Sample,
    uav_index: int,
    grid: BevGrid,
    image_wh: tuple[int, int],
    limits: TargetLimits | None = None,
    with_images: bool = True,
) -> dict[str, np.ndarray]:
    """Arrays of one UAV frame (shapes in export.models), ready to be stacked into a batch."""
    lim = limits or TargetLimits()
    w, h = image_wh
    view = sample.uavs[uav_index]
    origin = view.ground_point_world[:2]
    g, valid, cams = frame_geometry([cv.camera for cv in view.cameras], grid, origin, w, h)
    ex: dict[str, np.ndarray] = {"sample_grid": g, "sample_valid": valid}
    if with_images:
        ex["images"] = preprocess_images([cv.image() for cv in view.cameras], w, h)

    boxes_bev, _ = sample.boxes_bev(uav_index, grid)
    heat, cells, reg = encode_targets(boxes_bev, grid)
    ex["heatmap"] = heat[None]
    ex["bev_cells"], ex["bev_mask"] = _pad(cells, lim.max_bev_objects, 2, np.int64)
    ex["bev_reg"], _ = _pad(reg, lim.max_bev_objects, N_REG, np.float32)

    fh, fw = h // FEATURE_STRIDE, w // FEATURE_STRIDE
    heats, cells2, regs2, masks2 = [], [], [], []
    for c, cam in enumerate(cams):
        uv, wh = projected_2d_boxes(sample.boxes_world, cam)
        if sample.visible is not None:
            keep = sample.visible[:, uav_index, c].copy()
        else:  # real data without per-camera visibility: in front and inside the image
            keep = in_image(np.nan_to_num(uv, nan=-1e9), np.where(np.isnan(uv[:, 0]), -1.0, 1.0), w, h)
        keep &= np.all(np.isfinite(uv), axis=1)
        hm2, cl2, rg2 = encode_targets_2d(uv[keep], wh[keep], (fh, fw), FEATURE_STRIDE)
        heats.append(hm2[None])
        c_pad, m_pad = _pad(cl2, lim.max_2d_objects, 2, np.int64)
        r_pad, _ = _pad(rg2, lim.max_2d_objects, 4, np.float32)
        cells2.append(c_pad)
        masks2.append(m_pad)
        regs2.append(r_pad)
    ex["det2d_heat"] = np.stack(heats)
    ex["det2d_cells"] = np.stack(cells2)
    ex["det2d_mask"] = np.stack(masks2)
    ex["det2d_reg"] = np.stack(regs2)
    return ex


# --- the pipeline: samples -> examples -> batches --------------------------------------------------------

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
        ds = Uav3dDataset(cfg.dataset_dir, split)
        names = None if scenes is None else {f"scene_{s:04d}" for s in scenes}
        for i in range(len(ds)):
            if names is None or ds.scene_name_of(i) in names:
                yield ds[i]


def split_scenes(cfg: DataConfig, split: str) -> list[int]:
    """Scene numbers of a split (disk: those in the folder).

    Stream: train keeps the train scenes among 0..scenes-1; val and test take the first
    ``eval_scenes`` numbers of their split (1, 3, 5, 21, ... for val), so the evaluation
    set does not shrink with a small training preset.
    """
    if cfg.source == "stream":
        if split == "train":
            return [s for s in range(cfg.scenes) if layout.split_of_scene(s) == split]
        return layout.first_scenes_of_split(split, cfg.eval_scenes)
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
    if all("heat_ignore" in e for e in examples):  # stage 1's ignored cars (export.augment)
        batch["heat_ignore"] = torch.from_numpy(np.stack([e["heat_ignore"] for e in examples])).to(device)
    return batch
