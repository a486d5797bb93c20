"""Camera sources of the edge node: 5 synchronised images (CAMERA_NAMES order) + calibration per frame.

    src = ReplayCameraSource("data/uav3d", "val", "scene_0001", uav_index=0, pose_source=pose)
    for frame in src.poll(0.1):          # one CameraFrame per CAMERA_TRIGGER of the autopilot
        world_from_cam = pose.pose_at(frame.t_capture_us).world_from_body @ frame.body_from_cam[0]

    cams = OpenCvCameraSource(["/dev/video0", "/dev/video2", "1", "rtsp://10.0.0.5/cam", "back.avi"])
    frames = cams.poll(0.5)              # at most rate_hz frames per second

Frames and units: ``t_capture_us`` is local Unix time in µs (the clock the pose source maps to the
autopilot's); ``K`` is the 3x3 pinhole matrix of each image at its delivered size (pixels, OpenCV
convention); ``body_from_cam`` is the 4x4 mount of each camera's OpenCV optical frame (x right,
y down, z forward) in the body FLU frame (x forward, y left, z up), metres. The camera pose in
the world is ``world_from_body(t_capture_us) @ body_from_cam``.

Neither source raises once running: a trigger without a dataset frame, an unreadable image or a
failed grab is counted in ``counters`` and skipped. Opening does raise, naming what is missing.
"""

from __future__ import annotations

import copy
import math
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from lifcore.camera import intrinsics, scale_intrinsics
from lifcore.clock import now_us
from lifcore.errors import LifError
from lifcore.transforms import invert_transform
from lifcore.typed_toml import read_toml
from lifcore.uav3d import rig as uav3d_rig
from lifcore.uav3d.layout import scene_aliases
from lifcore.uav3d.reader import Uav3dDataset, build_sample
from lifcore.uav3d.records import CAMERA_NAMES, Sample

F64 = NDArray[np.float64]
N_CAMERAS = len(CAMERA_NAMES)
# a CAMERA_TRIGGER time_usec above this (µs, 2001-09-09) is Unix time, not time since boot
UNIX_US_THRESHOLD = 1_000_000_000_000_000
PENDING_TRIGGERS = 16  # triggers kept while the autopilot clock is not synced yet
OPEN_TIMEOUT_MS = 5000  # cv2 FFmpeg/GStreamer open and read timeouts (network streams)
REOPEN_AFTER_FAILURES = 5  # consecutive failed grabs of one device before it is reopened


class CameraSourceError(LifError, RuntimeError):
    """A camera source cannot start: dataset, scene, UAV, device or calibration missing or invalid."""


class CameraNotFoundError(CameraSourceError):
    """A camera device (``/dev/videoN``, an index, a URL or a video file) cannot be opened."""

    def __init__(self, device: str, reason: str = "") -> None:
        self.device = device
        hint = reason or "check the device exists (`ls /dev/video*`, `v4l2-ctl --list-devices`), that this user may " \
                         "read it (group `video`), that no other process holds it, or that the URL/file is right"
        super().__init__(f"camera {device!r} cannot be opened: {hint}")


@dataclass(frozen=True)
class CameraFrame:
    """Five images of one UAV taken together, with their calibration (see the module docstring)."""

    t_capture_us: int  # local Unix µs
    frame_index: int
    images_bgr: tuple[NDArray[np.uint8], ...]  # 5 x (H, W, 3) uint8 BGR, CAMERA_NAMES order
    K: F64  # (5, 3, 3), at the images' size
    body_from_cam: F64  # (5, 4, 4), optical frame -> body FLU
    source: str
    gt_world_from_body: F64 | None = None  # 4x4, the dataset's pose (replay only; tests and evaluation)


class TriggerSource(Protocol):
    """What :class:`ReplayCameraSource` needs of the pose source (``MavlinkPoseSource`` has it)."""

    def camera_triggers(self) -> list[tuple[int, int]]: ...

    def local_time_us(self, t_autopilot_boot_us: int) -> int: ...


# --- calibration ------------------------------------------------------------------------


@dataclass(frozen=True)
class RigCamera:
    """One calibrated camera: pinhole intrinsics at ``width_px`` x ``height_px`` and its body mount."""

    name: str
    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float
    body_from_cam: F64  # 4x4, optical frame -> body FLU, metres

    def K_at(self, width_px: int, height_px: int) -> F64:
        """K for images of ``width_px`` x ``height_px`` (scaled from the calibrated size)."""
        K = intrinsics(self.fx, self.fy, self.cx, self.cy)
        if (width_px, height_px) == (self.width_px, self.height_px):
            return K
        return scale_intrinsics(K, width_px / self.width_px, height_px / self.height_px)


_RIG_KEYS = ("name", "width_px", "height_px", "fx", "fy", "cx", "cy", "body_from_cam")


@dataclass(frozen=True)
class Rig:
    """The 5 cameras of a UAV in CAMERA_NAMES order.

    TOML form (one ``[[camera]]`` per camera, any order, each name once)::

        [[camera]]
        name = "CAMERA_FRONT"
        width_px = 800
        height_px = 450
        fx = 400.0
        fy = 400.0
        cx = 400.0
        cy = 225.0
        body_from_cam = [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]]
    """

    cameras: tuple[RigCamera, ...]

    def __post_init__(self) -> None:
        names = tuple(c.name for c in self.cameras)
        if names != CAMERA_NAMES:
            raise CameraSourceError(f"a rig needs the cameras {', '.join(CAMERA_NAMES)} in that order, got {names}")

    @classmethod
    def uav3d_default(cls) -> Rig:
        """The UAV3D 5-camera rig (:mod:`lifcore.uav3d.rig`): 800 x 450, HFOV 90°, side cameras 45° down."""
        K = uav3d_rig.native_intrinsics()
        w, h = uav3d_rig.NATIVE_SIZE_PX
        return cls(tuple(RigCamera(n, w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], uav3d_rig.body_from_cam(n))
                         for n in CAMERA_NAMES))

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        """Read a calibration TOML file; CameraSourceError naming the file and the key."""
        p = Path(path)
        raw = read_toml(p, "camera calibration file", CameraSourceError)
        extra = sorted(set(raw) - {"camera"})
        if extra:
            raise CameraSourceError(f"{p}: unknown key(s) {', '.join(extra)}; expected [[camera]] tables")
        tables = raw.get("camera")
        if not isinstance(tables, list) or len(tables) != N_CAMERAS:
            raise CameraSourceError(f"{p}: needs exactly {N_CAMERAS} [[camera]] tables, one per {CAMERA_NAMES}")
        by_name: dict[str, RigCamera] = {}
        for i, t in enumerate(tables):
            cam = _rig_camera(t, f"{p}: camera[{i}]")
            if cam.name in by_name:
                raise CameraSourceError(f"{p}: camera {cam.name} is given twice")
            by_name[cam.name] = cam
        missing = [n for n in CAMERA_NAMES if n not in by_name]
        if missing:
            raise CameraSourceError(f"{p}: no [[camera]] for {', '.join(missing)}")
        return cls(tuple(by_name[n] for n in CAMERA_NAMES))

    def K_at(self, sizes_px: Sequence[tuple[int, int]]) -> F64:
        """(5, 3, 3) intrinsics for images of the given (width, height) each."""
        return np.stack([c.K_at(w, h) for c, (w, h) in zip(self.cameras, sizes_px, strict=True)])

    @property
    def body_from_cam(self) -> F64:
        """(5, 4, 4) mounts."""
        return np.stack([c.body_from_cam for c in self.cameras])


def _rig_camera(t: Any, where: str) -> RigCamera:
    if not isinstance(t, dict):
        raise CameraSourceError(f"{where} must be a table")
    unknown = sorted(set(t) - set(_RIG_KEYS))
    missing = [k for k in _RIG_KEYS if k not in t]
    if unknown or missing:
        raise CameraSourceError(f"{where}: unknown key(s) {unknown}, missing key(s) {missing}; "
                                f"keys are {', '.join(_RIG_KEYS)}")
    name = t["name"]
    if name not in CAMERA_NAMES:
        raise CameraSourceError(f"{where}.name = {name!r}: expected one of {', '.join(CAMERA_NAMES)}")
    ints = {}
    for k in ("width_px", "height_px"):
        v = t[k]
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise CameraSourceError(f"{where}.{k} must be a positive integer, got {v!r}")
        ints[k] = v
    floats = {}
    for k in ("fx", "fy", "cx", "cy"):
        v = t[k]
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            raise CameraSourceError(f"{where}.{k} must be a finite number, got {v!r}")
        floats[k] = float(v)
    if floats["fx"] <= 0 or floats["fy"] <= 0:
        raise CameraSourceError(f"{where}: fx and fy must be > 0")
    try:
        T = np.asarray(t["body_from_cam"], dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraSourceError(f"{where}.body_from_cam must be a 4x4 list of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CameraSourceError(f"{where}.body_from_cam must be a 4x4 list of finite numbers, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
            or np.linalg.det(R) < 0:
        raise CameraSourceError(f"{where}.body_from_cam is not a rigid transform (rotation + translation, "
                                "last row 0 0 0 1)")
    return RigCamera(name, ints["width_px"], ints["height_px"], floats["fx"], floats["fy"], floats["cx"],
                     floats["cy"], T)


# --- replay: a UAV3D-format dataset ----------------------------------------------------


class ReplayCameraSource:
    """The images of one UAV of one scene of a UAV3D-format dataset, at the autopilot's CAMERA_TRIGGERs.

    The replay autopilot (:mod:`sim_link.replay.vehicle`) sends CAMERA_TRIGGER(time_usec = capture
    time in its boot µs, seq = frame index) at each keyframe; :meth:`poll` turns them into frames.
    ``pose_source`` may be None when only :meth:`frames_for_index` is used.
    """

    def __init__(self, dataset_root: str | Path, split: str, scene: str, uav_index: int,
                 pose_source: TriggerSource | None = None) -> None:
        root = Path(dataset_root)
        if not str(dataset_root):
            raise CameraSourceError("no replay dataset given (camera.dataset): set it to a UAV3D-format folder")
        try:
            ds = Uav3dDataset(root, split)
        except (FileNotFoundError, ValueError) as exc:
            raise CameraSourceError(f"replay dataset: {exc}") from None
        wanted = scene_aliases(str(scene))
        names = [n for n in ds.scene_names if n in wanted]
        if not scene or not names:
            have = ds.scene_names
            listing = ", ".join(have[:8]) + (" ..." if len(have) > 8 else "") if have else "none"
            raise CameraSourceError(f"scene {scene!r} is not in the {split} split of {root} (scenes there: {listing})")
        self.scene_name = names[0]
        token = next(s["token"] for s in ds.index.tables["scene"] if s.get("name") == self.scene_name)
        self._samples: dict[int, Sample] = {}
        try:
            for i, rec in enumerate(ds.index.scene_samples(token)):
                self._samples[i] = build_sample(ds.index, rec, self.scene_name, i, ds.root)
        except (KeyError, ValueError) as exc:
            raise CameraSourceError(f"replay dataset {root}, {self.scene_name}: {exc}") from None
        if not self._samples:
            raise CameraSourceError(f"{self.scene_name} of {root} has no samples")
        n_uavs = min(len(s.uavs) for s in self._samples.values())
        if not 0 <= uav_index < n_uavs:
            raise CameraSourceError(f"UAV {uav_index} is not in {self.scene_name} of {root}: "
                                    f"it has UAVs 0..{n_uavs - 1}")
        self.root = root
        self.split = split
        self.uav_index = uav_index
        self.pose_source = pose_source
        self.counters: Counter[str] = Counter()
        self.last_error = ""  # the last image that could not be read, for the node status
        self._waiting: deque[tuple[int, int]] = deque(maxlen=PENDING_TRIGGERS)

    def with_uav(self, uav_index: int) -> ReplayCameraSource:
        """The same scene's source for another UAV, sharing the samples already read (no MAVLink)."""
        n_uavs = min(len(s.uavs) for s in self._samples.values())
        if not 0 <= uav_index < n_uavs:
            raise CameraSourceError(f"UAV {uav_index} is not in {self.scene_name} of {self.root}: "
                                    f"it has UAVs 0..{n_uavs - 1}")
        other = copy.copy(self)
        other.uav_index = uav_index
        other.pose_source = None
        other.counters = Counter()
        other._waiting = deque(maxlen=PENDING_TRIGGERS)
        return other

    @property
    def frame_indices(self) -> list[int]:
        """The frame indices of the scene, in time order."""
        return sorted(self._samples)

    def sample(self, frame_index: int) -> Sample:
        """The dataset sample at a frame index; CameraSourceError if the scene has none."""
        try:
            return self._samples[int(frame_index)]
        except KeyError:
            raise CameraSourceError(f"{self.scene_name} has no frame {frame_index} "
                                    f"(frames 0..{len(self._samples) - 1})") from None

    def frames_for_index(self, frame_index: int, t_capture_us: int | None = None) -> CameraFrame:
        """The 5 images of this UAV at ``frame_index``, without MAVLink (synchronous runner, benchmarks).

        ``t_capture_us`` defaults to the dataset's timestamp of the sample. Raises CameraSourceError
        for an unknown frame and FileNotFoundError/ValueError for an unreadable image.
        """
        s = self.sample(frame_index)
        uav = s.uavs[self.uav_index]
        images, Ks, mounts = [], [], []
        body_from_world = invert_transform(uav.world_from_body)
        for view in uav.cameras:
            img = view.image()
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ValueError(f"image of {view.channel} is not a uint8 (H, W, 3) BGR image: {img.shape}")
            h, w = img.shape[:2]
            cam = view.camera if (w, h) == (view.camera.width_px, view.camera.height_px) else view.camera.resized(w, h)
            images.append(img)
            Ks.append(cam.K)
            mounts.append(body_from_world @ cam.world_from_cam)
        return CameraFrame(
            t_capture_us=int(s.timestamp_us if t_capture_us is None else t_capture_us),
            frame_index=int(frame_index), images_bgr=tuple(images), K=np.stack(Ks), body_from_cam=np.stack(mounts),
            source=f"replay:{self.root}:{self.scene_name}:uav{self.uav_index}",
            gt_world_from_body=np.array(uav.world_from_body, dtype=np.float64),
        )

    def poll(self, timeout_s: float = 0.0) -> list[CameraFrame]:
        """Frames for the CAMERA_TRIGGERs received since the last call (waits up to ``timeout_s`` for one)."""
        if self.pose_source is None:
            raise RuntimeError("ReplayCameraSource.poll needs a pose_source (use frames_for_index without one)")
        t_end = time.monotonic() + max(0.0, timeout_s)
        while True:  # bounded by t_end
            for trig in self.pose_source.camera_triggers():
                if len(self._waiting) == self._waiting.maxlen:
                    self.counters["triggers_dropped"] += 1
                self._waiting.append(trig)
            frames = self._convert_waiting()
            if frames or time.monotonic() >= t_end:
                return frames
            time.sleep(min(0.01, max(0.0, t_end - time.monotonic())))

    def _convert_waiting(self) -> list[CameraFrame]:
        frames: list[CameraFrame] = []
        while self._waiting:
            t_us, seq = self._waiting[0]
            if seq not in self._samples:
                self._waiting.popleft()
                self.counters["triggers_unknown_frame"] += 1
                continue
            try:
                t_local = t_us if t_us >= UNIX_US_THRESHOLD else self.pose_source.local_time_us(t_us)  # type: ignore[union-attr]
            except LookupError:
                self.counters["triggers_waiting_clock"] += 1
                break  # keep them (bounded) until the clock is synced
            self._waiting.popleft()
            try:
                frames.append(self.frames_for_index(seq, t_local))
            except (OSError, ValueError) as exc:
                self.counters["image_errors"] += 1
                self.last_error = str(exc)
                continue
            self.counters["frames"] += 1
        return frames

    def close(self) -> None:
        """Nothing to release (the images are read per frame)."""


# --- live cameras through OpenCV -------------------------------------------------------


def _capture_arg(device: str) -> str | int:
    """``"2"`` -> 2 (a camera index); everything else as given (``/dev/video0``, ``rtsp://...``, a file)."""
    text = str(device).strip()
    return int(text) if text.isdigit() else text


class OpenCvCameraSource:
    """Five ``cv2.VideoCapture`` sources (V4L2 devices, indices, RTSP/HTTP streams, video files).

    All five are opened at construction (CameraNotFoundError for the first that cannot be). Each
    :meth:`poll` grabs all five first and decodes after (``grab()`` then ``retrieve()``), so the
    images are close in time, at most ``rate_hz`` times a second. ``calibration`` gives K and the
    mounts; None uses the UAV3D rig scaled to the delivered image size.
    """

    def __init__(self, devices: Sequence[str], calibration: Rig | None = None, rate_hz: float = 2.0) -> None:
        import cv2

        self._cv2 = cv2
        devices = [str(d) for d in devices]
        if len(devices) != N_CAMERAS:
            raise CameraSourceError(f"camera.devices needs {N_CAMERAS} devices, in the order "
                                    f"{', '.join(CAMERA_NAMES)}; got {len(devices)}")
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise CameraSourceError(f"camera.rate_hz must be > 0, got {rate_hz}")
        self.devices = devices
        self.rig = calibration or Rig.uav3d_default()
        self.period_s = 1.0 / rate_hz
        self.counters: Counter[str] = Counter()
        self.last_grab_spread_us = 0
        self._failures = [0] * N_CAMERAS
        self._next_s = 0.0
        self._frame_index = 0
        self._caps: list[Any] = []
        try:
            for d in devices:
                self._caps.append(self._open(d))
        except BaseException:
            self.close()
            raise

    def _open(self, device: str) -> Any:
        cv2 = self._cv2
        arg = _capture_arg(device)
        is_path = isinstance(arg, str) and "://" not in arg and "!" not in arg and not arg.startswith("/dev/")
        if is_path and not Path(arg).exists():  # not a URL, a device or a GStreamer pipeline
            raise CameraNotFoundError(device, "no such file (a video file path, /dev/videoN, an index or a URL)")
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, OPEN_TIMEOUT_MS, cv2.CAP_PROP_READ_TIMEOUT_MSEC, OPEN_TIMEOUT_MS]
        try:
            cap = cv2.VideoCapture(arg, cv2.CAP_ANY, params)
        except cv2.error as exc:
            raise CameraNotFoundError(device, f"OpenCV: {exc}") from None
        if not cap.isOpened():
            cap.release()
            raise CameraNotFoundError(device)
        return cap

    def poll(self, timeout_s: float = 0.0) -> list[CameraFrame]:
        """One frame of all 5 cameras once the rate allows (waiting at most ``timeout_s``), else []."""
        now = time.monotonic()
        wait = self._next_s - now
        if wait > max(0.0, timeout_s):
            time.sleep(max(0.0, timeout_s))
            return []
        if wait > 0:
            time.sleep(wait)
        now = time.monotonic()
        # keep the cadence, but never burst to catch up after a stall
        self._next_s = self._next_s + self.period_s if now - self._next_s < self.period_s else now + self.period_s
        t_grab_us = []
        ok = True
        for i, cap in enumerate(self._caps):
            good = bool(cap.grab())
            t_grab_us.append(now_us())
            if not good:
                self._failed(i)
                ok = False
        if not ok:
            self.counters["dropped_frames"] += 1
            return []
        images = []
        for i, cap in enumerate(self._caps):
            good, img = cap.retrieve()
            if not good or img is None:
                self._failed(i)
                self.counters["dropped_frames"] += 1
                return []
            if img.ndim == 2:
                img = self._cv2.cvtColor(img, self._cv2.COLOR_GRAY2BGR)
            elif img.shape[2] == 4:
                img = self._cv2.cvtColor(img, self._cv2.COLOR_BGRA2BGR)
            images.append(np.ascontiguousarray(img, dtype=np.uint8))
            self._failures[i] = 0
        self.last_grab_spread_us = max(t_grab_us) - min(t_grab_us)
        sizes = [(im.shape[1], im.shape[0]) for im in images]
        frame = CameraFrame(
            t_capture_us=sum(t_grab_us) // len(t_grab_us), frame_index=self._frame_index,
            images_bgr=tuple(images), K=self.rig.K_at(sizes), body_from_cam=self.rig.body_from_cam,
            source="opencv:" + ",".join(self.devices),
        )
        self._frame_index += 1
        self.counters["frames"] += 1
        return [frame]

    def _failed(self, i: int) -> None:
        """Count a failed grab/retrieve; after a few in a row, reopen the device (a file restarts)."""
        self.counters[f"failures_{CAMERA_NAMES[i]}"] += 1
        self._failures[i] += 1
        if self._failures[i] < REOPEN_AFTER_FAILURES:
            return
        self._failures[i] = 0
        self._caps[i].release()
        try:
            self._caps[i] = self._open(self.devices[i])
            self.counters["reopened"] += 1
        except CameraNotFoundError:
            self.counters["reopen_failed"] += 1
            self._caps[i] = self._cv2.VideoCapture()  # closed: grab() fails, retried later

    def status(self) -> dict[str, Any]:
        """Counters and the last grab spread (µs between the first and the last of the 5 grabs)."""
        return {"grab_spread_us": self.last_grab_spread_us, **dict(self.counters)}

    def close(self) -> None:
        for cap in self._caps:
            cap.release()
        self._caps = []

    def __enter__(self) -> OpenCvCameraSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
