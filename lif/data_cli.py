"""``lif data``: synthesise, inspect and show UAV3D-format datasets.

    lif data synth --out data/synth --scenes 10 --frames 20 --seed 0 [--size 800x450] [--workers 2]
    lif data info data/synth [--json info.json]
    lif data show data/synth --sample 0 --out sample0.png

Thin commands over :mod:`sim_link.synth`, :mod:`lifcore.uav3d.reader` and the plain
functions below (:func:`dataset_info`, :func:`render_sample`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lif.errors import CliError
from lifcore.camera import Camera
from lifcore.uav3d.records import CameraView, Sample

RANGE_M = 102.4  # UAV3D's GT / BEV range around each UAV
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
_GREEN, _GREY, _RED, _YELLOW, _WHITE = (60, 220, 60), (150, 150, 150), (60, 60, 230), (40, 220, 230), (255, 255, 255)
_UAV_COLOURS = ((255, 140, 40), (40, 180, 255), (230, 80, 230), (80, 230, 230), (120, 120, 255))


def register(parser: argparse.ArgumentParser) -> None:
    """Add ``synth``, ``info`` and ``show`` under ``lif data``."""
    sub = parser.add_subparsers(dest="data_command", metavar="SUBCOMMAND")

    p = sub.add_parser("synth", help="render a synthetic dataset in the UAV3D layout")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--scenes", type=int, default=2, help="number of scenes (0000, 0001, ...; default 2)")
    p.add_argument("--split", choices=("all", "train", "val", "test"), default="all",
                   help="write only the first --scenes scenes of this split by UAV3D's pattern (val: 0001, "
                   "0003, 0005, 0021, ...), e.g. the validation set of the results table")
    p.add_argument("--frames", type=int, default=20, help="frames per scene (default 20, as UAV3D)")
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--size", type=_size, default=(800, 450), metavar="WxH", help="image size (default 800x450)")
    p.add_argument("--workers", type=int, default=1, help="scenes rendered in parallel processes (default 1)")
    p.add_argument("--force", action="store_true",
                   help="write into a folder that already holds a dataset (tables are replaced; images of "
                   "scenes no longer written stay)")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("info", help="splits, counts and visibility statistics of a dataset")
    p.add_argument("root", type=Path, metavar="DIR")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the numbers as JSON")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("show", help="picture of one sample: 25 images with GT wireframes and a BEV plot")
    p.add_argument("root", type=Path, metavar="DIR")
    p.add_argument("--sample", type=int, required=True, metavar="I", help="sample index within --split")
    p.add_argument("--split", choices=("all", "train", "val", "test"), default="all",
                   help="split to index into (default all: train, then val, then test)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.png")
    p.add_argument("--tile-width", type=int, default=320, help="width of each camera tile in pixels")
    p.set_defaults(func=_cmd_show)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 800x450, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"size must be at least 16x16, got {text!r}")
    return w, h


# --- synth -----------------------------------------------------------------------------


def _cmd_synth(args: argparse.Namespace) -> int:
    from sim_link.synth import default_scene_source, generate_dataset

    if args.scenes < 1 or args.frames < 1 or args.workers < 1:
        raise CliError("--scenes, --frames and --workers must be at least 1")
    if (args.out / "v1.0-trainval").exists() and not args.force:
        raise CliError(f"{args.out} already holds a dataset; use --force to overwrite it")
    try:
        source = default_scene_source()
    except ModuleNotFoundError as exc:
        raise CliError(f"the synthetic world is not in this build ({exc})") from exc
    from lifcore.uav3d.layout import first_scenes_of_split

    scenes = args.scenes if args.split == "all" else first_scenes_of_split(args.split, args.scenes)
    s = generate_dataset(args.out, scenes, args.frames, args.seed, args.size, scene_source=source,
                         workers=args.workers)
    print(
        f"wrote {s['samples']} samples ({s['images']} images) of {s['scenes']} scenes to {args.out} in "
        f"{s['seconds']:.1f} s: {s['scenes_per_s']:.3f} scenes/s, {s['images_per_s']:.1f} images/s; "
        f"splits {s['splits']}"
    )
    return 0


# --- info ------------------------------------------------------------------------------


def _open_splits(root: Path) -> dict[str, Any]:
    from lifcore.uav3d.layout import SPLITS, version_of_split
    from lifcore.uav3d.reader import Uav3dDataset

    if not root.is_dir():
        raise CliError(f"dataset not found: {root}")
    out = {}
    try:
        for split in SPLITS:
            if (root / version_of_split(split)).is_dir():
                out[split] = Uav3dDataset(root, split)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from exc
    if not out:
        raise CliError(f"{root} is not a UAV3D-layout dataset (no v1.0-trainval/ or v1.0-test/)")
    return out


def in_range_of_uavs(sample: Sample) -> NDArray[np.bool_]:
    """(N, U): box n inside UAV u's GT range (UAV3D's filter around the UAV's ground point)."""
    from sim_link.world.visibility_stats import ego_range_mask

    return ego_range_mask(sample.boxes_world, np.array([u.ground_point_world for u in sample.uavs]))


def dataset_info(root: Path, progress: bool = True) -> dict[str, Any]:
    """Splits, sample/box counts and visibility statistics of a dataset folder."""
    from tqdm import tqdm

    datasets = _open_splits(root)
    info: dict[str, Any] = {"root": str(root), "splits": {}, "samples": 0, "boxes": 0}
    vis, rng = [], []
    has_vis = True
    for split, ds in datasets.items():
        n_boxes = ds.n_boxes()
        info["splits"][split] = {"scenes": len(ds.scene_names), "samples": len(ds), "boxes": n_boxes}
        info["samples"] += len(ds)
        info["boxes"] += n_boxes
        if len(ds) and ds.index.visibility is None:
            has_vis = False  # no lif_visibility table (the real UAV3D): nothing to count
            continue
        for sample in tqdm(ds, desc=f"visibility {split}", unit="sample", disable=not progress or not len(ds)):
            vis.append(sample.visible)
            rng.append(in_range_of_uavs(sample))
    info["peer_only_fraction"] = None
    if vis and has_vis:
        shapes = {v.shape[1:] for v in vis}
        if len(shapes) != 1:
            raise CliError(f"{root}: samples have different numbers of UAVs {sorted(shapes)}")
        visible, in_range = np.concatenate(vis), np.concatenate(rng)
        from sim_link.world.visibility_stats import peer_only_stats

        stats, source = peer_only_stats(visible, in_range), "sim_link.world.visibility_stats"
        info["visibility"] = {k: (float(v) if isinstance(v, (np.floating, np.integer)) else v)
                              for k, v in stats.items()}
        # a mean over (sample, ego) pairs: the stats saw all samples stacked as one
        info["visibility"]["mean_cars_per_ego_range"] = float(in_range.sum()) / max(1, in_range.shape[1] * len(vis))
        info["visibility_source"] = source
        info["peer_only_fraction"] = float(stats["peer_only_fraction"])
    return info


def _cmd_info(args: argparse.Namespace) -> int:
    info = dataset_info(args.root)
    print(f"{info['root']}: {info['samples']} samples, {info['boxes']} boxes")
    print(f"{'split':<6} {'scenes':>7} {'samples':>8} {'boxes':>8}")
    for split, s in info["splits"].items():
        print(f"{split:<6} {s['scenes']:>7} {s['samples']:>8} {s['boxes']:>8}")
    if info["peer_only_fraction"] is None:
        print("visibility: no lif_visibility table (real UAV3D has none)")
    else:
        v = info["visibility"]
        extras = ", ".join(f"{k} {v[k]:.3f}" for k in sorted(v)
                           if isinstance(v[k], float) and k != "peer_only_fraction")
        print(f"peer-only fraction {info['peer_only_fraction']:.3f} ({extras}) [{info['visibility_source']}]")
    if args.json:
        try:
            args.json.write_text(json.dumps(info, indent=2, default=float) + "\n", encoding="utf-8")
        except OSError as exc:
            raise CliError(f"cannot write {args.json}: {exc}") from exc
    return 0


# --- show ------------------------------------------------------------------------------


def _clip_to_rect(p0: NDArray, p1: NDArray, w: float, h: float) -> tuple[NDArray, NDArray] | None:
    """Liang-Barsky clip of a 2D segment to [0, w] x [0, h]; None when it misses."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for p, q in ((-d[0], p0[0]), (d[0], w - p0[0]), (-d[1], p0[1]), (d[1], h - p0[1])):
        if abs(p) < 1e-12:
            if q < 0:
                return None
            continue
        t = q / p
        if p < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1:
            return None
    return p0 + t0 * d, p0 + t1 * d


def box_segments_px(camera: Camera, boxes_world: NDArray, near_m: float = 0.1) -> list[list[tuple[NDArray, NDArray]]]:
    """Per box, its wireframe edges in pixels, clipped at the near plane and to the image."""
    from lifcore.boxes import box_corners
    from lifcore.camera import project_cam
    from lifcore.transforms import apply_transform, invert_transform

    out: list[list[tuple[NDArray, NDArray]]] = []
    if len(boxes_world) == 0:
        return out
    corners_cam = apply_transform(invert_transform(camera.world_from_cam), box_corners(boxes_world))  # (N, 8, 3)
    for cc in corners_cam:
        segs = []
        for i, j in _EDGES:
            a, b = cc[i], cc[j]
            if a[2] < near_m and b[2] < near_m:
                continue  # edge wholly behind the camera
            # cut the part behind the near plane so the projection stays on the right side
            if a[2] < near_m:
                a = a + (b - a) * (near_m - a[2]) / (b[2] - a[2])
            elif b[2] < near_m:
                b = b + (a - b) * (near_m - b[2]) / (a[2] - b[2])
            (uv, _) = project_cam(camera.K, np.stack([a, b]))
            clipped = _clip_to_rect(uv[0], uv[1], camera.width_px - 1, camera.height_px - 1)
            if clipped is not None:
                segs.append(clipped)
        out.append(segs)
    return out


def _tile(view: CameraView, sample: Sample, u: int, c: int, tile_w: int) -> NDArray[np.uint8]:
    import cv2

    img = view.image()
    tile_h = max(1, round(tile_w * img.shape[0] / img.shape[1]))
    tile = cv2.resize(img, (tile_w, tile_h), interpolation=cv2.INTER_AREA)
    cam = view.camera.resized(tile_w, tile_h)
    for n, segs in enumerate(box_segments_px(cam, sample.boxes_world)):
        if sample.visible is None:
            colour = _YELLOW
        else:
            colour = _GREEN if sample.visible[n, u, c] else _GREY
        for a, b in segs:
            cv2.line(tile, tuple(round(float(v)) for v in a), tuple(round(float(v)) for v in b), colour, 1,
                     cv2.LINE_AA)
    cv2.putText(tile, view.channel, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _WHITE, 1, cv2.LINE_AA)
    return tile


def _bev_panel(sample: Sample, size_px: int) -> NDArray[np.uint8]:
    import cv2

    from lifcore.boxes import bev_corners

    img = np.full((size_px, size_px, 3), 30, dtype=np.uint8)
    g = np.stack([u.ground_point_world[:2] for u in sample.uavs])
    lo, hi = g.min(axis=0) - RANGE_M - 10, g.max(axis=0) + RANGE_M + 10
    span = float(max(hi - lo))
    centre = (lo + hi) / 2
    scale = (size_px - 20) / span

    def px(xy):  # north up: image v grows to the south
        xy = np.asarray(xy, dtype=np.float64)
        u = (xy[..., 0] - centre[0]) * scale + size_px / 2
        v = -(xy[..., 1] - centre[1]) * scale + size_px / 2
        return np.stack([u, v], axis=-1).round().astype(np.int32)

    for k, uav in enumerate(sample.uavs):
        col = _UAV_COLOURS[k % len(_UAV_COLOURS)]
        x, y = uav.ground_point_world[:2]
        sq = px([[x - RANGE_M, y - RANGE_M], [x + RANGE_M, y - RANGE_M], [x + RANGE_M, y + RANGE_M],
                 [x - RANGE_M, y + RANGE_M]])
        cv2.polylines(img, [sq], True, col, 1, cv2.LINE_AA)
    if len(sample.boxes_world):
        fp = bev_corners(sample.boxes_world)
        seen = sample.visible.any(axis=(1, 2)) if sample.visible is not None else None
        for n, quad in enumerate(fp):
            colour = _YELLOW if seen is None else (_GREEN if seen[n] else _RED)
            q = px(quad)
            cv2.polylines(img, [q], True, colour, 1, cv2.LINE_AA)
            cv2.line(img, tuple(q[0]), tuple(q[3]), _WHITE, 1, cv2.LINE_AA)  # the front edge
    for k, uav in enumerate(sample.uavs):
        col = _UAV_COLOURS[k % len(_UAV_COLOURS)]
        p0 = uav.ground_point_world[:2]
        fwd = uav.world_from_body[:2, 0]
        fwd = fwd / (np.linalg.norm(fwd) + 1e-12)
        a, b = px(p0), px(p0 + 25.0 * fwd)
        cv2.circle(img, tuple(a), 5, col, -1, cv2.LINE_AA)
        cv2.arrowedLine(img, tuple(a), tuple(b), col, 2, cv2.LINE_AA, tipLength=0.3)
        cv2.putText(img, f"UAV {uav.uav_index}", (int(a[0]) + 7, int(a[1]) - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col,
                    1, cv2.LINE_AA)
    legend = ["BEV, north up; squares: +-102.4 m of each UAV",
              "green: seen by some camera, red: seen by none" if sample.visible is not None else
              "yellow: GT (no visibility table)"]
    for i, text in enumerate(legend):
        cv2.putText(img, text, (8, 18 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _WHITE, 1, cv2.LINE_AA)
    return img


def render_sample(sample: Sample, tile_width: int = 320) -> NDArray[np.uint8]:
    """The picture of one sample: U x 5 camera tiles with GT wireframes (green: visible in that
    camera, grey: not), and a BEV plot of boxes, UAVs, headings and ranges on the right."""
    rows = []
    for u, uav in enumerate(sample.uavs):
        rows.append(np.hstack([_tile(v, sample, u, c, tile_width) for c, v in enumerate(uav.cameras)]))
    mosaic = np.vstack(rows)
    bev = _bev_panel(sample, mosaic.shape[0])
    return np.hstack([mosaic, bev])


def _cmd_show(args: argparse.Namespace) -> int:
    import cv2

    datasets = _open_splits(args.root)
    order = [s for s in ("train", "val", "test") if s in datasets] if args.split == "all" else [args.split]
    if args.split != "all" and args.split not in datasets:
        raise CliError(f"{args.root} has no {args.split} split")
    entries = [(datasets[s], i) for s in order for i in range(len(datasets[s]))]
    if not 0 <= args.sample < len(entries):
        raise CliError(f"sample index {args.sample} out of range: {args.root} ({args.split}) has "
                       f"{len(entries)} samples")
    ds, i = entries[args.sample]
    if args.tile_width < 32:
        raise CliError("--tile-width must be at least 32")
    try:
        sample = ds[i]
        picture = render_sample(sample, args.tile_width)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), picture):
        raise CliError(f"cannot write {args.out} (is the extension .png?)")
    print(f"{args.out}: sample {sample.token} ({sample.scene_name} frame {sample.frame_index}, {ds.split}), "
          f"{len(sample.boxes_world)} boxes, {len(sample.uavs)} UAVs")
    return 0
