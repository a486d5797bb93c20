"""The CARLA / UAV3D file conventions, applied in this one module (numpy only).

Everything the UAV3D files say is in CARLA's conventions; everything inside the
stack is in ours (:mod:`lifcore.rotations`). The reader and the writer convert here
and nowhere else. Facts below were read from the UAV3D repository
(github.com/huiyegit/UAV3D):

* ``perception/bevfusion/tools/data_converter/uav_converter.py`` (UC) — builds
  ``uav3d_infos_*.pkl`` from the nuScenes-style tables;
* ``perception/bevfusion/mmdet3d/datasets/nuscenes_dataset.py`` (DS) — turns an
  info into camera matrices for training;
* ``Dataset.md`` — the folder layout (``sweeps/town03_row1/...``).

Frames
======

==============  ===========================================  ====================
frame           axes                                         handedness
==============  ===========================================  ====================
CARLA world     x forward, y right, z up (Unreal Engine)      **left-handed**, m
our world       x east, y north, z up (ENU)                   right-handed, m
UE camera       x forward (optical axis), y right, z up       left-handed
OpenCV optical  x right, y down, z forward                    right-handed
==============  ===========================================  ====================

* World (decided, the only choice that keeps x and z): ``x_ours = x_carla``,
  ``y_ours = -y_carla``, ``z_ours = z_carla`` (:data:`WORLD_FROM_CARLA`).
* UE camera -> optical: ``p_optical = OPTICAL_FROM_UE @ p_ue`` with
  ``[[0,1,0],[0,0,-1],[1,0,0]]`` (DS, ``matrix_xyz2yminuszx``).
* Rotations in the tables are quaternions (w, x, y, z) that UC/DS decode with
  transforms3d ``quat2euler`` — default axes ``'sxyz'``, returning (roll, pitch,
  yaw) in radians — and rebuild as CARLA's rotation matrix ``get_matrix(pitch, yaw,
  roll)`` (degrees), *not* as the matrix of the quaternion. CARLA's matrix is
  ``Rz(yaw) @ Ry(-pitch) @ Rx(-roll)`` in the numbers of the left-handed frame; it
  maps UE-camera (or actor) axes to the CARLA world.
  The quaternion is therefore ``euler2quat(roll, pitch, yaw, 'sxyz')`` of the CARLA
  angles. Near pitch = ±90° (the BOTTOM cameras) Euler angles are degenerate, but
  both the 'sxyz' matrix and CARLA's matrix depend only on yaw + roll there, so the
  decode/rebuild is still exact (tested).
* Annotations (``sample_annotation``): ``translation`` is the CARLA-world **bottom
  centre** (DS builds LiDARInstance3DBoxes with origin (0.5, 0.5, 0)); ``size`` is
  ``[length, width, height]`` — length first, unlike nuScenes' w-l-h; ``rotation``
  is a quaternion whose 'sxyz' yaw is the CARLA yaw (UC: ``quat2euler(q)[2]``).
  A CARLA yaw psi points the length axis along (cos psi, sin psi) in CARLA's
  numbers, i.e. (cos psi, -sin psi) in ours: ``yaw_ours = -psi``.
* Info pkl boxes (UC): ``gt_boxes = [x, y, z, size0, size1, size2, -psi - pi/2]``
  with x, y, z the table translation minus the info ego origin (still CARLA axes,
  z still the bottom). So ``pkl_yaw = yaw_ours - pi/2``.
* Info ego frame (UC): world-axis-aligned (rotation identity), origin at the x, y
  of ``CAMERA_BOTTOM_id_0``'s calibrated_sensor translation with z = 0; GT kept if
  ``|x|, |y| < 102.4`` and ``|z| < 10`` m relative to it (strict inequalities).
* ``calibrated_sensor`` holds each camera's **world** pose (UC subtracts the ego
  origin from it to get ``sensor2ego_translation``); the tables' ego_pose records are
  identity (decided for our writer; UC overwrites their translation and uses their
  rotation, identity, in ``sensor2lidar_rotation``).
* Per-camera info keys (UC ``obtain_sensor2top``): ``data_path``, ``type`` (the
  channel), ``sample_data_token``, ``sensor2ego_translation`` (camera world position
  minus ego origin), ``sensor2ego_rotation`` (the table quaternion, unchanged),
  ``ego2global_translation`` (ego origin), ``ego2global_rotation`` (ego_pose's,
  identity), ``timestamp``, ``sensor2lidar_rotation`` (3x3 CARLA matrix UE camera
  -> info ego axes), ``sensor2lidar_translation`` (= sensor2ego_translation),
  ``cam_intrinsic`` (3x3 K).
* Categories (UC ``UAV_NameMapping``): every name whose first dotted part is
  ``vehicle`` maps to ``car``.
* Timestamps: nanoseconds (file names such as ``1701307796749329408.png``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.boxes import YAW, H, L, W, as_boxes
from lifcore.rotations import euler_zyx_to_matrix, matrix_to_quat, quat_to_matrix, rot_x, rot_y, rot_z, wrap_angle

F64 = NDArray[np.float64]

# p_ours = WORLD_FROM_CARLA @ p_carla (flip y); its own inverse.
WORLD_FROM_CARLA: F64 = np.diag([1.0, -1.0, 1.0])
CARLA_FROM_WORLD: F64 = WORLD_FROM_CARLA.copy()
# p_optical = OPTICAL_FROM_UE @ p_ue (DS matrix_xyz2yminuszx)
OPTICAL_FROM_UE: F64 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
UE_FROM_OPTICAL: F64 = OPTICAL_FROM_UE.T.copy()

GT_RANGE_XY_M = 102.4
GT_RANGE_Z_M = 10.0
EGO_CHANNEL = "CAMERA_BOTTOM_id_0"
NS_PER_US = 1000

# transforms3d's threshold for the gimbal-lock branch of mat2euler (4 * float eps)
_EPS4 = np.finfo(float).eps * 4.0


# --- Euler angles and quaternions as UAV3D decodes them ------------------------


def quat2euler_sxyz(q_wxyz: ArrayLike) -> tuple[float, float, float]:
    """transforms3d ``quat2euler(q)`` with its default axes 'sxyz': (roll, pitch, yaw), radians.

    ``R(q) = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; at gimbal lock (cos pitch < 4 eps) yaw
    is 0 and roll takes the whole rotation about z, as transforms3d does.
    """
    M = quat_to_matrix(q_wxyz)
    cy = float(np.hypot(M[0, 0], M[1, 0]))
    if cy > _EPS4:
        roll = float(np.arctan2(M[2, 1], M[2, 2]))
        pitch = float(np.arctan2(-M[2, 0], cy))
        yaw = float(np.arctan2(M[1, 0], M[0, 0]))
    else:
        roll = float(np.arctan2(-M[1, 2], M[1, 1]))
        pitch = float(np.arctan2(-M[2, 0], cy))
        yaw = 0.0
    return roll, pitch, yaw


def euler2quat_sxyz(roll_rad: float, pitch_rad: float, yaw_rad: float) -> F64:
    """transforms3d ``euler2quat(roll, pitch, yaw)`` ('sxyz'): the table quaternion (w, x, y, z)."""
    return matrix_to_quat(euler_zyx_to_matrix(roll_rad, pitch_rad, yaw_rad))


def carla_rotation_matrix(pitch_deg: float, yaw_deg: float, roll_deg: float) -> F64:
    """CARLA's ``Transform`` rotation matrix (actor/UE-camera axes -> CARLA world).

    Equal, element by element, to the ``get_matrix`` of CARLA's
    ``client_bounding_boxes.py`` that UC and DS use: ``Rz(yaw) Ry(-pitch) Rx(-roll)``.
    """
    p, y, r = np.deg2rad([pitch_deg, yaw_deg, roll_deg])
    return rot_z(y) @ rot_y(-p) @ rot_x(-r)


def carla_euler_from_matrix(R_carla: ArrayLike) -> tuple[float, float, float]:
    """Inverse of :func:`carla_rotation_matrix`: (pitch_deg, yaw_deg, roll_deg)."""
    M = np.asarray(R_carla, dtype=np.float64)
    # M = Rz(yaw) Ry(-pitch) Rx(-roll) is the 'sxyz' matrix of (-roll, -pitch, yaw)
    cy = float(np.hypot(M[0, 0], M[1, 0]))
    if cy > _EPS4:
        a_roll = float(np.arctan2(M[2, 1], M[2, 2]))
        yaw = float(np.arctan2(M[1, 0], M[0, 0]))
    else:
        a_roll = float(np.arctan2(-M[1, 2], M[1, 1]))
        yaw = 0.0
    a_pitch = float(np.arctan2(-M[2, 0], cy))
    return float(np.rad2deg(-a_pitch)), float(np.rad2deg(yaw)), float(np.rad2deg(-a_roll))


def carla_matrix_from_table_quat(q_wxyz: ArrayLike) -> F64:
    """A table quaternion to the CARLA rotation matrix, exactly as UC/DS rebuild it."""
    roll, pitch, yaw = quat2euler_sxyz(q_wxyz)
    return carla_rotation_matrix(np.rad2deg(pitch), np.rad2deg(yaw), np.rad2deg(roll))


def table_quat_from_carla_matrix(R_carla: ArrayLike) -> F64:
    """Inverse of :func:`carla_matrix_from_table_quat`: the quaternion to write."""
    pitch_deg, yaw_deg, roll_deg = carla_euler_from_matrix(R_carla)
    return euler2quat_sxyz(*np.deg2rad([roll_deg, pitch_deg, yaw_deg]))


# --- points and camera poses -----------------------------------------------------


def carla_from_world_xyz(xyz_world: ArrayLike) -> F64:
    """Our world points (..., 3) to CARLA world points (flip y)."""
    return np.asarray(xyz_world, dtype=np.float64) * np.array([1.0, -1.0, 1.0])


def world_from_carla_xyz(xyz_carla: ArrayLike) -> F64:
    """CARLA world points (..., 3) to ours (flip y)."""
    return np.asarray(xyz_carla, dtype=np.float64) * np.array([1.0, -1.0, 1.0])


def world_from_cam_from_carla(R_carla_from_ue: ArrayLike, t_carla_m: ArrayLike) -> F64:
    """A camera's CARLA pose (UE axes -> CARLA world, position) to our 4x4 ``world_from_cam`` (optical)."""
    T = np.eye(4)
    T[:3, :3] = WORLD_FROM_CARLA @ np.asarray(R_carla_from_ue, dtype=np.float64) @ UE_FROM_OPTICAL
    T[:3, 3] = world_from_carla_xyz(np.asarray(t_carla_m, dtype=np.float64).reshape(3))
    return T


def carla_from_world_from_cam(world_from_cam: ArrayLike) -> tuple[F64, F64]:
    """Inverse of :func:`world_from_cam_from_carla`: (R_carla_from_ue 3x3, t_carla_m 3)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    R = CARLA_FROM_WORLD @ T[:3, :3] @ OPTICAL_FROM_UE
    return R, carla_from_world_xyz(T[:3, 3])


def table_pose_from_world_from_cam(world_from_cam: ArrayLike) -> tuple[list[float], list[float]]:
    """Our camera pose to a calibrated_sensor (translation, rotation quaternion) pair."""
    R, t = carla_from_world_from_cam(world_from_cam)
    return t.tolist(), table_quat_from_carla_matrix(R).tolist()


def world_from_cam_from_table(translation: ArrayLike, rotation_wxyz: ArrayLike) -> F64:
    """A calibrated_sensor (translation, rotation) to our ``world_from_cam``, through CARLA's matrix."""
    return world_from_cam_from_carla(carla_matrix_from_table_quat(rotation_wxyz), translation)


def table_pose_from_world_from_body(world_from_body: ArrayLike) -> tuple[list[float], list[float]]:
    """A body (FLU) pose to a CARLA-style (translation, quaternion), the body as a CARLA actor.

    Our extension table (decided): the actor's axes are x forward, y right, z up, so
    ``R_carla_from_actor = CARLA_FROM_WORLD @ R_world_from_flu @ diag(1, -1, 1)``.
    """
    T = np.asarray(world_from_body, dtype=np.float64)
    R = CARLA_FROM_WORLD @ T[:3, :3] @ np.diag([1.0, -1.0, 1.0])
    return carla_from_world_xyz(T[:3, 3]).tolist(), table_quat_from_carla_matrix(R).tolist()


def world_from_body_from_table(translation: ArrayLike, rotation_wxyz: ArrayLike) -> F64:
    """Inverse of :func:`table_pose_from_world_from_body`."""
    R = carla_matrix_from_table_quat(rotation_wxyz)
    T = np.eye(4)
    T[:3, :3] = WORLD_FROM_CARLA @ R @ np.diag([1.0, -1.0, 1.0])
    T[:3, 3] = world_from_carla_xyz(np.asarray(translation, dtype=np.float64).reshape(3))
    return T


# --- boxes -------------------------------------------------------------------------


def annotations_from_boxes(boxes_world: ArrayLike) -> list[dict[str, list[float]]]:
    """Internal boxes (N, 7) to sample_annotation fields: translation (bottom centre, CARLA),
    size [l, w, h], rotation (the 'sxyz' quaternion of the CARLA yaw)."""
    b = as_boxes(boxes_world)
    bottom = carla_from_world_xyz(np.column_stack([b[:, 0], b[:, 1], b[:, 2] - b[:, H] / 2.0]))
    # euler2quat(0, 0, psi) is (cos psi/2, 0, 0, sin psi/2); psi in [-pi, pi] keeps w >= 0
    psi = wrap_angle(-b[:, YAW])
    zero = np.zeros(len(b))
    quats = np.column_stack([np.cos(psi / 2.0), zero, zero, np.sin(psi / 2.0)])
    return [
        {"translation": t, "size": sz, "rotation": q}
        for t, sz, q in zip(bottom.tolist(), b[:, [L, W, H]].tolist(), quats.tolist(), strict=True)
    ]


def boxes_from_annotations(records: list[dict]) -> F64:
    """Inverse of :func:`annotations_from_boxes` for any records with translation/size/rotation.

    Pitch and roll of a real annotation are dropped (boxes stay upright), as UC does.
    Raises ValueError naming the first malformed record.
    """
    try:
        t = np.array([r["translation"] for r in records], dtype=np.float64).reshape(-1, 3)
        size = np.array([r["size"] for r in records], dtype=np.float64).reshape(-1, 3)
        q = np.array([r["rotation"] for r in records], dtype=np.float64).reshape(-1, 4)
        if not (len(t) == len(size) == len(q) == len(records)):
            raise ValueError("translation/size/rotation of the wrong length")
    except (KeyError, TypeError, ValueError):
        # find the first bad record to name it
        for i, r in enumerate(records):
            try:
                ok = (np.asarray(r["translation"], dtype=float).shape == (3,)
                      and np.asarray(r["size"], dtype=float).shape == (3,)
                      and np.asarray(r["rotation"], dtype=float).shape == (4,))
            except (KeyError, TypeError, ValueError):
                ok = False
            if not ok:
                name = r.get("token", "?") if isinstance(r, dict) else repr(r)
                raise ValueError(f"annotation {i} ({name}) needs translation (3), size (3), rotation (4)") from None
        raise
    psi = _quat_yaw_sxyz(q)
    xyz = world_from_carla_xyz(t)
    boxes = np.column_stack([xyz[:, 0], xyz[:, 1], xyz[:, 2] + size[:, 2] / 2.0, size, wrap_angle(-psi)])
    try:
        return as_boxes(boxes.reshape(-1, 7))
    except ValueError as exc:
        raise ValueError(f"annotations: {exc}") from exc


def _quat_yaw_sxyz(q_wxyz: F64) -> F64:
    """Vectorised ``quat2euler_sxyz(q)[2]`` for (M, 4) quaternions (same gimbal-lock rule)."""
    q = q_wxyz / np.linalg.norm(q_wxyz, axis=1, keepdims=True)
    w, x, y, z = q.T
    m00 = 1 - 2 * (y * y + z * z)
    m10 = 2 * (x * y + w * z)
    yaw = np.arctan2(m10, m00)
    return np.where(np.hypot(m00, m10) > _EPS4, yaw, 0.0)


def info_ego_origin_carla(ego_camera_translation: ArrayLike) -> F64:
    """The info ego origin: x, y of CAMERA_BOTTOM_id_0's CARLA position, z = 0."""
    t = np.asarray(ego_camera_translation, dtype=np.float64).reshape(3).copy()
    t[2] = 0.0
    return t


def gt_in_range_mask(xyz_rel_m: ArrayLike) -> NDArray[np.bool_]:
    """UC's GT filter on positions relative to the ego: |x|, |y| < 102.4 and |z| < 10 (strict)."""
    p = np.asarray(xyz_rel_m, dtype=np.float64).reshape(-1, 3)
    return (np.abs(p[:, 0]) < GT_RANGE_XY_M) & (np.abs(p[:, 1]) < GT_RANGE_XY_M) & (np.abs(p[:, 2]) < GT_RANGE_Z_M)


def pkl_gt_boxes(annotations: list[dict], ego_origin_carla: ArrayLike) -> tuple[F64, NDArray[np.bool_]]:
    """UC's ``gt_boxes`` (M, 7) from table annotations and the mask of the kept ones.

    Row: table translation minus the ego origin (CARLA axes, bottom z), the table
    size as written (length first), yaw ``-psi - pi/2``.
    """
    if not annotations:
        return np.zeros((0, 7)), np.zeros(0, dtype=bool)
    t = np.array([a["translation"] for a in annotations], dtype=np.float64).reshape(-1, 3)
    rel = t - np.asarray(ego_origin_carla, dtype=np.float64).reshape(3)
    keep = gt_in_range_mask(rel)
    size = np.array([a["size"] for a in annotations], dtype=np.float64).reshape(-1, 3)
    psi = np.array([quat2euler_sxyz(a["rotation"])[2] for a in annotations])
    gt = np.concatenate([rel, size, (-psi - np.pi / 2.0)[:, None]], axis=1)
    return gt[keep], keep


def yaw_from_pkl_yaw(pkl_yaw_rad: ArrayLike) -> F64:
    """The info pkl yaw (``-psi - pi/2``, psi = -yaw, unwrapped as UC writes it) to our yaw, wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(pkl_yaw_rad, dtype=np.float64) + np.pi / 2.0)


def detection_name(category_name: str) -> str:
    """UC's name mapping: every ``vehicle.*`` category is ``car``; other names pass through."""
    return "car" if category_name.split(".")[0] == "vehicle" else category_name
