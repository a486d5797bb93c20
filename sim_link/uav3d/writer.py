"""Write synthetic frames (:class:`~sim_link.world.synth_frame.SynthFrame`) in the UAV3D layout.

The tables are the nuScenes ones the official devkit loads; values are in CARLA's
conventions (:mod:`lifcore.carla`) exactly as the real UAV3D files are, so UAV3D's own
converter and loaders read our sets. Tokens are derived from (seed, scene, frame,
channel, instance), so writing the same frames twice gives identical files.

    with Uav3dWriter("out/synth", seed=0) as w:
        for frame in generate_scene(0, seed=0):
            w.add_frame(frame)

Decisions (no UAV3D fact exists for them): ``visibility_token`` is the share of the
swarm's UAVs that see the box in at least one camera, binned like nuScenes
(1: < 40 %, 2: 40-60 %, 3: 60-80 %, 4: >= 80 %); ``num_lidar_pts`` and
``num_radar_pts`` are -1 (no lidar, as in UAV3D's infos); ``gt_velocity`` is NaN; the
test infos keep their GT (UAV3D's converter drops it; ours is synthetic).
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lifcore import carla
from lifcore.boxes import as_boxes
from lifcore.uav3d import layout
from lifcore.uav3d.reader import TableIndex, Tables
from lifcore.uav3d.records import CAMERA_NAMES, channel_name
from sim_link.world.synth_frame import SynthFrame

ATTRIBUTES = (
    "cycle.with_rider", "cycle.without_rider", "pedestrian.moving", "pedestrian.standing",
    "pedestrian.sitting_lying_down", "vehicle.moving", "vehicle.parked", "vehicle.stopped",
)
VISIBILITY_LEVELS = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
MAP_FILE = "maps/lif_blank.png"
IDENTITY_QUAT = [1.0, 0.0, 0.0, 0.0]


def visibility_token(n_uavs_seeing: int, n_uavs: int) -> str:
    """nuScenes visibility level ('1'..'4') of the share of UAVs that see a box."""
    frac = n_uavs_seeing / max(n_uavs, 1)
    if frac < 0.4:
        return "1"
    if frac < 0.6:
        return "2"
    if frac < 0.8:
        return "3"
    return "4"


def static_records(n_uavs: int, category_names: Sequence[str]) -> Tables:
    """sensor, category, attribute and visibility records (seed-independent tokens)."""
    sensors = [
        {"token": layout.fixed_token("sensor", channel_name(c, u)), "channel": channel_name(c, u), "modality": "camera"}
        for u in range(n_uavs)
        for c in CAMERA_NAMES
    ]
    names = sorted(set(category_names) | {"vehicle.car"})
    return {
        "sensor": sensors,
        "category": [{"token": layout.fixed_token("category", n), "name": n, "description": n} for n in names],
        "attribute": [{"token": layout.fixed_token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES],
        "visibility": [{"token": t, "level": lvl, "description": f"visible to {lvl[1:]} % of the UAVs"}
                       for t, lvl in VISIBILITY_LEVELS],
    }


def _check_frame(frame: SynthFrame) -> None:
    as_boxes(frame.boxes_world)
    n, u = len(frame.boxes_world), len(frame.uavs)
    where = f"scene {frame.scene_index} frame {frame.frame_index}"
    if len(frame.instance_ids) != n or len(frame.category_names) != n:
        raise ValueError(f"{where}: {n} boxes but {len(frame.instance_ids)} instance ids, "
                         f"{len(frame.category_names)} category names")
    if len(set(np.asarray(frame.instance_ids).tolist())) != n:
        raise ValueError(f"{where}: instance ids are not unique")
    shape = (n, u, len(CAMERA_NAMES))
    if np.shape(frame.visible) != shape or np.shape(frame.visible_px) != shape:
        raise ValueError(f"{where}: visible/visible_px must have shape {shape}, got "
                         f"{np.shape(frame.visible)} and {np.shape(frame.visible_px)}")
    for i, uav in enumerate(frame.uavs):
        if uav.uav_index != i or len(uav.cameras) != len(CAMERA_NAMES):
            raise ValueError(f"{where}: UAV {i} must have uav_index {i} and {len(CAMERA_NAMES)} cameras")


@dataclass
class FrameRecords:
    """The table records of one frame (prev/next links are the writer's job)."""

    tables: Tables
    images: list[tuple[str, int, int]] = field(default_factory=list)  # (relpath, uav, camera index)
    category_names: tuple[str, ...] = ()
    n_uavs: int = 0
    scene_index: int = 0


# Cars farther than the BEV range plus this margin from every UAV, and seen by no
# camera, are not annotated: the synthetic town holds ~2,000 cars, of which a swarm's
# ranges cover a fraction, and a track should start a little before a car enters range.
ANNOTATION_MARGIN_M = 10.0


def annotated_mask(frame: SynthFrame) -> NDArray[np.bool_]:
    """(N,) the boxes a frame annotates: near some UAV's BEV range, or visible in some camera."""
    b = np.asarray(frame.boxes_world, dtype=np.float64).reshape(-1, 7)
    uav_xy = np.array([u.world_from_body[:2, 3] for u in frame.uavs]).reshape(-1, 2)
    d = np.abs(b[:, None, :2] - uav_xy[None])
    near = (d < carla.GT_RANGE_XY_M + ANNOTATION_MARGIN_M).all(axis=-1).any(axis=1)
    seen = np.asarray(frame.visible, dtype=bool).any(axis=(1, 2)) if len(b) else np.zeros(0, dtype=bool)
    return near | seen


def frame_records(frame: SynthFrame, seed: int) -> FrameRecords:
    """All records of one frame, in CARLA conventions, with deterministic tokens."""
    _check_frame(frame)
    s, f = frame.scene_index, frame.frame_index
    ts_ns = int(frame.timestamp_us) * carla.NS_PER_US
    sample_token = layout.token(seed, "sample", s, f)
    t: Tables = {k: [] for k in ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sample_annotation",
                                 "instance", layout.VISIBILITY_TABLE, layout.UAV_POSE_TABLE)}
    t["sample"].append({"token": sample_token, "timestamp": ts_ns, "prev": "", "next": "",
                        "scene_token": layout.token(seed, "scene", s)})
    out = FrameRecords(t, category_names=tuple(frame.category_names), n_uavs=len(frame.uavs), scene_index=s)
    sd_tokens = {}
    for uav in frame.uavs:
        u = uav.uav_index
        trans, rot = carla.table_pose_from_world_from_body(uav.world_from_body)
        t[layout.UAV_POSE_TABLE].append({"token": layout.token(seed, "uav_pose", s, f, u), "sample_token": sample_token,
                                         "uav_index": u, "translation": trans, "rotation": rot})
        for c, cam in enumerate(uav.cameras):
            ch = channel_name(CAMERA_NAMES[c], u)
            sd_token, cs_token, ego_token = (layout.token(seed, kind, s, f, ch) for kind in ("sd", "cs", "ego"))
            sd_tokens[(u, c)] = sd_token
            trans, rot = carla.table_pose_from_world_from_cam(cam.world_from_cam)
            t["calibrated_sensor"].append({
                "token": cs_token, "sensor_token": layout.fixed_token("sensor", ch),
                "translation": trans, "rotation": rot, "camera_intrinsic": np.asarray(cam.K, dtype=float).tolist(),
            })
            # the world pose lives in calibrated_sensor (as in UAV3D); the ego pose is identity
            t["ego_pose"].append({"token": ego_token, "timestamp": ts_ns, "rotation": IDENTITY_QUAT,
                                  "translation": [0.0, 0.0, 0.0]})
            rel = layout.image_relpath(s, ch, ts_ns)
            t["sample_data"].append({
                "token": sd_token, "sample_token": sample_token, "ego_pose_token": ego_token,
                "calibrated_sensor_token": cs_token, "timestamp": ts_ns, "fileformat": "png", "is_key_frame": True,
                "height": int(cam.height_px), "width": int(cam.width_px), "filename": rel, "prev": "", "next": "",
            })
            out.images.append((rel, u, c))
    anns = carla.annotations_from_boxes(frame.boxes_world)
    visible = np.asarray(frame.visible, dtype=bool)
    visible_px = np.asarray(frame.visible_px)
    n_uavs = len(frame.uavs)
    keep = annotated_mask(frame)
    for n, (iid, cat, ann) in enumerate(zip(np.asarray(frame.instance_ids).tolist(), frame.category_names, anns,
                                             strict=True)):
        if not keep[n]:
            continue
        ann_token = layout.token(seed, "ann", s, f, iid)
        inst_token = layout.token(seed, "instance", s, iid)
        t["instance"].append({"token": inst_token, "category_token": layout.fixed_token("category", cat),
                              "nbr_annotations": 1, "first_annotation_token": ann_token,
                              "last_annotation_token": ann_token})
        seeing = int(np.count_nonzero(visible[n].any(axis=1)))
        t["sample_annotation"].append({
            "token": ann_token, "sample_token": sample_token, "instance_token": inst_token,
            "visibility_token": visibility_token(seeing, n_uavs), "attribute_tokens": [],
            "translation": ann["translation"], "size": ann["size"], "rotation": ann["rotation"],
            "prev": "", "next": "", "num_lidar_pts": -1, "num_radar_pts": -1,
        })
        for u, c in np.argwhere(visible[n] | (visible_px[n] > 0)).tolist():
            t[layout.VISIBILITY_TABLE].append({
                "token": layout.token(seed, "vis", ann_token, sd_tokens[(u, c)]),
                "sample_annotation_token": ann_token, "sample_data_token": sd_tokens[(u, c)],
                "visible": bool(visible[n, u, c]), "visible_px": int(visible_px[n, u, c]),
            })
    return out


def write_frame_images(root: Path, frame: SynthFrame, recs: FrameRecords,
                       images: Sequence[Sequence[NDArray[np.uint8]]] | None = None, png_compression: int = 1) -> int:
    """Write a frame's PNGs where its records say; returns the number written."""
    import cv2  # local: the tables-only users of this module stay light

    if images is None:
        images = [uav.render() for uav in frame.uavs]
    for rel, u, c in recs.images:
        img = np.asarray(images[u][c])
        cam = frame.uavs[u].cameras[c]
        if img.dtype != np.uint8 or img.shape != (cam.height_px, cam.width_px, 3):
            raise ValueError(f"scene {frame.scene_index} frame {frame.frame_index} UAV {u} camera {c}: image "
                             f"{img.shape} {img.dtype}, expected ({cam.height_px}, {cam.width_px}, 3) uint8")
        path = Path(root) / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, png_compression]):
            raise OSError(f"cannot write image {path}")
    return len(recs.images)


# --- the info pkl ---------------------------------------------------------------------------


def sample_info(index: TableIndex, sample_rec: dict, location: str) -> dict:
    """UAV3D's per-sample info (uav_converter.py ``_fill_trainval_infos``) from the tables."""
    cams = index.cameras_of_sample(sample_rec["token"])
    _, ego_cs, _ = cams[(0, CAMERA_NAMES.index("CAMERA_BOTTOM"))]
    ego_origin = carla.info_ego_origin_carla(ego_cs["translation"])
    info = {
        "lidar_path": "", "token": sample_rec["token"], "sweeps": [], "cams": {},
        "lidar2ego_translation": [0.0, 0.0, 0.0], "lidar2ego_rotation": IDENTITY_QUAT,
        "ego2global_translation": ego_origin.tolist(), "ego2global_rotation": IDENTITY_QUAT,
        "timestamp": sample_rec["timestamp"],
    }
    for (u, c) in sorted(cams):
        sd, cs, ego = cams[(u, c)]
        rel = (np.asarray(cs["translation"], dtype=np.float64) - ego_origin).tolist()
        R = carla.carla_matrix_from_table_quat(ego["rotation"]) @ carla.carla_matrix_from_table_quat(cs["rotation"])
        info["cams"][channel_name(CAMERA_NAMES[c], u)] = {
            "data_path": sd["filename"], "type": channel_name(CAMERA_NAMES[c], u), "sample_data_token": sd["token"],
            "sensor2ego_translation": rel, "sensor2ego_rotation": list(cs["rotation"]),
            "ego2global_translation": ego_origin.tolist(), "ego2global_rotation": list(ego["rotation"]),
            "timestamp": sd["timestamp"], "sensor2lidar_rotation": R, "sensor2lidar_translation": np.array(rel),
            "cam_intrinsic": np.asarray(cs["camera_intrinsic"], dtype=np.float64),
        }
    anns = index.ann_by_sample.get(sample_rec["token"], [])
    gt, keep = carla.pkl_gt_boxes(anns, ego_origin)
    kept = [a for a, k in zip(anns, keep, strict=True) if k]
    names = [carla.detection_name(index.get("category", index.get("instance", a["instance_token"])["category_token"])
                                  ["name"]) for a in kept]
    lidar = np.array([a["num_lidar_pts"] for a in kept], dtype=np.int64)
    radar = np.array([a["num_radar_pts"] for a in kept], dtype=np.int64)
    info.update(
        gt_boxes=gt, gt_names=np.array(names, dtype="<U32"), gt_velocity=np.full((len(kept), 2), np.nan),
        num_lidar_pts=lidar, num_radar_pts=radar, valid_flag=(lidar + radar) != 0, location=location,
    )
    return info


def build_infos(index: TableIndex, split: str) -> list[dict]:
    """Infos of one split's samples, scene by scene in time order."""
    logs = {r["token"]: r for r in index.tables.get("log", [])}
    infos = []
    for scene in sorted(index.tables["scene"], key=lambda r: r["name"]):
        number = layout.scene_number_of(scene["name"])
        if number is None or layout.split_of_scene(number) != split:
            continue
        location = logs.get(scene.get("log_token"), {}).get("location", "synthetic")
        infos.extend(sample_info(index, s, location) for s in index.scene_samples(scene["token"]))
    return infos


# --- the writer -------------------------------------------------------------------------------


class _JsonArraySink:
    """One table written record by record: the same bytes as ``json.dump(list, separators=(",", ":"))``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._part = path.with_name(path.name + ".part")
        self._f = self._part.open("w", encoding="utf-8")
        self._f.write("[")
        self._n = 0

    def write(self, records: Sequence[dict]) -> None:
        for r in records:
            self._f.write(("," if self._n else "") + json.dumps(r, separators=(",", ":")))
            self._n += 1

    def close(self) -> None:
        self._f.write("]")
        self._f.close()
        self._part.replace(self.path)  # the table appears only when complete

    def abort(self) -> None:
        self._f.close()
        self._part.unlink(missing_ok=True)


# tables streamed to disk as frames come; the rest are small and written by close()
_STREAMED = ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sample_annotation", "instance",
             "log", "scene", layout.VISIBILITY_TABLE, layout.UAV_POSE_TABLE)


@dataclass
class _SceneState:
    scene_index: int
    version: str
    split: str
    first_sample: str = ""
    last_sample: str = ""
    n_samples: int = 0
    frames: list[FrameRecords] = field(default_factory=list)  # held until the scene ends: links reach back
    instances: dict[str, dict] = field(default_factory=dict)  # instance token -> record
    last_ann: dict[str, dict] = field(default_factory=dict)  # instance token -> last annotation record


class Uav3dWriter:
    """Writes frames scene by scene; :meth:`close` finishes the tables and writes the info pkls.

    Frames of a scene must come together and in time order. Images are written as
    frames arrive (PNG, lossless) and the tables are streamed to disk scene by scene, so
    memory stays bounded by one scene's records (plus the infos of the pkls).
    """

    def __init__(self, root: str | Path, seed: int, png_compression: int = 1) -> None:
        self.root = Path(root)
        self.seed = int(seed)
        self.png_compression = int(png_compression)
        self._sinks: dict[str, dict[str, _JsonArraySink]] = {}
        for version in (layout.TRAINVAL, layout.TEST):
            d = self.root / version
            d.mkdir(parents=True, exist_ok=True)
            self._sinks[version] = {name: _JsonArraySink(d / f"{name}.json") for name in _STREAMED}
        self._logs: dict[str, list[str]] = {layout.TRAINVAL: [], layout.TEST: []}
        self._infos: dict[str, list[dict]] = {split: [] for split in layout.SPLITS}
        self._scene: _SceneState | None = None
        self._done_scenes: set[int] = set()
        self._n_uavs = 0
        self._categories: set[str] = set()
        self._closed = False
        self.n_images = 0
        self.n_samples = 0

    def __enter__(self) -> Uav3dWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:  # a half-written set must not look complete: drop the partial tables
            self.abort()

    def add_frame(self, frame: SynthFrame, images: Sequence[Sequence[NDArray[np.uint8]]] | None = None) -> None:
        """Add one frame; ``images[u][c]`` (BGR uint8) default to each UAV's ``render()``."""
        if self._closed:
            raise ValueError("the writer is closed")
        recs = frame_records(frame, self.seed)
        self._begin_scene(frame.scene_index)
        write_frame_images(self.root, frame, recs, images, self.png_compression)
        self.add_written_frame(recs)

    def add_written_frame(self, recs: FrameRecords) -> None:
        """Add a frame whose images are already on disk (:func:`write_frame_images`, e.g. by a worker)."""
        if self._closed:
            raise ValueError("the writer is closed")
        self._begin_scene(recs.scene_index)
        self.n_images += len(recs.images)
        self._n_uavs = max(self._n_uavs, recs.n_uavs)
        self._categories.update(recs.category_names)
        self._link(self._scene, recs)
        self.n_samples += 1

    def _begin_scene(self, scene_index: int) -> None:
        if self._scene is not None and self._scene.scene_index == scene_index:
            return
        self._close_scene()
        if scene_index in self._done_scenes:
            raise ValueError(f"scene {scene_index} was already written: frames of a scene must come together")
        split = layout.split_of_scene(scene_index)
        self._scene = _SceneState(scene_index, layout.version_of_split(split), split)

    def _link(self, st: _SceneState, recs: FrameRecords) -> None:
        """Link a frame to the scene's earlier ones (prev/next, instances); the scene's end writes them."""
        t = recs.tables
        (sample,) = t["sample"]
        prev = st.frames[-1] if st.frames else None
        if prev is not None:
            (psample,) = prev.tables["sample"]
            psample["next"], sample["prev"] = sample["token"], psample["token"]
            prev_sd = {(u, c): sd for sd, (_, u, c) in zip(prev.tables["sample_data"], prev.images, strict=True)}
            for sd, (_, u, c) in zip(t["sample_data"], recs.images, strict=True):
                psd = prev_sd.get((u, c))
                if psd is not None:
                    psd["next"], sd["prev"] = sd["token"], psd["token"]
        st.first_sample = st.first_sample or sample["token"]
        st.n_samples += 1
        for inst in t["instance"]:
            known = st.instances.get(inst["token"])
            if known is None:
                st.instances[inst["token"]] = dict(inst)
            else:
                known["nbr_annotations"] += 1
                known["last_annotation_token"] = inst["last_annotation_token"]
        for ann in t["sample_annotation"]:
            last = st.last_ann.get(ann["instance_token"])
            if last is not None:
                last["next"], ann["prev"] = ann["token"], last["token"]
            st.last_ann[ann["instance_token"]] = ann
        st.frames.append(recs)
        st.last_sample = sample["token"]

    def _flush(self, st: _SceneState, recs: FrameRecords) -> None:
        """Write a fully linked frame's records and its info."""
        sinks = self._sinks[st.version]
        t = recs.tables
        for name in ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sample_annotation",
                     layout.VISIBILITY_TABLE, layout.UAV_POSE_TABLE):
            sinks[name].write(t[name])
        index = TableIndex({**t, **static_records(recs.n_uavs, recs.category_names)})
        self._infos[st.split].append(sample_info(index, t["sample"][0], location="synthetic"))

    def _close_scene(self) -> None:
        st = self._scene
        if st is None:
            return
        for recs in st.frames:  # every prev/next link of the scene is set now
            self._flush(st, recs)
        sinks = self._sinks[st.version]
        sinks["instance"].write(list(st.instances.values()))
        log_token = layout.token(self.seed, "log", st.scene_index)
        sinks["log"].write([{"token": log_token, "logfile": layout.town_row(st.scene_index), "vehicle": "uav_swarm",
                             "date_captured": "2026-01-01", "location": "synthetic"}])
        self._logs[st.version].append(log_token)
        sinks["scene"].write([{"token": layout.token(self.seed, "scene", st.scene_index), "log_token": log_token,
                               "nbr_samples": st.n_samples, "first_sample_token": st.first_sample,
                               "last_sample_token": st.last_sample, "name": layout.scene_name(st.scene_index),
                               "description": f"synthetic, seed {self.seed}"}])
        self._done_scenes.add(st.scene_index)
        self._scene = None

    def close(self) -> dict[str, int]:
        """Finish both table versions, the map mask and the three info pkls; returns sample counts per split."""
        import cv2

        if self._closed:
            raise ValueError("the writer is already closed")
        self._close_scene()
        (self.root / "maps").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(self.root / MAP_FILE), np.zeros((8, 8), dtype=np.uint8))
        static = static_records(self._n_uavs or 5, sorted(self._categories))
        for version, sinks in self._sinks.items():
            for sink in sinks.values():
                sink.close()
            small = dict(static)
            # the devkit needs one map whose log_tokens cover every log (it reads map[0] even when empty)
            small["map"] = [{"token": layout.fixed_token("map"), "log_tokens": self._logs[version],
                             "category": "semantic_prior", "filename": MAP_FILE}]
            for name, records in small.items():
                with (self.root / version / f"{name}.json").open("w", encoding="utf-8") as f:
                    json.dump(records, f, separators=(",", ":"))
        for split, infos in self._infos.items():
            with (self.root / f"uav3d_infos_{split}.pkl").open("wb") as f:
                pickle.dump({"infos": infos, "metadata": {"version": layout.version_of_split(split)}}, f)
        self._closed = True
        return {split: len(infos) for split, infos in self._infos.items()}

    def abort(self) -> None:
        """Drop the partial tables (images already written stay)."""
        for sinks in self._sinks.values():
            for sink in sinks.values():
                sink.abort()
        self._closed = True
