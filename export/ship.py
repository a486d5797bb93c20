"""Copy a finished run's weights into a shippable folder (no optimiser state, a few MB).

    python -m export.ship --run runs/default --out export/weights/default

Keeps ``config.toml`` and, per checkpoint, the model weights, the step, the fusion flags
and the training seconds; :mod:`export.bench_methods` and the edge load this folder.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import torch

KEEP = ("stage", "step", "model", "config", "seconds", "use_vpe", "use_bobev")


def ship(run: Path, out: Path) -> list[Path]:
    """Write the slim checkpoints of ``run`` into ``out``; returns the files written."""
    ckpts = sorted(run.glob("stage*.pt"))
    if not (run / "stage1.pt").exists() or not (run / "config.toml").exists():
        raise FileNotFoundError(f"{run} has no stage1.pt / config.toml: train it with lif train first")
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "config.toml"]
    shutil.copyfile(run / "config.toml", written[0])
    for c in ckpts:
        state = torch.load(c, map_location="cpu", weights_only=False)
        slim = {k: state[k] for k in KEEP if k in state}
        torch.save(slim, out / c.name)
        written.append(out / c.name)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    for p in ship(a.run, a.out):
        print(f"{p}  {p.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
