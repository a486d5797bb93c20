"""``lif train``: train the LIF models from a config file (needs the [train] extra).

    lif train --config export/configs/default.toml --out runs/default [--stage 1|2|all]
              [--variants full,vpe,bobev] [--cache DIR]

Checkpoints go to ``OUT/stage1.pt`` and, per fusion variant, ``OUT/stage2.pt`` (LIF full),
``OUT/stage2_vpe.pt`` (VPE only), ``OUT/stage2_bobev.pt`` (LIF base); rerunning resumes.
Wall time per phase goes to ``OUT/timing.json``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from lif.errors import CliError

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "default.toml"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="TOML config (default: the shipped preset)")
    parser.add_argument("--out", type=Path, required=True, help="run folder for checkpoints")
    parser.add_argument("--stage", choices=("1", "2", "all"), default="all")
    parser.add_argument("--variants", default="full,vpe,bobev,paper",
                        help="fusion variants of stage 2: full (LIF full), vpe (VPE only), bobev (LIF base), "
                             "paper (LIF full with the paper's 5-channel BoBEV)")
    parser.add_argument("--cache", type=Path, help="keep the rendered training examples here (~1.3 GB)")
    parser.set_defaults(func=_cmd_train)


def _finished(ckpt: Path, steps: int) -> bool:
    import torch

    return ckpt.exists() and int(torch.load(ckpt, map_location="cpu", weights_only=False)["step"]) >= steps


def _cmd_train(args: argparse.Namespace) -> int:
    try:
        import torch
    except ImportError:
        raise CliError("lif train needs PyTorch: pip install -e '.[train]'") from None
    import json
    import time

    from export.baselines import EARLY_CKPT, INTERMEDIATE_CKPT, train_early, train_intermediate
    from export.cache import build_cache
    from export.config import TrainConfigError, load_config
    from export.data import cached_examples
    from export.models import FUSION_VARIANTS, LifEncoder
    from export.stage2 import train_stage2
    from export.train import train_stage1
    from sim_link.synth import stream_samples

    try:
        cfg = load_config(args.config)
    except TrainConfigError as exc:
        raise CliError(str(exc)) from exc

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = sorted(set(variants) - set(FUSION_VARIANTS))
    if bad:
        raise CliError(f"unknown fusion variant(s) {', '.join(bad)}; choose from {', '.join(FUSION_VARIANTS)}")
    # under torchrun every rank trains stage 1 (data-parallel); rank 0 alone writes files and trains the rest
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    args.out.mkdir(parents=True, exist_ok=True)
    if rank == 0:
        (args.out / "config.toml").write_text(args.config.read_text(encoding="utf-8"), encoding="utf-8")
    ckpt1 = args.out / "stage1.pt"
    if args.stage == "2" and not ckpt1.exists():
        raise CliError(f"stage 2 needs the stage-1 checkpoint {ckpt1}: run --stage 1 first")
    todo2 = [v for v in variants if args.stage in ("2", "all")
             and not _finished(args.out / f"{FUSION_VARIANTS[v].checkpoint}.pt", cfg.stage2_steps(v))]
    b = cfg.baselines
    todo_early = args.stage in ("2", "all") and b.early_steps > 0 and not _finished(args.out / EARLY_CKPT,
                                                                                     b.early_steps)
    todo_inter = args.stage in ("2", "all") and b.intermediate_steps > 0 and not _finished(
        args.out / INTERMEDIATE_CKPT, b.intermediate_steps)
    need = (args.stage in ("1", "all") and not _finished(ckpt1, cfg.stage1.steps)) or bool(todo2) or todo_early \
        or todo_inter
    timing_path = args.out / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else {}

    def lap(name: str, t0: float) -> None:  # wall seconds per phase, summed over resumed runs
        timing[name] = timing.get(name, 0.0) + time.perf_counter() - t0
        if rank == 0:
            timing_path.write_text(json.dumps(timing, indent=2))

    t = time.perf_counter()
    # rendered once, for both stages
    examples = cached_examples(cfg, "train", args.cache, stream=stream_samples) if need else None
    if need:
        lap("examples_s", t)
    if args.stage in ("1", "all"):
        t = time.perf_counter()
        done_before = _finished(ckpt1, cfg.stage1.steps)
        ckpt1 = train_stage1(cfg, args.out, examples=examples)
        if not done_before:
            lap("stage1_s", t)
        print(f"stage 1: {ckpt1}")
    if world > 1:  # stage 2 and the baselines train on rank 0 (they are short and read one shared cache)
        if torch.distributed.is_initialized():
            torch.distributed.barrier()
            torch.distributed.destroy_process_group()
        if rank != 0:
            return 0
    if todo_early:
        t = time.perf_counter()
        print(f"early fusion: {train_early(cfg, args.out, ckpt1, examples, b.early_steps)}")
        lap("early_s", t)
    if todo2 or todo_inter:
        t = time.perf_counter()
        enc = LifEncoder(cfg.model)
        enc.load_state_dict(torch.load(ckpt1, map_location="cpu", weights_only=False)["model"])
        cache = build_cache(enc, cfg, "train", examples=examples)  # shared by every variant
        del examples
        lap("stage2_cache_s", t)
        for v in todo2:
            t = time.perf_counter()
            print(f"stage 2 ({v}): {train_stage2(cfg, args.out, ckpt1, v, cache=cache)}")
            lap(f"stage2_{v}_s", t)
        if todo_inter:
            t = time.perf_counter()
            print(f"intermediate: {train_intermediate(cfg, args.out, ckpt1, cache, b.intermediate_steps)}")
            lap("intermediate_s", t)
    timing["total_s"] = sum(v for k, v in timing.items() if k != "total_s")
    if rank == 0:
        timing_path.write_text(json.dumps(timing, indent=2))
    return 0
