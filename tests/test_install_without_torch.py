"""The install: the drone install has no torch (the CLI, the data path and the edge must not import it), and
the project metadata installs without setuptools warnings."""

import subprocess
import sys

BLOCK_TORCH = "import sys; sys.modules['torch'] = None\n"


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK_TORCH + code], capture_output=True, text=True, timeout=120)


def test_lif_help_lists_subcommands_without_torch():
    r = _run("from lif.cli import main\nraise SystemExit(main(['--help']))")
    assert r.returncode == 0, r.stderr
    for name in ("data", "sim", "mavlink", "eval"):
        assert name in r.stdout


def test_core_data_and_edge_modules_import_without_torch():
    mods = ["lifcore.camera", "lifcore.carla", "lifcore.raster", "lifcore.box_coding", "lifcore.metrics.detection",
            "lifcore.mavlink.codec", "lifcore.mavlink.secure_link", "sim_link.synth", "sim_link.world.scene",
            "lifcore.uav3d.reader", "sim_link.replay.swarm", "sim_link.radio.emulator", "edge.pose.source",
            "edge.preprocess", "edge.results", "lif.data_cli", "lif.eval_cli", "edge.model_files",
            "edge.exchange", "edge.inbox", "edge.camera", "edge.config", "edge.checks", "edge.detector", "edge.node",
            "edge.run", "edge.swarm", "lif.edge_cli", "lif.bench_edge", "lif.bench", "lif.cross_arch",
            "export.onnx_export"]
    r = _run("import importlib\n" + "".join(f"importlib.import_module({m!r})\n" for m in mods))
    assert r.returncode == 0, r.stderr


def test_pyproject_metadata_applies_without_setuptools_deprecations(monkeypatch):
    """`pip install -e .` printed setuptools' banner for `license = { text = ... }`; the SPDX string form is quiet."""
    import warnings
    from pathlib import Path

    import pytest

    pyprojecttoml = pytest.importorskip("setuptools.config.pyprojecttoml")
    from setuptools.dist import Distribution

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)  # the package finder and the dynamic version are relative to the project
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        dist = pyprojecttoml.apply_configuration(Distribution(), root / "pyproject.toml")
    assert not [str(w.message)[:200] for w in seen if "eprecat" in w.category.__name__ + str(w.message)]
    assert getattr(dist.metadata, "license_expression", None) == "Apache-2.0"
