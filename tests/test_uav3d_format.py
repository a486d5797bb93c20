"""UAV3D writer / loader / stream: round trips, splits, the info pkl, errors naming files."""

import dataclasses
import json
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from uav3d_fakes import fake_scene_source, make_frame

from lifcore import carla
from lifcore.rotations import wrap_angle
from lifcore.uav3d import layout
from lifcore.uav3d.reader import Uav3dDataset
from sim_link.synth import generate_dataset, stream_samples
from sim_link.uav3d.writer import Uav3dWriter

SEED = 7
N_FRAMES = 3


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("uav3d")
    summary = generate_dataset(root, scenes=2, n_frames=N_FRAMES, seed=SEED, image_size=(64, 36),
                               scene_source=fake_scene_source, progress=False)
    return root, summary


def _frames(scene):
    return [make_frame(scene, f, SEED, size=(64, 36)) for f in range(N_FRAMES)]


def test_split_pattern():
    assert [layout.split_of_scene(i) for i in (0, 1, 2, 3, 5, 11, 13, 15, 21, 31, 1011)] == [
        "train", "val", "train", "val", "val", "test", "test", "test", "val", "test", "test"]
    counts = {s: sum(layout.split_of_scene(i) == s for i in range(1000)) for s in layout.SPLITS}
    assert counts == {"train": 700, "val": 150, "test": 150}


def test_two_scene_set_has_scene0_train_scene1_val(written):
    root, summary = written
    assert summary["splits"] == {"train": N_FRAMES, "val": N_FRAMES, "test": 0}
    assert summary["images"] == 2 * N_FRAMES * 25
    train, val, test = (Uav3dDataset(root, s) for s in layout.SPLITS)
    assert (len(train), len(val), len(test)) == (N_FRAMES, N_FRAMES, 0)
    assert {s.scene_name for s in train} == {"scene_0000"}
    assert {s.scene_name for s in val} == {"scene_0001"}
    assert [s.frame_index for s in val] == list(range(N_FRAMES))
    assert (root / "sweeps" / "synth_row0001" / "CAMERA_BOTTOM_id_4").is_dir()


@pytest.mark.parametrize(("split", "scene"), [("train", 0), ("val", 1)])
def test_written_frames_come_back_in_our_frames(written, split, scene):
    root, _ = written
    ds = Uav3dDataset(root, split)
    for frame, sample in zip(_frames(scene), ds, strict=True):
        b, g = sample.boxes_world, frame.boxes_world
        np.testing.assert_allclose(b[:, :6], g[:, :6], atol=1e-5)
        np.testing.assert_allclose(wrap_angle(b[:, 6] - g[:, 6]), 0.0, atol=1e-5)
        assert sample.box_names == tuple("car" for _ in g)  # every vehicle class maps to car
        assert sample.timestamp_us == frame.timestamp_us
        np.testing.assert_array_equal(sample.visible, frame.visible)
        np.testing.assert_array_equal(sample.visible_px, frame.visible_px)
        assert len(sample.uavs) == 5
        for su, fu in zip(sample.uavs, frame.uavs, strict=True):
            np.testing.assert_allclose(su.world_from_body, fu.world_from_body, atol=1e-9)
            for view, cam, img in zip(su.cameras, fu.cameras, fu.render(), strict=True):
                np.testing.assert_allclose(view.camera.K, cam.K, atol=1e-12)
                np.testing.assert_allclose(view.camera.world_from_cam, cam.world_from_cam, atol=1e-9)
                assert (view.camera.width_px, view.camera.height_px) == (64, 36)
                np.testing.assert_array_equal(view.image(), img)


def test_stream_equals_write_then_load(written):
    root, _ = written
    loaded = list(Uav3dDataset(root, "train")) + list(Uav3dDataset(root, "val"))
    streamed = list(stream_samples(SEED, scenes=2, n_frames=N_FRAMES, image_size=(64, 36),
                                   scene_source=fake_scene_source))
    assert len(streamed) == len(loaded)
    for a, b in zip(streamed, loaded, strict=True):
        assert (a.token, a.scene_name, a.frame_index, a.timestamp_us) == (b.token, b.scene_name, b.frame_index,
                                                                          b.timestamp_us)
        assert a.instance_tokens == b.instance_tokens and a.box_names == b.box_names
        np.testing.assert_allclose(a.boxes_world, b.boxes_world, atol=1e-9)
        np.testing.assert_array_equal(a.visible, b.visible)
        for ua, ub in zip(a.uavs, b.uavs, strict=True):
            np.testing.assert_allclose(ua.world_from_body, ub.world_from_body, atol=1e-12)
            for va, vb in zip(ua.cameras, ub.cameras, strict=True):
                assert va.channel == vb.channel and va.sample_data_token == vb.sample_data_token
                np.testing.assert_allclose(va.camera.world_from_cam, vb.camera.world_from_cam, atol=1e-12)
                np.testing.assert_array_equal(va.camera.K, vb.camera.K)
                np.testing.assert_array_equal(va.image(), vb.image())


def test_stream_split_filter_keeps_only_that_split():
    s = list(stream_samples(SEED, scenes=[0, 1, 2], n_frames=1, scene_source=fake_scene_source, split="val"))
    assert [x.scene_name for x in s] == ["scene_0001"]


def test_regenerating_gives_identical_files(written, tmp_path):
    root, _ = written
    generate_dataset(tmp_path, scenes=2, n_frames=N_FRAMES, seed=SEED, image_size=(64, 36),
                     scene_source=fake_scene_source, progress=False)
    for version in (layout.TRAINVAL, layout.TEST):
        for f in sorted((root / version).glob("*.json")):
            assert f.read_bytes() == (tmp_path / version / f.name).read_bytes(), f.name
    a = pickle.loads((root / "uav3d_infos_val.pkl").read_bytes())
    b = pickle.loads((tmp_path / "uav3d_infos_val.pkl").read_bytes())
    assert [i["token"] for i in a["infos"]] == [i["token"] for i in b["infos"]]


def test_tables_link_scenes_and_instances(written):
    root, _ = written
    t = {n: json.loads((root / layout.TRAINVAL / f"{n}.json").read_text()) for n in layout.NUSCENES_TABLES}
    assert len(t["scene"]) == 2 and all(s["nbr_samples"] == N_FRAMES for s in t["scene"])
    by = {s["token"]: s for s in t["sample"]}
    first = by[t["scene"][0]["first_sample_token"]]
    assert first["prev"] == "" and by[first["next"]]["prev"] == first["token"]
    assert all(i["nbr_annotations"] == N_FRAMES for i in t["instance"])
    anns = {a["token"]: a for a in t["sample_annotation"]}
    inst = t["instance"][0]
    assert anns[inst["first_annotation_token"]]["next"] != ""
    assert anns[inst["last_annotation_token"]]["next"] == ""
    assert {v["token"] for v in t["visibility"]} == {"1", "2", "3", "4"}
    assert all(a["visibility_token"] in {"1", "2", "3", "4"} for a in t["sample_annotation"])
    assert all(len(a["size"]) == 3 and a["size"][0] > a["size"][1] for a in t["sample_annotation"])  # length first


def test_info_pkl_follows_uav3d_converter(written):
    root, _ = written
    data = pickle.loads((root / "uav3d_infos_train.pkl").read_bytes())
    assert data["metadata"] == {"version": "v1.0-trainval"} and len(data["infos"]) == N_FRAMES
    info = data["infos"][0]
    frame = make_frame(0, 0, SEED, size=(64, 36))
    for key in ("token", "cams", "lidar2ego_translation", "lidar2ego_rotation", "ego2global_translation",
                "ego2global_rotation", "timestamp", "gt_boxes", "gt_names", "gt_velocity", "num_lidar_pts",
                "num_radar_pts", "valid_flag"):
        assert key in info, key
    assert info["timestamp"] == frame.timestamp_us * 1000  # nanoseconds
    assert list(info["cams"])[:5] == ["CAMERA_FRONT_id_0", "CAMERA_BACK_id_0", "CAMERA_LEFT_id_0",
                                      "CAMERA_RIGHT_id_0", "CAMERA_BOTTOM_id_0"]
    assert len(info["cams"]) == 25
    # ego origin: CAMERA_BOTTOM_id_0's CARLA x, y with z = 0
    bottom = frame.uavs[0].cameras[4].world_from_cam[:3, 3]
    ego = np.array([bottom[0], -bottom[1], 0.0])
    np.testing.assert_allclose(info["ego2global_translation"], ego, atol=1e-9)
    cam = info["cams"]["CAMERA_FRONT_id_2"]
    for key in ("data_path", "type", "sample_data_token", "sensor2ego_translation", "sensor2ego_rotation",
                "ego2global_translation", "ego2global_rotation", "timestamp", "sensor2lidar_rotation",
                "sensor2lidar_translation", "cam_intrinsic"):
        assert key in cam, key
    assert (root / cam["data_path"]).is_file()
    # sensor2lidar (UE camera axes -> ego axes) rebuilt into our camera pose gives the camera back
    T = carla.world_from_cam_from_carla(cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"] + ego)
    np.testing.assert_allclose(T, frame.uavs[2].cameras[0].world_from_cam, atol=1e-9)
    # GT: CARLA axes around the ego, bottom z, length first, yaw = ours - pi/2, range-filtered
    rel = frame.boxes_world[:, :3] * [1, -1, 1] - ego
    rel[:, 2] -= frame.boxes_world[:, 5] / 2
    keep = carla.gt_in_range_mask(rel)
    assert 0 < keep.sum() < len(keep)  # the fake frame has boxes on both sides of the range
    np.testing.assert_allclose(info["gt_boxes"][:, :3], rel[keep], atol=1e-9)
    np.testing.assert_allclose(info["gt_boxes"][:, 3:6], frame.boxes_world[keep, 3:6], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(info["gt_boxes"][:, 6] - (frame.boxes_world[keep, 6] - np.pi / 2)), 0,
                               atol=1e-9)
    assert set(info["gt_names"]) == {"car"} and np.isnan(info["gt_velocity"]).all()
    assert info["valid_flag"].all() and (info["num_lidar_pts"] == -1).all()


def test_missing_image_error_names_the_file(written, tmp_path):
    root, _ = written
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    sample = Uav3dDataset(copy, "val")[1]  # loading the sample does not read images
    view = sample.uavs[3].cameras[2]
    view.image_path.unlink()
    with pytest.raises(FileNotFoundError, match=str(view.image_path)):
        view.image()


def test_truncated_table_error_names_the_file(written, tmp_path):
    root, _ = written
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    path = copy / layout.TRAINVAL / "sample_annotation.json"
    path.write_bytes(path.read_bytes()[: 1000])
    with pytest.raises(ValueError, match=r"sample_annotation\.json"):
        Uav3dDataset(copy, "train")


def test_unknown_channel_error_names_channel_and_file(written, tmp_path):
    root, _ = written
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    path = copy / layout.TRAINVAL / "sensor.json"
    sensors = json.loads(path.read_text())
    sensors[3]["channel"] = "LIDAR_TOP"
    path.write_text(json.dumps(sensors))
    with pytest.raises(ValueError, match=r"LIDAR_TOP.*sensor\.json"):
        Uav3dDataset(copy, "train")


def test_missing_dataset_and_bad_index(tmp_path, written):
    with pytest.raises(FileNotFoundError, match="not found"):
        Uav3dDataset(tmp_path / "nope", "train")
    with pytest.raises(ValueError, match="unknown split"):
        Uav3dDataset(written[0], "trainval")
    with pytest.raises(IndexError, match="out of range"):
        Uav3dDataset(written[0], "val")[N_FRAMES]


def test_writer_rejects_bad_frames(tmp_path):
    w = Uav3dWriter(tmp_path, seed=0)
    f = make_frame(0, 0)
    bad = make_frame(0, 1)
    object.__setattr__(bad, "visible", bad.visible[:, :2])
    with pytest.raises(ValueError, match="visible"):
        w.add_frame(bad)
    w.add_frame(f)
    w.add_frame(make_frame(2, 0))
    with pytest.raises(ValueError, match="already written"):
        w.add_frame(make_frame(0, 1))
    with pytest.raises(ValueError, match="image"):
        w.add_frame(make_frame(4, 0), images=[[np.zeros((2, 2, 3), np.uint8)] * 5] * 5)


def test_uav3d_training_projection_matches_our_camera(written):
    """UAV3D's loader projects with lidar2image = K @ OPTICAL_FROM_UE @ inv(camera2lidar) in the info ego
    frame; the same point through our Camera must land on the same pixel."""
    root, _ = written
    info = pickle.loads((root / "uav3d_infos_val.pkl").read_bytes())["infos"][1]
    frame = make_frame(1, 1, SEED, size=(64, 36))
    ego = np.asarray(info["ego2global_translation"])
    pts_world = np.array([[5.0, -3.0, 0.5], [40.0, 25.0, 1.0], [-30.0, 10.0, 0.0]]) + [*frame.uavs[3].world_from_body[
        :2, 3], 0.0]
    for c, ch in enumerate(("CAMERA_FRONT_id_3", "CAMERA_BACK_id_3", "CAMERA_LEFT_id_3", "CAMERA_RIGHT_id_3",
                            "CAMERA_BOTTOM_id_3")):
        cam = info["cams"][ch]
        camera2lidar = np.eye(4)
        camera2lidar[:3, :3] = cam["sensor2lidar_rotation"]
        camera2lidar[:3, 3] = cam["sensor2lidar_translation"]
        P = np.eye(4)
        P[:3, :3] = carla.OPTICAL_FROM_UE
        K4 = np.eye(4)
        K4[:3, :3] = cam["cam_intrinsic"]
        lidar2image = K4 @ P @ np.linalg.inv(camera2lidar)
        pts_ego = pts_world * [1, -1, 1] - ego  # CARLA axes, info ego origin
        hom = (lidar2image @ np.c_[pts_ego, np.ones(len(pts_ego))].T).T
        uv_theirs, depth_theirs = hom[:, :2] / hom[:, 2:3], hom[:, 2]
        uv_ours, depth_ours = frame.uavs[3].cameras[c].project(pts_world)
        np.testing.assert_allclose(depth_theirs, depth_ours, atol=1e-6)
        front = depth_ours > 0.1
        np.testing.assert_allclose(uv_theirs[front], uv_ours[front], atol=1e-6)


def test_frame_without_boxes_round_trips(tmp_path):
    frame = make_frame(0, 0, n_boxes=0)
    with Uav3dWriter(tmp_path, seed=0) as w:
        w.add_frame(frame)
    (sample,) = Uav3dDataset(tmp_path, "train")
    assert sample.boxes_world.shape == (0, 7) and sample.visible.shape == (0, 5, 5)
    info = pickle.loads((tmp_path / "uav3d_infos_train.pkl").read_bytes())["infos"][0]
    assert info["gt_boxes"].shape == (0, 7) and info["gt_names"].shape == (0,)
    (streamed,) = stream_samples(0, [0], n_frames=1, scene_source=lambda *a, **k: iter([frame]))
    assert streamed.boxes_world.shape == (0, 7)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-300, 300), st.floats(-300, 300), st.floats(-2, 5), st.floats(3, 6), st.floats(1.5, 2.5),
                  st.floats(1.2, 2.0), st.floats(-np.pi, np.pi)),
        max_size=5,
    ),
    st.integers(0, 2**31 - 1),
)
def test_records_round_trip_any_boxes_and_poses(rows, seed):
    """Through the table records (what the files hold) and back: boxes and cameras in our frames."""
    from sim_link.synth import sample_from_frame

    frame = make_frame(0, 0, seed, n_boxes=len(rows), n_uavs=2)
    boxes = np.array(rows, dtype=np.float64).reshape(-1, 7)
    # anywhere within UAV 0's annotated range (far, unseen cars are not annotated)
    boxes[:, :2] = frame.uavs[0].world_from_body[:2, 3] + boxes[:, :2] * (110.0 / 300.0)
    object.__setattr__(frame, "boxes_world", boxes)
    s = sample_from_frame(frame, seed)
    np.testing.assert_allclose(s.boxes_world[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(s.boxes_world[:, 6] - boxes[:, 6]), 0, atol=1e-9)
    for su, fu in zip(s.uavs, frame.uavs, strict=True):
        np.testing.assert_allclose(su.world_from_body, fu.world_from_body, atol=1e-9)
        for v, cam in zip(su.cameras, fu.cameras, strict=True):
            np.testing.assert_allclose(v.camera.world_from_cam, cam.world_from_cam, atol=1e-9)


def test_instance_missing_for_a_frame_links_across_the_gap(tmp_path):
    frames = [make_frame(0, f, n_boxes=3) for f in range(3)]
    mid = frames[1]  # instance 101 leaves for the middle frame
    keep = np.array([0, 2])
    frames[1] = dataclasses.replace(
        mid, boxes_world=mid.boxes_world[keep], instance_ids=mid.instance_ids[keep],
        category_names=tuple(mid.category_names[i] for i in keep), visible=mid.visible[keep],
        visible_px=mid.visible_px[keep],
    )
    with Uav3dWriter(tmp_path, seed=0) as w:
        for f in frames:
            w.add_frame(f)
    anns = {a["token"]: a for a in json.loads((tmp_path / layout.TRAINVAL / "sample_annotation.json").read_text())}
    inst = {i["token"]: i for i in json.loads((tmp_path / layout.TRAINVAL / "instance.json").read_text())}
    gone = inst[layout.token(0, "instance", 0, 101)]
    assert gone["nbr_annotations"] == 2
    first = anns[gone["first_annotation_token"]]
    assert first["next"] == gone["last_annotation_token"] and anns[first["next"]]["prev"] == first["token"]
    assert len(Uav3dDataset(tmp_path, "train")[1].boxes_world) == 2


def test_failed_generation_leaves_no_tables(tmp_path):
    def broken(scene_index, seed, n_frames=20, image_size=(64, 36), config=None):
        yield make_frame(scene_index, 0, seed)
        raise RuntimeError("world crashed")

    with pytest.raises(RuntimeError, match="world crashed"):
        generate_dataset(tmp_path, scenes=1, n_frames=2, seed=0, scene_source=broken, progress=False)
    assert not list((tmp_path / layout.TRAINVAL).glob("*.json*"))
    with pytest.raises(FileNotFoundError, match="table missing"):
        Uav3dDataset(tmp_path, "train")


def test_infos_rebuilt_from_tables_on_disk_equal_the_written_pkl(written):
    """build_infos regenerates the pkl from the tables alone, as UAV3D's converter does."""
    from lifcore.uav3d.reader import TableIndex, load_table
    from sim_link.uav3d.writer import build_infos

    root, _ = written
    d = root / layout.TRAINVAL
    index = TableIndex({p.stem: load_table(p) for p in d.glob("*.json")}, d)
    for split in ("train", "val"):
        rebuilt = build_infos(index, split)
        stored = pickle.loads((root / f"uav3d_infos_{split}.pkl").read_bytes())["infos"]
        assert [i["token"] for i in rebuilt] == [i["token"] for i in stored]
        for a, b in zip(rebuilt, stored, strict=True):
            np.testing.assert_array_equal(a["gt_boxes"], b["gt_boxes"])
            np.testing.assert_array_equal(a["cams"]["CAMERA_LEFT_id_1"]["sensor2lidar_rotation"],
                                          b["cams"]["CAMERA_LEFT_id_1"]["sensor2lidar_rotation"])


def test_far_unseen_cars_are_not_annotated_but_far_seen_ones_are():
    import dataclasses

    from uav3d_fakes import make_frame

    from sim_link.uav3d.writer import annotated_mask, frame_records

    fr = make_frame(0, 0, n_boxes=3)
    boxes = fr.boxes_world.copy()
    boxes[0, :2] = fr.uavs[0].world_from_body[:2, 3] + [30.0, -20.0]  # in UAV 0's range
    boxes[1, :2] = [5000.0, 5000.0]  # far from every UAV, seen by nobody
    boxes[2, :2] = [-5000.0, 0.0]  # far, but (say) a camera sees it
    vis = np.zeros_like(fr.visible)
    vis[2, 0, 0] = True
    fr = dataclasses.replace(fr, boxes_world=boxes, visible=vis, visible_px=vis.astype(np.int32) * 50)
    assert annotated_mask(fr).tolist() == [True, False, True]
    anns = frame_records(fr, seed=0).tables["sample_annotation"]
    assert len(anns) == 2


def test_parallel_generation_writes_identical_files(tmp_path):
    from uav3d_fakes import fake_scene_source

    from sim_link.synth import generate_dataset

    for name, workers in (("one", 1), ("two", 2)):
        generate_dataset(tmp_path / name, scenes=3, n_frames=2, seed=4, image_size=(64, 36),
                         scene_source=fake_scene_source, progress=False, workers=workers)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert len(files) > 30
    for rel in files:
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "two" / rel).read_bytes(), rel
