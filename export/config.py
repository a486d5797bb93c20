"""Training configuration: TOML files under version control, loaded into typed objects.

Loaded by :mod:`lifcore.typed_toml` (the rules of the edge config too): unknown keys are errors
(a typo must not silently train the default), and so are values of the wrong type and NaN or
infinite numbers; every error is a :class:`TrainConfigError` naming the file and the dotted key.
``export/configs/default.toml`` is the shipped preset.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from export.augment import Stage1Augment
from export.models import ModelConfig
from lifcore.errors import LifError
from lifcore.typed_toml import load_typed


class TrainConfigError(LifError, ValueError):
    """An invalid training configuration: the message names the file and the dotted key."""


@dataclass(frozen=True)
class DataConfig:
    """Where training samples come from: the in-memory stream or a dataset on disk."""

    source: str = "stream"  # "stream" (render on the fly) or "disk" (a UAV3D-layout folder)
    dataset_dir: str = ""
    seed: int = 0
    scenes: int = 16  # stream: the train split is the train scenes among numbers 0..N-1
    eval_scenes: int = 10  # stream: val / test are the first N scenes of that split by UAV3D's pattern
    workers: int = 2  # processes rendering and preparing examples
    n_frames: int = 20  # train: keyframes per scene (few frames of many scenes = more diverse towns and light)
    eval_frames: int = 20  # val / test: keyframes per scene
    render_width_px: int = 400
    render_height_px: int = 225
    bev_cell_m: float = 1.6

    def __post_init__(self) -> None:
        if self.source not in ("stream", "disk"):
            raise ValueError(f"data.source must be 'stream' or 'disk', got {self.source!r}")
        if self.source == "disk" and not self.dataset_dir:
            raise ValueError("data.source = 'disk' needs data.dataset_dir")


@dataclass(frozen=True)
class StageConfig:
    """One optimisation stage."""

    steps: int = 1000
    batch_size: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    log_every: int = 20
    checkpoint_every: int = 200
    # the BEV regression trained at the 8 cells around each car's centre too, at this weight (0: the centre only;
    # export.losses.neighbour_targets)
    neighbour_reg_weight: float = 0.0
    # stage 2: the peer-box gate supervised toward whichever of the head's value and the peer's is closer to the
    # target, at this weight (0: trained only through the fused regression; export.losses.gate_loss)
    gate_weight: float = 0.0


@dataclass(frozen=True)
class FusionAugment:
    """Stage-2 augmentation of the peers' messages."""

    peer_dropout: float = 0.2
    pose_noise_m: float = 0.2
    pose_noise_deg: float = 0.2
    latency_prob: float = 0.2  # use the peer's previous frame instead of this one
    # the fused heads' targets (stage 2, Intermediate, Early): True: the cars some UAV's camera shows, the rest of
    # the cars in range ignored (neither positives nor background: export.cache.fused_targets); False: every car
    # in range. Off: on the shipped stage 1 it moved no row beyond a rerun's spread (README, "Results")
    unseen_ignored: bool = False


@dataclass(frozen=True)
class BaselineConfig:
    """The trained bounds of the results table (export.baselines); 0 steps = not trained."""

    early_steps: int = 400  # keyframes (25 cameras each, every UAV as the ego)
    intermediate_steps: int = 600  # batches of stage2.batch_size ego frames
    ablation_steps: int = 0  # stage-2 steps of the ablation variants (vpe, bobev, paper); 0 = stage2.steps


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``lif train`` needs."""

    name: str = "default"
    seed: int = 0
    threads: int = 0  # torch threads; 0 = torch's default
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    stage1: StageConfig = field(default_factory=StageConfig)
    stage2: StageConfig = field(default_factory=StageConfig)
    stage1_augment: Stage1Augment = field(default_factory=Stage1Augment)
    augment: FusionAugment = field(default_factory=FusionAugment)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)

    def stage2_steps(self, variant: str) -> int:
        """Steps of one fusion variant: LIF full gets ``stage2.steps``, the ablations ``baselines.ablation_steps``."""
        if variant == "full" or self.baselines.ablation_steps <= 0:
            return self.stage2.steps
        return self.baselines.ablation_steps


def load_config(path: str | Path) -> TrainConfig:
    """Read a TOML file into a :class:`TrainConfig`; TrainConfigError naming the file and the key."""
    return load_typed(TrainConfig, path, TrainConfigError)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict of a config (for checkpoints and model cards)."""
    return dataclasses.asdict(cfg)
