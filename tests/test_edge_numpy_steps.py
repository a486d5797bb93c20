"""The edge frame's numpy steps (images, sampling geometry, rasterisers, peak finding) against the
implementations they replaced: the same numbers, on the benchmark's frame and on random rigs and poses.

The references below are the previous per-camera / padded implementations, kept here verbatim as the
definition of what the fast paths must reproduce (training shares these functions, so its inputs
must not move). Float comparisons use tolerances that hold on any x86-64 CPU: products and sums that
are IEEE-exact in both are compared exactly, projections within 1e-5 (normalised units), and a point's
validity may differ only within 1e-6 px of an image border.
"""

import math

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.preprocess import area_resize_rows, frame_geometry, frame_slot_geometry, preprocess_images, slot_geometry
from lifcore import raster
from lifcore.bev_grid import BevGrid
from lifcore.bev_sampling import bev_sampling_grid, bev_slot_grid, slot_sampling, visible_points
from lifcore.box_coding import decode_2d_cameras, local_maxima
from lifcore.boxes import YAW, L, W, X, Y, bev_corners
from lifcore.camera import Camera, in_image, intrinsics_from_hfov, pixels_to_plane, pixels_to_plane_cameras
from lifcore.rotations import FLU_FROM_OPTICAL, rot_x, rot_y, rot_z
from lifcore.transforms import make_transform

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- the references (the implementations before issue 16) --------------------------------------------------------

def ref_bev_sampling_grid(cameras, grid, origin_xy_world_m, heights_m=(0.0, 1.5)):
    centres = grid.cell_centers_xy() + np.asarray(origin_xy_world_m, dtype=np.float64)[:2]
    Hh, Ww = grid.shape
    D = len(heights_m)
    pts = np.empty((D, Hh, Ww, 3))
    pts[..., :2] = centres[None]
    pts[..., 2] = np.asarray(heights_m, dtype=np.float64)[:, None, None]
    g = np.empty((len(cameras), D * Hh, Ww, 2), dtype=np.float32)
    valid = np.empty((len(cameras), D, Hh, Ww), dtype=np.float32)
    border = np.empty((len(cameras), D, Hh, Ww))  # px from the nearest image border (or the image plane)
    for i, cam in enumerate(cameras):
        uv, z = cam.project(pts)
        ok = in_image(uv, z, cam.width_px, cam.height_px)
        gx = (uv[..., 0] + 0.5) / cam.width_px * 2.0 - 1.0
        gy = (uv[..., 1] + 0.5) / cam.height_px * 2.0 - 1.0
        gx = np.where(ok, gx, -2.0)
        gy = np.where(ok, gy, -2.0)
        g[i] = np.stack([gx, gy], axis=-1).reshape(D * Hh, Ww, 2)
        valid[i] = ok
        with np.errstate(invalid="ignore"):
            border[i] = np.nanmin(np.abs(np.stack([uv[..., 0] + 0.5, uv[..., 0] - cam.width_px + 0.5,
                                                   uv[..., 1] + 0.5, uv[..., 1] - cam.height_px + 0.5,
                                                   z * 1e9])), axis=0)
    return g, valid, border


def ref_slot_sampling(grid_norm, valid, feat_height):
    N, D, Hh, Ww = valid.shape
    ok = (valid > 0.5).reshape(N, -1)
    count = ok.sum(axis=0)
    S = max(1, int(count.max()))
    slot = np.cumsum(ok, axis=0) - 1
    rows = N * (feat_height + 1)
    g = grid_norm.reshape(N, -1, 2)
    out = np.full((S, D * Hh * Ww, 2), -2.0, dtype=np.float32)
    for k in range(N):
        pts = np.flatnonzero(ok[k])
        out[slot[k, pts], pts, 0] = g[k, pts, 0]
        out[slot[k, pts], pts, 1] = (k * (feat_height + 1) + (g[k, pts, 1] + 1.0) * 0.5 * feat_height) / rows * 2 - 1
    return out.reshape(S * D * Hh, Ww, 2), count.reshape(D, Hh, Ww).astype(np.float32)


def ref_preprocess_images(images_bgr, width_px, height_px):
    out = np.empty((len(images_bgr), 3, height_px, width_px), dtype=np.float32)
    for i, img in enumerate(images_bgr):
        if img.shape[:2] != (height_px, width_px):
            img = cv2.resize(img, (width_px, height_px), interpolation=cv2.INTER_AREA)
        out[i] = img.transpose(2, 0, 1).astype(np.float32) / 255.0
    return out


def _ref_coverage(b, r0, c0, nr, nc, grid):
    n = raster.SUBSAMPLES
    R, C = max(1, int(nr.max())), max(1, int(nc.max()))
    sub = (np.arange(n) + 0.5) / n
    rows = r0[:, None, None] + np.arange(R)[None, :, None] + sub[None, None, :]
    cols = c0[:, None, None] + np.arange(C)[None, :, None] + sub[None, None, :]
    x = grid.x_min_m + cols.reshape(len(b), 1, C * n) * grid.cell_m - b[:, X, None, None]
    y = grid.y_min_m + rows.reshape(len(b), R * n, 1) * grid.cell_m - b[:, Y, None, None]
    cy, sy = np.cos(b[:, YAW])[:, None, None], np.sin(b[:, YAW])[:, None, None]
    along = x * cy + y * sy
    across = -x * sy + y * cy
    inside = (np.abs(along) <= b[:, L, None, None] / 2) & (np.abs(across) <= b[:, W, None, None] / 2)
    cov = inside.reshape(len(b), R, n, C, n).mean(axis=(2, 4))
    in_window = (np.arange(R)[None, :, None] < nr[:, None, None]) & (np.arange(C)[None, None, :] < nc[:, None, None])
    return np.where(in_window, cov, 0.0)


def ref_covered_cells(b, sc, grid):
    r0, c0, nr, nc = raster._windows(bev_corners(b), grid)
    centre_rc, centre_in = grid.xy_to_cell(b[:, :2])
    cells, boxes, values = [], [], []
    order = np.argsort(nr * nc, kind="stable")
    start = 0
    while start < len(order):
        stop = start + 1
        while stop < len(order) and (stop + 1 - start) * nr[order[stop]] * nc[order[stop]] * raster.SUBSAMPLES**2 \
                <= raster.CHUNK_SUBSAMPLES:
            stop += 1
        idx = order[start:stop]
        cov = _ref_coverage(b[idx], r0[idx], c0[idx], nr[idx], nc[idx], grid)
        k = np.flatnonzero(centre_in[idx] & (nr[idx] > 0) & (nc[idx] > 0))
        a, c = centre_rc[idx[k], 0] - r0[idx[k]], centre_rc[idx[k], 1] - c0[idx[k]]
        cov[k, a, c] = np.maximum(cov[k, a, c], 1.0 / raster.SUBSAMPLES**2)
        j, a, c = np.nonzero(cov)
        cells.append((r0[idx[j]] + a) * grid.width + (c0[idx[j]] + c))
        boxes.append(idx[j])
        values.append((sc[idx[j]] * cov[j, a, c]).astype(np.float32))
        start = stop
    return np.concatenate(cells), np.concatenate(boxes), np.concatenate(values)


def ref_local_maxima(heatmap):
    h = np.asarray(heatmap, dtype=np.float32)
    pad = np.pad(h, 1, mode="constant", constant_values=-np.inf)
    neigh = np.max(np.stack([pad[dr: dr + h.shape[0], dc: dc + h.shape[1]] for dr in range(3) for dc in range(3)]),
                   axis=0)
    return h >= neigh


def ref_decode_2d(heatmap, reg, stride, score_threshold, max_dets):
    hm = np.asarray(heatmap, dtype=np.float32)
    peaks = ref_local_maxima(hm) & (hm >= score_threshold)
    rows, cols = np.nonzero(peaks)
    scores = hm[rows, cols].astype(np.float64)
    order = np.argsort(-scores, kind="stable")[:max_dets]
    rows, cols, scores = rows[order], cols[order], scores[order]
    v = np.asarray(reg, dtype=np.float32)[:, rows, cols].astype(np.float64)
    out = np.empty((len(rows), 5))
    out[:, 0] = (cols + v[0]) * stride - 0.5
    out[:, 1] = (rows + v[1]) * stride - 0.5
    out[:, 2:4] = np.exp(np.clip(v[2:4].T, -5.0, 8.0))
    out[:, 4] = scores
    return out


def ref_single_agent_centres(det2d_heat, det2d_reg, cameras, thr):
    """The per-camera loop of edge.results.single_agent_results before issue 16: (centres, scores, cameras)."""
    pts, confs, cams = [], [], []
    for c, cam in enumerate(cameras):
        d = ref_decode_2d(det2d_heat[c, 0], det2d_reg[c], 8, thr.centre_score, thr.max_centres_per_camera)
        if len(d) == 0:
            continue
        xyz, ok = pixels_to_plane(cam.K, cam.world_from_cam, d[:, :2], 1.5)
        pts.append(xyz[ok, :2])
        confs.append(d[ok, 4])
        cams.append(np.full(int(ok.sum()), c))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)
    return np.concatenate(pts), np.concatenate(confs), np.concatenate(cams)


# --- inputs --------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bench_frames():
    """Every UAV's frame of the benchmark's keyframe (lif bench edge's default inputs)."""
    from lif.bench_edge import synthetic_frames

    return synthetic_frames()[0]


def _assert_geometry_matches(cameras, grid, origin, heights=(0.0, 1.5)):
    g, valid = bev_sampling_grid(cameras, grid, origin, heights)
    rg, rvalid, border = ref_bev_sampling_grid(cameras, grid, origin, heights)
    differ = valid != rvalid
    assert np.all(border[differ] < 1e-6), "validity differs away from an image border"
    rows = (len(cameras), -1, grid.width)  # the grid's (camera, height·row, column) layout
    both = ((valid > 0) & (rvalid > 0)).reshape(rows)
    np.testing.assert_allclose(g[both], rg[both], rtol=0, atol=1e-5)
    assert np.all(g[~((valid > 0) | (rvalid > 0)).reshape(rows)] == -2.0)
    return g, valid


def test_geometry_of_the_bench_frame_matches_the_per_camera_projection(bench_frames):
    from edge.node import frame_cameras

    grid = BevGrid()
    for f in bench_frames:
        cams = [c.resized(400, 224) for c in frame_cameras(f, f.gt_world_from_body)]
        g, valid = _assert_geometry_matches(cams, grid, f.gt_world_from_body[:2, 3])
        assert valid.mean() > 0.1  # the rig sees a good part of the grid
        # the encoder's slot form is the same to the bit (float32 arithmetic in the same order)
        s, c = slot_sampling(g, valid, 56)
        rs, rc = ref_slot_sampling(g, valid, 56)
        np.testing.assert_array_equal(s, rs)
        np.testing.assert_array_equal(c, rc)


@SETTINGS
@given(yaw=st.floats(-math.pi, math.pi), pitch=st.floats(-0.3, 0.3), roll=st.floats(-0.3, 0.3),
       alt=st.floats(5.0, 120.0), xy=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
       hfov=st.floats(40.0, 120.0), tilt=st.floats(0.2, math.pi / 2), n_cams=st.integers(1, 6),
       size=st.sampled_from([(400, 224), (64, 48), (33, 17)]))
def test_geometry_matches_on_random_rigs_and_poses(yaw, pitch, roll, alt, xy, hfov, tilt, n_cams, size):
    w, h = size
    world_from_body = make_transform(rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), [xy[0], xy[1], alt])
    cams = []
    for k in range(n_cams):  # a ring of cameras tilted down by `tilt`, one straight down when there are 6
        mount = rot_z(2 * math.pi * k / max(1, n_cams)) @ rot_y(tilt if k < 5 else math.pi / 2) @ FLU_FROM_OPTICAL
        K = intrinsics_from_hfov(w, h, hfov)
        cams.append(Camera(K, world_from_body @ make_transform(mount, [0.1 * k, -0.05 * k, -0.2]), w, h))
    grid = BevGrid(-51.2, 51.2, -25.6, 38.4, 1.6)
    g, valid = _assert_geometry_matches(cams, grid, np.array(xy), heights=(0.0, 1.5, 3.0))
    s, c = slot_sampling(g, valid, max(1, h // 4))
    rs, rc = ref_slot_sampling(g, valid, max(1, h // 4))
    np.testing.assert_array_equal(s, rs)
    np.testing.assert_array_equal(c, rc)


@SETTINGS
@given(n=st.integers(1, 10), seed=st.integers(0, 2**31 - 1), p_see=st.floats(0.0, 1.0))
def test_slot_sampling_matches_the_per_camera_loop(n, seed, p_see):
    rng = np.random.default_rng(seed)
    D, Hh, Ww = 2, 6, 5
    valid = (rng.random((n, D, Hh, Ww)) < p_see).astype(np.float32)
    g = rng.uniform(-1, 1, (n, D * Hh, Ww, 2)).astype(np.float32)
    g[np.repeat(valid.reshape(n, D * Hh, Ww)[..., None] == 0, 2, axis=-1)] = -2.0
    s, c = slot_sampling(g, valid, 7)
    rs, rc = ref_slot_sampling(g, valid, 7)
    np.testing.assert_array_equal(s, rs)
    np.testing.assert_array_equal(c, rc)


def test_edge_geometry_is_the_training_geometry(bench_frames):
    """frame_geometry + slot_geometry (what the node and export/data.py's collate call) on the bench frame."""
    from edge.node import frame_cameras

    f = bench_frames[0]
    cams = frame_cameras(f, f.gt_world_from_body)
    g, valid, resized = frame_geometry(cams, BevGrid(), f.gt_world_from_body[:2, 3], 400, 224)
    assert [(c.width_px, c.height_px) for c in resized] == [(400, 224)] * len(cams)
    s, c = slot_geometry(g, valid, 224)
    rg, rvalid, _ = ref_bev_sampling_grid(resized, BevGrid(), f.gt_world_from_body[:2, 3])
    rs, rc = ref_slot_sampling(rg, rvalid, 56)
    assert s.shape == rs.shape
    np.testing.assert_allclose(s, rs, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(c, rc)


def _ring_rig(yaw, pitch, roll, alt, xy, hfov, tilt, n_cams, size):
    """A ring of cameras tilted down by ``tilt`` (one straight down as the sixth) on a UAV at this pose."""
    w, h = size
    world_from_body = make_transform(rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), [xy[0], xy[1], alt])
    cams = []
    for k in range(n_cams):
        mount = rot_z(2 * math.pi * k / max(1, n_cams)) @ rot_y(tilt if k < 5 else math.pi / 2) @ FLU_FROM_OPTICAL
        K = intrinsics_from_hfov(w, h, hfov)
        cams.append(Camera(K, world_from_body @ make_transform(mount, [0.1 * k, -0.05 * k, -0.2]), w, h))
    return cams


@SETTINGS
@given(yaw=st.floats(-math.pi, math.pi), pitch=st.floats(-0.6, 0.6), roll=st.floats(-0.6, 0.6),
       alt=st.floats(0.5, 150.0), xy=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
       hfov=st.floats(30.0, 150.0), tilt=st.floats(-0.4, math.pi / 2), n_cams=st.integers(1, 9),
       size=st.sampled_from([(400, 224), (64, 48), (33, 17), (5, 3)]),
       heights=st.sampled_from([(0.0, 1.5), (0.0,), (-1.0, 1.5, 40.0)]))
def test_the_nodes_direct_slot_grid_is_the_training_path_to_the_bit(yaw, pitch, roll, alt, xy, hfov, tilt, n_cams,
                                                                     size, heights):
    """The node's one-step geometry (only each row's visible columns projected) == the dense per-camera grids
    then the slots (what training stores and collates), bit for bit, on random rigs and poses: cameras
    looking above the horizon, points behind them, more cameras than a byte of bits."""
    cams = _ring_rig(yaw, pitch, roll, alt, xy, hfov, tilt, n_cams, size)
    grid = BevGrid(-51.2, 51.2, -25.6, 38.4, 1.6)
    origin = np.array(xy) + 3.0
    fh = max(1, size[1] // 4)
    g, valid = _assert_geometry_matches(cams, grid, origin, heights)  # the dense grids vs per-camera projection
    s, c = bev_slot_grid(cams, grid, origin, fh, heights)
    rs, rc = slot_sampling(g, valid, fh)
    np.testing.assert_array_equal(s, rs)
    np.testing.assert_array_equal(c, rc)
    # the pairs both are built from: each visible (camera, point) once, camera-major, with the dense grid's values
    cam, point, gk = visible_points(cams, grid, origin, heights)
    P = valid[0].size
    assert np.all(np.diff(cam * P + point) > 0)
    np.testing.assert_array_equal(valid.reshape(len(cams), P)[cam, point], 1.0)
    np.testing.assert_array_equal(g.reshape(len(cams), P, 2)[cam, point], gk)
    assert int(valid.sum()) == len(cam)


def test_the_nodes_geometry_of_the_bench_frame_is_the_training_geometry(bench_frames):
    from edge.node import frame_cameras

    for f in bench_frames:
        cams = frame_cameras(f, f.gt_world_from_body)
        s, c, resized = frame_slot_geometry(cams, BevGrid(), f.gt_world_from_body[:2, 3], 400, 224)
        g, valid, _ = frame_geometry(cams, BevGrid(), f.gt_world_from_body[:2, 3], 400, 224)
        rs, rc = slot_geometry(g, valid, 224)
        assert [(cm.width_px, cm.height_px) for cm in resized] == [(400, 224)] * len(cams)
        np.testing.assert_array_equal(s, rs)
        np.testing.assert_array_equal(c, rc)
    with pytest.raises(ValueError, match="not a multiple of 4"):
        frame_slot_geometry(cams, BevGrid(), f.gt_world_from_body[:2, 3], 400, 225)


# --- images --------------------------------------------------------------------------------------------------------

def _assert_images_match(got, want):
    # cv2's own area resize is the reference: the fast path does its float32 arithmetic in its order, so the
    # bytes agree; a build that fused a multiply-add could round a tie the other way (one level, rarely)
    differ = got != want
    assert differ.mean() <= 1e-3
    assert np.abs(got - want).max(initial=0.0) <= 1.0 / 255 + 1e-7


def test_images_of_the_bench_frame_match_cv2_area_resize(bench_frames):
    for f in bench_frames:
        _assert_images_match(preprocess_images(f.images_bgr, 400, 224), ref_preprocess_images(f.images_bgr, 400, 224))


def test_images_are_written_into_the_given_buffer(bench_frames):
    imgs = bench_frames[0].images_bgr
    buf = np.full((len(imgs), 3, 224, 400), np.nan, dtype=np.float32)
    out = preprocess_images(imgs, 400, 224, out=buf)
    assert out is buf and np.isfinite(buf).all()
    with pytest.raises(ValueError, match="C-contiguous float32"):
        preprocess_images(imgs, 400, 224, out=np.empty((len(imgs), 3, 224, 401), np.float32))


@SETTINGS
@given(src_h=st.integers(2, 300), shrink=st.floats(0.34, 1.0), w=st.integers(1, 50), seed=st.integers(0, 2**31 - 1))
def test_area_resize_rows_matches_cv2(src_h, shrink, w, seed):
    dst_h = max(1, min(src_h, round(src_h * shrink)))
    img = np.random.default_rng(seed).integers(0, 256, (src_h, w, 3), dtype=np.uint8)
    want = cv2.resize(img, (w, dst_h), interpolation=cv2.INTER_AREA)
    got = area_resize_rows(img, dst_h)
    assert got.shape == want.shape and got.dtype == np.uint8
    assert np.abs(got.astype(int) - want).max(initial=0) <= 1 and (got != want).mean() <= 1e-3
    # the network's input of such an image (the fast path when the height shrinks by less than 2)
    _assert_images_match(preprocess_images([img], w, dst_h), ref_preprocess_images([img], w, dst_h))


# --- rasterisers and peaks -----------------------------------------------------------------------------------------

_box = st.tuples(st.floats(-120, 120), st.floats(-120, 120), st.floats(-2, 3), st.floats(0.1, 15.0),
                 st.floats(0.1, 5.0), st.floats(0.5, 4.0),
                 st.one_of(st.sampled_from([0.0, math.pi / 2, -math.pi, 0.25]), st.floats(-4, 4)))


@SETTINGS
@given(boxes=st.lists(_box, max_size=40), seed=st.integers(0, 2**31 - 1), layout=st.sampled_from(["paper", "offset"]))
def test_box_raster_matches_the_padded_window_implementation(boxes, seed, layout):
    grid = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
    b = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    s = np.random.default_rng(seed).uniform(0.0, 1.0, len(b))
    got = raster._covered_cells(b, s, grid)
    want = ref_covered_cells(b, s, grid) if len(b) else (np.zeros(0, np.int64),) * 2 + (np.zeros(0, np.float32),)
    for g_, w_ in zip(got, want, strict=True):  # the same cells, boxes and values, in the same order
        np.testing.assert_array_equal(g_, w_)
    assert raster.rasterize_boxes(b, s, grid, layout).shape == (raster.bobev_channels(layout), *grid.shape)


@SETTINGS
@given(h=st.integers(1, 40), w=st.integers(1, 40), levels=st.integers(1, 256), seed=st.integers(0, 2**31 - 1))
def test_local_maxima_match_the_padded_max_pool(h, w, levels, seed):
    rng = np.random.default_rng(seed)
    heat = (np.round(rng.random((h, w)) * levels) / levels).astype(np.float32)  # few levels: plateaus, ties
    heat[rng.random((h, w)) < 0.05] = -np.inf
    np.testing.assert_array_equal(local_maxima(heat), ref_local_maxima(heat))


@SETTINGS
@given(n=st.integers(1, 6), h=st.integers(1, 30), w=st.integers(1, 30), levels=st.integers(1, 64),
       max_dets=st.integers(1, 30), thr=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_2d_decode_of_all_cameras_is_the_per_camera_decode(n, h, w, levels, max_dets, thr, seed):
    rng = np.random.default_rng(seed)
    heat = (np.round(rng.random((n, h, w)) * levels) / levels).astype(np.float32)  # plateaus and ties across cells
    reg = rng.normal(0.0, 2.0, (n, 4, h, w)).astype(np.float32)
    cams, got = decode_2d_cameras(heat, reg, 8, thr, max_dets)
    want = [ref_decode_2d(heat[c], reg[c], 8, thr, max_dets) for c in range(n)]
    np.testing.assert_array_equal(got, np.concatenate(want))  # the same rows, in the same order, to the bit
    np.testing.assert_array_equal(cams, np.repeat(np.arange(n), [len(x) for x in want]))


@SETTINGS
@given(yaw=st.floats(-3.1, 3.1), pitch=st.floats(-0.3, 0.3), roll=st.floats(-0.3, 0.3), alt=st.floats(20.0, 120.0),
       hfov=st.floats(50.0, 110.0), n_cams=st.integers(1, 6), seed=st.integers(0, 2**31 - 1))
def test_the_projector_of_all_cameras_is_the_per_camera_projector(yaw, pitch, roll, alt, hfov, n_cams, seed):
    cams = _ring_rig(yaw, pitch, roll, alt, np.zeros(2), hfov, 0.6, n_cams, (400, 224))
    rng = np.random.default_rng(seed)
    which = rng.integers(0, n_cams, 200)
    uv = rng.uniform(-50.0, 450.0, (200, 2))
    pts, ok = pixels_to_plane_cameras(np.stack([c.K for c in cams]), np.stack([c.world_from_cam for c in cams]),
                                      which, uv, 1.5)
    for c, cam in enumerate(cams):
        want, want_ok = pixels_to_plane(cam.K, cam.world_from_cam, uv[which == c], 1.5)
        np.testing.assert_array_equal(ok[which == c], want_ok)
        np.testing.assert_allclose(pts[which == c][want_ok], want[want_ok], rtol=1e-9, atol=1e-9)


def test_the_centres_of_the_bench_frame_are_the_per_camera_loops(bench_frames):
    from edge.detector import LifOnnxDetector
    from edge.node import frame_cameras
    from edge.results import single_agent_results
    from lif.bench_edge import DEFAULT_MODELS

    det = LifOnnxDetector(DEFAULT_MODELS, threads=1)
    f = bench_frames[0]
    pose = f.gt_world_from_body
    cams = frame_cameras(f, pose)
    images = np.empty((1, 5, 3, det.height_px, det.width_px), np.float32)
    preprocess_images(f.images_bgr, det.width_px, det.height_px, out=images[0])
    slot_grid, count, resized = frame_slot_geometry(cams, det.grid, pose[:2, 3], det.width_px, det.height_px)
    _, heat, reg, h2, r2 = det.encoder({"images": images, "sample_grid": slot_grid[None], "sample_count": count[None]})
    res = single_agent_results(heat[0], reg[0], h2[0], r2[0], resized, det.grid, pose[:2, 3], det.thresholds)
    pts, confs, which = ref_single_agent_centres(h2[0], r2[0], resized, det.thresholds)
    assert len(pts) > 20  # the frame has cars in several cameras
    np.testing.assert_array_equal(res.centre_camera, which)
    np.testing.assert_array_equal(res.centre_scores, confs)
    np.testing.assert_allclose(res.centres_xy_world_m, pts, rtol=0, atol=1e-7)
