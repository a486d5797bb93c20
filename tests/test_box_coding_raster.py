"""Box coding (CenterHead targets <-> decode) and the LIF rasterisers."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lifcore import box_coding as bc
from lifcore import raster
from lifcore.bev_grid import BevGrid

GRID = BevGrid()


def _spaced_boxes(draw_xy, yaws):
    # keep centres >= 3 cells apart so every box has its own peak
    xy = []
    for p in draw_xy:
        if all(np.hypot(p[0] - q[0], p[1] - q[1]) > 3 * GRID.cell_m for q in xy):
            xy.append(p)
    n = len(xy)
    return np.column_stack([np.array(xy).reshape(-1, 2), np.full(n, 0.8), np.full(n, 4.6), np.full(n, 1.9),
                            np.full(n, 1.55), np.array(yaws[:n] + [0.0] * (n - len(yaws[:n])))])


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-100, 100), st.floats(-100, 100)), min_size=1, max_size=20),
    st.lists(st.floats(-np.pi, np.pi, exclude_max=True), min_size=20, max_size=20),
)
def test_encode_then_decode_recovers_boxes(xy, yaws):
    boxes = _spaced_boxes(xy, yaws)
    heat, cells, reg = bc.encode_targets(boxes, GRID)
    assert heat.max() == pytest.approx(1.0)
    reg_map = np.zeros((bc.N_REG, *GRID.shape), np.float32)
    reg_map[:, cells[:, 0], cells[:, 1]] = reg.T
    out, scores = bc.decode(heat, reg_map, GRID, score_threshold=0.99)
    assert len(out) == len(boxes)
    # match decoded to input by nearest centre
    for b in boxes:
        j = np.argmin(np.hypot(*(out[:, :2] - b[:2]).T))
        assert np.allclose(out[j, :6], b[:6], atol=1e-4)
        assert np.cos(out[j, 6] - b[6]) > 1 - 1e-6
    assert np.all(scores >= 0.99)


def test_decode_rejects_wrong_shapes_and_keeps_best_first():
    heat = np.zeros(GRID.shape, np.float32)
    heat[10, 10], heat[50, 60] = 0.5, 0.9
    out, scores = bc.decode(heat, np.zeros((bc.N_REG, *GRID.shape), np.float32), GRID)
    assert scores.tolist() == pytest.approx([0.9, 0.5])
    # cell (50, 60) with zero offset sits at its south-west corner
    assert np.allclose(out[0, :2], [-102.4 + 60 * 1.6, -102.4 + 50 * 1.6])
    with pytest.raises(ValueError, match="do not match the grid"):
        bc.decode(heat[:10], np.zeros((bc.N_REG, 10, 128)), GRID)


def test_decode_keeps_two_cars_in_adjacent_cells_and_drops_a_cells_echo_of_its_car():
    # two cars parked side by side 2.5 m apart: their centre cells touch, and a max-pool kept only the better one
    boxes = np.array([[0.2, 0.9, 0.8, 4.6, 1.9, 1.55, np.pi / 2], [2.7, 0.9, 0.8, 4.6, 1.9, 1.55, np.pi / 2]])
    heat, cells, reg = bc.encode_targets(boxes, GRID)
    assert abs(int(cells[0, 1]) - int(cells[1, 1])) == 1 and cells[0, 0] == cells[1, 0]
    heat = np.clip(heat * 0.9, 0, 1)
    heat[cells[1, 0], cells[1, 1]] = 0.8  # the second car's peak is lower than the first's
    reg_map = np.zeros((bc.N_REG, *GRID.shape), np.float32)
    reg_map[:, cells[:, 0], cells[:, 1]] = reg.T
    r, c = int(cells[0, 0]) + 1, int(cells[0, 1])  # a cell next to the first car that points at its centre
    reg_map[:, r, c] = reg[0]
    reg_map[1, r, c] = reg[0, 1] - 1.0
    heat[r, c] = 0.85
    out, scores = bc.decode(heat, reg_map, GRID, score_threshold=0.5)
    assert len(out) == 2 and scores.tolist() == pytest.approx([0.9, 0.8])
    assert np.allclose(out[:, :2], boxes[:, :2], atol=1e-4)
    assert not bc.local_maxima(heat)[cells[1, 0], cells[1, 1]]  # what the max-pool would have lost


def test_local_maxima_suppresses_neighbours():
    h = np.zeros((5, 5), np.float32)
    h[2, 2], h[2, 3] = 1.0, 0.8
    m = bc.local_maxima(h)
    assert m[2, 2] and not m[2, 3]


def test_bobev_axis_aligned_box_fills_its_footprint():
    # a 4.8 x 1.6 m box at a cell corner grid: covers 3 x 1 cell centres along x
    box = np.array([[0.8 + 1.6, 0.8, 0.8, 4.8, 1.6, 1.5, 0.0]])
    r = raster.rasterize_boxes(box, [0.7], GRID)
    filled = np.argwhere(r[4] > 0)
    assert sorted(map(tuple, filled)) == [(64, 64), (64, 65), (64, 66)]
    assert np.allclose(r[:, 64, 65], [1.6 / 5, 1.5 / 5, 4.8 / 10, 0.0, 0.7])


def test_bobev_small_box_keeps_centre_cell_and_larger_value_owns():
    tiny = np.array([[0.1, 0.1, 0.5, 0.3, 0.3, 0.3, 0.0]])
    r = raster.rasterize_boxes(tiny, [0.9], GRID)
    assert np.argwhere(r[4] > 0).tolist() == [[64, 64]]  # never lost between sub-samples
    assert r[4, 64, 64] == pytest.approx(0.9 / raster.SUBSAMPLES**2)
    # a big box covering the whole cell with a lower score still has the larger value: it owns the cell
    both = np.array([tiny[0], [0.2, 0.2, 0.5, 8.0, 8.0, 1.5, 1.0]])
    r = raster.rasterize_boxes(both, [0.9, 0.4], GRID)
    assert r[4, 64, 64] == pytest.approx(0.4) and r[3, 64, 64] == pytest.approx(1.0 / np.pi)
    assert raster.rasterize_boxes(np.zeros((0, 7)), [], GRID).sum() == 0


def test_bobev_rotated_box_coverage_sums_to_its_area():
    box = np.array([[10.0, -20.0, 0.8, 16.0, 8.0, 1.5, 0.7]])
    r = raster.rasterize_boxes(box, [1.0], GRID)
    assert r[4].sum() == pytest.approx(16 * 8 / 1.6**2, abs=1.5)  # 50 cells of area


@settings(max_examples=10, deadline=None)
@given(st.floats(-90, 90), st.floats(-90, 90), st.floats(-np.pi, np.pi - 1e-6), st.floats(3.5, 5.5),
       st.floats(1.6, 2.2))
def test_bobev_keeps_the_sub_cell_position_of_a_box(x, y, yaw, length, width):
    """The anti-aliased footprint pins the box centre to ~0.1 m (the raster of the true
    position matches best among shifts on a 0.1 m lattice), where a raster of whole cells
    could not tell positions 0.8 m apart."""
    box = np.array([x, y, 0.8, length, width, 1.5, yaw])
    target = raster.rasterize_boxes(box[None], [1.0], GRID)[4]
    shifts = np.arange(-0.5, 0.51, 0.1)
    err = np.array([[np.abs(raster.rasterize_boxes((box + [dx, dy, 0, 0, 0, 0, 0])[None], [1.0], GRID)[4]
                            - target).sum() for dx in shifts] for dy in shifts])
    iy, ix = np.unravel_index(np.argmin(err), err.shape)
    assert (abs(shifts[ix]), abs(shifts[iy])) <= (0.1 + 1e-9, 0.1 + 1e-9)
    assert err[5, 5] == 0.0 and (err > 0).sum() >= err.size - 9  # nearly every 0.1 m shift changes it


def test_vpe_splats_bilinearly_takes_max_per_cell_and_ignores_outside():
    on_centre = np.array([[0.8, 0.8]])  # the centre of cell (64, 64)
    m = raster.rasterize_vpe(on_centre, [0.7], GRID)
    assert m[64, 64] == pytest.approx(0.7) and m.sum() == pytest.approx(0.7)
    # a quarter cell east of a centre: 3/4 stays, 1/4 goes to the eastern neighbour; the centroid is the point
    m = raster.rasterize_vpe([[0.8 + 0.4, 0.8]], [1.0], GRID)
    assert m[64, 64] == pytest.approx(0.75) and m[64, 65] == pytest.approx(0.25)
    # two reports of one car take the max, not the sum; outside and NaN are ignored
    pts = np.array([[0.8, 0.8], [0.8, 0.8], [500.0, 0.0], [np.nan, 0.0]])
    m = raster.rasterize_vpe(pts, [0.3, 0.8, 1.0, 1.0], GRID)
    assert m[64, 64] == pytest.approx(0.8) and m.sum() == pytest.approx(0.8)
    with pytest.raises(ValueError, match="confidences"):
        raster.rasterize_vpe(pts, [0.1], GRID)


def test_uncertainty():
    s = np.array([[0.0, 0.15, 1.0]], np.float32)
    assert np.allclose(raster.uncertainty(s), [[0.85, 1.0, 0.15]])


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 399), st.floats(0, 223), st.floats(4, 60), st.floats(4, 60)),
                min_size=1, max_size=8))
def test_2d_encode_then_decode_recovers_centres(dets):
    d = np.array(dets)
    # one detection per feature cell neighbourhood
    keep = []
    for i, p in enumerate(d):
        if all(np.hypot(*(p[:2] - d[j, :2])) > 3 * 8 for j in keep):
            keep.append(i)
    d = d[keep]
    heat, cells, reg = bc.encode_targets_2d(d[:, :2], d[:, 2:4], (28, 50), 8)
    reg_map = np.zeros((4, 28, 50), np.float32)
    reg_map[:, cells[:, 0], cells[:, 1]] = reg.T
    out = bc.decode_2d(heat, reg_map, 8, score_threshold=0.99)
    assert len(out) == len(d)
    for p in d:
        j = np.argmin(np.hypot(*(out[:, :2] - p[:2]).T))
        assert np.allclose(out[j, :4], p[:4], atol=1e-3)


def test_received_rasters_shift_world_to_ego_frame():
    ego = np.array([100.0, -50.0])
    boxes_world = np.array([[100.8, -49.2, 0.8, 0.9, 0.9, 1.5, 0.0]])
    vpe, bob = raster.received_rasters(boxes_world, [0.9], [[100.8, -49.2]], [0.6], ego, GRID)
    assert vpe.shape == (1, 128, 128) and bob.shape == (5, 128, 128)
    # the 0.9 m box covers 4 x 4 of the cell's 8 x 8 sub-samples
    assert vpe[0, 64, 64] == pytest.approx(0.6) and bob[4, 64, 64] == pytest.approx(0.9 * 16 / 64)


# --- the vectorised BoBEV rasteriser equals the box-by-box loop it replaced ----------------------------------------

from lifcore.boxes import YAW, H, L, W, as_boxes, bev_corners  # noqa: E402
from lifcore.raster import BOBEV_CHANNELS, BOBEV_SCALE, SUBSAMPLES  # noqa: E402
from lifcore.rotations import wrap_angle  # noqa: E402


def _reference_rasterize_boxes(boxes_bev, scores, grid):
    """The box-by-box loop the vectorised rasteriser replaced (what stage 2 was trained with)."""
    b = as_boxes(boxes_bev)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(b) != len(s):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    out = np.zeros((len(BOBEV_CHANNELS), *grid.shape), dtype=np.float32)
    if len(b) == 0:
        return out
    n = SUBSAMPLES
    sub = (np.arange(n) + 0.5) / n  # sub-sample offsets inside a cell, in cells
    corners = bev_corners(b)
    for i in range(len(b)):
        box, sc = b[i], float(np.clip(s[i], 0.0, 1.0)) if np.isfinite(s[i]) else 0.0
        if not np.all(np.isfinite(box)):
            continue
        lo = grid.xy_to_cell_float(corners[i].min(axis=0))
        hi = grid.xy_to_cell_float(corners[i].max(axis=0))
        r0, c0 = max(0, int(np.floor(lo[0]))), max(0, int(np.floor(lo[1])))
        r1, c1 = min(grid.height, int(np.floor(hi[0])) + 1), min(grid.width, int(np.floor(hi[1])) + 1)
        cov = np.zeros((max(0, r1 - r0), max(0, c1 - c0)))
        if cov.size:
            rows = (np.arange(r0, r1)[:, None] + sub[None, :]).reshape(-1)  # (R*n,)
            cols = (np.arange(c0, c1)[:, None] + sub[None, :]).reshape(-1)  # (C*n,)
            rr, cc = np.meshgrid(rows, cols, indexing="ij")
            xy = grid.cell_to_xy(np.stack([rr, cc], axis=-1)) - box[:2]
            c, sn = np.cos(box[YAW]), np.sin(box[YAW])
            along = xy[..., 0] * c + xy[..., 1] * sn
            across = -xy[..., 0] * sn + xy[..., 1] * c
            inside = (np.abs(along) <= box[L] / 2) & (np.abs(across) <= box[W] / 2)
            cov = inside.reshape(r1 - r0, n, c1 - c0, n).mean(axis=(1, 3))
        centre_rc, centre_in = grid.xy_to_cell(box[None, :2])
        if centre_in[0] and cov.size:  # the centre cell lies inside the footprint's window
            rc0 = (int(centre_rc[0, 0]) - r0, int(centre_rc[0, 1]) - c0)
            cov[rc0] = max(cov[rc0], 1.0 / n**2)
        loc_r, loc_c = np.nonzero(cov)
        if len(loc_r) == 0:
            continue
        cells_r, cells_c = loc_r + r0, loc_c + c0
        value = (sc * cov[loc_r, loc_c]).astype(np.float32)
        take = value > out[4, cells_r, cells_c]
        cells_r, cells_c, value = cells_r[take], cells_c[take], value[take]
        attrs = np.array([box[W], box[H], box[L], wrap_angle(box[YAW])]) / BOBEV_SCALE[:4]
        out[:4, cells_r, cells_c] = attrs[:, None].astype(np.float32)
        out[4, cells_r, cells_c] = value
    return out


@pytest.mark.parametrize("grid", [BevGrid(), BevGrid(cell_m=3.2), BevGrid(-20, 30, -40, 10, 0.5)],
                         ids=["1.6m", "3.2m", "offset-0.5m"])
def test_vectorised_box_raster_equals_the_loop_bit_for_bit(grid):
    rng = np.random.default_rng(0)
    for _ in range(60):
        n = int(rng.integers(0, 250))
        b = np.column_stack([rng.uniform(-110, 110, n), rng.uniform(-110, 110, n), rng.uniform(0, 2, n),
                             rng.uniform(0.5, 13, n), rng.uniform(0.3, 5, n), rng.uniform(1, 3, n),
                             rng.uniform(-4, 4, n)])
        s = rng.uniform(0, 1, n)
        if n > 3:  # exact duplicates and equal scores: the first box must own the cell, as in the loop
            b[1], s[1] = b[0], s[0]
            b[3, :2] = b[2, :2] + 0.3
            s[2] = np.nan
        np.testing.assert_array_equal(raster.rasterize_boxes(b, s, grid), _reference_rasterize_boxes(b, s, grid))


@settings(max_examples=200, deadline=None)
@given(st.floats(-np.pi, np.pi, exclude_max=True))
def test_yaw_axis_and_direction_bin_round_trip(yaw):
    s2, c2, d = bc.yaw_axis_dir(np.array([yaw]))
    back = bc.yaw_from_axis_dir(s2, c2, np.where(d > 0.5, 2.0, -2.0))  # a confident logit per bin
    assert np.cos(back[0] - yaw) > 1 - 1e-9
    # the other bin is the same axis turned by 180 degrees
    flipped = bc.yaw_from_axis_dir(s2, c2, np.where(d > 0.5, -2.0, 2.0))
    assert np.cos(flipped[0] - yaw) < -1 + 1e-9


def test_road_headings_sit_far_from_the_direction_bins_border():
    """Cars on the road grid head 0, ±90, 180 degrees: each is 45 degrees from the bin's border."""
    for yaw in (0.0, np.pi / 2, np.pi - 1e-12, -np.pi / 2):
        assert abs(np.cos(yaw - bc.DIR_NORMAL_RAD)) == pytest.approx(np.sqrt(0.5))


def test_bobev_offset_layout_points_every_cell_at_its_box_and_adds_evidence():
    box = np.array([[0.3 + 1.6, 0.5, 0.8, 4.8, 1.6, 1.5, 0.4]])
    r = raster.rasterize_boxes(box, [0.8], GRID, layout="offset")
    assert r.shape == (10, *GRID.shape)
    cells = np.argwhere(r[7] > 0)
    for row, col in cells:  # every covered cell points at the box centre
        cx, cy = GRID.cell_to_xy(np.array([row + 0.5, col + 0.5]))
        assert r[0, row, col] * 2 * GRID.cell_m + cx == pytest.approx(box[0, 0], abs=1e-5)
        assert r[1, row, col] * 2 * GRID.cell_m + cy == pytest.approx(box[0, 1], abs=1e-5)
        assert (r[5, row, col], r[6, row, col]) == pytest.approx((np.sin(0.4), np.cos(0.4)), abs=1e-6)
    assert np.all(r[7][r[9] > 0] == np.float32(0.8))  # every covered cell: the score the peer sent
    paper = raster.rasterize_boxes(box, [0.8], GRID, layout="paper")
    np.testing.assert_allclose(r[8], paper[4])  # one box: the sum is its own value (score x coverage)
    twice = raster.rasterize_boxes(np.concatenate([box, box + [0.1, 0, 0, 0, 0, 0, 0]]), [0.8, 0.6], GRID,
                                   layout="offset")
    c = tuple(cells[0])
    assert twice[9][c] == pytest.approx(2 / raster.COUNT_SCALE)  # two reports of one car add up
    assert twice[8][c] > r[8][c] and twice[7][c] == np.float32(0.8)  # evidence adds; the larger value owns
    with pytest.raises(ValueError, match="unknown BoBEV layout"):
        raster.rasterize_boxes(box, [0.8], GRID, layout="nope")


def test_bobev_offset_layout_averages_the_reports_of_one_car_and_only_of_it():
    """Two peers' boxes of one car (0.4 m apart, one with its front/back flipped) -> every cell they both cover
    describes their score-weighted mean car, heading kept; a car 2.5 m away (beside it) is never mixed in."""
    a = np.array([0.3, 0.5, 0.8, 4.6, 1.8, 1.5, 0.4])
    b = np.array([0.7, 0.5, 0.8, 4.2, 2.0, 1.5, 0.5 - np.pi])  # the same car, its heading called the other way
    side = np.array([0.5, 3.0, 0.8, 4.4, 1.9, 1.5, 0.4])  # the next car in the lane beside it
    r = raster.rasterize_boxes(np.stack([a, b, side]), [0.9, 0.3, 0.6], GRID, layout="offset")
    alone = raster.rasterize_boxes(side[None], [0.6], GRID, layout="offset")
    rc, _ = GRID.xy_to_cell(a[None, :2])
    row, col = rc[0]
    cx, cy = GRID.cell_to_xy(np.array([row + 0.5, col + 0.5]))
    assert r[9, row, col] == pytest.approx(2 / raster.COUNT_SCALE)  # both reports reach the centre cell
    wa = raster.rasterize_boxes(a[None], [0.9], GRID, layout="paper")[4, row, col]  # their values here
    wb = raster.rasterize_boxes(b[None], [0.3], GRID, layout="paper")[4, row, col]
    assert r[8, row, col] == pytest.approx(wa + wb, abs=1e-6) and r[7, row, col] == pytest.approx(0.9)  # a owns it
    mean_x = (wa * a[0] + wb * b[0]) / (wa + wb)
    assert r[0, row, col] * 2 * GRID.cell_m + cx == pytest.approx(mean_x, abs=1e-5)
    assert r[1, row, col] * 2 * GRID.cell_m + cy == pytest.approx(0.5, abs=1e-5)
    assert r[4, row, col] * 10 == pytest.approx((wa * 4.6 + wb * 4.2) / (wa + wb), abs=1e-5)
    heading = np.arctan2(r[5, row, col], r[6, row, col])
    assert 0.4 < heading < 0.5  # between the two calls' axes, the owner's front: not cancelled out
    owned_by_side = (alone[7] > 0) & (r[7] == alone[7]) & (r[9] == alone[9])
    assert owned_by_side.any()
    np.testing.assert_allclose(r[:7][:, owned_by_side], alone[:7][:, owned_by_side], atol=1e-6)
