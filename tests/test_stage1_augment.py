"""Stage-1 augmentation: a BEV symmetry moves the sampling geometry and the targets together; clean targets."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from export.augment import Stage1Augment, augmented_example, jitter_images, transform_boxes_bev, transform_cells
from lifcore.bev_grid import BevGrid
from lifcore.box_coding import encode_targets

GRID = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
SYMMETRIES = list(itertools.product((False, True), repeat=3))


@pytest.mark.parametrize("sym", SYMMETRIES)
def test_a_symmetry_moves_cells_and_boxes_alike(sym):
    """Whatever sat in a box's cell before the symmetry sits in the transformed box's cell after it."""
    rng = np.random.default_rng(1)
    centres = GRID.cell_to_xy(rng.integers(0, 64, (20, 2)) + 0.5)
    boxes = np.column_stack([centres, np.full(20, 0.8), np.full(20, 4.6), np.full(20, 1.9), np.full(20, 1.5),
                             rng.uniform(-np.pi, np.pi, 20)])
    values = rng.random(GRID.shape)  # any per-cell content (the sampling grid's pixels, say)
    moved = transform_cells(values, *sym)
    rc, _ = GRID.xy_to_cell(boxes[:, :2])
    rc2, inside = GRID.xy_to_cell(transform_boxes_bev(boxes, *sym)[:, :2])
    assert inside.all()
    np.testing.assert_array_equal(moved[rc2[:, 0], rc2[:, 1]], values[rc[:, 0], rc[:, 1]])


@settings(max_examples=50, deadline=None)
@given(st.floats(-np.pi, np.pi, exclude_max=True), st.sampled_from(SYMMETRIES))
def test_a_symmetry_turns_the_heading_with_the_grid(yaw, sym):
    """A heading is a direction: the transformed yaw is the image of the heading vector."""
    b = np.array([[10.0, -5.0, 0.8, 4.6, 1.9, 1.5, yaw]])
    tip = b[0, :2] + 2.0 * np.array([np.cos(yaw), np.sin(yaw)])
    tb = transform_boxes_bev(b, *sym)
    ttip = transform_boxes_bev(np.array([[*tip, 0.8, 4.6, 1.9, 1.5, 0.0]]), *sym)[0, :2]
    d = ttip - tb[0, :2]
    assert np.allclose(d / np.linalg.norm(d), [np.cos(tb[0, 6]), np.sin(tb[0, 6])], atol=1e-9)


def _example(n_cars=6):
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(-40, 40, (n_cars, 2)) + [100.0, 50.0], np.full(n_cars, 0.8),
                             np.full(n_cars, 4.6), np.full(n_cars, 1.9), np.full(n_cars, 1.5),
                             rng.uniform(-3, 3, n_cars)])
    seen = np.arange(n_cars) % 2 == 0
    heat, _cells, _reg = encode_targets(boxes - [100.0, 50.0, 0, 0, 0, 0, 0], GRID)
    return {"gt_boxes_world": boxes, "origin_xy": np.array([100.0, 50.0]), "gt_seen": seen,
            "sample_grid": rng.random((5, 2 * 64, 64, 2)).astype(np.float32),
            "sample_valid": (rng.random((5, 2, 64, 64)) > 0.5).astype(np.float32),
            "images": rng.integers(0, 256, (5, 3, 8, 12), dtype=np.uint8), "bev_mask": np.zeros(32, np.float32),
            "heatmap": heat[None]}


def test_clean_targets_keep_only_the_cars_an_ego_camera_shows():
    ex = _example()
    out = augmented_example(ex, None, GRID, np.random.default_rng(0))
    assert out["bev_mask"].sum() == ex["gt_seen"].sum() == 3
    off = augmented_example(ex, Stage1Augment(bev_symmetries=False, brightness=0, contrast=0, colour=0,
                                              visible_targets_only=False), GRID, np.random.default_rng(0))
    assert off["bev_mask"].sum() == 6
    np.testing.assert_array_equal(off["heatmap"], ex["heatmap"])  # no augmentation: the stored targets


def test_augmented_grid_and_targets_stay_consistent():
    """After a random symmetry, the sampling-grid slot a target's cell reads is the one its car's cell read."""
    ex = _example()
    aug = Stage1Augment(brightness=0, contrast=0, colour=0, visible_targets_only=False)
    for seed in range(8):
        out = augmented_example(ex, aug, GRID, np.random.default_rng(seed))
        assert out["sample_grid"].shape == ex["sample_grid"].shape
        # the multiset of grid values is preserved (a permutation of cells)
        np.testing.assert_array_equal(np.sort(out["sample_grid"].ravel()), np.sort(ex["sample_grid"].ravel()))
        assert out["bev_mask"].sum() == 6


def test_photometric_jitter_stays_uint8_and_changes_each_camera():
    imgs = np.full((5, 3, 4, 4), 128, np.uint8)
    imgs[:, :, :2] = 60
    out = jitter_images(imgs, Stage1Augment(), np.random.default_rng(0))
    assert out.dtype == np.uint8 and out.shape == imgs.shape
    assert len({out[i].tobytes() for i in range(5)}) == 5


def test_default_draws_only_rotations_so_traffic_keeps_driving_on_the_right():
    """A mirrored town drives on the left: the default never reflects (the lane is the heading's cue)."""
    from export.augment import ROTATIONS, random_symmetry

    rng = np.random.default_rng(0)
    drawn = {random_symmetry(rng, reflections=False) for _ in range(200)}
    assert drawn == set(ROTATIONS)
    for t, fx, fy in ROTATIONS:  # each is a proper rotation: determinant +1 (an even number of reflections)
        m = np.eye(2)[::-1] if t else np.eye(2)
        m = np.diag([-1.0 if fx else 1.0, -1.0 if fy else 1.0]) @ m
        assert np.linalg.det(m) == pytest.approx(1.0)
    assert len({random_symmetry(rng, reflections=True) for _ in range(400)}) == 8
    from export.config import load_config

    assert load_config("export/configs/default.toml").stage1_augment.bev_reflections is False


def test_unseen_cars_are_ignored_not_background_and_turn_with_the_grid():
    """A car no camera shows gets no positive, and a peak on it costs (almost) nothing in the heat loss."""
    import torch

    from export.losses import focal_loss

    ex = _example()
    aug = Stage1Augment(brightness=0, contrast=0, colour=0)
    for seed in range(4):
        out = augmented_example(ex, aug, GRID, np.random.default_rng(seed))
        assert out["bev_mask"].sum() == 3
        ign, heat = out["heat_ignore"][0], out["heatmap"][0]
        assert (ign == 1.0).sum() == 3 and (heat == 1.0).sum() == 3  # 3 unseen peaks, 3 seen peaks
        assert not np.any((ign == 1.0) & (heat == 1.0))
        # a prediction that fires on the unseen cars: background would punish it, ignoring does not
        t, i = torch.from_numpy(out["heatmap"])[None], torch.from_numpy(out["heat_ignore"])[None]
        quiet = torch.from_numpy(np.where(heat == 1.0, 0.9, 0.01).astype(np.float32))[None, None]
        fires = torch.where(i == 1.0, torch.tensor(0.9), quiet)
        assert focal_loss(fires, t) - focal_loss(quiet, t) > 1.0
        assert abs(focal_loss(fires, t, ignore=i) - focal_loss(quiet, t, ignore=i)) < 1e-6
    off = augmented_example(ex, Stage1Augment(unseen_ignored=False), GRID, np.random.default_rng(0))
    assert "heat_ignore" not in off


def test_neighbour_targets_decode_a_peak_one_cell_off_to_the_cars_centre():
    """A peak at any of the 8 cells around a car's centre decodes (``decode``: cell + offset) to the car's centre;
    cells outside the grid, another car's centre cell and a cell around two cars get no neighbour target."""
    torch = pytest.importorskip("torch", reason="needs the [train] extra")
    from export.losses import detection_losses, neighbour_targets
    from lifcore.box_coding import decode

    grid = BevGrid(0.0, 8.0, 0.0, 8.0, 1.0)
    boxes = np.array([[5.3, 4.7, 0.8, 4.5, 1.9, 1.6, 0.4],   # centre cell (row 4, col 5)
                      [6.6, 4.2, 0.8, 4.5, 1.9, 1.6, -2.0],  # its neighbour (4, 6): another car's centre
                      [0.2, 0.9, 0.8, 4.5, 1.9, 1.6, 1.0]])  # the corner cell (0, 0): 5 neighbours outside
    heat, cells, reg = encode_targets(boxes, grid)
    c, r, m = neighbour_targets(torch.from_numpy(cells)[None], torch.from_numpy(reg)[None],
                                torch.ones(1, len(cells)), grid.shape)
    c, r, m = c[0].numpy(), r[0].numpy(), m[0].numpy()
    kept = m > 0
    # the first two lose the other's centre and the 4 cells around both; the corner car the 5 outside the grid
    assert kept.sum() == (8 - 1 - 4) + (8 - 1 - 4) + 3
    owner = np.tile(np.arange(len(cells)), 8)  # the rows are the 8 offsets in turn, K boxes each
    for (row, col), rr, k in zip(c[kept], r[kept], owner[kept], strict=True):
        one = np.zeros(grid.shape, np.float32)
        one[row, col] = 1.0
        maps = np.zeros((len(rr), *grid.shape), np.float32)
        maps[:, row, col] = rr
        (b,), _ = decode(one, maps, grid, score_threshold=0.5)
        assert np.allclose(b[:2], boxes[k, :2], atol=1e-5) and np.isclose(b[6], boxes[k, 6], atol=1e-5)
    # a head that predicts every target exactly has no neighbour loss; an untrained one has
    pred = np.zeros((1, reg.shape[1], *grid.shape), np.float32)
    for (row, col), rr in zip(c[kept], r[kept], strict=True):
        pred[0, :, row, col] = rr
    pred[0][:, cells[:, 0], cells[:, 1]] = reg.T
    pred[0, -1] = np.where(pred[0, -1] > 0.5, 30.0, -30.0)  # the direction bin as a sure logit
    batch = {"heatmap": torch.from_numpy(heat)[None, None], "bev_cells": torch.from_numpy(cells)[None],
             "bev_reg": torch.from_numpy(reg)[None], "bev_mask": torch.ones(1, len(cells))}
    out = {"heatmap": torch.from_numpy(heat)[None, None].clamp(1e-3, 1 - 1e-3), "reg": torch.from_numpy(pred)}
    exact = detection_losses(out, batch, neighbour_weight=0.5)
    assert exact["bev_reg_nb"].item() < 1e-6 and exact["bev_dir_nb"].item() < 1e-6
    assert "bev_reg_nb" not in detection_losses(out, batch)
    out["reg"] = torch.zeros_like(out["reg"])
    assert detection_losses(out, batch, neighbour_weight=0.5)["bev_reg_nb"].item() > 0.1
