"""``lif bench edge``: the edge runtime benchmark -- one UAV's full LIF frame per backend, as a table.

    lif bench edge [--models edge/models/default] [--weights export/weights/default]
                   [--dataset data/val10 --split val] [--frames 30] [--warmup 3] [--threads 2]
                   [--backends ort-fp32,ort-int8,torch] [--busy-cores 0] [--json FILE]

What one iteration measures: the ego's node (UAV 0 of one keyframe of 5 UAVs, an :class:`~edge.node.EdgeNode`
in a :class:`~edge.swarm.Lockstep` with the other four) through its steps -- ``perceive`` (image resize,
sampling geometry, encoder, decode and 2D projection, then its request built, signed and sent), ``receive``
(verifying and decoding the peers' signed requests and answers), ``select`` (its answer to their requests
under the budget, encoded, signed, sent) and ``finish`` (VPE + BoBEV rasters, the fusion network, decode,
the report to the ground station). Only the ego's calls are timed. The peers' nodes replay their FP32 ONNX
detections of that keyframe (:class:`~edge.detector.RecordedDetector`), so every backend receives the
same peer data through the real message path.

Backends (the same :class:`~edge.detector.LifDetector` numpy code; only the two network runners differ):
``ort-fp32`` (``encoder.onnx`` + ``fusion_full.onnx``), ``ort-int8`` (their ``_int8`` files), ``torch``
(the run folder's eager modules, :mod:`export.torch_runner`; needs torch). Each backend runs in its own
subprocess (``python -m lif.bench_edge --worker``), so its peak RSS (:func:`peak_rss_mib`) is its own. Latencies are
wall-clock milliseconds (``time.perf_counter``): median, 90th percentile and minimum over ``--frames``
iterations after ``--warmup``; Hz = 1000 / median frame ms. Each row also says how many cores other
processes kept busy while it was measured (from /proc/stat, ``others_cores``): on a shared machine that, not
the backend, can double a row's times (torch's OpenMP spin-waiting suffers most; ``OMP_WAIT_POLICY=PASSIVE``
is passed through to the workers and recorded).

``--busy-cores N`` measures under a known load instead: the worker starts N processes that each spin one
core (:class:`BusyCores`, a Python busy loop) after loading its backend and before the warm-up, and stops
them after the last frame -- the node sharing its cores with another process, as in the demo's 5 nodes on
2 cores. Their CPU is read from /proc/PID/stat and reported apart (``busy_cores``: the load that was added,
about N); ``others_cores`` never counts it, so it still shows only load nobody asked for.

Model cost is counted from the FP32 ONNX graphs at the frame's real input shapes (:func:`graph_gflop`);
achieved GFLOP/s = (encoder + fusion GFLOP) / (encoder + fusion median seconds), beside DESIGN §7's
~240 GFLOP/s fp32 matrix-product peak of the 2-core reference machine. This module does not import torch.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import itertools
import json
import os
import resource
import select
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.camera import CameraFrame
from edge.detector import LifDetector, LifOnnxDetector, Perception, RecordedDetector
from edge.exchange import ExchangeConfig
from edge.model_files import ENCODER_FILE, fusion_file, int8_file
from edge.node import frame_cameras
from edge.preprocess import frame_slot_geometry
from edge.results import FrameResults
from edge.swarm import Lockstep, SwarmFrame

F64 = NDArray[np.float64]

REPO = Path(__file__).resolve().parent.parent
DEFAULT_MODELS = REPO / "edge" / "models" / "default"
DEFAULT_WEIGHTS = REPO / "export" / "weights" / "default"
BACKENDS = ("ort-fp32", "ort-int8", "torch")
FUSION_VARIANT = "full"
ORT_FILES = {"ort-fp32": (ENCODER_FILE, fusion_file(FUSION_VARIANT)),
             "ort-int8": (int8_file(ENCODER_FILE), int8_file(fusion_file(FUSION_VARIANT)))}
# per-stage latency keys, in frame order (LifDetector.perceive, then the exchange, then LifDetector.fuse)
STAGES = ("images", "geometry", "encoder", "decode", "request", "receive", "select", "rasterise", "fusion",
          "fused_decode")
FRAME = "frame"  # the whole UAV frame, cameras to fused boxes
PEAK_GFLOPS_FP32 = 240.0  # DESIGN §7: torch fp32 matmul on the reference machine's 2 cores, GFLOP/s
TARGET_HZ = 10.0  # DESIGN §7: a full UAV frame at >= 10 Hz on 2 CPU cores
EGO = 0  # the measured UAV; the others are its peers
SYNTH_SEED, SYNTH_SCENE, SYNTH_SIZE_PX = 0, 1, (400, 225)  # the default keyframe: val scene 1, frame 0
TORCH_MISSING = "torch not installed"
# environment that changes how the thread pools behave (OMP_WAIT_POLICY=PASSIVE stops OpenMP's spin-waiting,
# which costs torch most when other work shares the cores); recorded with the machine
THREAD_ENV = ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME", "MKL_NUM_THREADS",
              "OPENBLAS_NUM_THREADS")
# one busy core (--busy-cores): says it is spinning (one byte), then never sleeps or does I/O again
SPIN = "import sys; sys.stdout.write('.'); sys.stdout.flush()\nwhile True: pass"
SPIN_START_S = 60.0  # an interpreter's start on a loaded machine; a spinner not spinning by then is an error


# --- inputs --------------------------------------------------------------------------------------------------------

def frame_of_sample(sample: Any, uav_index: int) -> CameraFrame:
    """One UAV of a :class:`~lifcore.uav3d.records.Sample` as the camera frame the node receives
    (as :meth:`edge.camera.ReplayCameraSource.frames_for_index` builds it; K at the images' size)."""
    from lifcore.transforms import invert_transform

    uav = sample.uavs[uav_index]
    body_from_world = invert_transform(uav.world_from_body)
    images, Ks, mounts = [], [], []
    for view in uav.cameras:
        img = view.image()
        h, w = img.shape[:2]
        cam = view.camera if (w, h) == (view.camera.width_px, view.camera.height_px) else view.camera.resized(w, h)
        images.append(img)
        Ks.append(cam.K)
        mounts.append(body_from_world @ cam.world_from_cam)
    return CameraFrame(int(sample.timestamp_us), int(sample.frame_index), tuple(images), np.stack(Ks),
                       np.stack(mounts), f"synth:{sample.scene_name}:uav{uav_index}",
                       np.array(uav.world_from_body, dtype=np.float64))


def synthetic_frames(seed: int = SYNTH_SEED, scene: int = SYNTH_SCENE,
                     size_px: tuple[int, int] = SYNTH_SIZE_PX) -> tuple[list[CameraFrame], dict[str, Any]]:
    """Every UAV's frame of the first keyframe of a streamed synthetic scene (no data on disk needed)."""
    from sim_link.synth import stream_samples

    sample = next(stream_samples(seed, [scene], 1, size_px))
    frames = [frame_of_sample(sample, u) for u in range(len(sample.uavs))]
    return frames, {"source": "synthetic", "seed": seed, "scene": sample.scene_name,
                    "frame_index": int(sample.frame_index), "render_size_px": list(size_px)}


def dataset_frames(dataset: str | Path, split: str) -> tuple[list[CameraFrame], dict[str, Any]]:
    """Every UAV's frame of the first keyframe of the first scene of a UAV3D-format split.

    Raises :class:`~edge.camera.CameraSourceError` for a missing dataset, split or scene.
    """
    from edge.camera import ReplayCameraSource
    from lifcore.uav3d.reader import Uav3dDataset

    try:
        ds = Uav3dDataset(dataset, split)
    except (FileNotFoundError, ValueError) as exc:
        from edge.camera import CameraSourceError

        raise CameraSourceError(f"dataset {dataset} ({split}): {exc}") from None
    scene = ds.scene_names[0]
    first = ReplayCameraSource(dataset, split, scene, 0)
    k = first.frame_indices[0]
    n_uavs = len(first.sample(k).uavs)
    frames = [first.frames_for_index(k)] + [ReplayCameraSource(dataset, split, scene, u).frames_for_index(k)
                                            for u in range(1, n_uavs)]
    return frames, {"source": "dataset", "dataset": str(dataset), "split": split, "scene": scene, "frame_index": k}


def _pose(frame: CameraFrame) -> F64:
    if frame.gt_world_from_body is None:
        raise ValueError(f"{frame.source} has no pose")
    return np.asarray(frame.gt_world_from_body, dtype=np.float64)


def prepare_inputs(frames: Sequence[CameraFrame], model_dir: str | Path, threads: int) -> dict[str, np.ndarray]:
    """The arrays every worker reads: the ego's frame, and every peer's FP32 detections and pose.

    Runs the FP32 ONNX detector once on every UAV; in :func:`measure` the peers' nodes replay those
    detections (:class:`~edge.detector.RecordedDetector`) so the ego's node hears their requests and
    answers, exactly as in a swarm. Raises ValueError for fewer than 2 UAVs.
    """
    if len(frames) < 2:
        raise ValueError(f"the keyframe has {len(frames)} UAV(s); the benchmark needs an ego and a peer")
    det = LifOnnxDetector(model_dir, *ORT_FILES["ort-fp32"], threads=threads)
    ego_frame = frames[EGO]
    out: dict[str, np.ndarray] = {
        "images": np.stack(ego_frame.images_bgr), "K": ego_frame.K, "body_from_cam": ego_frame.body_from_cam,
        "world_from_body": _pose(ego_frame), "t_capture_us": np.array(ego_frame.t_capture_us, np.int64),
        "peers": np.array([u for u in range(len(frames)) if u != EGO], np.int64)}
    for u, f in enumerate(frames):
        if u == EGO:
            continue
        pose = _pose(f)
        r = det.perceive(f.images_bgr, frame_cameras(f, pose), pose[:2, 3]).results
        out.update({f"peer{u}_world_from_body": pose, f"peer{u}_boxes_world": r.boxes_world,
                    f"peer{u}_box_scores": r.box_scores, f"peer{u}_centres_xy_world_m": r.centres_xy_world_m,
                    f"peer{u}_centre_scores": r.centre_scores, f"peer{u}_centre_camera": r.centre_camera,
                    f"peer{u}_heatmap": r.heatmap})
    return out


def peer_detectors(inputs: dict[str, np.ndarray], meta: dict[str, Any]) -> list[tuple[RecordedDetector, F64]]:
    """Every peer's node detector (its recorded FP32 detections, replayed every frame) and its pose."""
    out = []
    for u in inputs["peers"].tolist():
        pose = np.asarray(inputs[f"peer{u}_world_from_body"], np.float64)
        r = FrameResults(*(inputs[f"peer{u}_{k}"] for k in ("boxes_world", "box_scores", "centres_xy_world_m",
                                                            "centre_scores", "centre_camera", "heatmap")))
        perception = Perception(r, pose[:2, 3].copy())
        out.append((RecordedDetector(meta, itertools.repeat(perception), None, f"peer{u}"), pose))
    return out


def slot_rows(inputs: dict[str, np.ndarray], meta: dict[str, Any]) -> int:
    """The encoder's ``sample_grid`` rows (S·D·H) for the ego's frame: the dynamic axis of its input."""
    from edge.detector import grid_from_metadata

    frame = _frame_from_inputs(inputs)
    w, h = int(meta["image_width_px"]), int(meta["image_height_px"])
    pose = inputs["world_from_body"]
    grid, _, _ = frame_slot_geometry(frame_cameras(frame, pose), grid_from_metadata(meta), pose[:2, 3], w, h)
    return int(grid.shape[0])


def _frame_from_inputs(inputs: dict[str, np.ndarray]) -> CameraFrame:
    return CameraFrame(int(inputs["t_capture_us"]), 0, tuple(np.asarray(inputs["images"])), inputs["K"],
                       inputs["body_from_cam"], "bench", inputs["world_from_body"])


# --- model cost ----------------------------------------------------------------------------------------------------

def graph_gflop(path: str | Path, input_shapes: dict[str, Sequence[int]] | None = None) -> dict[str, Any]:
    """GFLOP (1e9 floating-point operations) of one run of an ONNX graph at the given input shapes.

    ``input_shapes`` fixes graph inputs (e.g. the dynamic ``slot_rows`` axis of ``sample_grid``) before
    ``onnx.shape_inference``. Counted, a multiply-add as 2 FLOP: Conv 2·N·Cout·Hout·Wout·(Cin/group)·kh·kw
    (bias ignored), GridSample 8·N·C·Hout·Wout (4 bilinear taps, one multiply-add each), MatMul 2·|Y|·K,
    Gemm 2·M·N·K. Ignored (memory-bound, a small share here): element-wise ops (Relu, Add, Mul, Sigmoid,
    Div, Clip), Resize, Pad, ReduceSum, reshapes/transposes/concats, and Quantize/DequantizeLinear.
    Returns {"gflop": total, "by_op": {op: gflop}, "nodes": counted nodes}. Raises ValueError when a
    counted node's shapes cannot be inferred.
    """
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    for inp in model.graph.input:
        if input_shapes and inp.name in input_shapes:
            dims = inp.type.tensor_type.shape.dim
            want = list(input_shapes[inp.name])
            if len(dims) != len(want):
                raise ValueError(f"{path}: input {inp.name} has {len(dims)} axes, got shape {want}")
            for d, v in zip(dims, want, strict=True):
                d.Clear()
                d.dim_value = int(v)
    model = onnx.shape_inference.infer_shapes(model, strict_mode=True)
    shapes: dict[str, tuple[int, ...] | None] = {}
    for vi in [*model.graph.input, *model.graph.value_info, *model.graph.output]:
        dims = vi.type.tensor_type.shape.dim
        shapes[vi.name] = tuple(d.dim_value for d in dims) if all(d.HasField("dim_value") for d in dims) else None
    for t in model.graph.initializer:
        shapes[t.name] = tuple(t.dims)
    for n in model.graph.node:
        if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
            shapes[n.output[0]] = tuple(numpy_helper.to_array(n.attribute[0].t).shape)

    def shape(name: str, node: Any) -> tuple[int, ...]:
        s = shapes.get(name)
        if s is None:
            raise ValueError(f"{path}: shape of {name!r} ({node.op_type} {node.name}) could not be inferred")
        return s

    by_op: dict[str, float] = {}
    counted = 0
    for n in model.graph.node:
        if n.op_type == "Conv":
            w, y = shape(n.input[1], n), shape(n.output[0], n)
            flop = 2.0 * y[0] * y[1] * float(np.prod(y[2:])) * w[1] * float(np.prod(w[2:]))
        elif n.op_type == "GridSample":
            flop = 8.0 * float(np.prod(shape(n.output[0], n)))
        elif n.op_type == "MatMul":
            a, y = shape(n.input[0], n), shape(n.output[0], n)
            flop = 2.0 * float(np.prod(y)) * a[-1]
        elif n.op_type == "Gemm":
            a, y = shape(n.input[0], n), shape(n.output[0], n)
            trans_a = any(at.name == "transA" and at.i for at in n.attribute)
            flop = 2.0 * float(np.prod(y)) * (a[0] if trans_a else a[1])
        else:
            continue
        by_op[n.op_type] = by_op.get(n.op_type, 0.0) + flop / 1e9
        counted += 1
    return {"gflop": sum(by_op.values()), "by_op": by_op, "nodes": counted}


def model_gflop(model_dir: str | Path, n_slot_rows: int) -> dict[str, Any]:
    """GFLOP of the FP32 encoder (at ``n_slot_rows`` sample_grid rows) and fusion model of one UAV frame.

    The INT8 files are the same graphs with quantize/dequantize nodes: the same count applies to them.
    """
    from edge.model_files import read_metadata

    d = Path(model_dir)
    enc_file, fus_file = ORT_FILES["ort-fp32"]
    g = read_metadata(d / enc_file)["bev_grid"]
    enc = graph_gflop(d / enc_file, {"sample_grid": (1, n_slot_rows, int(g["cols"]), 2)})
    fus = graph_gflop(d / fus_file)
    return {"encoder": enc["gflop"], "fusion": fus["gflop"], "total": enc["gflop"] + fus["gflop"],
            "encoder_by_op": enc["by_op"], "fusion_by_op": fus["by_op"], "sample_grid_rows": n_slot_rows,
            "counted": "Conv, GridSample, MatMul, Gemm (multiply-add = 2 FLOP); other ops ignored",
            "peak_gflops_fp32_design": PEAK_GFLOPS_FP32}


# --- the worker: one backend in its own process --------------------------------------------------------------------

def make_backend(backend: str, model_dir: str | Path, weights: str | Path, threads: int) -> LifDetector:
    """The detector of one backend name (see the module docstring). Raises ImportError without torch."""
    if backend in ORT_FILES:
        return LifOnnxDetector(model_dir, *ORT_FILES[backend], threads=threads, name=backend)
    if backend == "torch":
        import torch  # noqa: F401  (ImportError here = the torch row's "torch not installed")

        from export.torch_runner import torch_detector

        return torch_detector(weights, model_dir, threads, FUSION_VARIANT, name=backend)
    raise ValueError(f"unknown backend {backend!r}: expected one of {', '.join(BACKENDS)}")


class BusyCores:
    """``n`` processes that each keep one core busy (:data:`SPIN`) until :meth:`stop`: ``--busy-cores``' load.

    A context manager; the processes are this one's children and only they are stopped. Returns once every
    one is spinning (its interpreter has started), so the load is there from the first measured frame.
    Raises RuntimeError if one is not spinning within :data:`SPIN_START_S`.
    """

    def __init__(self, n: int) -> None:
        if n < 0:
            raise ValueError(f"busy cores must be >= 0, got {n}")
        self.procs = [subprocess.Popen([sys.executable, "-c", SPIN], stdin=subprocess.DEVNULL,
                                       stdout=subprocess.PIPE) for _ in range(n)]
        t_end = time.monotonic() + SPIN_START_S
        for p in self.procs:
            assert p.stdout is not None
            ready, _, _ = select.select([p.stdout], [], [], max(0.0, t_end - time.monotonic()))
            if not ready or p.stdout.read(1) != b".":
                self.stop()
                raise RuntimeError(f"a --busy-cores process did not start spinning within {SPIN_START_S:g} s")

    def cpu_s(self) -> float | None:
        """CPU seconds the spinning processes used so far (utime + stime of /proc/PID/stat; None without /proc)."""
        total = 0.0
        for p in self.procs:
            try:
                with open(f"/proc/{p.pid}/stat", encoding="utf-8") as f:
                    fields = f.read().rsplit(")", 1)[1].split()  # after "(comm)", which may hold spaces
                total += (float(fields[11]) + float(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
            except (OSError, ValueError, IndexError):
                return None
        return total

    def stop(self) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait(timeout=10)
            if p.stdout is not None:
                p.stdout.close()

    def __enter__(self) -> BusyCores:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


Snapshot = tuple[float, float | None, float, float | None]


def _cpu_snapshot(load: BusyCores | None = None) -> Snapshot:
    """(wall s, CPU s every process spent busy on all cores -- None without /proc/stat --, this process's CPU s,
    the CPU s of ``load``'s spinning processes -- 0 without a load, None where it cannot be read)."""
    busy = None
    try:
        with open("/proc/stat", encoding="utf-8") as f:
            v = [float(x) for x in f.readline().split()[1:]]
        # user nice system idle iowait irq softirq steal (guest time is inside user): busy = all but idle, iowait
        busy = (sum(v[:8]) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        pass
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return time.perf_counter(), busy, ru.ru_utime + ru.ru_stime, load.cpu_s() if load is not None else 0.0


def busy_cores(start: Snapshot, end: Snapshot) -> float | None:
    """Cores the ``--busy-cores`` processes kept busy on average between two :func:`_cpu_snapshot`."""
    wall = end[0] - start[0]
    if start[3] is None or end[3] is None or wall <= 0:
        return None
    return (end[3] - start[3]) / wall


def others_cores(start: Snapshot, end: Snapshot) -> float | None:
    """Cores other processes kept busy on average between two :func:`_cpu_snapshot` (0 = the machine was ours),
    neither this process nor the ``--busy-cores`` load counted."""
    wall, added = end[0] - start[0], busy_cores(start, end)
    if start[1] is None or end[1] is None or wall <= 0 or added is None:
        return None
    return max(0.0, ((end[1] - start[1]) - (end[2] - start[2])) / wall - added)


def measure(det: LifDetector, inputs: dict[str, np.ndarray], frames: int, warmup: int,
            exchange: ExchangeConfig, progress: Callable[[], None] | None = None,
            load: BusyCores | None = None) -> dict[str, Any]:
    """Run the ego's node through ``warmup + frames`` frames; latencies (ms) per stage of the last ``frames``.

    The ego is an :class:`~edge.node.EdgeNode` with ``det`` in a :class:`~edge.swarm.Lockstep` with the peers'
    nodes (:func:`peer_detectors`): each frame it perceives and sends its request, receives the peers'
    requests, answers them, receives their answers and fuses -- the node's own steps, signing and decoding
    included. Only the ego's calls are timed. Returns {"samples_ms": {stage: [ms per frame]}, "fused_boxes":
    boxes of the last frame, "fused_method", "peer_boxes", "peer_centres" (received in the last frame),
    "others_cores": cores other processes used meanwhile (:func:`others_cores`), "busy_cores": cores ``load``'s
    spinning processes used meanwhile (:func:`busy_cores`; 0 without one)}.
    """
    frame = _frame_from_inputs(inputs)
    pose = np.asarray(inputs["world_from_body"], dtype=np.float64)
    peers = peer_detectors(inputs, det.meta)
    swarm = Lockstep([det, *(d for d, _ in peers)], exchange)
    empty = CameraFrame(0, 0, (), np.zeros((0, 3, 3)), np.zeros((0, 4, 4)), "peer")
    samples: dict[str, list[float]] = {s: [] for s in (*STAGES, FRAME)}
    rec = None
    start = _cpu_snapshot(load)
    for i in range(warmup + frames):
        if i == warmup:
            start = _cpu_snapshot(load)
        t_us = int(inputs["t_capture_us"]) + i * 100_000  # a new frame every 100 ms (replay protection)
        frames_i = [SwarmFrame(dataclasses.replace(frame, t_capture_us=t_us, frame_index=i), pose, np.zeros((0, 7)))]
        frames_i += [SwarmFrame(dataclasses.replace(empty, t_capture_us=t_us, frame_index=i), p, np.zeros((0, 7)))
                     for _, p in peers]
        rec = swarm.step(frames_i)[0]
        if i >= warmup:
            lat = {**rec.latency_ms, "receive": swarm.receive_s[0] * 1e3,
                   FRAME: (swarm.step_s[0] + swarm.receive_s[0]) * 1e3}
            for s in samples:
                samples[s].append(float(lat.get(s, 0.0)))
        if progress is not None:
            progress()
    swarm.close()
    out = {"samples_ms": samples, "fused_boxes": len(rec.fused_scores) if rec else 0,
            "fused_method": rec.method if rec else "", "peer_boxes": rec.peer_boxes if rec else 0,
            "peer_centres": rec.peer_centres if rec else 0}
    end = _cpu_snapshot(load)
    return {**out, "others_cores": others_cores(start, end), "busy_cores": busy_cores(start, end)}


def peak_rss_mib() -> float:
    """This process's peak resident set size since its exec, MiB.

    Linux: ``VmHWM`` of /proc/self/status (KiB). ``getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux) is
    kept across execve, so a worker would report its parent's peak (the process that forked it holds
    onnxruntime and the frames); it is the fallback where /proc is absent.
    """
    try:
        for line in Path("/proc/self/status").read_text(encoding="utf-8").splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker_main(argv: Sequence[str] | None = None) -> int:
    """``python -m lif.bench_edge --worker BACKEND ...``: measure one backend, write its JSON to ``--out``."""
    p = argparse.ArgumentParser(prog="python -m lif.bench_edge", description="one backend of `lif bench edge`")
    p.add_argument("--worker", required=True, choices=BACKENDS)
    p.add_argument("--inputs", required=True, help="the .npz of prepare_inputs")
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--models", default=str(DEFAULT_MODELS))
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--busy-cores", type=int, default=0, help="processes that spin one core each while it measures")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    out: dict[str, Any] = {"backend": a.worker}
    rc = 0
    try:
        with np.load(a.inputs) as z:
            inputs = {k: z[k] for k in z.files}
        t0 = time.perf_counter()
        det = make_backend(a.worker, a.models, a.weights, a.threads)
        out["load_s"] = time.perf_counter() - t0
        from tqdm import tqdm

        with tqdm(total=a.warmup + a.frames, desc=f"{a.worker:<8}", unit="frame", disable=a.no_progress,
                  file=sys.stderr, leave=True) as bar, BusyCores(a.busy_cores) as load:
            out.update(measure(det, inputs, a.frames, a.warmup, ExchangeConfig(), lambda: bar.update(1), load))
    except ImportError as exc:
        if a.worker == "torch" and (exc.name or "").split(".")[0] == "torch":
            out["error"] = TORCH_MISSING
        else:
            traceback.print_exc()
            out["error"], rc = f"{type(exc).__name__}: {exc}", 1
    except Exception as exc:  # reported in the backend's row; the traceback goes to stderr
        traceback.print_exc()
        out["error"], rc = f"{type(exc).__name__}: {exc}", 1
    out["peak_rss_mib"] = peak_rss_mib()
    out["load_avg_1m"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None  # others' work shows here
    Path(a.out).write_text(json.dumps(out) + "\n", encoding="utf-8")
    return rc


def _worker_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # the node's budget for every pool
        env[k] = str(threads)
    return env


def run_worker(backend: str, inputs_npz: Path, out_json: Path, model_dir: str | Path, weights: str | Path,
               frames: int, warmup: int, threads: int, progress: bool = True, busy: int = 0) -> dict[str, Any]:
    """One backend in its own ``python -m lif.bench_edge --worker`` process (with ``busy`` cores kept busy
    while it measures); its raw result (or {"error": ...})."""
    cmd = [sys.executable, "-m", "lif.bench_edge", "--worker", backend, "--inputs", str(inputs_npz), "--out",
           str(out_json), "--models", str(Path(model_dir).resolve()), "--weights", str(Path(weights).resolve()),
           "--frames", str(frames), "--warmup", str(warmup), "--threads", str(threads), "--busy-cores", str(busy)]
    if not progress:
        cmd.append("--no-progress")
    r = subprocess.run(cmd, env=_worker_env(threads), cwd=str(REPO), check=False)
    if not out_json.is_file():
        return {"backend": backend, "error": f"worker exited with status {r.returncode} (see its output above)"}
    return json.loads(out_json.read_text(encoding="utf-8"))


# --- the parent: inputs, workers, table ----------------------------------------------------------------------------

def _stats(values_ms: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values_ms, dtype=np.float64)
    return {"median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)), "min_ms": float(v.min())}


def summarise(raw: dict[str, Any], gflop: dict[str, Any]) -> dict[str, Any]:
    """A worker's samples -> the JSON row: median/p90 per stage and frame, Hz, peak RSS, achieved GFLOP/s."""
    row: dict[str, Any] = {"peak_rss_mib": raw.get("peak_rss_mib")}
    if "error" in raw:
        return {"error": raw["error"], **row}
    s = raw["samples_ms"]
    frame = _stats(s[FRAME])
    stages = {k: _stats(s[k]) for k in STAGES}
    net_s = (stages["encoder"]["median_ms"] + stages["fusion"]["median_ms"]) / 1e3
    gflops = gflop["total"] / net_s if net_s > 0 else None
    return {**frame, "hz": 1e3 / frame["median_ms"], "stages": stages, **row, "gflops_per_s": gflops,
            "pct_of_peak": 100.0 * gflops / PEAK_GFLOPS_FP32 if gflops else None, "frames": len(s[FRAME]),
            "fused_boxes": raw.get("fused_boxes"), "peer_boxes": raw.get("peer_boxes"),
            "peer_centres": raw.get("peer_centres"), "load_s": raw.get("load_s"), "load_avg_1m": raw.get("load_avg_1m"),
            "others_cores": raw.get("others_cores"), "busy_cores": raw.get("busy_cores")}


def _received(doc: dict[str, Any]) -> str:
    rows = [r for r in doc["backends"].values() if r.get("peer_boxes") is not None]
    return f"{rows[0]['peer_boxes']} boxes, {rows[0]['peer_centres']} centres" if rows else "nothing (no backend ran)"


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine_info() -> dict[str, Any]:
    """:func:`lifcore.machine.machine_info` plus the runtime versions (torch's read from its metadata, not imported)
    and the thread environment."""
    from lifcore.machine import machine_info as base

    return {**base(), "onnxruntime": _version("onnxruntime"), "torch": _version("torch"),
            "env": {k: os.environ[k] for k in THREAD_ENV if k in os.environ}}


def _ratio(rows: dict[str, Any], a: str, b: str) -> float | None:
    ra, rb = rows.get(a, {}), rows.get(b, {})
    if "median_ms" in ra and "median_ms" in rb:
        return ra["median_ms"] / rb["median_ms"]
    return None


def run_bench(backends: Sequence[str], model_dir: str | Path = DEFAULT_MODELS, weights: str | Path = DEFAULT_WEIGHTS,
              dataset: str | Path | None = None, split: str = "val", frames: int = 30, warmup: int = 3,
              threads: int = 2, progress: bool = True, busy: int = 0) -> dict[str, Any]:
    """The whole benchmark (see the module docstring), ``busy`` cores kept busy while each backend measures;
    returns the JSON document.

    Raises ValueError for an unknown backend or bad counts, :class:`~edge.model_files.ModelFileError` for
    bad models and :class:`~edge.camera.CameraSourceError` for a dataset that cannot be read.
    """
    from edge.model_files import read_metadata

    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or not backends:
        raise ValueError(f"unknown backend(s) {unknown or '(none given)'}: choose from {', '.join(BACKENDS)}")
    if frames < 1 or warmup < 0 or threads < 1 or busy < 0:
        raise ValueError(f"need frames >= 1, warmup >= 0, threads >= 1, busy cores >= 0 "
                         f"(got {frames}, {warmup}, {threads}, {busy})")
    fr, source = dataset_frames(dataset, split) if dataset else synthetic_frames()
    inputs = prepare_inputs(fr, model_dir, threads)
    meta = read_metadata(Path(model_dir) / ENCODER_FILE)
    gflop = model_gflop(model_dir, slot_rows(inputs, meta))
    h, w = inputs["images"].shape[1:3]
    doc: dict[str, Any] = {
        "machine": machine_info(),
        "inputs": {**source, "uavs": len(fr), "ego_uav": EGO,
                   "cameras": int(inputs["images"].shape[0]), "image_size_px": [int(w), int(h)],
                   "model_input_px": [int(meta["image_width_px"]), int(meta["image_height_px"])],
                   "peer_detections": {str(u): [len(inputs[f"peer{u}_box_scores"]),
                                                len(inputs[f"peer{u}_centre_scores"])]
                                       for u in inputs["peers"].tolist()},
                   "frames": frames, "warmup": warmup, "threads": threads, "busy_cores": busy,
                   "fusion_variant": FUSION_VARIANT},
        "gflop": gflop, "backends": {}, "ratios": {},
    }
    with tempfile.TemporaryDirectory(prefix="lif-bench-") as tmp:
        npz = Path(tmp) / "inputs.npz"
        np.savez(npz, **inputs)
        for b in backends:
            raw = run_worker(b, npz, Path(tmp) / f"{b}.json", model_dir, weights, frames, warmup, threads, progress,
                             busy)
            doc["backends"][b] = summarise(raw, gflop)
    rows = doc["backends"]
    doc["ratios"] = {"torch_over_ort_fp32": _ratio(rows, "torch", "ort-fp32"),
                     "ort_fp32_over_ort_int8": _ratio(rows, "ort-fp32", "ort-int8"),
                     "target_hz": TARGET_HZ,
                     "meets_target": [b for b, r in rows.items() if r.get("hz", 0.0) >= TARGET_HZ]}
    return doc


def _f(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_table(doc: dict[str, Any]) -> str:
    """The benchmark document as a fixed-width table with the ratios and the 10 Hz verdict."""
    stage_w = 9
    head = (f"{'backend':<10}{'frame ms':>9}{'p90 ms':>8}{'min ms':>8}{'Hz':>7} |"
            + "".join(f"{s[:stage_w - 1]:>{stage_w}}" for s in STAGES)
            + f" |{'RSS MiB':>8}{'GFLOP/s':>9}{'% peak':>7}{'boxes':>6}{'busy':>6}{'others':>7}")
    lines = [head, "-" * len(head)]
    for name, r in doc["backends"].items():
        if "error" in r:
            lines.append(f"{name:<10}{r['error']}")
            continue
        lines.append(f"{name:<10}{r['median_ms']:>9.1f}{r['p90_ms']:>8.1f}{r['min_ms']:>8.1f}{r['hz']:>7.1f} |"
                     + "".join(f"{r['stages'][s]['median_ms']:>{stage_w}.1f}" for s in STAGES)
                     + f" |{_f(r['peak_rss_mib'], '.0f'):>8}{_f(r['gflops_per_s'], '.0f'):>9}"
                     + f"{_f(r['pct_of_peak'], '.0f'):>7}{r['fused_boxes']:>6}{_f(r.get('busy_cores'), '.2f'):>6}"
                     + f"{_f(r['others_cores'], '.2f'):>7}")
    g, i, m = doc["gflop"], doc["inputs"], doc["machine"]
    floor_ms = 1e3 * g["total"] / PEAK_GFLOPS_FP32
    lines += [
        "",
        f"stage columns: median ms; frame = cameras in -> fused boxes out, {i['frames']} frames after "
        f"{i['warmup']} warm-up, {i['threads']} threads, {i.get('busy_cores', 0)} core(s) kept busy "
        "(--busy-cores); boxes = fused boxes; busy = cores the --busy-cores processes used meanwhile (the load "
        "added on purpose); others = cores any other process used meanwhile (above 0: load nobody asked for)",
        f"model: encoder {g['encoder']:.2f} + fusion {g['fusion']:.2f} = {g['total']:.2f} GFLOP per UAV frame "
        f"({g['sample_grid_rows']} sample_grid rows); DESIGN §7 peak ~{PEAK_GFLOPS_FP32:.0f} GFLOP/s fp32 matmul "
        f"-> networks >= {floor_ms:.0f} ms",
        f"inputs: {i['source']} {i['scene']} frame {i['frame_index']}, UAV {i['ego_uav']} of {i['uavs']}, "
        f"{i['cameras']} cameras {i['image_size_px'][0]}x{i['image_size_px'][1]} -> "
        f"{i['model_input_px'][0]}x{i['model_input_px'][1]}; the ego's node received "
        f"{_received(doc)} from {len(i['peer_detections'])} peers' nodes each frame",
        f"machine: {m['cpu']}, {m['usable_cores']}/{m['cores']} cores, onnxruntime {m['onnxruntime']}, "
        f"torch {m['torch'] or '-'}, load average {_f(m['load_avg_1m'], '.2f')} at the start",
    ]
    r = doc["ratios"]
    lines.append(f"full frame: torch / ORT-FP32 = {_f(r['torch_over_ort_fp32'], '.2f')}x, "
                 f"ORT-FP32 / ORT-INT8 = {_f(r['ort_fp32_over_ort_int8'], '.2f')}x")
    ok = r["meets_target"]
    busy = f", {i['busy_cores']} other core(s) kept busy" if i.get("busy_cores") else ""
    lines.append(f">= {TARGET_HZ:.0f} Hz on {i['threads']} threads{busy}: {', '.join(ok) if ok else 'no backend'}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(worker_main())
