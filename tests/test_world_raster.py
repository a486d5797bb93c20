"""The rasteriser against brute-force ray casting (exact per-pixel depth, near-plane clipping)."""

from __future__ import annotations

import numpy as np
import pytest

from lifcore.camera import pixel_rays_cam
from lifcore.rotations import rot_z
from lifcore.transforms import make_transform
from lifcore.uav3d.rig import uav_cameras
from sim_link.world.mesh import concat_facesets, prisms_faceset, rect_xy, regular_polygon
from sim_link.world.raster import rasterize


def _random_solids(rng: np.random.Generator, n: int):
    parts = []
    for i in range(n):
        c = rng.uniform(-40, 40, (1, 2))
        if rng.random() < 0.5:
            L, W = rng.uniform(2, 25, 2)
            fp = rect_xy(c, np.array([L]), np.array([W]), rng.uniform(-np.pi, np.pi, 1))
            top = fp if rng.random() < 0.5 else 0.7 * (fp - c[:, None]) + c[:, None]
        else:
            fp = regular_polygon(8, rng.uniform(2, 8))[None] + c[:, None]
            top = 0.5 * (fp - c[:, None]) + c[:, None]
        z0 = rng.uniform(0, 5)
        parts.append(prisms_faceset(fp, top, z0, z0 + rng.uniform(1, 45), [i], np.array([[100.0, 100, 100]])))
    return concat_facesets(parts)


def _ray_cast(fs, cam, uv: np.ndarray) -> np.ndarray:
    """Nearest face hit by the ray through each pixel centre (-1: none), by brute force."""
    if len(uv) > 3000:
        return np.concatenate([_ray_cast(fs, cam, uv[i:i + 3000]) for i in range(0, len(uv), 3000)])
    T = cam.world_from_cam
    o = T[:3, 3]
    d = pixel_rays_cam(cam.K, uv) @ T[:3, :3].T  # (P, 3)
    nd = d @ fs.normals.T  # (P, F)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (fs.plane_d - fs.normals @ o)[None] / nd
    p = o + t[..., None] * d[:, None]  # (P, F, 3)
    v = fs.verts_world[fs.faces]  # (F, 4, 3)
    inside = np.ones(t.shape, bool)
    for e in range(4):
        a, b = v[:, e], v[:, (e + 1) % 4]
        cross = np.cross(b - a, p - a[None])
        inside &= np.einsum("pfk,fk->pf", cross, fs.normals) >= -1e-9
    t = np.where(inside & (t > 0) & (nd < 0), t, np.inf)
    best = np.argmin(t, axis=1)
    return np.where(np.isfinite(t[np.arange(len(best)), best]), best, -1)


def _objects(fs, face_idx: np.ndarray) -> np.ndarray:
    return np.where(face_idx >= 0, fs.obj[np.maximum(face_idx, 0)], -1)


@pytest.mark.parametrize("seed", [0, 1])
def test_rasteriser_matches_ray_casting(seed: int) -> None:
    """Every pixel shows the solid its ray meets first, up to the fill rule on boundaries."""
    rng = np.random.default_rng(seed)
    fs = _random_solids(rng, 25)
    wfb = make_transform(rot_z(rng.uniform(-np.pi, np.pi)), [rng.uniform(-10, 10), rng.uniform(-10, 10), 60.0])
    W, H = 160, 90
    uv = np.stack(np.meshgrid(np.arange(float(W)), np.arange(float(H))), -1).reshape(-1, 2)
    for cam in uav_cameras(wfb, (W, H)):
        fid, _ = rasterize(fs, cam.K, cam.world_from_cam, W, H)
        ref = _objects(fs, _ray_cast(fs, cam, uv).reshape(H, W))
        got = _objects(fs, fid)
        assert (ref >= 0).mean() > 0.05  # the solids are in view
        mismatch = ref != got
        # a mismatch away from any boundary (the ray-cast solid nowhere in the 3x3 neighbourhood) is an error
        pad = np.pad(got, 1, constant_values=-5)
        near = np.stack([pad[1 + dy:H + 1 + dy, 1 + dx:W + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
        hard = mismatch & ~(near == ref[None]).any(axis=0)
        assert mismatch.mean() < 0.05  # boundary pixels only: fill rules differ by a pixel
        assert hard.mean() < 1e-3, f"{hard.sum()} pixels show the wrong solid"


def test_faces_crossing_the_camera_plane_are_clipped() -> None:
    """A wall reaching behind a side camera: only its part in front is drawn, where the rays hit it."""
    # a 50 m tall slab 5 m ahead of a camera at 40 m: its top edge lies above and behind the camera
    fp = rect_xy(np.array([[5.0, 0.0]]), np.array([1.0]), np.array([200.0]), np.array([0.0]))
    fs = prisms_faceset(fp, fp, 0.0, 50.0, [0], np.array([[90.0, 90, 90]]))
    cam = uav_cameras(make_transform(np.eye(3), [0.0, 0.0, 40.0]), (200, 112))[0]  # FRONT, 45 deg down
    fid, invz = rasterize(fs, cam.K, cam.world_from_cam, 200, 112)
    uv = np.stack(np.meshgrid(np.arange(200.0), np.arange(112.0)), -1).reshape(-1, 2)
    ref = _ray_cast(fs, cam, uv).reshape(112, 200)
    assert np.mean((fid >= 0) == (ref >= 0)) > 0.99
    assert (fid >= 0).mean() > 0.5
    # exact depth: the ray through pixel (100, 56) meets the wall's face x = 4.5 at optical depth z
    ray_cam = pixel_rays_cam(cam.K, np.array([100.0, 56.0]))  # z = 1
    ray_world = cam.world_from_cam[:3, :3] @ ray_cam
    z_expected = (4.5 - cam.world_from_cam[0, 3]) / ray_world[0]
    assert 1.0 / invz[56, 100] == pytest.approx(z_expected, rel=1e-4)
