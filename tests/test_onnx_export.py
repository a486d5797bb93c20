"""lif export: ONNX models that match torch on real inputs, carry their metadata, quantize to INT8."""

import dataclasses
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
torch = pytest.importorskip("torch", reason="needs the [train] extra")
onnx = pytest.importorskip("onnx")

TINY = "export/configs/tiny.toml"
VARIANTS = ("full", "vpe", "bobev", "paper")
ATOL = 1e-4


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from lif.cli import main

    out = tmp_path_factory.mktemp("tiny_run")
    assert main(["train", "--config", TINY, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def exported(tiny_run, tmp_path_factory):
    """The CLI end to end: FP32 and INT8 of every model; its own parity check must pass."""
    from lif.cli import main

    out = tmp_path_factory.mktemp("onnx")
    assert main(["export", "--weights", str(tiny_run), "--out", str(out), "--int8", "--calib-frames", "5"]) == 0
    return out


@pytest.fixture(scope="module")
def frame(tiny_run):
    """Real inputs, built here independently of the export: streamed scene 0, frame 0, every UAV
    as the ego; the fusion inputs from the torch encoder's F and the peers' decoded results."""
    from export.onnx_export import frame_inputs, load_run
    from sim_link.synth import stream_samples

    run = load_run(tiny_run)
    d = run.cfg.data
    sample = next(iter(stream_samples(d.seed, [0], 1, (d.render_width_px, d.render_height_px))))
    return run, frame_inputs(run.encoder, run.cfg, sample)


FP32_FILES = ["encoder.onnx"] + [f"fusion_{v}.onnx" for v in VARIANTS]


def test_models_pass_the_checker_with_the_edge_interface_and_a_manifest(exported):
    from edge.model_files import ENCODER_INPUTS, ENCODER_OUTPUTS, FUSION_INPUTS, FUSION_OUTPUTS, int8_file

    names = FP32_FILES
    for name in names + [int8_file(n) for n in names]:
        m = onnx.load(str(exported / name))
        onnx.checker.check_model(m, full_check=True)
        assert next(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= 17
        enc = name.startswith("encoder")
        assert [i.name for i in m.graph.input] == list(ENCODER_INPUTS if enc else FUSION_INPUTS), name
        assert [o.name for o in m.graph.output] == list(ENCODER_OUTPUTS if enc else FUSION_OUTPUTS), name
        assert not any(n.op_type == "BatchNormalization" for n in m.graph.node)  # eval mode, folded
    shapes = {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim]
              for i in onnx.load(str(exported / "encoder.onnx")).graph.input}
    assert shapes == {"images": [1, 5, 3, 112, 200], "sample_grid": [1, 0, 64, 2],  # 0: dynamic (slots)
                      "sample_count": [1, 2, 64, 64]}
    manifest = json.loads((exported / "manifest.json").read_text())
    listed = {f["file"]: f for f in manifest["files"]}
    assert set(listed) == set(names + [int8_file(n) for n in names])
    for name, f in listed.items():
        data = (exported / name).read_bytes()
        assert f["sha256"] == hashlib.sha256(data).hexdigest() and f["bytes"] == len(data)
    assert [s["file"] for s in manifest["sources"]] == ["config.toml", "stage1.pt", "stage2.pt", "stage2_vpe.pt",
                                                        "stage2_bobev.pt", "stage2_paper.pt"]


def test_metadata_round_trips_and_says_what_the_edge_needs(exported, tiny_run):
    from edge.model_files import LIF_FORMAT_VERSION
    from edge.results import Thresholds
    from export.config import config_to_dict, load_config
    from export.onnx_export import model_metadata, read_metadata
    from lifcore.bev_sampling import DEFAULT_HEIGHTS_M
    from lifcore.box_coding import REG_CHANNELS

    cfg = load_config(tiny_run / "config.toml")
    enc = read_metadata(exported / "encoder.onnx")
    assert enc == model_metadata(cfg, "encoder")
    assert enc["lif_version"] == LIF_FORMAT_VERSION and enc["role"] == "encoder" and enc["precision"] == "fp32"
    assert enc["reg_channels"] == list(REG_CHANNELS)
    assert enc["bev_grid"] == {"x_min_m": -102.4, "x_max_m": 102.4, "y_min_m": -102.4, "y_max_m": 102.4,
                               "cell_m": 3.2, "rows": 64, "cols": 64}
    assert (enc["image_width_px"], enc["image_height_px"], enc["n_cameras"]) == (200, 112, 5)
    assert tuple(enc["sample_heights_m"]) == DEFAULT_HEIGHTS_M and enc["classes"] == ["car"]
    assert enc["thresholds"] == dataclasses.asdict(Thresholds())
    assert enc["train_config"] == json.loads(json.dumps(config_to_dict(cfg)))
    flags_of = [(True, True, "offset"), (True, False, "offset"), (False, True, "offset"), (True, True, "paper")]
    for v, flags in zip(VARIANTS, flags_of, strict=True):
        meta = read_metadata(exported / f"fusion_{v}.onnx")
        assert (meta["role"], meta["variant"], meta["use_vpe"], meta["use_bobev"], meta["bobev_layout"]) == \
            ("fusion", v, *flags)
        q = read_metadata(exported / f"fusion_{v}_int8.onnx")
        assert q["precision"] == "int8" and {**q, "precision": "fp32"} == meta


def test_read_metadata_rejects_a_foreign_model(tmp_path):
    from export.onnx_export import read_metadata

    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    g = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g", [x],
                               [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])])
    onnx.save(onnx.helper.make_model(g), str(tmp_path / "other.onnx"))
    with pytest.raises(ValueError, match="no lif_version"):
        read_metadata(tmp_path / "other.onnx")


def _assert_parity(p):
    """Outputs within 1e-4; decoded boxes identical (paired within 1e-4) except a peak that a
    near-flat, barely trained heatmap ties with its neighbour to ~1e-7 (see Parity)."""
    assert p.cases > 0 and max(p.max_abs.values()) <= ATOL, p.summary()
    assert p.n_boxes[0] > 0 and p.box_max_abs <= ATOL, p.summary()
    assert p.n_unexplained == 0 and p.n_unpaired <= 2 * p.n_boundary, p.summary()
    assert abs(p.n_boxes[0] - p.n_boxes[1]) <= p.n_boundary and p.ok(), p.summary()


def test_encoder_matches_torch_on_a_real_frame(exported, frame):
    from export.data import grid_of
    from export.onnx_export import compare, session

    run, inputs = frame
    p = compare("encoder.onnx", run.encoder, session(exported / "encoder.onnx"), inputs.encoder,
                grid_of(run.cfg.data))
    print(p.summary())
    _assert_parity(p)
    assert set(p.max_abs) == {"bev_feat", "heatmap", "reg", "det2d_heat", "det2d_reg"}


@pytest.mark.parametrize("variant", VARIANTS)
def test_fusion_matches_torch_on_real_messages(exported, frame, variant):
    from export.data import grid_of
    from export.onnx_export import compare, session

    run, inputs = frame
    cases = inputs.fusion[run.fusions[variant].bobev_layout]
    assert any(f["vpe_map"].any() for f in cases) and any(f["bobev"].any() for f in cases)
    sess = session(exported / f"fusion_{variant}.onnx")
    p = compare(f"fusion_{variant}", run.fusions[variant], sess, cases, grid_of(run.cfg.data))
    print(p.summary())
    _assert_parity(p)
    # the input a variant ignores is still there, and still ignored
    feeds = dict(cases[1])
    ref = sess.run(None, feeds)
    ignored = {"full": None, "vpe": "bobev", "bobev": "vpe_map", "paper": None}[variant]
    if ignored:
        feeds[ignored] = np.random.default_rng(0).random(feeds[ignored].shape, dtype=np.float32)
        assert all(np.array_equal(a, b) for a, b in zip(ref, sess.run(None, feeds), strict=True))


def test_decoded_box_comparison_excuses_ties_only():
    from export.onnx_export import pair_rows, peak_flips

    hm = np.full((8, 8), 0.01, np.float32)
    hm[2, 2], hm[2, 3] = 0.5, 0.5 - 1e-7  # a near-tie: either may be the peak
    hm[6, 6] = 0.8
    tied = hm.copy()
    tied[2, 3] = 0.5 + 1e-7
    assert peak_flips(hm, tied, 0.1, ATOL) == (2, 0)
    moved = hm.copy()
    moved[6, 6], moved[5, 5] = 0.01, 0.8  # a real difference
    assert peak_flips(hm, moved, 0.1, ATOL)[1] == 2
    a = np.array([[0.0, 1.0, 3.1], [5.0, 5.0, 0.0]])
    assert pair_rows(a, a[::-1] + 1e-6, ATOL) == (2, pytest.approx(1e-6, rel=1e-3))
    assert pair_rows(a, a + [0, 0, 1e-3], ATOL)[0] == 0
    yaw = np.array([[np.pi - 1e-6]])
    assert pair_rows(yaw, -yaw, ATOL, angle_cols=(0,))[0] == 1  # ±π is one angle


def test_int8_models_run_and_stay_close_to_fp32(exported, frame):
    from export.data import grid_of
    from export.onnx_export import compare, session

    run, inputs = frame
    grid = grid_of(run.cfg.data)
    for name, cases in [("encoder", inputs.encoder)] + [(f"fusion_{v}", inputs.fusion[run.fusions[v].bobev_layout])
                                                         for v in VARIANTS]:
        q = onnx.load(str(exported / f"{name}_int8.onnx"))
        ops = {n.op_type for n in q.graph.node}
        assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops
        assert any(t.data_type == onnx.TensorProto.INT8 for t in q.graph.initializer)  # int8 weights
        p = compare(f"{name}_int8", session(exported / f"{name}.onnx"), session(exported / f"{name}_int8.onnx"),
                    cases, grid)
        print(f"{name}_int8: heatmap max |diff| vs fp32 {p.max_abs['heatmap']:.2e}, "
              f"boxes fp32 {p.n_boxes[0]} / int8 {p.n_boxes[1]}")
        assert p.cases == len(cases) and p.max_abs["heatmap"] < 0.05  # close-ish; the tiny head is near flat
    assert (exported / "encoder_int8.onnx").stat().st_size < (exported / "encoder.onnx").stat().st_size


def test_cli_says_what_is_missing(tmp_path, capsys):
    from lif.cli import main

    missing = tmp_path / "nope"
    assert main(["export", "--weights", str(missing), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "lif export: error:" in err and "not found" in err and "lif train" in err
    run = tmp_path / "half"
    run.mkdir()
    (run / "config.toml").write_text(open(TINY).read())
    assert main(["export", "--weights", str(run), "--out", str(tmp_path / "o")]) == 2
    assert "no stage1.pt" in capsys.readouterr().err
    assert main(["export", "--weights", str(run), "--out", str(tmp_path / "o"), "--opset", "16"]) == 2
    assert "opset 16" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_metadata_reads_without_torch(exported):
    """The drone has no torch: the reader and ``lif export --help`` must not import it."""
    code = ("import sys; sys.modules['torch'] = None\n"
            "from export.onnx_export import read_metadata\n"
            f"print(read_metadata({str(exported / 'fusion_vpe.onnx')!r})['variant'])\n"
            "from lif.cli import main\n"
            "raise SystemExit(main(['export', '--help']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("vpe\n") and "--calib-frames" in r.stdout


def test_precision_bench_scores_torch_fp32_and_int8_on_the_same_split(tiny_run, exported):
    """``lif.bench_precision``: onnxruntime FP32 gives torch's numbers (same boxes), INT8 its own row."""
    from lif.bench_precision import run

    table = run(tiny_run, exported)
    assert set(table) == {f"{m}, {b}" for m in ("No fusion", "LIF full")
                          for b in ("torch", "onnxruntime FP32", "onnxruntime INT8")}
    for m in ("No fusion", "LIF full"):
        assert table[f"{m}, onnxruntime FP32"]["mAP"] == pytest.approx(table[f"{m}, torch"]["mAP"], abs=0.01)
    assert all(0.0 <= r["mAP"] <= 1.0 for r in table.values())


@pytest.mark.slow
def test_shipped_onnx_models_are_what_lif_export_writes_from_the_shipped_weights(tmp_path):
    """edge/models/default is `lif export --weights export/weights/default --int8` output: the same graphs, and
    weights within float rounding (not bytes: on another CPU the folding and calibration round differently)."""
    from edge.model_files import sha256_of
    from export.onnx_export import export_run

    shipped = ROOT / "edge" / "models" / "default"
    manifest = json.loads((shipped / "manifest.json").read_text())
    for src in manifest["sources"]:  # made from the checkpoints that are shipped now
        assert sha256_of(ROOT / "export" / "weights" / "default" / src["file"]) == src["sha256"], src["file"]
    for f in manifest["files"]:
        assert sha256_of(shipped / f["file"]) == f["sha256"], f["file"]
    from sim_link.synth import stream_samples

    export_run(ROOT / "export" / "weights" / "default", tmp_path, int8=True, stream=stream_samples)
    again = json.loads((tmp_path / "manifest.json").read_text())
    assert [f["file"] for f in again["files"]] == [f["file"] for f in manifest["files"]]
    for f in manifest["files"]:
        assert_same_model(shipped / f["file"], tmp_path / f["file"])


# what export's float arithmetic may differ by between CPUs (BN folding, calibration reductions): an AVX2 and an
# AVX-512 machine gave up to 4.8e-7 on the encoder's weights (issue 14); an INT8 value may then round one step apart
FLOAT_ATOL, FLOAT_RTOL, INT_ATOL = 1e-5, 1e-4, 1


def assert_same_model(path_a: Path, path_b: Path) -> None:
    """Two exports of one checkpoint: the same graph exactly (nodes, their inputs, outputs and attributes, the
    graph's inputs and outputs), and the same initializers (names, shapes, dtypes) within the tolerances above."""
    import onnx
    from onnx import numpy_helper

    a, b = onnx.load(str(path_a)), onnx.load(str(path_b))
    assert a.opset_import == b.opset_import, path_a.name

    def nodes(m):
        return [(n.op_type, list(n.input), list(n.output), [x.SerializeToString() for x in n.attribute])
                for n in m.graph.node]

    assert nodes(a) == nodes(b), f"{path_a.name}: the graphs differ"
    assert [i.SerializeToString() for i in a.graph.input] == [i.SerializeToString() for i in b.graph.input]
    assert [o.SerializeToString() for o in a.graph.output] == [o.SerializeToString() for o in b.graph.output]
    ta = {t.name: numpy_helper.to_array(t) for t in a.graph.initializer}
    tb = {t.name: numpy_helper.to_array(t) for t in b.graph.initializer}
    assert sorted(ta) == sorted(tb), f"{path_a.name}: the initializers differ"
    for name, x in ta.items():
        y = tb[name]
        assert x.shape == y.shape and x.dtype == y.dtype, f"{path_a.name}:{name}"
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(y, x, rtol=FLOAT_RTOL, atol=FLOAT_ATOL, err_msg=f"{path_a.name}:{name}")
        else:
            diff = np.abs(x.astype(np.int64) - y.astype(np.int64))
            assert diff.max(initial=0) <= INT_ATOL, f"{path_a.name}:{name} differs by {diff.max()}"


@pytest.mark.parametrize("variant", ["full", "bobev"])
def test_shipped_int8_fusion_is_finite_with_nothing_received_and_with_one_box(variant):
    """The INT8 fusion's output tail (the peer paths take logs of BoBEV values) stays float: a QDQ pair there
    once rounded the clamped values to 0 and made every cell NaN, boxes received or not."""
    import onnxruntime as ort

    from export.config import load_config
    from export.data import grid_of
    from lifcore.raster import rasterize_boxes

    models = ROOT / "edge" / "models" / "default"
    grid = grid_of(load_config(ROOT / "export" / "weights" / "default" / "config.toml").data)
    fp32, int8 = (ort.InferenceSession(str(models / f"fusion_{variant}{s}.onnx"), providers=["CPUExecutionProvider"])
                  for s in ("", "_int8"))
    feat = np.random.default_rng(0).random((1, 64, *grid.shape), dtype=np.float32) * 0.3
    one = rasterize_boxes(np.array([[5.0, -3.0, 0.8, 4.5, 1.9, 1.5, 0.6]]), [0.7], grid, "offset")[None]
    for bobev in (np.zeros_like(one), one):
        feeds = {"bev_feat": feat, "vpe_map": np.zeros((1, 1, *grid.shape), np.float32), "bobev": bobev}
        for want, got in zip(fp32.run(None, feeds), int8.run(None, feeds), strict=True):
            assert np.all(np.isfinite(got)), f"fusion_{variant}_int8: {int(np.sum(~np.isfinite(got)))} cells not finite"
            assert np.abs(got - want).max() < 2.0


def test_bev_decode_comparison_excuses_nms_ties_and_threshold_ties_only():
    from export.onnx_export import bev_decode_flips
    from lifcore.bev_grid import BevGrid
    from lifcore.box_coding import N_REG, decode

    grid = BevGrid(-6.4, 6.4, -6.4, 6.4, 1.6)

    def kept(outs: dict, max_boxes: int) -> np.ndarray:
        return decode(outs["heatmap"][0, 0], outs["reg"][0], grid, 0.1, max_boxes)[1]

    hm = np.full((1, 1, 8, 8), 0.01, np.float32)
    hm[0, 0, 2, 2], hm[0, 0, 2, 3] = 0.5, 0.5 - 1e-7  # two candidates 1.6 m apart: no NMS decision between them
    hm[0, 0, 6, 6] = 0.8
    ref = {"heatmap": hm, "reg": np.zeros((1, N_REG, 8, 8), np.float32)}
    assert bev_decode_flips(ref, ref, grid, 0.1, ATOL, 500, kept(ref, 500)) == (0, 0)
    near = {"heatmap": hm, "reg": ref["reg"].copy()}
    near["reg"][0, 0, 2, 3] = -0.5  # now 0.8 m from the other, scores tied: either may be kept
    assert bev_decode_flips(near, near, grid, 0.1, ATOL, 500, kept(near, 500)) == (1, 0)
    crossed = {"heatmap": hm.copy(), "reg": ref["reg"]}
    crossed["heatmap"][0, 0, 6, 6] = 0.01  # a candidate lost away from the threshold: a real difference
    assert bev_decode_flips(ref, crossed, grid, 0.1, ATOL, 500, kept(ref, 500)) == (0, 1)
    # two boxes kept at most: the two near-equal candidates at 0.5 straddle the cut, either may be the one kept
    assert bev_decode_flips(ref, ref, grid, 0.1, ATOL, 2, kept(ref, 2)) == (2, 0)
