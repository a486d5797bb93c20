"""Detectors a node can run: the LIF ONNX pair, or any model that emits boxes, behind one interface.

A node needs two things of its detector (DESIGN §2 steps 3-7):

* ``perceive(images, cameras, origin)`` -> :class:`Perception`: its own boxes and projected 2D
  centres in the world frame (what it shares), the single-agent heatmap S (where it is
  uncertain), and whatever it keeps for fusion (the BEV features F);
* ``fuse(perception, peers)`` -> fused boxes in the world frame, from what its peers sent.

:class:`LifOnnxDetector` runs ``encoder.onnx`` and a ``fusion_*.onnx`` of ``lif export`` with
onnxruntime (FP32 or INT8 files alike); fusion writes the peers' boxes and centres into the
ego's grid with the training rasterisers (:func:`lifcore.raster.received_rasters`). Without a
fusion model it late-fuses instead. :class:`BoxDetectorAdapter` wraps any other detector that
returns boxes (a third-party 3D detector, a 2D detector whose boxes were lifted): its heatmap is
its own boxes rasterised, and it late-fuses what it receives. Peers cannot tell the kinds apart:
the wire carries only results, which is what lets a heterogeneous swarm fuse.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from edge.inbox import PeerData
from edge.model_files import ENCODER_INPUTS, FUSION_INPUTS, ModelFileError, read_metadata
from edge.preprocess import frame_slot_geometry, preprocess_images
from edge.results import FrameResults, Thresholds, decode_boxes_world, single_agent_results
from lifcore.bev_grid import BevGrid
from lifcore.box_coding import REG_CHANNELS
from lifcore.camera import Camera
from lifcore.merge import late_fusion
from lifcore.raster import rasterize_boxes, received_rasters

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Perception:
    """One UAV frame after its own detector (world frame ENU, metres)."""

    results: FrameResults
    origin_xy_world_m: F64  # the BEV frame's origin: the UAV's ground point
    bev_feat: NDArray[np.float32] | None = None  # (1, C, H, W) for the fusion model
    latency_ms: dict[str, float] = field(default_factory=dict)
    shared: FrameResults | None = None  # what the node answers with, when not ``results`` (see below)

    @property
    def shared_results(self) -> FrameResults:
        """The results this frame's answers draw from: ``results``, unless a detector shares something else
        (the benchmarks' condition of a peer whose pose is off or whose view is old)."""
        return self.results if self.shared is None else self.shared


@dataclass(frozen=True)
class Fused:
    """A node's fused output for one frame (world frame)."""

    boxes_world: F64  # (N, 7)
    scores: F64  # (N,)
    method: str  # "lif", "late" or "single" (nothing received)
    latency_ms: dict[str, float] = field(default_factory=dict)


class Detector(Protocol):
    """What a node needs of a detector (see the module docstring)."""

    name: str
    grid: BevGrid

    def perceive(self, images_bgr: Sequence[NDArray[np.uint8]], cameras: Sequence[Camera],
                 origin_xy_world_m: F64) -> Perception: ...

    def fuse(self, perception: Perception, peers: PeerData) -> Fused: ...


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def grid_from_metadata(meta: dict[str, Any]) -> BevGrid:
    """The BEV grid an exported model was trained on."""
    g = meta["bev_grid"]
    return BevGrid(g["x_min_m"], g["x_max_m"], g["y_min_m"], g["y_max_m"], g["cell_m"])


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)
RETAINED_HEAP_BYTES = 32 << 20  # glibc's largest mmap threshold on 64-bit


def retain_freed_memory() -> bool:
    """Keep the memory a frame's arrays free in the process heap, for the next frame's (glibc only).

    By default glibc gives every large array (> 128 KiB at first) its own ``mmap`` and returns it to the
    kernel when freed, so each frame pays page faults and zeroing for its few MiB of numpy temporaries
    again (on a loaded 2-core machine a third of the geometry step's time). With arrays up to 32 MiB
    from the heap and the heap not trimmed, a steady frame loop reuses the same pages. Process-wide and
    idempotent; returns False where there is no glibc (the node runs as before).
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, RETAINED_HEAP_BYTES)) and \
            bool(libc.mallopt(M_TRIM_THRESHOLD, 4 * RETAINED_HEAP_BYTES))
    except (OSError, AttributeError):
        return False


def ort_session(path: str | Path, threads: int = 2, spin: bool = False, optimized_path: str | Path | None = None
                ) -> Any:
    """An onnxruntime CPU session with ``threads`` intra-op threads (the node's compute budget).

    ``spin`` False stops the pool's threads from spinning after a run: a node interleaves the
    networks with numpy steps (geometry, decoding, rasterising) and the radio, and spinning
    threads would take the cores those need. ``optimized_path``: also write the graph as onnxruntime
    optimised it for this CPU (:mod:`lif.ort_graph` reads it).
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if optimized_path is not None:
        opts.optimized_model_filepath = str(optimized_path)
        opts.log_severity_level = 3  # not the warning that an NCHWc graph is specific to this CPU: it is the point
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _check_inputs(sess: Any, path: Path, expected: Sequence[str]) -> None:
    got = [i.name for i in sess.get_inputs()]
    if got != list(expected):
        raise ModelFileError(f"{path} has inputs {got}; this node feeds {list(expected)} "
                             "(re-export it with this version's `lif export`)")


def late_fused(perception: Perception, peers: PeerData, t0: float, method: str = "late") -> Fused:
    """Late fusion of the ego's boxes with the peers' (circle NMS); the single-agent result without peers."""
    r = perception.results
    if peers.empty:
        return Fused(r.boxes_world, r.box_scores, "single", {"fuse": _ms(t0)})
    b, s = late_fusion(r.boxes_world, r.box_scores, peers.boxes_world, peers.box_scores)
    return Fused(b, s, method, {"fuse": _ms(t0)})


# one network call: named float32 inputs -> the outputs in the export's order
Runner = Callable[[dict[str, NDArray[np.float32]]], Sequence[NDArray[np.float32]]]


def onnx_runner(sess: Any) -> Runner:
    """An onnxruntime session as a :data:`Runner`."""
    return lambda feeds: sess.run(None, feeds)


class LifDetector:
    """The LIF encoder and fusion networks behind :data:`Runner` callables, with every numpy step around them.

    ``meta`` is the encoder's export metadata (grid, input size, thresholds); ``fusion`` None means a
    node that late-fuses. The runners may be onnxruntime sessions (:class:`LifOnnxDetector`) or torch
    modules (the benchmark's eager baseline): everything else is this one implementation.
    """

    def __init__(self, meta: dict[str, Any], encoder: Runner, fusion: Runner | None, name: str,
                 bobev_layout: str = "offset") -> None:
        self.meta = meta
        self.bobev_layout = bobev_layout  # the fusion model's BoBEV input (its metadata's bobev_layout)
        self.grid = grid_from_metadata(meta)
        self.width_px, self.height_px = int(meta["image_width_px"]), int(meta["image_height_px"])
        self.n_cameras = int(meta["n_cameras"])
        self.thresholds = Thresholds(**meta["thresholds"])
        self.encoder = encoder
        self.fusion = fusion
        self.name = name
        # the encoder's image input, written in place every frame (the runners read it before perceive returns)
        self._images = np.empty((1, self.n_cameras, 3, self.height_px, self.width_px), dtype=np.float32)
        retain_freed_memory()

    def perceive(self, images_bgr: Sequence[NDArray[np.uint8]], cameras: Sequence[Camera],
                 origin_xy_world_m: F64) -> Perception:
        """Encoder and single-agent decode of one frame; cameras at the images' size, world_from_cam live."""
        if len(images_bgr) != self.n_cameras or len(cameras) != self.n_cameras:
            raise ValueError(f"{len(images_bgr)} images and {len(cameras)} cameras; the model takes "
                             f"{self.n_cameras} cameras")
        lat: dict[str, float] = {}
        t0 = time.perf_counter()
        preprocess_images(images_bgr, self.width_px, self.height_px, out=self._images[0])
        lat["images"] = _ms(t0)
        t0 = time.perf_counter()
        slot_grid, count, resized = frame_slot_geometry(cameras, self.grid, origin_xy_world_m, self.width_px,
                                                        self.height_px)
        lat["geometry"] = _ms(t0)
        t0 = time.perf_counter()
        f, heat, reg, h2, r2 = self.encoder({"images": self._images, "sample_grid": slot_grid[None],
                                             "sample_count": count[None]})
        lat["encoder"] = _ms(t0)
        t0 = time.perf_counter()
        res = single_agent_results(heat[0], reg[0], h2[0], r2[0], resized, self.grid, origin_xy_world_m,
                                   self.thresholds)
        lat["decode"] = _ms(t0)
        return Perception(res, np.asarray(origin_xy_world_m, np.float64)[:2].copy(), f, lat)

    def fuse(self, perception: Perception, peers: PeerData) -> Fused:
        """LIF fusion of what the peers sent (VPE + BoBEV rasters -> fusion model -> decode)."""
        t0 = time.perf_counter()
        if self.fusion is None or perception.bev_feat is None:
            return late_fused(perception, peers, t0)
        origin = perception.origin_xy_world_m
        vpe, bobev = received_rasters(peers.boxes_world, peers.box_scores, peers.centres_xy_world_m,
                                      peers.centre_confidences, origin, self.grid, self.bobev_layout)
        lat = {"rasterise": _ms(t0)}
        t0 = time.perf_counter()
        heat, reg = self.fusion({"bev_feat": perception.bev_feat, "vpe_map": vpe[None], "bobev": bobev[None]})
        lat["fusion"] = _ms(t0)
        t0 = time.perf_counter()
        boxes, scores = decode_boxes_world(heat[0, 0], reg[0], self.grid, origin, self.thresholds)
        lat["fused_decode"] = _ms(t0)
        return Fused(boxes, scores, "lif" if not peers.empty else "single", lat)


def load_models(model_dir: str | Path, encoder: str = "encoder.onnx", fusion: str = "fusion_full.onnx"
                ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Check and read the metadata of an encoder and a fusion model ("" = none) of one export.

    Raises :class:`~edge.model_files.ModelFileError` naming the file for a missing model, a
    wrong format version, a wrong role, or an encoder and fusion model of different grids.
    """
    d = Path(model_dir)
    enc_path = d / encoder
    meta = read_metadata(enc_path)
    if meta.get("role") != "encoder":
        raise ModelFileError(f"{enc_path} is a {meta.get('role')!r} model, not an encoder")
    if meta.get("reg_channels") != list(REG_CHANNELS):  # the box coding this node decodes with
        raise ModelFileError(f"{enc_path} has head channels {meta.get('reg_channels')}; this node decodes "
                             f"{list(REG_CHANNELS)} (re-export it with this version's `lif export`)")
    if not fusion:
        return meta, None
    fus_path = d / fusion
    fmeta = read_metadata(fus_path)
    if fmeta.get("role") != "fusion":
        raise ModelFileError(f"{fus_path} is a {fmeta.get('role')!r} model, not a fusion model")
    if fmeta["bev_grid"] != meta["bev_grid"]:
        raise ModelFileError(f"{fus_path} was trained on grid {fmeta['bev_grid']}, {enc_path} on "
                             f"{meta['bev_grid']}: export them from one run")
    return meta, fmeta


class LifOnnxDetector(LifDetector):
    """``encoder.onnx`` + a ``fusion_*.onnx`` (``fusion=""``: late fusion) of one ``lif export`` folder,
    run by onnxruntime with ``threads`` intra-op threads. Errors as :func:`load_models`."""

    def __init__(self, model_dir: str | Path, encoder: str = "encoder.onnx", fusion: str = "fusion_full.onnx",
                 threads: int = 2, name: str | None = None) -> None:
        meta, fmeta = load_models(model_dir, encoder, fusion)
        enc_sess = ort_session(Path(model_dir) / encoder, threads)
        _check_inputs(enc_sess, Path(model_dir) / encoder, ENCODER_INPUTS)
        fus_run = None
        if fmeta is not None:
            fus_sess = ort_session(Path(model_dir) / fusion, threads)
            _check_inputs(fus_sess, Path(model_dir) / fusion, FUSION_INPUTS)
            fus_run = onnx_runner(fus_sess)
        self.fusion_meta = fmeta
        variant = fmeta["variant"] if fmeta else "late"
        super().__init__(meta, onnx_runner(enc_sess), fus_run, name or f"lif-{variant}-{meta['precision']}",
                         bobev_layout=fmeta.get("bobev_layout", "offset") if fmeta else "offset")


def _no_encoder(feeds: dict[str, NDArray[np.float32]]) -> Sequence[NDArray[np.float32]]:
    raise RuntimeError("a RecordedDetector replays its encoder's outputs and runs no encoder")


class RecordedDetector(LifDetector):
    """A LIF detector whose encoder already ran: :meth:`perceive` replays recorded perceptions in order,
    and :meth:`fuse` is :class:`LifDetector`'s (the fusion runner, or late fusion without one).

    The benchmarks and stage 2 record the encoder once per split (the stage-1 cache) and then run the
    node's own steps over it as often as they need: the same node code whether the encoder is computed
    or replayed. A perception for another pose than the node's is an error (the replay is out of step).
    """

    def __init__(self, meta: dict[str, Any], perceptions: Iterable[Perception], fusion: Runner | None, name: str,
                 bobev_layout: str = "offset") -> None:
        super().__init__(meta, _no_encoder, fusion, name, bobev_layout)
        self._replay = iter(perceptions)

    def perceive(self, images_bgr: Sequence[NDArray[np.uint8]], cameras: Sequence[Camera],
                 origin_xy_world_m: F64) -> Perception:
        p = next(self._replay, None)
        if p is None:
            raise ValueError(f"{self.name}: no recorded frame left to replay")
        if not np.allclose(p.origin_xy_world_m, np.asarray(origin_xy_world_m, np.float64)[:2], atol=1e-6):
            raise ValueError(f"{self.name}: the recorded frame is at {p.origin_xy_world_m}, the node at "
                             f"{np.asarray(origin_xy_world_m)[:2]}: the replay is out of step")
        return p


# what a box-only detector returns for one frame: boxes (N, 7) world, scores (N,),
# projected 2D centres (K, 2) world and their confidences (K,) (may be empty)
BoxFn = Callable[[Sequence[NDArray[np.uint8]], Sequence[Camera], F64], tuple[F64, F64, F64, F64]]


class BoxDetectorAdapter:
    """Any detector that emits boxes, as a node's detector: it shares its boxes and late-fuses.

    ``detect(images_bgr, cameras, origin_xy_world_m)`` returns (boxes_world (N, 7), scores (N,),
    centres_xy_world_m (K, 2), centre_confidences (K,)). The heatmap S its requests are computed
    from is its boxes' anti-aliased footprints (the BoBEV score channel), so it asks its peers
    about everything it did not see.
    """

    def __init__(self, detect: BoxFn, grid: BevGrid, name: str = "boxes") -> None:
        self.detect = detect
        self.grid = grid
        self.name = name

    def perceive(self, images_bgr: Sequence[NDArray[np.uint8]], cameras: Sequence[Camera],
                 origin_xy_world_m: F64) -> Perception:
        t0 = time.perf_counter()
        boxes, scores, centres, confs = self.detect(images_bgr, cameras, origin_xy_world_m)
        lat = {"detector": _ms(t0)}
        origin = np.asarray(origin_xy_world_m, np.float64)[:2].copy()
        b = np.asarray(boxes, np.float64).reshape(-1, 7).copy()
        b[:, :2] -= origin
        heat = rasterize_boxes(b, scores, self.grid)[-1]
        res = FrameResults(np.asarray(boxes, np.float64).reshape(-1, 7), np.asarray(scores, np.float64).ravel(),
                           np.asarray(centres, np.float64).reshape(-1, 2), np.asarray(confs, np.float64).ravel(),
                           np.zeros(len(np.asarray(confs).ravel()), np.int64), heat.astype(np.float32))
        return Perception(res, origin, None, lat)

    def fuse(self, perception: Perception, peers: PeerData) -> Fused:
        return late_fused(perception, peers, time.perf_counter())


def encoder_boxes(detector: LifOnnxDetector) -> BoxFn:
    """A box-only view of a LIF encoder (its single-agent boxes and centres): a stand-in for a
    third-party 3D detector in the heterogeneous swarm, and the adapter's reference user."""
    def detect(images_bgr: Sequence[NDArray[np.uint8]], cameras: Sequence[Camera],
               origin_xy_world_m: F64) -> tuple[F64, F64, F64, F64]:
        r = detector.perceive(images_bgr, cameras, origin_xy_world_m).results
        return r.boxes_world, r.box_scores, r.centres_xy_world_m, r.centre_scores

    return detect
