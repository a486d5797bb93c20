"""The pinhole camera and the paper's 2D -> 3D projector (numpy only).

Camera frame: OpenCV optical (x right, y down, z forward), metres. Pixels: (u, v)
with u along the image width, v down, the centre of the top-left pixel at (0, 0)
(OpenCV's convention, so ``cv2.projectPoints`` agrees). ``K`` is 3x3.
``world_from_cam`` is the 4x4 pose of the optical frame in the world (ENU).

The projector (LIF §III-C): a 2D detection centre is cast as a ray through the
camera and intersected with the horizontal plane z = h in the world
(h = 1.5 m, the car height prior of UAV3D) — :func:`pixels_to_plane`.
The BEV view transform samples images at :func:`project` of BEV cell centres, so
both use the same K and extrinsics and a pose error moves both alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.transforms import apply_transform, invert_transform

F64 = NDArray[np.float64]

CAR_HEIGHT_PRIOR_M = 1.5


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> F64:
    """3x3 pinhole matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def intrinsics_from_hfov(width_px: int, height_px: int, hfov_deg: float) -> F64:
    """Square-pixel K for a horizontal field of view, principal point at the image centre.

    UAV3D: 800 x 450 at 90 deg gives fx = fy = 400, cx = 400, cy = 225 (the
    principal point is width/2, height/2, as CARLA writes it).
    """
    if not (0.0 < hfov_deg < 180.0):
        raise ValueError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
    f = width_px / (2.0 * np.tan(np.deg2rad(hfov_deg) / 2.0))
    return intrinsics(f, f, width_px / 2.0, height_px / 2.0)


def scale_intrinsics(K: ArrayLike, sx: float, sy: float) -> F64:
    """K after resizing an image by (sx, sy) = (new_w / old_w, new_h / old_h).

    With the corner-of-pixel convention of cv2.resize: u' + 0.5 = sx (u + 0.5).
    """
    k = np.asarray(K, dtype=np.float64).copy()
    k[0, 0] *= sx
    k[1, 1] *= sy
    k[0, 2] = sx * (k[0, 2] + 0.5) - 0.5
    k[1, 2] = sy * (k[1, 2] + 0.5) - 0.5
    return k


def project(K: ArrayLike, world_from_cam: ArrayLike, xyz_world: ArrayLike) -> tuple[F64, F64]:
    """World points (..., 3) to pixels (..., 2) and optical-frame depth z (...).

    Points behind the camera get a negative depth; their pixels are meaningless,
    so callers must mask with ``depth > 0``.
    """
    xyz_cam = apply_transform(invert_transform(world_from_cam), xyz_world)
    return project_cam(K, xyz_cam)


def project_cam(K: ArrayLike, xyz_cam: ArrayLike) -> tuple[F64, F64]:
    """Optical-frame points (..., 3) to pixels (..., 2) and depth (...)."""
    k = np.asarray(K, dtype=np.float64)
    p = np.asarray(xyz_cam, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
        u = k[0, 0] * p[..., 0] / safe + k[0, 1] * p[..., 1] / safe + k[0, 2]
        v = k[1, 1] * p[..., 1] / safe + k[1, 2]
    return np.stack([u, v], axis=-1), z


def unproject(K: ArrayLike, uv: ArrayLike, depth_m: ArrayLike) -> F64:
    """Pixels (..., 2) at optical depths z (...) to optical-frame points (..., 3)."""
    rays = pixel_rays_cam(K, uv)
    return rays * np.asarray(depth_m, dtype=np.float64)[..., None]


def pixel_rays_cam(K: ArrayLike, uv: ArrayLike) -> F64:
    """Ray directions (..., 3) in the optical frame with z = 1 (not normalised)."""
    k = np.asarray(K, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    ones = np.ones(uv.shape[:-1] + (1,))
    pix = np.concatenate([uv, ones], axis=-1)
    return pix @ np.linalg.inv(k).T


def pixels_to_plane(
    K: ArrayLike, world_from_cam: ArrayLike, uv: ArrayLike, plane_z_m: float = CAR_HEIGHT_PRIOR_M
) -> tuple[F64, NDArray[np.bool_]]:
    """The LIF projector: pixels (..., 2) -> world points (..., 3) on the plane z = plane_z_m.

    Returns the points and a validity mask: False where the ray is parallel to the
    plane or meets it behind the camera (those points are NaN).
    """
    T = np.asarray(world_from_cam, dtype=np.float64)
    dirs_world = pixel_rays_cam(K, uv) @ T[:3, :3].T
    origin = T[:3, 3]
    dz = dirs_world[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane_z_m - origin[2]) / dz
    valid = np.isfinite(s) & (s > 0) & (np.abs(dz) > 1e-12)
    pts = origin + dirs_world * np.where(valid, s, np.nan)[..., None]
    return pts, valid


def pixels_to_plane_cameras(
    Ks: ArrayLike, world_from_cams: ArrayLike, camera: ArrayLike, uv: ArrayLike,
    plane_z_m: float = CAR_HEIGHT_PRIOR_M,
) -> tuple[F64, NDArray[np.bool_]]:
    """:func:`pixels_to_plane` of pixels from several cameras at once: ``Ks`` (N, 3, 3), ``world_from_cams``
    (N, 4, 4), ``camera`` (M,) the camera of each pixel of ``uv`` (M, 2) -> world points (M, 3) on the plane
    z = plane_z_m and their validity (M,), as :func:`pixels_to_plane` defines it (equal to it within float
    rounding: each camera's inverse K and rotation are applied as one 3x3 matrix)."""
    k = np.asarray(Ks, dtype=np.float64).reshape(-1, 3, 3)
    T = np.asarray(world_from_cams, dtype=np.float64).reshape(-1, 4, 4)
    cam = np.asarray(camera, dtype=np.int64).reshape(-1)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(k) != len(T) or len(cam) != len(uv) or (len(cam) and (cam.min() < 0 or cam.max() >= len(k))):
        raise ValueError(f"{len(k)} K, {len(T)} poses, cameras {np.unique(cam).tolist()} for {len(uv)} pixels")
    m = T[:, :3, :3] @ np.linalg.inv(k)  # (N, 3, 3): pixel (u, v, 1) -> world ray direction
    pix = np.concatenate([uv, np.ones((len(uv), 1))], axis=1)
    dirs_world = np.einsum("mij,mj->mi", m[cam], pix)
    origin = T[cam, :3, 3]
    dz = dirs_world[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane_z_m - origin[:, 2]) / dz
    valid = np.isfinite(s) & (s > 0) & (np.abs(dz) > 1e-12)
    return origin + dirs_world * np.where(valid, s, np.nan)[:, None], valid


def in_image(uv: ArrayLike, depth_m: ArrayLike, width_px: int, height_px: int) -> NDArray[np.bool_]:
    """True for points in front of the camera whose pixel lies inside the image.

    The image covers u in [-0.5, width - 0.5) and v in [-0.5, height - 0.5).
    """
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    return (
        (d > 0)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] < width_px - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] < height_px - 0.5)
    )


@dataclass(frozen=True)
class Camera:
    """One calibrated camera at one instant: K, pose of the optical frame, image size."""

    K: F64
    world_from_cam: F64
    width_px: int
    height_px: int

    def project(self, xyz_world: ArrayLike) -> tuple[F64, F64]:
        """World points to (pixels, depth); see :func:`project`."""
        return project(self.K, self.world_from_cam, xyz_world)

    def resized(self, width_px: int, height_px: int) -> Camera:
        """The same camera after resizing its image to (width_px, height_px)."""
        K = scale_intrinsics(self.K, width_px / self.width_px, height_px / self.height_px)
        return Camera(K, self.world_from_cam, width_px, height_px)
