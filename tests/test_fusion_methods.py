"""The fusion networks and the baselines' building blocks behave as the table assumes."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lifcore.bev_grid import BevGrid

torch = pytest.importorskip("torch", reason="needs the [train] extra")

SMALL = dict(image_width_px=200, image_height_px=112, img_channels=16, bev_channels=16, bev_mid_channels=16,
             head_channels=16)


def _encoder_inputs(seed=0):
    from export.data import uav_example
    from tests.test_train_smoke import hand_made_sample

    grid = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
    ex = uav_example(hand_made_sample(seed), 0, grid, (200, 112))
    b = {k: torch.from_numpy(v)[None] for k, v in ex.items()}
    b["camera_grid"], b["camera_valid"] = b.pop("sample_grid"), b.pop("sample_valid")
    b["sample_grid"], b["sample_count"] = _slots(ex["sample_grid"], ex["sample_valid"])
    return grid, b


def _slots(camera_grid, camera_valid):
    from edge.preprocess import slot_geometry

    g, c = slot_geometry(np.asarray(camera_grid), np.asarray(camera_valid), 112)
    return torch.from_numpy(g)[None], torch.from_numpy(c)[None]


def test_untrained_fusion_is_exactly_the_single_agent_head():
    """Stage 2 starts from stage 1: with the head copied and the block at zero, F -> same outputs,
    whatever the peers sent (the block's output layers start at zero); where no received box covers a
    cell, the offset layout's peer-box path leaves the regression alone."""
    from export.models import LifEncoder, LifFusion, ModelConfig

    torch.manual_seed(0)
    cfg = ModelConfig(**SMALL)
    enc = LifEncoder(cfg).eval()
    for layout, n_ch in (("offset", 10), ("paper", 5)):
        fusion = LifFusion(cfg, use_vpe=False, use_bobev=True, bobev_layout=layout).eval()
        fusion.init_from_encoder(enc)
        f = torch.rand(2, 16, 64, 64)
        bobev = torch.rand(2, n_ch, 64, 64)
        if layout == "offset":
            bobev[:, -1] = 0.0  # count: no box anywhere
        h_enc, r_enc = enc.head(f)
        h_fus, r_fus = fusion(f, torch.zeros(2, 1, 64, 64), bobev)
        assert torch.allclose(h_enc, h_fus) and torch.allclose(r_enc, r_fus)


def _one_box_bobev(box, grid):
    from lifcore.raster import rasterize_boxes

    return torch.from_numpy(rasterize_boxes(np.asarray([box]), [0.8], grid, "offset"))[None]


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-48, 48), y=st.floats(-48, 48), length=st.floats(3.0, 6.0), width=st.floats(1.5, 2.5),
       height=st.floats(1.2, 2.0), yaw=st.floats(-3.14159, 3.14159))
def test_peer_box_code_decodes_to_the_box_the_peer_sent(x, y, length, width, height, yaw):
    """The peer-box path's target is the received box itself: its code at the box's centre cell decodes
    (lifcore.box_coding.decode, the edge's decoder) to the box, to float32 rounding (z is not sent)."""
    from export.models import peer_box_code
    from lifcore.box_coding import decode
    from lifcore.rotations import wrap_angle

    grid = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
    box = np.array([x, y, 0.9, length, width, height, yaw])
    code = peer_box_code(_one_box_bobev(box, grid))[0].numpy()
    rc, _ = grid.xy_to_cell(box[None, :2])
    heat = np.zeros(grid.shape, np.float32)
    heat[rc[0, 0], rc[0, 1]] = 1.0
    out, _ = decode(heat, code, grid)
    err = out[0] - box
    err[6] = wrap_angle(err[6])
    assert np.all(np.abs(err[[0, 1, 3, 4, 5]]) < 1e-4) and abs(err[6]) < 1e-3, err


def test_untrained_peer_box_path_blends_evenly_where_a_box_was_received():
    """At the cells a received box covers, the untrained path gives the mean of the head's regression and
    the box's own parameters (gate 0.5), and never touches z; elsewhere the head's regression."""
    from export.models import LifFusion, ModelConfig, peer_box_code

    torch.manual_seed(0)
    grid = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
    fusion = LifFusion(ModelConfig(**SMALL), use_vpe=False, use_bobev=True, bobev_layout="offset").eval()
    bobev = _one_box_bobev(np.array([3.3, -7.1, 0.9, 4.5, 1.9, 1.5, 0.7]), grid)
    f = torch.rand(1, 16, 64, 64)
    with torch.no_grad():
        _, reg_none = fusion(f, torch.zeros(1, 1, 64, 64), torch.zeros_like(bobev))
        _, reg = fusion(f, torch.zeros(1, 1, 64, 64), bobev)
    covered = bobev[0, -1] > 0
    want = 0.5 * (reg_none + peer_box_code(bobev))
    want[:, 2] = reg_none[:, 2]
    assert covered.sum() >= 3
    assert torch.allclose(reg[0][:, covered], want[0][:, covered], atol=1e-5)
    assert torch.equal(reg[0][:, ~covered], reg_none[0][:, ~covered])


def test_peer_heat_path_moves_the_heat_towards_the_peers_score_only_where_a_box_was_received():
    """Untrained, the heat path moves the fused logit sigmoid(-2) of the way to the peer's (its score times
    the targets' Gaussian of the distance to the box's centre) at the cells the box covers, nowhere else;
    with the gate open, the fused heat at the box's centre cell is the score the peer sent."""
    from export.models import LifFusion, ModelConfig, PeerHeatPath

    torch.manual_seed(0)
    grid = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
    fusion = LifFusion(ModelConfig(**SMALL), use_vpe=False, use_bobev=True, bobev_layout="offset").eval()
    box = np.array([3.3, -7.1, 0.9, 4.5, 1.9, 1.5, 0.7])
    rc, _ = grid.xy_to_cell(box[None, :2])
    r, c = int(rc[0, 0]), int(rc[0, 1])
    bobev = _one_box_bobev(box, grid)
    f = torch.rand(1, 16, 64, 64)
    logit = lambda p: torch.log(p) - torch.log1p(-p)  # noqa: E731
    with torch.no_grad():
        heat_none, _ = fusion(f, torch.zeros(1, 1, 64, 64), torch.zeros_like(bobev))
        heat, _ = fusion(f, torch.zeros(1, 1, 64, 64), bobev)
        covered = bobev[0, -1] > 0
        assert torch.equal(heat[0, 0][~covered], heat_none[0, 0][~covered])
        moved = logit(heat[0, 0][covered]) - logit(heat_none[0, 0][covered])
        assert torch.all(moved.abs() > 1e-4)
        g = float(torch.sigmoid(torch.tensor(-2.0)))
        path = PeerHeatPath(16, 10)
        path.gate.bias.fill_(30.0)  # open
        opened = torch.sigmoid(path(torch.rand(1, 16, 64, 64), bobev, torch.zeros(1, 1, 64, 64)))
    sent = float(bobev[0, 7, r, c])  # the score the peer sent with its box
    d2 = 4.0 * float(bobev[0, 0, r, c] ** 2 + bobev[0, 1, r, c] ** 2)
    assert d2 < 0.5 and abs(sent - 0.8) < 1e-6
    assert abs(float(opened[0, 0, r, c]) - sent * np.exp(-d2 / (2 * (5 / 6) ** 2))) < 1e-4
    at = (heat_none[0, 0, r, c], heat[0, 0, r, c])
    want = logit(at[0]) + g * (logit(opened[0, 0, r, c]) - logit(at[0]))
    assert abs(float(logit(at[1]) - want)) < 1e-3


@pytest.mark.parametrize("layout", ["offset", "paper"])
def test_fusion_padded_for_export_computes_the_same_function(layout):
    """The exported fusion widens its block's input with zero channels (onnxruntime's blocked layout
    needs a multiple of 16): with every weight trained (random here, BatchNorm statistics too), the
    widened copy gives the original's outputs, and the original is left as it was."""
    from export.models import LifFusion, ModelConfig, padded_for_export

    torch.manual_seed(1)
    cfg = ModelConfig(**SMALL)
    fusion = LifFusion(cfg, use_vpe=True, use_bobev=True, bobev_layout=layout).eval()
    with torch.no_grad():
        for p in fusion.parameters():
            p.copy_(torch.randn_like(p) * 0.3)
        for m in fusion.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn_like(m.running_mean) * 0.2)
                m.running_var.copy_(torch.rand_like(m.running_var) + 0.5)
    before = {k: v.clone() for k, v in fusion.state_dict().items()}
    wide = padded_for_export(fusion)
    c_in = fusion.block.local[0].in_channels
    assert wide.block.local[0].in_channels % 16 == 0 and wide.block_input_pad == -c_in % 16 > 0
    f, vpe = torch.rand(2, 16, 64, 64), torch.rand(2, 1, 64, 64)
    bobev = torch.rand(2, fusion.bobev_channels, 64, 64)
    with torch.no_grad():
        for a, b in zip(fusion(f, vpe, bobev), wide(f, vpe, bobev), strict=True):
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)
    assert all(torch.equal(v, fusion.state_dict()[k]) for k, v in before.items())
    assert padded_for_export(wide).block_input_pad == wide.block_input_pad  # idempotent


def test_untrained_intermediate_fusion_is_the_single_agent_head():
    from export.baselines import IntermediateFusion
    from export.models import LifEncoder, ModelConfig

    torch.manual_seed(0)
    cfg = ModelConfig(**SMALL)
    enc = LifEncoder(cfg).eval()
    inter = IntermediateFusion(cfg).eval()
    inter.init_from_encoder(enc)
    f, peers = torch.rand(2, 16, 64, 64), torch.rand(2, 16, 64, 64)
    assert all(torch.allclose(a, b) for a, b in zip(enc.head(f), inter(f, peers), strict=True))


def test_split_encoder_equals_forward_and_takes_any_number_of_cameras():
    from export.models import LifEncoder, ModelConfig

    torch.manual_seed(0)
    enc = LifEncoder(ModelConfig(**SMALL)).eval()
    _, b = _encoder_inputs()
    with torch.no_grad():
        f, heat, _reg, _, _ = enc(b["images"], b["sample_grid"], b["sample_count"])
        f4, _, _ = enc.image_features(b["images"][0])
        f2, heat2, _ = enc.bev_from_features(f4[None], b["sample_grid"], b["sample_count"])
        assert torch.allclose(f, f2, atol=1e-6) and torch.allclose(heat, heat2, atol=1e-6)
        # the same 5 cameras twice (Early fusion's stacking) average to the same BEV
        f4x2 = torch.cat([f4, f4])[None]
        g2, c2 = _slots(b["camera_grid"][0].repeat(2, 1, 1, 1), b["camera_valid"][0].repeat(2, 1, 1, 1))
        f3, _, _ = enc.bev_from_features(f4x2, g2, c2)
        assert torch.allclose(f, f3, atol=1e-5)


def test_atlas_view_transform_equals_sampling_each_camera_and_averaging():
    """The slot/atlas sampling the network uses is the per-camera grid_sample averaged over the
    cameras that see a point (the formulation it replaced), up to float32 coordinate rounding."""
    import torch.nn.functional as F  # noqa: N812

    from export.models import view_transform

    _, b = _encoder_inputs(seed=3)
    g, v = b["camera_grid"][0], b["camera_valid"][0]  # (N, D*H, W, 2), (N, D, H, W)
    N, D, H, W = v.shape
    torch.manual_seed(1)
    feat = torch.rand(N, 8, 112 // 4, 200 // 4)
    per_cam = F.grid_sample(feat, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    per_cam = per_cam.reshape(N, 8, D, H, W) * v.unsqueeze(1)
    expected = (per_cam.sum(0) / v.sum(0).clamp(min=1.0)).reshape(1, 8 * D, H, W)
    got = view_transform(feat[None], b["sample_grid"], b["sample_count"])
    assert int(b["sample_count"].max()) >= 2  # some points are seen by several cameras
    assert b["sample_grid"].shape[1] == int(b["sample_count"].max()) * D * H
    assert torch.allclose(got, expected, atol=1e-4)


def test_warp_to_ego_moves_features_by_the_origin_offset():
    from export.baselines import warp_to_ego

    grid = BevGrid(-16.0, 16.0, -16.0, 16.0, 1.6)  # 20 x 20
    feat = torch.zeros(1, 20, 20)
    feat[0, 7, 4] = 1.0  # peer cell (row 7, col 4)
    peer_origin = np.array([100.0, 50.0])
    # the ego sits 3 cells east and 2 cells south of the peer: the peer's cell is at ego col 1, row 9
    ego_origin = peer_origin + np.array([3 * 1.6, -2 * 1.6])
    out = warp_to_ego(feat, peer_origin, ego_origin, grid)
    assert out.shape == (1, 20, 20)
    r, c = np.unravel_index(int(out[0].argmax()), (20, 20))
    assert (r, c) == (9, 1) and float(out[0, 9, 1]) == pytest.approx(1.0)
    # cells the peer's grid does not cover are zero
    far = warp_to_ego(torch.ones(1, 20, 20), peer_origin, peer_origin + [10 * 1.6, 0.0], grid)
    assert float(far[0, :, 10:].sum()) == 0.0 and float(far[0, :, :10].min()) == pytest.approx(1.0)


def test_fig3_grid_writes_a_picture(tmp_path):
    import cv2

    from export.figures import method_grid

    grid = BevGrid()
    box = np.array([[10.0, 5.0, 0.8, 4.5, 1.9, 1.5, 0.3]])
    keys = [("scene_0001", f, 0) for f in range(5)]
    preds = {"GT": {k: (box, np.ones(1)) for k in keys}, "origin": {k: np.zeros(2) for k in keys},
             "No fusion": {k: (box + [1, 0, 0, 0, 0, 0, 0], np.array([0.9])) for k in keys}}
    out = tmp_path / "fig.jpg"
    method_grid(preds, ["No fusion"], out, grid)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] == 24 + 3 * 360 and img.shape[1] == 360
    # both colours are drawn: green GT and red predictions
    assert (img[..., 1] > 150).any() and (img[..., 2] > 180).any()
