"""ONNX export of a trained LIF run: the encoder, one fusion model per variant, INT8, parity checks.

    export_run(weights, out)  ->  OUT/encoder.onnx, OUT/fusion_{full,vpe,bobev}.onnx, OUT/manifest.json
                                  (+ OUT/encoder_int8.onnx, OUT/fusion_*_int8.onnx with int8=True)

The models are those of :mod:`export.models` at batch 1 (one UAV's 5 cameras), with
fixed shapes and these names::

    encoder.onnx   images (1, N, 3, Hi, Wi), sample_grid (1, S*D*H, W, 2) (S dynamic), sample_count (1, D, H, W)
                   -> bev_feat (1, C, H, W), heatmap (1, 1, H, W), reg (1, 9, H, W),
                      det2d_heat (1, N, 1, Hi/8, Wi/8), det2d_reg (1, N, 4, Hi/8, Wi/8)
    fusion_*.onnx  bev_feat (1, C, H, W), vpe_map (1, 1, H, W), bobev (1, Cb, H, W) -> heatmap, reg

Every fusion variant keeps all three inputs, even the one it ignores (the exporter drops an
unused input; we put it back), so the edge feeds every variant the same way.

Metadata (``metadata_props``, read back by :func:`read_metadata`): ``lif_version`` is plain
text (the format version, :data:`LIF_FORMAT_VERSION`); every other key holds JSON::

    role            "encoder" | "fusion"          variant       "full" | "vpe" | "bobev" | "paper" (fusion)
    precision       "fp32" | "int8"               use_vpe, use_bobev, bobev_layout   the fusion's inputs
    bev_grid        {x_min_m, x_max_m, y_min_m, y_max_m, cell_m, rows, cols}
    image_width_px, image_height_px, n_cameras, feature_stride, sample_heights_m
    classes         ["car"]                       reg_channels  lifcore.box_coding.REG_CHANNELS
    thresholds      edge.results.Thresholds as a dict
    train_config    the run's TrainConfig as a dict

This module imports onnx and numpy only; torch and onnxruntime are imported where used,
so :func:`read_metadata` works on a drone without torch.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx

from edge.model_files import (  # the format facts the edge reads; re-exported for the exporter's callers
    ENCODER_FILE,
    ENCODER_OUTPUTS,
    FUSION_OUTPUTS,
    LIF_FORMAT_VERSION,
    MANIFEST_FILE,
    fusion_file,
    int8_file,
    read_metadata,
    sha256_of,
)
from edge.preprocess import slot_geometry
from edge.results import FEATURE_STRIDE, Thresholds, single_agent_results
from lifcore import __version__
from lifcore.bev_sampling import DEFAULT_HEIGHTS_M, VIEW_FEATURE_STRIDE
from lifcore.box_coding import (
    DECODE_NMS_RADIUS_M,
    MAX_CANDIDATES_PER_BOX,
    REG_CHANNELS,
    decode,
    decode_2d,
    decode_candidates,
    local_maxima,
)
from lifcore.boxes import YAW
from lifcore.errors import LifError
from lifcore.merge import close_pairs
from lifcore.raster import BOBEV_LAYOUTS, bobev_channels, received_rasters
from lifcore.uav3d.layout import first_scenes_of_split

if TYPE_CHECKING:
    from export.config import TrainConfig
    from export.data import SampleStream
    from export.models import LifEncoder, LifFusion
    from lifcore.bev_grid import BevGrid
    from lifcore.uav3d.records import Sample

DEFAULT_OPSET = 17  # GridSample needs 16; 17 is the oldest opset we test
PARITY_ATOL = 1e-4  # onnxruntime vs torch, on every output and every decoded box
CLASSES = ("car",)



class ParityError(LifError, RuntimeError):
    """An exported model disagrees with torch beyond the tolerance."""


Feeds = dict[str, np.ndarray]


# --- the trained run -----------------------------------------------------------------------


@dataclass
class RunWeights:
    """A trained run folder loaded for export: config, encoder and fusion models, in eval mode."""

    folder: Path
    cfg: TrainConfig
    encoder: LifEncoder
    fusions: dict[str, LifFusion]  # variant ("full", "vpe", "bobev") -> model, the ones the folder holds
    sources: list[Path]  # config.toml and the checkpoints loaded


def load_run(folder: str | Path) -> RunWeights:
    """Load ``config.toml``, ``stage1.pt`` and the ``stage2*.pt`` a run folder holds (``lif train`` or ship).

    Raises FileNotFoundError naming what is missing, ValueError for a bad config or checkpoint.
    """
    import torch

    from export.config import load_config  # lazy: export.config and export.models import torch
    from export.models import FUSION_VARIANTS, LifEncoder, LifFusion

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"weights folder {folder} not found: train one with "
                                f"lif train --config export/configs/tiny.toml --out {folder}")
    for name in ("config.toml", "stage1.pt"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder} has no {name}: it is not a finished run of lif train "
                                    f"(run lif train --out {folder} to finish stage 1)")
    cfg = load_config(folder / "config.toml")

    def state(path: Path) -> dict:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        if not isinstance(ck, dict) or "model" not in ck:
            raise ValueError(f"{path} is not a lif train checkpoint (no 'model' key)")
        return ck

    encoder = LifEncoder(cfg.model)
    encoder.load_state_dict(state(folder / "stage1.pt")["model"])
    fusions: dict[str, LifFusion] = {}
    sources = [folder / "config.toml", folder / "stage1.pt"]
    for variant, v in FUSION_VARIANTS.items():
        path = folder / f"{v.checkpoint}.pt"
        if not path.is_file():
            continue
        ck = state(path)
        flags = (bool(ck.get("use_vpe")), bool(ck.get("use_bobev")), ck.get("bobev_layout"))
        if flags != (v.use_vpe, v.use_bobev, v.bobev_layout):
            raise ValueError(f"{path} has use_vpe, use_bobev, bobev_layout = {flags}; the {variant} variant is "
                             f"{(v.use_vpe, v.use_bobev, v.bobev_layout)} (retrain it with this version)")
        m = LifFusion(cfg.model, v.use_vpe, v.use_bobev, v.bobev_layout)
        m.load_state_dict(ck["model"])
        fusions[variant] = m.eval()
        sources.append(path)
    return RunWeights(folder, cfg, encoder.eval(), fusions, sources)


# --- metadata ------------------------------------------------------------------------------


def model_metadata(cfg: TrainConfig, role: str, variant: str | None = None, use_vpe: bool | None = None,
                   use_bobev: bool | None = None, precision: str = "fp32",
                   bobev_layout: str | None = None) -> dict[str, Any]:
    """The metadata of one exported model, as Python values (see the module docstring)."""
    from export.config import config_to_dict  # lazy: export.config and export.data import torch
    from export.data import grid_of

    g = grid_of(cfg.data)
    if len(DEFAULT_HEIGHTS_M) != cfg.model.n_heights:
        raise ValueError(f"model.n_heights = {cfg.model.n_heights} but the edge samples "
                         f"{len(DEFAULT_HEIGHTS_M)} heights {DEFAULT_HEIGHTS_M}")
    meta: dict[str, Any] = {
        "lif_version": LIF_FORMAT_VERSION,
        "role": role,
        "precision": precision,
        "bev_grid": {"x_min_m": g.x_min_m, "x_max_m": g.x_max_m, "y_min_m": g.y_min_m, "y_max_m": g.y_max_m,
                     "cell_m": g.cell_m, "rows": g.height, "cols": g.width},
        "image_width_px": cfg.model.image_width_px,
        "image_height_px": cfg.model.image_height_px,
        "n_cameras": cfg.model.n_cameras,
        "feature_stride": FEATURE_STRIDE,
        "view_feature_stride": VIEW_FEATURE_STRIDE,
        "sample_heights_m": list(DEFAULT_HEIGHTS_M),
        "classes": list(CLASSES),
        "reg_channels": list(REG_CHANNELS),
        "thresholds": dataclasses.asdict(Thresholds()),
        "train_config": config_to_dict(cfg),
    }
    if role == "fusion":
        meta.update(variant=variant, use_vpe=bool(use_vpe), use_bobev=bool(use_bobev), bobev_layout=bobev_layout)
    return meta


def set_metadata(model: onnx.ModelProto, meta: dict[str, Any]) -> None:
    """Replace ``model``'s metadata_props with ``meta`` (lif_version as text, the rest as JSON)."""
    del model.metadata_props[:]
    for key, value in meta.items():
        text = value if key == "lif_version" else json.dumps(value, sort_keys=True)
        model.metadata_props.add(key=key, value=text)


# --- export --------------------------------------------------------------------------------


def example_feeds(cfg: TrainConfig, bobev_layout: str = "offset") -> tuple[Feeds, Feeds]:
    """Zero inputs of the right shapes for the encoder and the fusion models (tracing only)."""
    from export.data import grid_of  # lazy: export.data imports torch

    m, (H, W) = cfg.model, grid_of(cfg.data).shape
    n, d = m.n_cameras, m.n_heights
    enc = {"images": np.zeros((1, n, 3, m.image_height_px, m.image_width_px), np.float32),
           "sample_grid": np.zeros((1, 3 * d * H, W, 2), np.float32),
           "sample_count": np.ones((1, d, H, W), np.float32)}
    fus = {"bev_feat": np.zeros((1, m.bev_channels, H, W), np.float32),
           "vpe_map": np.zeros((1, 1, H, W), np.float32),
           "bobev": np.zeros((1, bobev_channels(bobev_layout), H, W), np.float32)}
    return enc, fus


def _torch_export(model: Any, feeds: Feeds, output_names: Sequence[str], path: Path, opset: int,
                  dynamic_axes: dict[str, dict[int, str]] | None = None) -> onnx.ModelProto:
    import torch

    model.eval()  # BatchNorm with its running statistics (and folded into the convolutions)
    args = tuple(torch.from_numpy(v) for v in feeds.values())
    with warnings.catch_warnings():
        # The TorchScript exporter (dynamo=False) is deprecated, but the torch.export one needs
        # onnxscript, which the [train] extra does not install; this graph has standard ops only.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
        torch.onnx.export(model, args, str(path), input_names=list(feeds), output_names=list(output_names),
                          opset_version=opset, do_constant_folding=True, dynamo=False, dynamic_axes=dynamic_axes)
    return onnx.load(str(path))


def _restore_inputs(model: onnx.ModelProto, feeds: Feeds) -> None:
    """Put back graph inputs the exporter dropped because the graph ignores them, in ``feeds``' order."""
    have = {i.name: i for i in model.graph.input}
    inputs = [have.get(name) or onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, list(v.shape))
              for name, v in feeds.items()]
    del model.graph.input[:]
    model.graph.input.extend(inputs)


def _compact_zero_constants(model: onnx.ModelProto, min_elements: int = 64) -> None:
    """Turn large all-zero constants (Constant nodes and initializers) into ConstantOfShape nodes.

    A variant that ignores an input gets its zeros folded into a full-size tensor (80 KB of
    BoBEV zeros at 64 x 64, 320 KB at 128 x 128); onnxruntime folds them back when it loads.
    """
    from onnx import helper, numpy_helper

    def zeros(a: np.ndarray | None) -> bool:
        return a is not None and a.size >= min_elements and not np.any(a != 0)

    def constant_of_shape(name: str, out: str, a: np.ndarray) -> list[onnx.NodeProto]:
        shape = out + "_shape"
        return [helper.make_node("Constant", [], [shape], name=name + "_shape",
                                 value=numpy_helper.from_array(np.array(a.shape, np.int64))),
                helper.make_node("ConstantOfShape", [shape], [out], name=name,
                                 value=numpy_helper.from_array(np.zeros(1, a.dtype)))]

    g = model.graph
    nodes: list[onnx.NodeProto] = []
    kept_init = []
    for t in g.initializer:
        a = numpy_helper.to_array(t)
        if zeros(a):
            nodes += constant_of_shape(f"/zeros/{t.name}", t.name, a)
        else:
            kept_init.append(t)
    for n in g.node:
        is_value = n.op_type == "Constant" and len(n.attribute) == 1 and n.attribute[0].name == "value"
        a = numpy_helper.to_array(n.attribute[0].t) if is_value else None
        nodes += constant_of_shape(n.name, n.output[0], a) if zeros(a) else [n]
    del g.initializer[:]
    g.initializer.extend(kept_init)
    del g.node[:]
    g.node.extend(nodes)


def _save_checked(model: onnx.ModelProto, path: Path, meta: dict[str, Any]) -> Path:
    _compact_zero_constants(model)
    set_metadata(model, meta)
    model.producer_name, model.producer_version = "lif", __version__
    model.doc_string = f"LIF {meta['role']}" + (f" ({meta['variant']})" if meta.get("variant") else "")
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def export_encoder(encoder: LifEncoder, cfg: TrainConfig, path: Path, opset: int = DEFAULT_OPSET) -> Path:
    """Write the encoder (batch 1, the names above) with its metadata; the checker must pass."""
    feeds, _ = example_feeds(cfg)
    # the slot count S (cameras seeing a point, at most) is the frame's: a dynamic axis
    model = _torch_export(encoder, feeds, ENCODER_OUTPUTS, path, opset, {"sample_grid": {1: "slot_rows"}})
    return _save_checked(model, path, model_metadata(cfg, "encoder"))


def export_fusion(fusion: LifFusion, cfg: TrainConfig, variant: str, path: Path, opset: int = DEFAULT_OPSET) -> Path:
    """Write one fusion variant with all three inputs and its metadata; the checker must pass."""
    from export.models import padded_for_export  # lazy: torch

    _, feeds = example_feeds(cfg, fusion.bobev_layout)
    model = _torch_export(padded_for_export(fusion), feeds, FUSION_OUTPUTS, path, opset)
    _restore_inputs(model, feeds)
    meta = model_metadata(cfg, "fusion", variant, fusion.use_vpe, fusion.use_bobev,
                          bobev_layout=fusion.bobev_layout)
    return _save_checked(model, path, meta)


# --- real inputs: frames of the synthetic world (or the configured dataset) ------------------


@dataclass
class FrameInputs:
    """Network inputs of one keyframe, every UAV in turn as the ego (batch 1, float32).

    ``fusion`` holds, per BoBEV layout, two cases per ego: what its node receives in the lockstep
    exchange (as in stage 2, :func:`export.replay.received_pass`), then the frame's ground truth as if
    sent by perfect peers, so the VPE and BoBEV inputs are never all zero even for a barely trained model.
    """

    encoder: list[Feeds]
    fusion: dict[str, list[Feeds]]


def real_samples(cfg: TrainConfig, n_samples: int, stream: SampleStream | None = None) -> Iterator[Sample]:
    """Up to ``n_samples`` keyframes of the train split: one frame from each of the first train
    scenes of the streamed synthetic world (``data.source = "stream"``, rendered by ``stream``),
    or the first ones on disk."""
    import dataclasses

    from export.data import iter_samples  # lazy: export.data imports torch

    if cfg.data.source == "stream":
        yield from iter_samples(dataclasses.replace(cfg.data, n_frames=1), "train",
                                first_scenes_of_split("train", n_samples), stream)
        return
    for k, s in enumerate(iter_samples(cfg.data, "train")):
        if k >= n_samples:
            return
        yield s


def frame_inputs(encoder: LifEncoder, cfg: TrainConfig, sample: Sample) -> FrameInputs:
    """Encoder and fusion inputs of every UAV of ``sample``; F comes from the torch ``encoder``."""
    import torch

    from export.cache import CacheEntry  # lazy: export.cache, .data and .replay import torch
    from export.data import grid_of, uav_example
    from export.replay import received_pass

    grid = grid_of(cfg.data)
    wh = (cfg.model.image_width_px, cfg.model.image_height_px)
    enc_feeds: list[Feeds] = []
    cache: dict[tuple[str, int, int], CacheEntry] = {}
    encoder.eval()
    for u, view in enumerate(sample.uavs):
        ex = uav_example(sample, u, grid, wh)
        slot_grid, count = slot_geometry(ex["sample_grid"], ex["sample_valid"], wh[1])
        feeds = {"images": np.ascontiguousarray(ex["images"][None], dtype=np.float32),
                 "sample_grid": slot_grid[None], "sample_count": count[None]}
        enc_feeds.append(feeds)
        with torch.no_grad():
            f, heat, reg, h2, r2 = (t[0].numpy() for t in encoder(*(torch.from_numpy(v) for v in feeds.values())))
        cams = [cv.camera.resized(*wh) for cv in view.cameras]
        origin = view.ground_point_world[:2].copy()
        res = single_agent_results(heat, reg, h2, r2, cams, grid, origin)
        key = (sample.scene_name, sample.frame_index, u)
        cache[key] = CacheEntry(key, origin, f, res, {}, sample.boxes_world)
    fus_feeds: dict[str, list[Feeds]] = {layout: [] for layout in BOBEV_LAYOUTS}
    n_boxes = len(sample.boxes_world)
    received = received_pass(cache, model_metadata(cfg, "encoder"))
    for key, e in cache.items():
        r = received[key]
        gt = sample.boxes_world
        for msg in ((r.boxes_world, r.box_scores, r.centres_xy_world_m, r.centre_confidences),
                    (gt, np.ones(n_boxes), gt[:, :2], np.ones(n_boxes))):
            for layout, feeds in fus_feeds.items():
                vpe, bobev = received_rasters(*msg, e.origin_xy_world_m, grid, layout)
                feeds.append({"bev_feat": e.bev_feat[None].astype(np.float32),
                              "vpe_map": vpe[None].astype(np.float32), "bobev": bobev[None].astype(np.float32)})
    return FrameInputs(enc_feeds, fus_feeds)


# --- checks ----------------------------------------------------------------------------------


def session(path: str | Path, threads: int = 1) -> Any:
    """An onnxruntime CPU session (one thread by default: checks, not benchmarks)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _decoded(outs: dict[str, np.ndarray], grid: BevGrid) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """What the edge decodes from a model's outputs, with the heatmap each set came from:
    [(BEV boxes with scores (M, 8), heatmap (H, W), threshold)] then, for an encoder, the
    2D detections (K, 5) of each camera with its heatmap (h, w) and threshold."""
    t = Thresholds()
    hm = outs["heatmap"][0, 0]
    boxes, scores = decode(hm, outs["reg"][0], grid, t.box_score, t.max_boxes)
    sets = [(np.column_stack([boxes, scores]), hm, t.box_score)]
    if "det2d_heat" in outs:
        for c in range(outs["det2d_heat"].shape[1]):
            hm2 = outs["det2d_heat"][0, c, 0]
            sets.append((decode_2d(hm2, outs["det2d_reg"][0, c], FEATURE_STRIDE, t.centre_score,
                                   t.max_centres_per_camera), hm2, t.centre_score))
    return sets


def pair_rows(a: np.ndarray, b: np.ndarray, atol: float, angle_cols: Sequence[int] = ()) -> tuple[int, float]:
    """Pair rows of ``a`` and ``b`` one to one, closest first, where they differ by at most ``atol``
    in every column (order-free: near-equal scores may sort either way). Returns (pairs, the
    largest difference within a pair)."""
    if len(a) == 0 or len(b) == 0:
        return 0, 0.0
    d = np.abs(a[:, None, :] - b[None, :, :])
    for c in angle_cols:  # a yaw near ±π may come out on either side
        d[..., c] = np.abs((d[..., c] + np.pi) % (2 * np.pi) - np.pi)
    d = d.max(axis=-1)
    ii, jj = np.nonzero(d <= atol)
    free_a, free_b = np.ones(len(a), bool), np.ones(len(b), bool)
    pairs, worst = 0, 0.0
    for k in np.argsort(d[ii, jj], kind="stable"):
        i, j = ii[k], jj[k]
        if free_a[i] and free_b[j]:
            free_a[i] = free_b[j] = False
            pairs += 1
            worst = max(worst, float(d[i, j]))
    return pairs, worst


def bev_decode_flips(ref: dict[str, np.ndarray], got: dict[str, np.ndarray], grid: BevGrid, threshold: float,
                     atol: float, max_boxes: int, kept_scores: np.ndarray) -> tuple[int, int]:
    """Decisions of the BEV decode (:func:`lifcore.box_coding.decode`) that may differ between two models' outputs:
    (at a decision boundary, elsewhere). A cell is a candidate iff its heat is at or above ``threshold``: a flip
    within ``2 atol`` of it is at the boundary, any other is not. The circle NMS decides at a boundary for each
    reference candidate pair whose centres lie within ``2 atol`` cells of the NMS radius, or within the radius
    with scores within ``2 atol`` (either may be kept). The two cuts by rank decide at a boundary too: a cell
    within ``2 atol`` of the last candidate's score when there are more than ``max_candidates``, and a candidate
    within ``2 atol`` of the last kept box's score when ``max_boxes`` were kept (an untrained head's flat heat;
    ``kept_scores``: the scores :func:`lifcore.box_coding.decode` kept from ``ref``, best first)."""
    hm_a, hm_b = ref["heatmap"][0, 0], got["heatmap"][0, 0]
    flips = (hm_a >= threshold) ^ (hm_b >= threshold)
    at_boundary = np.abs(hm_a - threshold) <= 2 * atol
    max_candidates = MAX_CANDIDATES_PER_BOX * max_boxes
    boxes, scores = decode_candidates(hm_a, ref["reg"][0], grid, threshold, max_candidates)
    slack_m = 2 * atol * grid.cell_m
    a, b, d = close_pairs(boxes[:, :2], DECODE_NMS_RADIUS_M + slack_m)
    pair = a < b
    a, b, d = a[pair], b[pair], d[pair]
    ties = int(((np.abs(d - DECODE_NMS_RADIUS_M) <= slack_m) | (np.abs(scores[a] - scores[b]) <= 2 * atol)).sum())
    if len(scores) == max_candidates:
        ties += int((np.abs(hm_a - scores[-1]) <= 2 * atol).sum())
    if len(kept_scores) == max_boxes:
        ties += int((np.abs(scores - kept_scores[-1]) <= 2 * atol).sum())
    return int((flips & at_boundary).sum()) + ties, int((flips & ~at_boundary).sum())


def peak_flips(hm_ref: np.ndarray, hm_got: np.ndarray, threshold: float, atol: float) -> tuple[int, int]:
    """Cells that are a decoded peak of the 2D decode (a 3x3 local maximum at or above ``threshold``) in one
    heatmap and not the other: (at a decision boundary, elsewhere). At a boundary means the cell is within
    ``2 atol`` of the threshold or of its largest neighbour, where outputs equal to ``atol`` may
    decide either way (an untrained head is nearly flat, so such ties are common there)."""
    def peaks(h: np.ndarray) -> np.ndarray:
        return local_maxima(h) & (h >= threshold)

    h = np.asarray(hm_ref, dtype=np.float32)
    pad = np.pad(h, 1, mode="constant", constant_values=-np.inf)
    shifts = [pad[r : r + h.shape[0], c : c + h.shape[1]] for r in range(3) for c in range(3) if (r, c) != (1, 1)]
    margin = np.minimum(np.abs(h - threshold), np.abs(h - np.max(shifts, axis=0)))
    flips = peaks(h) ^ peaks(np.asarray(hm_got, dtype=np.float32))
    at_boundary = margin <= 2 * atol
    return int((flips & at_boundary).sum()), int((flips & ~at_boundary).sum())


@dataclass
class Parity:
    """onnxruntime against torch (or INT8 against FP32) on the same inputs.

    Decoded boxes (BEV boxes and scores; for the encoder also every camera's 2D detections)
    are paired one to one within ``atol``. A box without a pair is excused only by a decision
    of the decode taken at a boundary (``n_boundary``: :func:`bev_decode_flips` for the BEV
    decode, :func:`peak_flips` for the 2D one); each such decision leaves one box unpaired,
    two when it moves another across ``max_boxes``.
    """

    model: str
    atol: float = PARITY_ATOL
    cases: int = 0
    max_abs: dict[str, float] = field(default_factory=dict)  # per output, over every case
    n_boxes: tuple[int, int] = (0, 0)  # decoded BEV boxes (reference, tested), summed over cases
    n_centres: tuple[int, int] = (0, 0)  # decoded 2D detections, encoder only
    box_max_abs: float = 0.0  # within pairs: [x, y, z, l, w, h, yaw, score] and 2D [u, v, w, h, score]
    n_unpaired: int = 0  # decoded boxes / 2D detections without a twin, both sides
    n_boundary: int = 0  # peaks decided differently within 2 atol of the decision
    n_unexplained: int = 0  # peaks decided differently away from any boundary

    def ok(self) -> bool:
        """Every output within ``atol``, and every decoded box too unless a boundary tie excuses it."""
        return (self.cases > 0 and max(self.max_abs.values()) <= self.atol and self.n_unexplained == 0
                and self.n_unpaired <= 2 * self.n_boundary)

    def summary(self) -> str:
        diffs = ", ".join(f"{k} {v:.1e}" for k, v in self.max_abs.items())
        cen = f", 2D {self.n_centres[0]}/{self.n_centres[1]}" if self.n_centres != (0, 0) else ""
        odd = f", {self.n_unpaired} unpaired ({self.n_boundary} boundary ties)" if self.n_unpaired else ""
        return (f"{self.model}: {self.cases} inputs, max |diff| {diffs}; boxes {self.n_boxes[0]}/{self.n_boxes[1]}"
                f"{cen}, paired max |diff| {self.box_max_abs:.1e}{odd}")


def run_model(model: Any, feeds: Feeds) -> dict[str, np.ndarray]:
    """Outputs by name of a torch module (called with the feeds in order) or an onnxruntime session."""
    if hasattr(model, "get_outputs"):
        names = [o.name for o in model.get_outputs()]
        return dict(zip(names, model.run(names, feeds), strict=True))
    import torch

    with torch.no_grad():
        outs = model(*(torch.from_numpy(v) for v in feeds.values()))
    names = ENCODER_OUTPUTS if len(outs) == len(ENCODER_OUTPUTS) else FUSION_OUTPUTS
    return {k: t.numpy() for k, t in zip(names, outs, strict=True)}


def compare(name: str, reference: Any, tested: Any, cases: Sequence[Feeds], grid: BevGrid,
            atol: float = PARITY_ATOL) -> Parity:
    """Run two models (torch modules or onnxruntime sessions) on ``cases``; compare outputs and decoded boxes."""
    return compare_outputs(name, ((run_model(reference, feeds), run_model(tested, feeds)) for feeds in cases), grid,
                           atol)


def compare_outputs(name: str, pairs: Iterable[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]], grid: BevGrid,
                    atol: float = PARITY_ATOL) -> Parity:
    """:func:`compare` of outputs already computed: (reference outputs, tested outputs) by name, per case."""
    p = Parity(name, atol)
    nb, nc = [0, 0], [0, 0]
    for ref, got in pairs:
        for k, v in ref.items():
            if got[k].shape != v.shape:
                raise ValueError(f"{name}: output {k} has shape {got[k].shape}, expected {v.shape}")
            p.max_abs[k] = max(p.max_abs.get(k, 0.0), float(np.abs(got[k] - v).max()))
        for k, ((a, src_a, thr), (b, src_b, _)) in enumerate(zip(_decoded(ref, grid), _decoded(got, grid),
                                                              strict=True)):
            counts = nb if k == 0 else nc
            counts[0] += len(a)
            counts[1] += len(b)
            n_pairs, worst = pair_rows(a, b, atol, angle_cols=(YAW,) if k == 0 else ())
            p.box_max_abs = max(p.box_max_abs, worst)
            p.n_unpaired += len(a) + len(b) - 2 * n_pairs
            boundary, unexplained = (bev_decode_flips(ref, got, grid, thr, atol, Thresholds().max_boxes, a[:, -1])
                                     if k == 0
                                     else peak_flips(src_a, src_b, thr, atol))
            p.n_boundary += boundary
            p.n_unexplained += unexplained
        p.cases += 1
    p.n_boxes, p.n_centres = (nb[0], nb[1]), (nc[0], nc[1])
    return p


# --- INT8 ------------------------------------------------------------------------------------

# Every op the quantizer supports is quantized (weights int8 per output channel, activations
# uint8: the pair onnxruntime's x86 VNNI and ARM dot-product kernels run fastest), so the
# tensors stay 8-bit between the convolutions instead of bouncing through float. The view
# transform's geometry stays float: the sampling grid and the camera counts go straight
# into GridSample and Div, which have no quantized form (8 bits of a grid in [-1, 1] would
# move a sample by about a stride-4 pixel). The output convolutions (heatmap logits and
# regression) stay float as well: a quantized logit makes the heatmap a staircase whose flat
# steps all decode as peaks -- and so do the fusion's peer paths between them and the outputs
# (export.models.PeerBoxPath / PeerHeatPath: elementwise blends of the head's logits with values
# computed from the BoBEV, and their 1x1 gates), whose log/exp and products would each add a
# quantisation step to the very logits kept float.
_ELEMENTWISE = ("Sigmoid", "Reshape", "Identity", "Flatten", "Add", "Sub", "Mul", "Div", "Log", "Exp", "Clip",
                "Neg", "Pow", "Sqrt", "Slice", "Gather", "Unsqueeze", "Squeeze", "Softplus")


def output_tail(model: onnx.ModelProto) -> list[str]:
    """Names of the nodes between the graph's outputs and the last convolutions before them: walking up from
    every output through elementwise ops (:data:`_ELEMENTWISE`) and the Concats among them, stopping at, and
    including, each Conv and the Concat that feeds it; a graph input or any other op ends a branch (so the
    walk never reaches the trunk). Why the Concats: a peer box code or a gate's input quantised at a Concat
    would put a QDQ pair on values the tail takes the log of (a pair rounds 1e-3 to 0, and onnxruntime then
    drops the Clip that kept them positive)."""
    producer = {o: n for n in model.graph.node for o in n.output}
    seen: dict[str, None] = {}
    todo = [producer[o.name] for o in model.graph.output if o.name in producer]
    while todo:  # bounded: every node is visited once
        n = todo.pop()
        if n.name in seen or (n.op_type not in ("Conv", "Concat") and n.op_type not in _ELEMENTWISE):
            continue
        seen[n.name] = None
        if n.op_type == "Conv":  # a gate's input Concat stays float too, the walk stops there
            seen.update((producer[i].name, None) for i in n.input if i in producer and producer[i].op_type == "Concat")
        else:  # an elementwise op or a Concat reached through one (a peer box code): on up its inputs
            todo.extend(producer[i] for i in n.input if i in producer)
    return list(seen)


def quantize_int8(fp32_path: Path, int8_path: Path, calibration: Sequence[Feeds], meta: dict[str, Any]) -> Path:
    """Static INT8 (QDQ, per-channel weights, min-max calibration on ``calibration``) of one model."""
    import tempfile

    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not calibration:
        raise ValueError("INT8 calibration needs at least one input")

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(calibration)

        def get_next(self) -> Feeds | None:
            return next(self._it, None)

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        keep_float = output_tail(onnx.load(str(pre)))
        quantize_static(str(pre), str(int8_path), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=keep_float)
    model = onnx.load(str(int8_path))
    return _save_checked(model, int8_path, {**meta, "precision": "int8"})


# --- the whole run ---------------------------------------------------------------------------


@dataclass
class ExportReport:
    """What :func:`export_run` wrote and measured."""

    files: list[Path]
    parity: list[Parity]  # onnxruntime vs torch, per FP32 model
    int8: list[Parity]  # INT8 vs FP32 (onnxruntime), per quantized model
    int8_failed: dict[str, str]  # model file -> why it stayed FP32


def write_manifest(out: Path, files: Sequence[Path], sources: Sequence[Path], opset: int) -> Path:
    """``manifest.json``: every exported file with its size and sha256, and the checkpoints it came from."""
    def entry(p: Path) -> dict[str, Any]:
        return {"file": p.name, "bytes": p.stat().st_size, "sha256": sha256_of(p)}

    files_out = []
    for p in files:
        meta = read_metadata(p)
        files_out.append({**entry(p), "role": meta["role"], "variant": meta.get("variant"),
                          "precision": meta["precision"]})
    doc = {"lif_version": LIF_FORMAT_VERSION, "opset": opset, "files": files_out,
           "sources": [entry(p) for p in sources]}
    path = out / MANIFEST_FILE
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return path


def export_run(weights: str | Path, out: str | Path, opset: int = DEFAULT_OPSET, int8: bool = False,
               calib_frames: int = 10, check: bool = True, atol: float = PARITY_ATOL,
               stream: SampleStream | None = None) -> ExportReport:
    """Export a run folder to ``out`` (see the module docstring) and check what was written.

    ``check`` compares every FP32 model with torch on one real keyframe (every UAV as the ego)
    and raises :class:`ParityError` beyond ``atol``. ``int8`` quantizes every model, calibrated on
    ``calib_frames`` UAV frames (5 per keyframe) of the train split; a fusion model whose
    quantization fails stays FP32 and the report says why. ``stream`` renders those keyframes when
    the run trained on the streamed world (:data:`export.data.SampleStream`).
    """
    if opset < DEFAULT_OPSET:
        raise ValueError(f"opset {opset} is too old: GridSample needs 16 and we export at >= {DEFAULT_OPSET}")
    if int8 and calib_frames < 1:
        raise ValueError(f"calib_frames must be >= 1, got {calib_frames}")
    from export.data import grid_of  # lazy: export.data imports torch

    run = load_run(weights)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg, grid = run.cfg, grid_of(run.cfg.data)
    models: dict[str, Any] = {ENCODER_FILE: run.encoder}
    export_encoder(run.encoder, cfg, out / ENCODER_FILE, opset)
    for variant, m in run.fusions.items():
        export_fusion(m, cfg, variant, out / fusion_file(variant), opset)
        models[fusion_file(variant)] = m
    files = [out / name for name in models]
    report = ExportReport(files, [], [], {})

    if check or int8:
        frames: list[FrameInputs] = []
        for sample in real_samples(cfg, calib_frames if int8 else 1, stream):  # a keyframe holds several UAV frames
            frames.append(frame_inputs(run.encoder, cfg, sample))
            if not int8 or sum(len(f.encoder) for f in frames) >= calib_frames:
                break
        if not frames:
            raise ValueError("no keyframes to check or calibrate on: check data.source / data.dataset_dir")
        enc_cases = [f for fr in frames for f in fr.encoder]
    layout = {fusion_file(v): m.bobev_layout for v, m in run.fusions.items()}

    def fus_cases(name: str) -> list[Feeds]:
        return [f for fr in frames for f in fr.fusion[layout[name]]]

    if check:
        for name, m in models.items():
            cases = frames[0].encoder if name == ENCODER_FILE else frames[0].fusion[layout[name]]
            p = compare(name, m, session(out / name), cases, grid, atol)
            report.parity.append(p)
            if not p.ok():
                raise ParityError(f"onnxruntime and torch disagree beyond {atol}: {p.summary()}")
    if int8:
        for name in models:
            is_enc = name == ENCODER_FILE
            calib = enc_cases[:calib_frames] if is_enc else fus_cases(name)[: 2 * calib_frames]
            q = out / int8_file(name)
            try:
                quantize_int8(out / name, q, calib, read_metadata(out / name))
                p = compare(int8_file(name), session(out / name), session(q),
                            frames[0].encoder if is_enc else frames[0].fusion[layout[name]], grid)
            except Exception as exc:  # any failure of the quantizer: keep FP32 (but not for the encoder)
                if is_enc:
                    raise
                q.unlink(missing_ok=True)
                report.int8_failed[name] = f"{type(exc).__name__}: {exc}"
                continue
            report.int8.append(p)
            files.append(q)
    files.append(write_manifest(out, files, run.sources, opset))
    return report
