"""Startup checks of the edge node: each finds one kind of misconfiguration before the first frame.

    lines = run_startup_checks(cfg)            # models, key, paths, cameras (offline); raises StartupError
    wait_for_autopilot(pose_source, cfg.autopilot.silent_timeout_s, cfg.autopilot.url)

A :class:`StartupError` says what failed, the detail (the file, the key, the device) and how to fix it;
``lif edge`` prints it without a traceback. DEPLOY.md lists every error.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from edge.camera import CameraSourceError, OpenCvCameraSource, ReplayCameraSource, Rig
from edge.config import EdgeConfig
from edge.model_files import ModelFileError, read_metadata
from lifcore.box_coding import REG_CHANNELS
from lifcore.errors import LifError
from lifcore.mavlink.secure_link import KeyFileError, StateFileError, TimestampStore, load_key
from lifcore.uav3d.records import CAMERA_NAMES

# metadata that the encoder and the fusion model must share (edge.model_files / export.onnx_export)
SHARED_METADATA = ("bev_grid", "image_width_px", "image_height_px", "n_cameras")
REEXPORT_FIX = "re-export the run with `lif export` (this version) and copy the whole output folder to models.dir"


class StartupError(LifError, RuntimeError):
    """A check failed: ``what`` (short), ``detail`` (the facts), ``fix`` (what to do)."""

    def __init__(self, what: str, detail: str, fix: str) -> None:
        self.what = what
        self.detail = detail
        self.fix = fix
        super().__init__(f"{what}: {detail}\n  fix: {fix}")


# --- models -----------------------------------------------------------------------------


def _model_meta(path: Path, what: str, role: str) -> dict[str, Any]:
    if not path.is_file():
        why = f"no folder {path.parent}" if not path.parent.is_dir() else f"no such file in {path.parent}"
        raise StartupError(what, f"{path} not found ({why})",
                           "copy the `lif export` output folder to the drone and point models.dir "
                           f"(and models.{'encoder' if role == 'encoder' else 'fusion'}) at it")
    try:
        meta = read_metadata(path)
    except ModelFileError as exc:
        raise StartupError(what, str(exc), REEXPORT_FIX) from None
    if meta.get("role") != role:
        raise StartupError(what, f"{path} is a {meta.get('role')!r} model, not the {role}",
                           f"set models.{'encoder' if role == 'encoder' else 'fusion'} to the {role} file of the "
                           "export (encoder.onnx / fusion_<variant>.onnx)")
    return meta


def _describe(meta: dict[str, Any]) -> str:
    g = meta.get("bev_grid") or {}
    return (f"{meta.get('precision', '?')}, {meta.get('image_width_px')}x{meta.get('image_height_px')} px, "
            f"BEV {g.get('rows')}x{g.get('cols')} at {g.get('cell_m')} m")


def check_models(cfg: EdgeConfig) -> list[str]:
    """The model files exist, are LIF exports of this format, have the right roles and agree on grid and image size."""
    enc_path = cfg.models.encoder_path
    enc = _model_meta(enc_path, "encoder model", "encoder")
    if enc.get("n_cameras") != len(CAMERA_NAMES):
        raise StartupError("encoder model", f"{enc_path} was exported for {enc.get('n_cameras')} cameras; the node "
                           f"has {len(CAMERA_NAMES)}", REEXPORT_FIX)
    if enc.get("reg_channels") != list(REG_CHANNELS):
        raise StartupError("encoder model", f"{enc_path} has head channels {enc.get('reg_channels')}; this node "
                           f"decodes {list(REG_CHANNELS)}", REEXPORT_FIX)
    out = [f"encoder {enc_path} ({_describe(enc)})"]
    fus_path = cfg.models.fusion_path
    if fus_path is None:
        out.append("fusion: none (models.fusion = \"\": box-only node, late fusion)")
        return out
    fus = _model_meta(fus_path, "fusion model", "fusion")
    for key in SHARED_METADATA:
        if enc.get(key) != fus.get(key):
            raise StartupError("fusion model", f"{fus_path} has {key} = {fus.get(key)!r} but {enc_path} has "
                               f"{enc.get(key)!r}: the two come from different exports",
                               "use an encoder and a fusion model from the same `lif export` folder")
    out.append(f"fusion {fus_path} ({fus.get('variant')}, {fus.get('precision', '?')})")
    return out


# --- signing key and state paths --------------------------------------------------------


def check_key(cfg: EdgeConfig) -> list[str]:
    """The signing key file is set (unless ``radio.accept_unsigned``), readable only by us, and 32 bytes."""
    path = cfg.radio.key_file
    keygen = "create one with `lif mavlink keygen /etc/lif/swarm.key`, copy the same file to every vehicle and " \
             "the ground station (owner: the service user, mode 0600) and set radio.key_file"
    if not path:
        if cfg.radio.accept_unsigned:
            return ["signing key: none; radio.accept_unsigned = true (unsigned links: anyone in range can inject)"]
        raise StartupError("signing key", "radio.key_file is not set and radio.accept_unsigned is false", keygen)
    try:
        load_key(path)
    except KeyFileError as exc:
        fix = f"run `chmod 600 {path}`" if "chmod" in str(exc) else keygen
        raise StartupError("signing key", str(exc), fix) from None
    except OSError as exc:  # e.g. permission denied: the service user cannot read it
        raise StartupError("signing key", f"signing key file {path} cannot be read: {exc.strerror or exc}",
                           f"make the service user own it: `chown lif: {path}; chmod 600 {path}`") from None
    extra = "" if not cfg.radio.accept_unsigned else "; unsigned frames accepted too (radio.accept_unsigned)"
    return [f"signing key {path} (32 bytes, link id {cfg.link_id}){extra}"]


def check_autopilot_key(cfg: EdgeConfig) -> list[str]:
    """``autopilot.key_file``, when set, is a readable 32-byte key only we may read (unset: nothing to check)."""
    path = cfg.autopilot.key_file
    if not path:
        return []  # an unsigned link: the pose source logs the source it locks to
    fix = ("use the key the autopilot signs this link with (PX4: MAV_SIGN_CFG and the key it was given; "
           f"ArduPilot: the key set up by the GCS), stored as 64 hex characters, mode 0600: `chmod 600 {path}`")
    try:
        load_key(path)
    except KeyFileError as exc:
        raise StartupError("autopilot signing key", str(exc), fix) from None
    except OSError as exc:
        raise StartupError("autopilot signing key", f"{path} cannot be read: {exc.strerror or exc}", fix) from None
    return [f"autopilot link: signed, key {path}; unsigned and forged frames are dropped"]


def _check_writable_file(path: str, what: str, key: str) -> str:
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise StartupError(what, f"{key} = {path}: the folder {parent} does not exist",
                           f"create it (`mkdir -p {parent}`, owned by the service user) or change {key}")
    target = p if p.exists() else parent
    if not os.access(target, os.W_OK):
        raise StartupError(what, f"{key} = {path}: {target} is not writable by this user",
                           f"give the service user write access to {parent} (and list it in the unit's "
                           "ReadWritePaths=) or change " + key)
    return f"{what} {path} (writable)"


def check_paths(cfg: EdgeConfig) -> list[str]:
    """The per-frame log and the signing state file can be written (and the state file read), when set."""
    out = []
    if cfg.node.log_path:
        out.append(_check_writable_file(cfg.node.log_path, "frame log", "node.log_path"))
    if cfg.node.predictions_path:
        out.append(_check_writable_file(cfg.node.predictions_path, "predictions log", "node.predictions_path"))
    if cfg.radio.state_file:
        out.append(_check_writable_file(cfg.radio.state_file, "signing state", "radio.state_file"))
        try:  # what a restart resumes from (sending timestamp, receive marks): corrupt is an error, not a reset
            TimestampStore(cfg.radio.state_file)
        except StateFileError as exc:
            raise StartupError("signing state", exc.detail, exc.fix) from None
    return out


# --- cameras ------------------------------------------------------------------------------


def check_camera(cfg: EdgeConfig) -> list[str]:
    """Replay: the dataset, split, scene and UAV exist. OpenCV: 5 devices given, all open, calibration valid."""
    c = cfg.camera
    if c.source == "replay":
        if not c.dataset:
            raise StartupError("camera", "camera.source = \"replay\" but camera.dataset is not set",
                               "set camera.dataset to a UAV3D-format folder (`lif data synth` writes one) "
                               "and camera.scene, or use camera.source = \"opencv\"")
        if not c.scene:
            raise StartupError("camera", "camera.source = \"replay\" but camera.scene is not set",
                               "set camera.scene to a scene of the split (e.g. scene_0001)")
        try:
            src = ReplayCameraSource(c.dataset, c.split, c.scene, cfg.node.uav_index)
        except CameraSourceError as exc:
            raise StartupError("camera", str(exc), "check camera.dataset, camera.split, camera.scene and "
                               "node.uav_index (`lif data info DIR` lists what a dataset holds)") from None
        return [f"camera replay {c.dataset} {c.split}/{src.scene_name} UAV {cfg.node.uav_index} "
                f"({len(src.frame_indices)} frames)"]

    if len(c.devices) != len(CAMERA_NAMES):
        raise StartupError("camera", f"camera.devices lists {len(c.devices)} devices; the node needs "
                           f"{len(CAMERA_NAMES)}",
                           f"list one device per camera, in the order {', '.join(CAMERA_NAMES)}")
    rig = None
    if c.calibration:
        try:
            rig = Rig.load(c.calibration)
        except CameraSourceError as exc:
            raise StartupError("camera calibration", str(exc),
                               "fix the file (see edge/camera.py Rig for the format) or set camera.calibration = "
                               "\"\" for the UAV3D rig") from None
    try:
        src_cv = OpenCvCameraSource(c.devices, rig, c.rate_hz)
    except CameraSourceError as exc:
        raise StartupError("camera", str(exc), "fix camera.devices (order: " + ", ".join(CAMERA_NAMES) + ")") from None
    src_cv.close()
    return [f"camera opencv {', '.join(c.devices)} (calibration {c.calibration or 'UAV3D default'})"]


# --- the autopilot ------------------------------------------------------------------------


def wait_for_autopilot(pose_source: Any, timeout_s: float, url: str = "") -> str:
    """Wait (at most ``timeout_s``) for a HEARTBEAT and pose telemetry (position and attitude) from the autopilot.

    Polls ``pose_source`` itself when its thread is not running; with the thread running it only
    watches. Returns a line for the log; raises StartupError "autopilot silent for N s on URL".
    """
    t0 = time.monotonic()
    t_end = t0 + max(0.0, timeout_s)
    running = getattr(pose_source, "_thread", None) is not None
    while True:  # bounded by t_end
        heard = pose_source.autopilot is not None
        span = pose_source.buffer.span_us
        if heard and span is not None:
            clock = pose_source.clock
            synced = f"clock from {clock.source}" if clock.synced else "clock not synced yet"
            return (f"autopilot system {pose_source.target_system} (MAV_AUTOPILOT {pose_source.autopilot}) on "
                    f"{url or 'its link'}: pose telemetry in, {synced} ({time.monotonic() - t0:.1f} s)")
        left = t_end - time.monotonic()
        if left <= 0:
            break
        if running:
            time.sleep(min(0.05, left))
        else:
            pose_source.poll(min(0.05, left))
    where = url or "its link"
    if pose_source.autopilot is None:
        detail = f"autopilot silent for {timeout_s:g} s on {where}: no HEARTBEAT from an autopilot"
        fix = ("check autopilot.url and that the autopilot streams to it (PX4: a MAVLink instance in onboard mode, "
               "e.g. `mavlink start -u 14540 -r 4000000 -m onboard`; ArduPilot: SERIALn_PROTOCOL = 2 or a "
               "forwarder), the cable/baud rate, and the firewall")
    else:
        detail = (f"autopilot silent for {timeout_s:g} s on {where}: HEARTBEAT from system "
                  f"{pose_source.target_system} but no position and attitude telemetry "
                  f"(received: {sorted(k[3:] for k in pose_source.counters if k.startswith('rx_'))})")
        fix = ("the autopilot must stream LOCAL_POSITION_NED (or GLOBAL_POSITION_INT with an origin) and "
               "ATTITUDE_QUATERNION/ATTITUDE: check it has a position estimate and accepts "
               "MAV_CMD_SET_MESSAGE_INTERVAL; see the pose source counters")
    raise StartupError("autopilot", detail, fix)


# --- all offline checks -------------------------------------------------------------------


def run_startup_checks(cfg: EdgeConfig) -> list[str]:
    """Models, signing key, writable paths, cameras (everything but the autopilot); what was checked, for the log.

    Raises the first StartupError.
    """
    out: list[str] = []
    for check in (check_models, check_key, check_autopilot_key, check_paths, check_camera):
        out.extend(check(cfg))
    return out
