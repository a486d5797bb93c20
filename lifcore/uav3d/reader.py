"""Read a UAV3D-layout dataset (the real one or ours) into :class:`~lifcore.uav3d.records.Sample`.

Only the nuScenes JSON tables are read (the info pkls are derived files); CARLA
conventions are undone by :mod:`lifcore.carla`. ``Sample.box_names`` are detection
names (every ``vehicle.*`` category is ``car``, as UAV3D maps them). Images are read lazily, when
``CameraView.image()`` is called, so a missing image fails there, naming the file.

    ds = Uav3dDataset("data/uav3d", "val")
    sample = ds[0]                      # a Sample, our frames
    img = sample.uavs[0].cameras[0].image()
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lifcore import carla
from lifcore.camera import Camera
from lifcore.transforms import make_transform
from lifcore.uav3d import layout
from lifcore.uav3d.records import CAMERA_NAMES, CameraView, Sample, UavView

_CHANNEL_RE = re.compile(r"^(CAMERA_[A-Z]+)_id_(\d+)$")

Tables = dict[str, list[dict]]
# (uav_index, camera_index) -> image function, for the in-memory stream
ImageSources = dict[tuple[int, int], Callable[[], NDArray[np.uint8]]]


def parse_channel(channel: str, source: str) -> tuple[int, int]:
    """'CAMERA_LEFT_id_3' -> (uav 3, camera index of CAMERA_LEFT); ValueError naming the channel and file."""
    m = _CHANNEL_RE.match(str(channel))
    if not m or m.group(1) not in CAMERA_NAMES:
        raise ValueError(
            f"unknown channel {channel!r} in {source}: expected CAMERA_{{FRONT,BACK,LEFT,RIGHT,BOTTOM}}_id_<uav>"
        )
    return int(m.group(2)), CAMERA_NAMES.index(m.group(1))


def load_table(path: Path) -> list[dict]:
    """One JSON table (a list of records with a 'token'); errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"table missing: {path}")
    try:
        with path.open(encoding="utf-8") as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"invalid JSON table {path}: {exc}") from exc
    if not isinstance(data, list) or not all(isinstance(r, dict) and "token" in r for r in data):
        raise ValueError(f"invalid table {path}: expected a JSON list of records with a 'token'")
    return data


def load_tables(table_dir: Path) -> Tables:
    """The nuScenes tables we use plus our optional extension tables, from one version folder."""
    needed = ("category", "instance", "sensor", "calibrated_sensor", "ego_pose", "scene", "sample", "sample_data",
              "sample_annotation")
    tables = {name: load_table(table_dir / f"{name}.json") for name in needed}
    for name in (layout.VISIBILITY_TABLE, layout.UAV_POSE_TABLE):
        if (table_dir / f"{name}.json").is_file():
            tables[name] = load_table(table_dir / f"{name}.json")
    return tables


class TableIndex:
    """Lookups over one version's tables (from disk, or one frame's records in memory)."""

    def __init__(self, tables: Tables, table_dir: Path | None = None) -> None:
        self.tables = tables
        self.table_dir = table_dir
        self.by_token = {
            name: {r["token"]: r for r in tables.get(name, [])}
            for name in ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "instance", "category",
                         "scene")
        }
        # every sensor must be one of our camera channels
        self.channel_of_sensor = {
            tok: parse_channel(r.get("channel"), self.source("sensor")) for tok, r in self.by_token["sensor"].items()
        }
        self.sd_by_sample: dict[str, list[dict]] = {}
        for sd in tables.get("sample_data", []):
            if sd.get("is_key_frame", True):
                self.sd_by_sample.setdefault(sd["sample_token"], []).append(sd)
        self.ann_by_sample: dict[str, list[dict]] = {}
        for ann in tables.get("sample_annotation", []):
            self.ann_by_sample.setdefault(ann["sample_token"], []).append(ann)
        # sample_annotation token -> [(sample_data token, visible, visible_px)]; None without the table
        self.visibility: dict[str, list[tuple[str, bool, int]]] | None = None
        if layout.VISIBILITY_TABLE in tables:
            self.visibility = {}
            for r in tables[layout.VISIBILITY_TABLE]:
                self.visibility.setdefault(r["sample_annotation_token"], []).append(
                    (r["sample_data_token"], bool(r["visible"]), int(r["visible_px"])))
        self._samples_by_scene: dict[str, list[dict]] | None = None
        self.uav_pose: dict[str, dict[int, dict]] = {}
        for r in tables.get(layout.UAV_POSE_TABLE, []):
            self.uav_pose.setdefault(r["sample_token"], {})[int(r["uav_index"])] = r

    def source(self, table: str) -> str:
        """The file a table came from, for error messages."""
        return str(self.table_dir / f"{table}.json") if self.table_dir else f"<in-memory {table} table>"

    def get(self, table: str, tok: str) -> dict:
        """A record by token; KeyError naming the table file."""
        try:
            return self.by_token[table][tok]
        except KeyError:
            raise KeyError(f"token {tok} not found in {self.source(table)}") from None

    def scene_samples(self, scene_token: str) -> list[dict]:
        """The samples of a scene in time order."""
        if self._samples_by_scene is None:
            self._samples_by_scene = {}
            for s in self.tables["sample"]:
                self._samples_by_scene.setdefault(s.get("scene_token"), []).append(s)
        return sorted(self._samples_by_scene.get(scene_token, []), key=lambda s: s["timestamp"])

    def cameras_of_sample(self, sample_token: str) -> dict[tuple[int, int], tuple[dict, dict, dict]]:
        """(uav, camera index) -> (sample_data, calibrated_sensor, ego_pose) of a sample's keyframes."""
        out = {}
        for sd in self.sd_by_sample.get(sample_token, []):
            cs = self.get("calibrated_sensor", sd["calibrated_sensor_token"])
            key = self.channel_of_sensor.get(cs["sensor_token"])
            if key is None:
                raise KeyError(f"sensor {cs['sensor_token']} not found in {self.source('sensor')}")
            if key in out:
                raise ValueError(f"sample {sample_token} has two images of one channel in {self.source('sample_data')}")
            out[key] = (sd, cs, self.get("ego_pose", sd["ego_pose_token"]))
        if not out:
            raise ValueError(f"sample {sample_token} has no camera keyframes in {self.source('sample_data')}")
        n_uavs = 1 + max(u for u, _ in out)
        missing = [(u, c) for u in range(n_uavs) for c in range(len(CAMERA_NAMES)) if (u, c) not in out]
        if missing:
            u, c = missing[0]
            raise ValueError(
                f"sample {sample_token} lacks {CAMERA_NAMES[c]}_id_{u} ({len(missing)} channels missing) in "
                f"{self.source('sample_data')}"
            )
        return out


def camera_from_records(sd: dict, cs: dict, ego: dict, source: str) -> Camera:
    """K and world_from_cam of one image; the ego_pose rotation (identity in UAV3D) composed as UC does."""
    try:
        K = np.asarray(cs["camera_intrinsic"], dtype=np.float64).reshape(3, 3)
        R = carla.carla_matrix_from_table_quat(ego["rotation"]) @ carla.carla_matrix_from_table_quat(cs["rotation"])
        T = carla.world_from_cam_from_carla(R, cs["translation"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"calibrated_sensor {cs.get('token')} in {source} is malformed: {exc}") from exc
    width = int(sd.get("width") or round(2 * K[0, 2]))
    height = int(sd.get("height") or round(2 * K[1, 2]))
    return Camera(K, T, width, height)


def _body_from_cameras(views: Sequence[CameraView]) -> NDArray[np.float64]:
    """UAV pose without our extension table (decided): at the BOTTOM camera, level, heading the FRONT axis."""
    front = views[CAMERA_NAMES.index("CAMERA_FRONT")].camera.world_from_cam
    bottom = views[CAMERA_NAMES.index("CAMERA_BOTTOM")].camera.world_from_cam
    fwd = front[:3, 2]  # the optical axis of the FRONT camera
    yaw = float(np.arctan2(fwd[1], fwd[0]))
    c, s = np.cos(yaw), np.sin(yaw)
    return make_transform([[c, -s, 0], [s, c, 0], [0, 0, 1]], bottom[:3, 3])


def build_sample(
    index: TableIndex,
    sample_rec: dict,
    scene_name: str,
    frame_index: int,
    root: Path | None,
    image_sources: ImageSources | None = None,
) -> Sample:
    """Assemble one Sample (our frames) from the table records of a sample."""
    stoken = sample_rec["token"]
    cams = index.cameras_of_sample(stoken)
    n_uavs = 1 + max(u for u, _ in cams)
    uavs = []
    sd_tokens: list[list[str]] = []
    for u in range(n_uavs):
        views = []
        for c in range(len(CAMERA_NAMES)):
            sd, cs, ego = cams[(u, c)]
            views.append(
                CameraView(
                    channel=f"{CAMERA_NAMES[c]}_id_{u}",
                    camera=camera_from_records(sd, cs, ego, index.source("calibrated_sensor")),
                    timestamp_us=int(sd["timestamp"]) // carla.NS_PER_US,
                    sample_data_token=sd["token"],
                    image_path=(root / sd["filename"]) if root is not None else None,
                    image_source=image_sources.get((u, c)) if image_sources else None,
                )
            )
        pose = index.uav_pose.get(stoken, {}).get(u)
        if pose is not None:
            world_from_body = carla.world_from_body_from_table(pose["translation"], pose["rotation"])
        else:
            world_from_body = _body_from_cameras(views)
        uavs.append(UavView(uav_index=u, world_from_body=world_from_body, cameras=tuple(views)))
        sd_tokens.append([v.sample_data_token for v in views])

    anns = index.ann_by_sample.get(stoken, [])
    try:
        boxes = carla.boxes_from_annotations(anns)
    except ValueError as exc:
        raise ValueError(f"{index.source('sample_annotation')}: {exc}") from exc
    names = []
    for a in anns:
        inst = index.get("instance", a["instance_token"])
        names.append(carla.detection_name(index.get("category", inst["category_token"])["name"]))

    visible = visible_px = None
    if index.visibility is not None:
        visible = np.zeros((len(anns), n_uavs, len(CAMERA_NAMES)), dtype=bool)
        visible_px = np.zeros(visible.shape, dtype=np.int32)
        slot = {sdt: (u, c) for u in range(n_uavs) for c, sdt in enumerate(sd_tokens[u])}
        for n, a in enumerate(anns):
            for sdt, vis, px in index.visibility.get(a["token"], ()):
                if sdt in slot:  # a pair of another sample cannot occur in our files; ignore it if it does
                    visible[n, slot[sdt][0], slot[sdt][1]] = vis
                    visible_px[n, slot[sdt][0], slot[sdt][1]] = px
    return Sample(
        token=stoken,
        scene_name=scene_name,
        frame_index=frame_index,
        timestamp_us=int(sample_rec["timestamp"]) // carla.NS_PER_US,
        boxes_world=boxes,
        box_names=tuple(names),
        instance_tokens=tuple(a["instance_token"] for a in anns),
        uavs=tuple(uavs),
        visible=visible,
        visible_px=visible_px,
    )


class Uav3dDataset:
    """The samples of one split of a UAV3D-layout folder, in scene then time order.

    ``len(ds)``, ``ds[i]`` (a :class:`Sample`, built on access) and iteration.
    Raises FileNotFoundError when the folder or its table version is missing and
    ValueError for a malformed table (naming the file).
    """

    def __init__(self, root: str | Path, split: str) -> None:
        self.root = Path(root)
        self.split = split
        version = layout.version_of_split(split)
        if not self.root.is_dir():
            raise FileNotFoundError(f"UAV3D dataset not found: {self.root} is not a folder")
        self.table_dir = self.root / version
        if not self.table_dir.is_dir():
            raise FileNotFoundError(f"UAV3D dataset {self.root} has no {version}/ table folder")
        self.index = TableIndex(load_tables(self.table_dir), self.table_dir)
        self._entries: list[tuple[dict, str, int]] = []  # (sample record, scene name, frame index)
        scenes = []
        for scene in self.index.tables["scene"]:
            number = layout.scene_number_of(str(scene.get("name", "")))
            if number is None:
                raise ValueError(f"scene name {scene.get('name')!r} in {self.index.source('scene')} is not scene_<n>")
            if layout.split_of_scene(number) == split:
                scenes.append(scene)
        for scene in sorted(scenes, key=lambda s: s["name"]):
            for i, s in enumerate(self.index.scene_samples(scene["token"])):
                self._entries.append((s, scene["name"], i))

    def __len__(self) -> int:
        return len(self._entries)

    def __getitem__(self, i: int) -> Sample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample index {i} out of range: the {self.split} split of {self.root} has {len(self)}")
        rec, scene, frame = self._entries[i]
        return build_sample(self.index, rec, scene, frame, self.root)

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self[i]

    def scene_name_of(self, i: int) -> str:
        """The scene of sample ``i`` (``"scene_0001"``), without building the sample."""
        return self._entries[i][1]

    @property
    def sample_tokens(self) -> list[str]:
        """Tokens of the samples in dataset order."""
        return [rec["token"] for rec, _, _ in self._entries]

    @property
    def scene_names(self) -> list[str]:
        """Names of the scenes with samples in this split, sorted."""
        return sorted({scene for _, scene, _ in self._entries})

    def n_boxes(self) -> int:
        """Annotations in this split (without building samples)."""
        return sum(len(self.index.ann_by_sample.get(rec["token"], [])) for rec, _, _ in self._entries)


def scenes_by_split(root: str | Path) -> dict[str, list[str]]:
    """The scenes of each split a dataset folder holds (``{"val": ["scene_0001"]}``); splits whose tables are
    missing or hold no scene are left out, so an empty dict means no readable scene at all."""
    found = {}
    for split in layout.SPLITS:
        try:
            names = Uav3dDataset(root, split).scene_names
        except (FileNotFoundError, ValueError):
            continue
        if names:
            found[split] = names
    return found
