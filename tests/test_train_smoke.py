"""Training smoke test: one hand-made UAV frame, a few steps, the loss falls."""

import numpy as np
import pytest

from lifcore.bev_grid import BevGrid
from lifcore.camera import Camera, intrinsics_from_hfov
from lifcore.rotations import FLU_FROM_OPTICAL, rot_y, rot_z
from lifcore.transforms import make_transform
from lifcore.uav3d.records import CAMERA_NAMES, CameraView, Sample, UavView, channel_name

torch = pytest.importorskip("torch", reason="needs the [train] extra")


def hand_made_sample(seed=0, n_boxes=12):
    rng = np.random.default_rng(seed)
    K = intrinsics_from_hfov(800, 450, 90.0)
    body = make_transform(rot_z(0.2), [5.0, -3.0, 65.0])
    views = []
    for name, yaw, pitch in zip(CAMERA_NAMES, [0, np.pi, np.pi / 2, -np.pi / 2, 0], [0.8] * 4 + [np.pi / 2],
                                strict=True):
        world_from_cam = body @ make_transform(rot_z(yaw) @ rot_y(pitch) @ FLU_FROM_OPTICAL, [0, 0, 0])
        img = rng.integers(0, 255, (450, 800, 3), dtype=np.uint8)
        views.append(CameraView(channel_name(name, 0), Camera(K, world_from_cam, 800, 450), 0, name,
                                image_source=lambda img=img: img))
    boxes = np.column_stack([rng.uniform(-60, 60, (n_boxes, 2)) + [5, -3], np.full(n_boxes, 0.78),
                             np.full(n_boxes, 4.6), np.full(n_boxes, 1.9), np.full(n_boxes, 1.55),
                             rng.uniform(-np.pi, np.pi, n_boxes)])
    vis = np.ones((n_boxes, 1, 5), bool)
    return Sample("tok", "scene-0000", 0, 0, boxes, ("car",) * n_boxes, tuple(f"i{i}" for i in range(n_boxes)),
                  (UavView(0, body, tuple(views)),), visible=vis)


def test_example_shapes_and_training_steps_reduce_loss():
    from export.data import uav_example
    from export.losses import detection_losses
    from export.models import LifEncoder, ModelConfig

    torch.manual_seed(0)
    cfg = ModelConfig(image_width_px=200, image_height_px=112, img_channels=16, bev_channels=16,
                      bev_mid_channels=16, head_channels=16)
    grid = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
    ex = uav_example(hand_made_sample(), 0, grid, (200, 112))
    assert ex["images"].shape == (5, 3, 112, 200)
    assert ex["sample_grid"].shape == (5, 2 * 64, 64, 2)
    assert ex["heatmap"].shape == (1, 64, 64) and ex["bev_mask"].sum() > 0
    assert ex["det2d_heat"].shape == (5, 1, 14, 25)
    from edge.preprocess import slot_geometry

    batch = {k: torch.from_numpy(v)[None] for k, v in ex.items()}
    g, count = slot_geometry(ex["sample_grid"], ex["sample_valid"], 112)
    batch["sample_grid"], batch["sample_count"] = torch.from_numpy(g)[None], torch.from_numpy(count)[None]
    model = LifEncoder(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = last = None
    for _ in range(12):
        _, heat, reg, h2, r2 = model(batch["images"], batch["sample_grid"], batch["sample_count"])
        losses = detection_losses({"heatmap": heat, "reg": reg, "det2d_heat": h2, "det2d_reg": r2}, batch)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        first = first if first is not None else losses["total"].item()
        last = losses["total"].item()
    assert np.isfinite(last) and last < 0.7 * first


TINY = "export/configs/tiny.toml"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from lif.cli import main

    out = tmp_path_factory.mktemp("tiny_run")
    assert main(["train", "--config", TINY, "--out", str(out)]) == 0
    return out


def test_lif_train_tiny_config_runs_both_stages_and_resumes(tiny_run):
    from export.config import load_config
    from lif.cli import main

    cfg_path, tmp_path = TINY, tiny_run
    load_config(cfg_path)  # the shipped configs parse
    load_config("export/configs/default.toml")
    s1 = torch.load(tmp_path / "stage1.pt", weights_only=False)
    s2 = torch.load(tmp_path / "stage2.pt", weights_only=False)
    assert s1["step"] == 3 and s2["step"] == 3
    assert (s2["use_vpe"], s2["use_bobev"], s2["bobev_layout"]) == (True, True, "offset")
    for name, flags in (("stage2_vpe", (True, False, "offset")), ("stage2_bobev", (False, True, "offset")),
                        ("stage2_paper", (True, True, "paper"))):  # the ablations
        st = torch.load(tmp_path / f"{name}.pt", weights_only=False)
        assert st["step"] == 3 and (st["use_vpe"], st["use_bobev"], st["bobev_layout"]) == flags
    for name in ("early", "intermediate"):  # the trained bounds
        assert torch.load(tmp_path / f"{name}.pt", weights_only=False)["step"] == 2
    assert (tmp_path / "config.toml").read_text() == open(cfg_path).read()
    # a finished run resumes to "nothing to do" and keeps its weights
    assert main(["train", "--config", cfg_path, "--out", str(tmp_path)]) == 0
    again = torch.load(tmp_path / "stage1.pt", weights_only=False)
    assert all(torch.equal(again["model"][k], v) for k, v in s1["model"].items())


def test_config_rejects_unknown_keys_and_wrong_types(tmp_path):
    from export.config import load_config

    p = tmp_path / "c.toml"
    p.write_text("[stage1]\nstepz = 3\n")
    with pytest.raises(ValueError, match=r"unknown key.*stepz"):
        load_config(p)
    p.write_text("[stage1]\nsteps = 'many'\n")
    with pytest.raises(ValueError, match=r"stage1\.steps must be int"):
        load_config(p)


def test_default_preset_trains_on_50_towns_and_validates_on_10_full_scenes():
    """The README's table is on 10 val scenes x 20 frames; training sees 50 other towns."""
    from export.config import load_config
    from export.data import split_scenes

    cfg = load_config("export/configs/default.toml").data
    train, val = split_scenes(cfg, "train"), split_scenes(cfg, "val")
    assert len(train) == 50 and cfg.n_frames == 4
    assert val == [1, 3, 5, 21, 23, 25, 41, 43, 45, 61] and cfg.eval_frames == 20
    assert not set(train) & set(val)


def test_methods_bench_scores_every_method_and_draws_fig3(tiny_run, tmp_path, capsys):
    """The benchmark end to end on a 1-frame val split: every row of the table, with the
    bytes a peer sends, the submission files for lif eval, and the picture."""
    from lif.bench_methods import METHOD_ROWS, main
    from lif.ship import ship

    weights = tmp_path / "weights"
    ship(tiny_run, weights)
    assert "opt" not in torch.load(weights / "stage1.pt", weights_only=False)
    fig, table_json, pred = tmp_path / "fig3.jpg", tmp_path / "t.json", tmp_path / "pred"
    assert main(["--weights", str(weights), "--json", str(table_json), "--figure", str(fig),
                 "--pred-dir", str(pred), "--markdown"]) == 0
    import json

    table = json.loads(table_json.read_text())
    assert list(table) == list(METHOD_ROWS)
    for row in table.values():
        assert all(np.isfinite(v) for v in row.values()) and 0.0 <= row["mAP"] <= 1.0
    b = {k: v["bytes_per_agent_frame"] for k, v in table.items()}
    full, base = "LIF full (ours, 10-ch BoBEV)", "LIF base (ours, 10-ch BoBEV)"
    assert b["No fusion"] == 0 and b["Intermediate (max, trained)"] == 16 * 64 * 64 * 2  # tiny: C=16, 64x64, 3.2 m
    assert b[full] >= b["Late fusion"] == b[base] > 0 and b["Early fusion (trained)"] > 1000
    assert fig.stat().st_size > 0 and len(list(pred.glob("*.json"))) == len(METHOD_ROWS)
    out = capsys.readouterr().out
    assert "LIF full" in out and "bytes/frame" in out and f"| {full} | " in out


def test_a_longer_run_starts_from_the_shipped_weights(tiny_run, tmp_path):
    """`lif.ship` keeps no optimiser or RNG state: a run folder holding a shipped stage1.pt continues from its
    weights and step with a fresh optimiser (a longer preset started from the shipped weights, e.g. on a GPU)
    instead of failing on the missing state."""
    from lif.cli import main
    from lif.ship import ship

    shipped = tmp_path / "shipped"
    ship(tiny_run, shipped)
    assert "opt" not in torch.load(shipped / "stage1.pt", weights_only=False)
    run = tmp_path / "longer"
    run.mkdir()
    (run / "stage1.pt").write_bytes((shipped / "stage1.pt").read_bytes())
    longer = tmp_path / "longer.toml"
    longer.write_text(open(TINY).read().replace("[stage1]\nsteps = 3", "[stage1]\nsteps = 5"))
    assert main(["train", "--config", str(longer), "--out", str(run), "--stage", "1"]) == 0
    after = torch.load(run / "stage1.pt", weights_only=False)
    assert after["step"] == 5 and "opt" in after
    before = torch.load(shipped / "stage1.pt", weights_only=False)["model"]
    assert any(not torch.equal(after["model"][k], v) for k, v in before.items())  # it trained on from them


def test_gate_loss_pulls_the_gate_toward_the_value_nearer_the_target_where_a_peer_box_is():
    """``export.losses.gate_loss``: at an object's centre cell with a peer's box, per channel, BCE toward 1 where the
    peer's value is nearer the target than the head's own, toward 0 where the head's is; cells without a peer
    box and padded objects do not count."""
    from export.losses import gate_loss
    from lifcore.box_coding import DIR_CHANNEL

    C = 9
    gt = torch.zeros(1, 2, C)
    gt[0, :, DIR_CHANNEL] = 1.0  # heading along the bin's normal: sigmoid(logit) -> 1 is right
    own = torch.zeros(1, C, 4, 4)
    peer = torch.zeros(1, C, 4, 4)
    own[0, :, 1, 1], peer[0, :, 1, 1] = 0.5, 0.1  # at cell (1, 1) the peer is nearer on every channel ...
    own[0, DIR_CHANNEL, 1, 1], peer[0, DIR_CHANNEL, 1, 1] = -4.0, 4.0  # ... the direction bin too (as a logit)
    own[0, 0, 1, 1], peer[0, 0, 1, 1] = 0.1, 0.5  # ... but channel 0, where the head's own value is
    present = torch.zeros(1, 1, 4, 4)
    present[0, 0, 1, 1] = 1.0
    batch = {"bev_cells": torch.tensor([[[1, 1], [2, 2]]]), "bev_reg": gt, "bev_mask": torch.tensor([[1.0, 1.0]])}
    big = 20.0
    right = torch.full((1, C, 4, 4), big)
    right[0, 0] = -big
    parts = {"gate_logit": right, "reg_own": own, "peer": peer, "present": present}
    assert float(gate_loss(parts, batch)) < 1e-6  # every channel's gate already on the nearer side
    parts["gate_logit"] = -right
    assert float(gate_loss(parts, batch)) == pytest.approx(big, rel=1e-3)  # each on the wrong side: BCE ~ |logit|
    parts["gate_logit"] = torch.zeros(1, C, 4, 4)
    assert float(gate_loss(parts, batch)) == pytest.approx(np.log(2.0), rel=1e-6)
    # the second object's cell (2, 2) has no peer box: whatever its gate says costs nothing
    parts["gate_logit"] = right.clone()
    parts["gate_logit"][0, :, 2, 2] = -big * right[0, :, 2, 2].sign()
    assert float(gate_loss(parts, batch)) < 1e-6
    present[0, 0, 1, 1] = 0.0  # no peer box anywhere: no term
    assert float(gate_loss(parts, batch)) == 0.0
