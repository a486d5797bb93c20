"""The official nuScenes devkit loads our tables, and its boxes are ours through lifcore.carla."""

import numpy as np
import pytest
from uav3d_fakes import fake_scene_source, make_frame

from lifcore import carla
from lifcore.rotations import wrap_angle
from lifcore.uav3d import layout
from sim_link.synth import generate_dataset

nuscenes = pytest.importorskip(
    "nuscenes.nuscenes",
    reason="nuScenes devkit not importable: pip install --no-deps nuscenes-devkit==1.2.0 && "
    "pip install matplotlib scikit-learn Pillow cachetools",
)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("devkit")
    generate_dataset(r, scenes=2, n_frames=2, seed=3, image_size=(64, 36), scene_source=fake_scene_source,
                     progress=False)
    return r


def test_devkit_loads_both_versions(root):
    nusc = nuscenes.NuScenes(version=layout.TRAINVAL, dataroot=str(root), verbose=False)
    assert len(nusc.scene) == 2 and len(nusc.sample) == 4
    assert len(nusc.sample[0]["data"]) == 25
    # the test version is empty for a 2-scene set, and still loads
    test = nuscenes.NuScenes(version=layout.TEST, dataroot=str(root), verbose=False)
    assert len(test.sample) == 0


def test_devkit_box_is_our_box(root):
    nusc = nuscenes.NuScenes(version=layout.TRAINVAL, dataroot=str(root), verbose=False)
    scene = next(s for s in nusc.scene if s["name"] == "scene_0001")
    sample = nusc.get("sample", scene["first_sample_token"])
    frame = make_frame(1, 0, seed=3, size=(64, 36))
    assert len(sample["anns"]) == len(frame.boxes_world)
    for n, ann_token in enumerate(sample["anns"]):
        box = nusc.get_box(ann_token)
        # the devkit hands back the file convention: CARLA bottom centre, size l-w-h, the table quaternion
        ours = carla.boxes_from_annotations(
            [{"translation": box.center.tolist(), "size": box.wlh.tolist(), "rotation": box.orientation.elements}]
        )[0]
        g = frame.boxes_world[n]
        np.testing.assert_allclose(ours[:6], g[:6], atol=1e-6)
        assert abs(wrap_angle(ours[6] - g[6])) < 1e-6
    # camera: the devkit's path and intrinsics are ours
    path, _, K = nusc.get_sample_data(sample["data"]["CAMERA_LEFT_id_2"])
    assert path.endswith(".png") and (root / path).is_file()
    np.testing.assert_allclose(K, frame.uavs[2].cameras[2].K, atol=1e-12)
