"""Torch eager :data:`edge.detector.Runner` callables: the shipped torch modules behind the edge's network interface.

    det = torch_detector("export/weights/default", "edge/models/default", threads=2)
    perception = det.perceive(images_bgr, cameras, origin_xy_world_m)   # the same numpy code as onnxruntime

:class:`~edge.detector.LifDetector` does every numpy step around two network calls; here those calls
are the torch modules of :func:`export.onnx_export.load_run` (eager, ``torch.inference_mode``,
float32 numpy in, float32 numpy out), so ``lif bench edge`` compares torch and onnxruntime on
exactly the same pre- and post-processing. This module imports torch: import it only where torch
is installed (the edge install has none).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from edge.detector import LifDetector, grid_from_metadata
from edge.model_files import ENCODER_FILE, ENCODER_INPUTS, FUSION_INPUTS, read_metadata
from export.data import grid_of
from export.onnx_export import load_run


class TorchRunner:
    """One torch module as a :data:`~edge.detector.Runner`: named float32 arrays in, its outputs as numpy.

    ``input_names`` is the order of the module's ``forward`` arguments (the export's input names,
    :data:`~edge.model_files.ENCODER_INPUTS` or :data:`~edge.model_files.FUSION_INPUTS`). The module is
    put in eval mode; outputs share memory with torch's tensors (copy them to keep them past the next call).
    """

    def __init__(self, module: torch.nn.Module, input_names: Sequence[str]) -> None:
        self.module = module.eval()
        self.input_names = tuple(input_names)

    def __call__(self, feeds: dict[str, NDArray[np.float32]]) -> list[NDArray[np.float32]]:
        if set(feeds) != set(self.input_names):
            raise ValueError(f"feeds {sorted(feeds)}; this module takes {list(self.input_names)}")
        args = [torch.from_numpy(np.ascontiguousarray(feeds[n], dtype=np.float32)) for n in self.input_names]
        with torch.inference_mode():
            outs = self.module(*args)
        return [o.numpy() for o in outs]


def set_threads(threads: int) -> None:
    """Give torch ``threads`` intra-op threads and one inter-op thread (the node's compute budget, as onnxruntime's)."""
    torch.set_num_threads(max(1, int(threads)))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only settable before torch's first parallel work; keep what it has
        pass


def torch_detector(weights: str | Path, model_dir: str | Path, threads: int = 2, variant: str = "full",
                   name: str | None = None) -> LifDetector:
    """The torch eager LIF detector of a run folder: its encoder and ``variant`` fusion module.

    ``model_dir``'s ``encoder.onnx`` supplies the metadata (grid, input size, thresholds) so the numpy
    steps are configured exactly as for onnxruntime. Raises FileNotFoundError for a missing weights folder,
    checkpoint or fusion variant, :class:`~edge.model_files.ModelFileError` for a bad encoder file, and
    ValueError when the weights and the ONNX models are not of one run (grid, image size or cameras differ).
    """
    meta: dict[str, Any] = read_metadata(Path(model_dir) / ENCODER_FILE)
    run = load_run(weights)
    if variant not in run.fusions:
        raise FileNotFoundError(f"{weights} has no {variant!r} fusion checkpoint (it holds {sorted(run.fusions)})")
    m = run.cfg.model
    ours = (grid_of(run.cfg.data), m.image_width_px, m.image_height_px, m.n_cameras)
    theirs = (grid_from_metadata(meta), int(meta["image_width_px"]), int(meta["image_height_px"]),
              int(meta["n_cameras"]))
    if ours != theirs:
        raise ValueError(f"{weights} (grid, width, height, cameras = {ours}) and {model_dir} ({theirs}) are not "
                         "of one run: export the models from these weights")
    set_threads(threads)
    return LifDetector(meta, TorchRunner(run.encoder, ENCODER_INPUTS), TorchRunner(run.fusions[variant], FUSION_INPUTS),
                       name or f"lif-{variant}-torch", bobev_layout=run.fusions[variant].bobev_layout)
