"""Data-parallel training as a user with several GPUs or machines runs it: torchrun, 2 processes (gloo, CPU)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="needs the [train] extra")

ROOT = Path(__file__).resolve().parents[1]


def _torchrun(cfg: Path, out: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "lif.cli",
           "train", "--config", str(cfg), "--out", str(out), "--stage", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_torchrun_two_processes_trains_stage1_and_resumes(tmp_path):
    tiny = (ROOT / "export/configs/tiny.toml").read_text()
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny)
    out = tmp_path / "run"
    r = _torchrun(cfg, out)
    assert r.returncode == 0, r.stderr[-3000:]
    first = torch.load(out / "stage1.pt", weights_only=False)
    assert first["step"] == 3 and first["world_size"] == 2
    # more steps in the same folder: both ranks resume from step 3 and go on to 5
    cfg.write_text(tiny.replace("[stage1]\nsteps = 3", "[stage1]\nsteps = 5"))
    r = _torchrun(cfg, out)
    assert r.returncode == 0, r.stderr[-3000:]
    again = torch.load(out / "stage1.pt", weights_only=False)
    assert again["step"] == 5 and again["world_size"] == 2
    assert any(not torch.equal(again["model"][k], v) for k, v in first["model"].items())
