"""``lif data``: synth / info / show on hand-made frames, and the errors a user sees."""

import json

import cv2
import numpy as np
import pytest
from uav3d_fakes import fake_scene_source

import sim_link.synth
from lif import data_cli
from lif.cli import main
from lifcore.camera import Camera, intrinsics_from_hfov
from lifcore.rotations import FLU_FROM_OPTICAL
from lifcore.transforms import make_transform


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli") / "ds"
    mp = pytest.MonkeyPatch()
    mp.setattr(sim_link.synth, "default_scene_source", lambda: fake_scene_source)
    try:
        assert main(["data", "synth", "--out", str(root), "--scenes", "2", "--frames", "2", "--seed", "1",
                     "--size", "64x36"]) == 0
    finally:
        mp.undo()
    return root


def test_synth_refuses_to_overwrite_without_force(dataset, capsys, monkeypatch):
    monkeypatch.setattr(sim_link.synth, "default_scene_source", lambda: fake_scene_source)
    assert main(["data", "synth", "--out", str(dataset), "--scenes", "1", "--frames", "1"]) == 2
    assert "--force" in capsys.readouterr().err


def test_synth_bad_size_is_a_usage_error(tmp_path):
    with pytest.raises(SystemExit):
        main(["data", "synth", "--out", str(tmp_path), "--size", "800by450"])


def test_info_counts_and_json(dataset, tmp_path, capsys):
    out = tmp_path / "info.json"
    assert main(["data", "info", str(dataset), "--json", str(out)]) == 0
    info = json.loads(out.read_text())
    assert info["samples"] == 4 and info["boxes"] == 4 * 6
    assert info["splits"]["train"] == {"scenes": 1, "samples": 2, "boxes": 12}
    assert info["splits"]["val"]["scenes"] == 1 and info["splits"]["test"]["samples"] == 0
    assert 0.0 <= info["peer_only_fraction"] <= 1.0
    assert "peer-only fraction" in capsys.readouterr().out


def test_show_writes_the_mosaic(dataset, tmp_path, capsys):
    out = tmp_path / "show.png"
    assert main(["data", "show", str(dataset), "--sample", "3", "--out", str(out), "--tile-width", "64"]) == 0
    img = cv2.imread(str(out))
    # 5 rows of 36-px tiles, 5 tiles of 64 px plus a square BEV panel as tall as the mosaic
    assert img.shape == (5 * 36, 5 * 64 + 5 * 36, 3)
    assert "scene_0001 frame 1" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["data", "info", "/nonexistent/ds"], "dataset not found"),
        (["data", "show", "/nonexistent/ds", "--sample", "0", "--out", "x.png"], "dataset not found"),
    ],
)
def test_errors_are_clear(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_show_sample_out_of_range(dataset, tmp_path, capsys):
    assert main(["data", "show", str(dataset), "--sample", "4", "--out", str(tmp_path / "x.png")]) == 2
    assert "out of range" in capsys.readouterr().err


def test_show_missing_image_names_it(dataset, tmp_path, capsys):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    victim = next((copy / "sweeps").rglob("*.png"))
    victim.unlink()
    rcs = [main(["data", "show", str(copy), "--sample", str(i), "--out", str(tmp_path / "x.png")]) for i in range(4)]
    assert 2 in rcs
    assert str(victim) in capsys.readouterr().err


def _front_camera(w=200, h=100):
    # camera at the origin looking along world +x (optical z = +x, x right = -y, y down = -z)
    R = FLU_FROM_OPTICAL
    return Camera(intrinsics_from_hfov(w, h, 90.0), make_transform(R, [0.0, 0.0, 0.0]), w, h)


def test_wireframe_of_box_partly_behind_camera_stays_in_image():
    cam = _front_camera()
    straddling = np.array([[0.0, 0.0, 0.0, 6.0, 2.0, 1.5, 0.0]])  # half in front, half behind
    behind = np.array([[-10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    (segs,) = data_cli.box_segments_px(cam, straddling)
    assert segs, "the visible half must be drawn"
    pts = np.array([p for s in segs for p in s])
    assert np.isfinite(pts).all()
    assert (pts[:, 0] >= 0).all() and (pts[:, 0] <= 199).all() and (pts[:, 1] >= 0).all() and (pts[:, 1] <= 99).all()
    assert data_cli.box_segments_px(cam, behind) == [[]]
    # a box ahead: its projected centre column is the image centre
    (ahead,) = data_cli.box_segments_px(cam, np.array([[20.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]))
    us = np.array([p[0] for s in ahead for p in s])
    assert us.min() < 100 < us.max()


def test_info_without_visibility_table_like_real_uav3d(dataset, tmp_path, capsys):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    (copy / "v1.0-trainval" / "lif_visibility.json").unlink()
    (copy / "v1.0-trainval" / "lif_uav_pose.json").unlink()
    info = data_cli.dataset_info(copy, progress=False)
    assert info["peer_only_fraction"] is None and info["samples"] == 4
    from lifcore.uav3d.reader import Uav3dDataset

    sample = Uav3dDataset(copy, "val")[0]
    assert sample.visible is None
    # without the pose table the UAV pose is derived from its cameras: at the BOTTOM camera, heading FRONT
    bottom = sample.uavs[2].cameras[4].camera.world_from_cam
    np.testing.assert_allclose(sample.uavs[2].world_from_body[:3, 3], bottom[:3, 3])
    fwd = sample.uavs[2].cameras[0].camera.world_from_cam[:2, 2]
    heading = sample.uavs[2].world_from_body[:2, 0]
    assert np.dot(fwd / np.linalg.norm(fwd), heading) > 0.999


def test_synth_split_writes_the_first_scenes_of_that_split_with_the_stream_tokens(tmp_path, monkeypatch):
    """``--split val`` writes scenes 0001, 0003 (not 0000, 0001), with the sample tokens the
    benchmark's ``--pred-dir`` uses, so ``lif eval`` scores the benchmark's predictions."""
    from lif.bench_methods import write_predictions
    from lifcore.uav3d import layout
    from lifcore.uav3d.reader import Uav3dDataset

    monkeypatch.setattr(sim_link.synth, "default_scene_source", lambda: fake_scene_source)
    root = tmp_path / "val"
    assert main(["data", "synth", "--out", str(root), "--split", "val", "--scenes", "2", "--frames", "1",
                 "--seed", "3", "--size", "64x36"]) == 0
    ds = Uav3dDataset(root, "val")
    assert ds.scene_names == ["scene_0001", "scene_0003"] and layout.first_scenes_of_split("val", 4) == [1, 3, 5, 21]
    s = ds[1]
    assert s.token == layout.token(3, "sample", 3, 0)
    preds = {"LIF full (ours, 10-ch BoBEV)": {("scene_0003", 0, 1): (s.boxes_world[:2], np.array([0.9, 0.8]))}}
    (path,) = write_predictions(preds, tmp_path / "pred", seed=3)
    assert path.name == "lif_full_ours_10_ch_bobev.json"
    sub = json.loads(path.read_text())
    assert list(sub["results"]) == [f"{s.token}@uav1"]
