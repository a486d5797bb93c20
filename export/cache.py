"""The stage-1 cache: every UAV frame of a split after the frozen encoder, kept once and replayed.

Entry per (scene, frame, UAV): the ego's BEV features F (float16), its decoded boxes and projected
2D centres in the world frame (:class:`edge.results.FrameResults`), its stage-1 targets and the
keyframe's GT boxes. Stage 2 trains on it, and every benchmark replays it through the node's steps
(:mod:`export.replay`) as often as it needs, without running the encoder again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from edge.results import FrameResults, single_agent_results
from export.augment import Stage1Augment, augmented_example
from export.config import TrainConfig
from export.data import SampleStream, build_examples, collate, grid_of
from export.models import LifEncoder
from lifcore.boxes import YAW
from lifcore.camera import Camera
from lifcore.rotations import wrap_angle
from lifcore.uav3d.layout import scene_name

# the clean-target rule alone: no symmetry, no photometric jitter (nothing random is drawn)
CLEAN_TARGETS = Stage1Augment(bev_symmetries=False, brightness=0.0, contrast=0.0, colour=0.0,
                              visible_targets_only=True, unseen_ignored=True)


@dataclass
class CacheEntry:
    """Stage-1 outputs and targets of one UAV frame."""

    key: tuple[str, int, int]  # (scene name, frame index, uav index)
    origin_xy_world_m: np.ndarray
    bev_feat: np.ndarray  # (C, H, W) float16
    results: FrameResults
    targets: dict[str, np.ndarray]
    gt_boxes_world: np.ndarray


@torch.no_grad()
def build_cache(encoder: LifEncoder, cfg: TrainConfig, split: str, progress: bool = True,
                examples: list[dict] | None = None, batch_size: int = 4, stream: SampleStream | None = None) -> dict:
    """Run the frozen encoder over a split's examples: {(scene name, frame, uav): CacheEntry}.

    ``examples`` are stage 1's (:func:`export.data.build_examples`); built here if not given.
    """
    from tqdm import tqdm

    if examples is None:
        examples = build_examples(cfg, split, progress=progress, stream=stream)
    is_torch = isinstance(encoder, torch.nn.Module)  # or any callable with its signature (an ONNX session)
    device = next(encoder.parameters()).device if is_torch else torch.device("cpu")
    grid = grid_of(cfg.data)
    w, h = cfg.model.image_width_px, cfg.model.image_height_px
    if is_torch:
        encoder.eval()
    seen_any = seen_by_any(examples)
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
            targets = fused_targets(ex, seen_any[(scene, frame)] if cfg.augment.unseen_ignored else None, grid)
            cache[key] = CacheEntry(key, ex["origin_xy"], f[j].cpu().numpy().astype(np.float16), res, targets,
                                    ex["gt_boxes_world"])
    return cache


def seen_by_any(examples: list[dict]) -> dict[tuple[int, int], np.ndarray]:
    """{(scene, frame): (G,) bool}: the keyframe's cars that some UAV's cameras show (its ``gt_seen`` ORed)."""
    out: dict[tuple[int, int], np.ndarray] = {}
    for ex in examples:
        k = (int(ex["key"][0]), int(ex["key"][1]))
        seen = np.asarray(ex["gt_seen"], bool)
        out[k] = out[k] | seen if k in out else seen.copy()
    return out


def fused_targets(ex: dict, seen: np.ndarray | None, grid) -> dict[str, np.ndarray]:
    """The fused head's targets of one ego frame: every car in range (``seen`` None), or the cars ``seen`` marks
    (some UAV shows them) as positives and the rest as ``heat_ignore`` -- stage 1's clean-target rule
    (:func:`export.augment.augmented_example`) over the swarm's cameras instead of the ego's. Why: a car no
    camera of the swarm shows cannot be found from what the swarm shares; as a positive it teaches the head
    to fire on empty road, as background it punishes a lucky guess."""
    if seen is None:
        return {k: ex[k] for k in ("heatmap", "bev_cells", "bev_reg", "bev_mask")}
    out = augmented_example(dict(ex, gt_seen=seen), CLEAN_TARGETS, grid, np.random.default_rng(0))
    return {k: out[k] for k in ("heatmap", "bev_cells", "bev_reg", "bev_mask", "heat_ignore")}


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


