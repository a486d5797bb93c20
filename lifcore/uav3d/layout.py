"""Where things are in a UAV3D folder, the scene splits, and our deterministic tokens.

Layout (UAV3D ``Dataset.md``)::

    ROOT/v1.0-trainval/*.json      nuScenes tables of the train and val scenes
    ROOT/v1.0-test/*.json          nuScenes tables of the test scenes
    ROOT/sweeps/<town_row>/<CHANNEL>/<timestamp_ns>.png
    ROOT/maps/<file>.png           the map mask the devkit insists on (blank here)
    ROOT/uav3d_infos_{train,val,test}.pkl

In UAV3D ``<town_row>`` is the CARLA town and the UAV row, e.g. ``town06_row3``.
Ours (decided): ``synth_row<scene:04d>``, one folder per synthetic scene.

Our extension tables, beside the nuScenes ones and ignored by the devkit:
``lif_visibility.json`` (per sample_annotation x sample_data where a box is seen:
``visible``, ``visible_px``; a missing pair means not visible, 0 px) and
``lif_uav_pose.json`` (per sample and UAV: the body pose, CARLA-style).
"""

from __future__ import annotations

import hashlib
import re

TRAINVAL = "v1.0-trainval"
TEST = "v1.0-test"
SPLITS = ("train", "val", "test")

NUSCENES_TABLES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
    "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
VISIBILITY_TABLE = "lif_visibility"
UAV_POSE_TABLE = "lif_uav_pose"

# scene number mod 20 -> split (UAV3D uav_converter.py val_split / test_split lists: 700/150/150)
_VAL_RESIDUES = frozenset({1, 3, 5})
_TEST_RESIDUES = frozenset({11, 13, 15})
_SCENE_RE = re.compile(r"^scene_(\d+)$")


def split_of_scene(scene_number: int) -> str:
    """'train', 'val' or 'test' for a scene number by UAV3D's published pattern.

    Val: 0001, 0003, 0005, then the same every 20 scenes; test: 0011, 0013, 0015 + 20k.
    """
    if scene_number < 0:
        raise ValueError(f"scene number must be >= 0, got {scene_number}")
    r = scene_number % 20
    if r in _VAL_RESIDUES:
        return "val"
    if r in _TEST_RESIDUES:
        return "test"
    return "train"


def first_scenes_of_split(split: str, n: int) -> list[int]:
    """The first ``n`` scene numbers of a split by the pattern (val: 1, 3, 5, 21, 23, ...)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    out: list[int] = []
    s = 0
    while len(out) < n:
        if split_of_scene(s) == split:
            out.append(s)
        s += 1
    return out


def version_of_split(split: str) -> str:
    """The table folder holding a split: test -> v1.0-test, train/val -> v1.0-trainval."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    return TEST if split == "test" else TRAINVAL


def scene_name(scene_number: int) -> str:
    """UAV3D scene name: 7 -> 'scene_0007'."""
    return f"scene_{scene_number:04d}"


def scene_number_of(name: str) -> int | None:
    """'scene_0007' -> 7; None for a name outside the pattern."""
    m = _SCENE_RE.match(name)
    return int(m.group(1)) if m else None


def town_row(scene_number: int) -> str:
    """Our sweeps sub-folder of a synthetic scene (UAV3D's are like 'town06_row3')."""
    return f"synth_row{scene_number:04d}"


def image_relpath(scene_number: int, channel: str, timestamp_ns: int) -> str:
    """Image path relative to the dataset root, as sample_data.filename and info data_path."""
    return f"sweeps/{town_row(scene_number)}/{channel}/{timestamp_ns}.png"


def token(seed: int, *parts: object) -> str:
    """A deterministic 32-hex token (nuScenes tokens are 32 hex characters)."""
    key = "/".join(["lif-uav3d", str(seed), *(str(p) for p in parts)])
    return hashlib.md5(key.encode()).hexdigest()  # not for security: a stable name


def fixed_token(*parts: object) -> str:
    """A token that does not depend on the seed (sensors, categories, the map)."""
    key = "/".join(["lif-uav3d-fixed", *(str(p) for p in parts)])
    return hashlib.md5(key.encode()).hexdigest()


def scene_aliases(scene: str) -> set[str]:
    """The names a scene argument may match: itself and, for a number, scene_NNNN / scene-NNNN / NNNN."""
    wanted = {scene}
    digits = "".join(ch for ch in scene if ch.isdigit())
    if digits:
        n = int(digits)
        wanted |= {f"scene_{n:04d}", f"scene-{n:04d}", f"{n:04d}", str(n)}
    return wanted
