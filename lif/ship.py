"""Copy a finished run's weights into a shippable folder (no optimiser state, a few MB).

    python -m lif.ship --run runs/default --out export/weights/default [--table T.json]

Keeps ``config.toml``, ``timing.json`` and, per checkpoint, the model weights, the step,
the fusion flags and the training seconds; :mod:`lif.bench_methods` and the edge load
this folder. With ``--table`` (the JSON of ``python -m lif.bench_methods``) it also
writes ``MODEL_CARD.md`` from what the folder and the table hold.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import torch

KEEP = ("stage", "step", "model", "config", "seconds", "use_vpe", "use_bobev", "bobev_layout")
CHECKPOINTS = ("stage*.pt", "early.pt", "intermediate.pt")


def ship(run: Path, out: Path) -> list[Path]:
    """Write the slim checkpoints of ``run`` into ``out``; returns the files written."""
    ckpts = sorted(p for pattern in CHECKPOINTS for p in run.glob(pattern))
    if not (run / "stage1.pt").exists() or not (run / "config.toml").exists():
        raise FileNotFoundError(f"{run} has no stage1.pt / config.toml: train it with lif train first")
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "config.toml"]
    shutil.copyfile(run / "config.toml", written[0])
    if (run / "timing.json").exists():
        written.append(out / "timing.json")
        shutil.copyfile(run / "timing.json", written[-1])
    for c in ckpts:
        state = torch.load(c, map_location="cpu", weights_only=False)
        slim = {k: state[k] for k in KEEP if k in state}
        torch.save(slim, out / c.name)
        written.append(out / c.name)
    return written


def model_card(weights: Path, table: dict[str, dict[str, float]], reproduce: str, note: str = "") -> str:
    """MODEL_CARD.md text for a shipped folder: data, config, training, metrics, commands."""
    import json

    from export.config import load_config
    from export.data import split_scenes
    from lif.bench_methods import COLUMNS

    cfg = load_config(weights / "config.toml")
    ck = {p.stem: torch.load(p, map_location="cpu", weights_only=False)
          for p in sorted(q for pattern in CHECKPOINTS for q in weights.glob(pattern))}
    timing = json.loads((weights / "timing.json").read_text()) if (weights / "timing.json").exists() else {}
    d = cfg.data
    lines = [
        f"# Model card: LIF `{cfg.name}` weights",
        "",
        "Camera-only 3D car detection from one UAV's 5 cameras (stage 1) and its LIF fusion with",
        "what peers send (stage 2), trained here from scratch; no weights from any hub.",
        "",
        "## Files",
        "",
        "| file | what | parameters | steps | training loop (s) |",
        "|---|---|---|---|---|",
    ]
    what = {"stage1": "LifEncoder: backbone, 2D head, view transform, BEV encoder, single-agent head",
            "stage2": "LifFusion, LIF full (VPE + BoBEV)", "stage2_vpe": "LifFusion, VPE only",
            "stage2_bobev": "LifFusion, LIF base (BoBEV only)",
            "stage2_paper": "LifFusion, LIF full with the paper's 5-channel BoBEV (ablation)",
            "early": "LifEncoder, BEV part retrained on 25 cameras (Early fusion baseline)",
            "intermediate": "IntermediateFusion (max-merged peer F, trained block and head)"}
    for name, st in ck.items():
        n = sum(v.numel() for v in st["model"].values() if v.dtype.is_floating_point)
        lines.append(f"| `{name}.pt` | {what.get(name, name)} | {n:,} | {st['step']} | {st.get('seconds', 0):.0f} |")
    lines += [
        "",
        "## Data",
        "",
        f"The synthetic UAV3D-format world (`sim_link/world`), seed {d.seed}, rendered at "
        f"{d.render_width_px}x{d.render_height_px} and fed at {cfg.model.image_width_px}x{cfg.model.image_height_px}; "
        f"BEV ±102.4 m at {d.bev_cell_m} m. Train: {len(split_scenes(d, 'train'))} scenes x {d.n_frames} keyframes "
        f"x 5 UAVs. Val: scenes {', '.join(str(s) for s in split_scenes(d, 'val'))} x {d.eval_frames} keyframes, "
        "every UAV in turn as the ego. Cars only.",
        "",
        "## Training",
        "",
        f"`config.toml` (a copy of `export/configs/{cfg.name}.toml`). Stage 1: {cfg.stage1.steps} steps x batch "
        f"{cfg.stage1.batch_size}, AdamW lr {cfg.stage1.lr}, cosine. Stage 2: LIF full {cfg.stage2.steps} steps, "
        f"the ablations {cfg.stage2_steps('vpe')}, x batch {cfg.stage2.batch_size} on the cached stage-1 outputs of "
        "every train UAV; its inputs are what every UAV's node receives in a lockstep run of the nodes over them "
        "(`export.replay.received_pass`: requests, uncertainty-driven selection, the codec, signed links), each "
        f"packet lost with p = {cfg.augment.peer_dropout}, pose noise {cfg.augment.pose_noise_m} m / "
        f"{cfg.augment.pose_noise_deg} deg, a peer's previous keyframe's view with p = {cfg.augment.latency_prob}. "
        "Stage-1 augmentation: "
        f"{cfg.stage1_augment}. Baselines: Early fusion {cfg.baselines.early_steps} keyframes, Intermediate "
        f"{cfg.baselines.intermediate_steps} steps (`export/baselines.py`).",
    ]
    if note:
        lines += ["", note]
    if timing:
        phases = {k: v for k, v in timing.items() if k != "total_s"}
        lines += ["", f"Wall time on the 2-core CPU (`timing.json`): {sum(phases.values()) / 60:.1f} min in all — "
                  + ", ".join(f"{k.removesuffix('_s')} {v / 60:.1f} min" for k, v in phases.items()) + "."]
    lines += ["", "## Metrics (val, UAV3D protocol, mean over egos)", "",
              "| method | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for m, row in table.items():
        lines.append(f"| {m} | " + " | ".join(f"{row[c]:.0f}" if c == "bytes_per_agent_frame" else f"{row[c]:.3f}"
                                               for c in COLUMNS) + " |")
    lines += ["", "## Reproduce", "", "```bash", reproduce, "```", "",
              "## Limits", "",
              "Trained on the synthetic world only: expect a domain gap on the real UAV3D (retrain with",
              "`data.source = \"disk\"`). Cars only; no velocity or attributes.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--table", type=Path, help="bench_methods JSON: also write MODEL_CARD.md")
    ap.add_argument("--reproduce", default="lif train --config export/configs/default.toml --out runs/default\n"
                    "python -m lif.bench_methods --weights export/weights/default --json out/table.json",
                    help="the commands the card lists")
    ap.add_argument("--note", default="", help="what else the card must say about how this run was trained")
    a = ap.parse_args(argv)
    for p in ship(a.run, a.out):
        print(f"{p}  {p.stat().st_size / 1e6:.2f} MB")
    if a.table:
        import json

        card = a.out / "MODEL_CARD.md"
        card.write_text(model_card(a.out, json.loads(a.table.read_text()), a.reproduce, a.note), encoding="utf-8")
        print(card)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
