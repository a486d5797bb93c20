"""Measure the synthetic world: generation speed and its collaboration statistics.

    python -m lif.world_measure --scenes 3 --seed 0 [--render] [--json out.json]

Statistics come from the world alone (GT boxes, the visibility rule, the UAV poses),
never from a model: peer-only / ego-visible / invisible shares of the (car, ego)
pairs, cars per ego range, car pixel sizes against distance. ``--render`` also
renders every image (the full cost of writing a dataset) and reports the time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def measure_scenes(scenes: list[int], seed: int, n_frames: int, image_size: tuple[int, int], render: bool) -> dict:
    """Generate the scenes, optionally render all images; pooled stats plus per-scene stats and timings."""
    from tqdm import tqdm

    from sim_link.world.scene import generate_scene
    from sim_link.world.visibility_stats import summarise_scene

    per_scene, all_frames, timings = [], [], []
    for s in tqdm(scenes, desc="scenes", unit="scene"):
        t0 = time.perf_counter()
        frames = []
        for fr in tqdm(generate_scene(s, seed, n_frames, image_size), total=n_frames, desc=f"scene {s}", leave=False):
            if render:
                for uav in fr.uavs:
                    uav.render()
            frames.append(fr)
        dt = time.perf_counter() - t0
        timings.append(dt)
        st = summarise_scene(frames)
        scalars = {k: v for k, v in st.items() if k != "px_vs_distance"}
        per_scene.append({"scene": s, "seconds": round(dt, 2), **scalars})
        all_frames += frames
    pooled = summarise_scene(all_frames)
    n_img = n_frames * len(all_frames[0].uavs) * 5 if render else 0
    return {
        "pooled": pooled,
        "per_scene": per_scene,
        "seconds_per_scene": float(np.mean(timings)),
        "images_per_scene": n_img,
        "image_size": list(image_size),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lif.world_measure", description=__doc__.split("\n")[0])
    p.add_argument("--scenes", type=int, default=3)
    p.add_argument("--first-scene", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--size", default="800x450", help="render size WxH (visibility is always native)")
    p.add_argument("--render", action="store_true", help="render all images too (timing of a full dataset write)")
    p.add_argument("--json", help="write the results here")
    a = p.parse_args(argv)
    try:
        w, h = (int(x) for x in a.size.lower().split("x"))
    except ValueError:
        p.error(f"--size must look like 800x450, got {a.size!r}")
    res = measure_scenes(list(range(a.first_scene, a.first_scene + a.scenes)), a.seed, a.frames, (w, h), a.render)
    pooled = res["pooled"]
    print(f"seconds per scene: {res['seconds_per_scene']:.1f} ({res['images_per_scene']} images at {w}x{h})")
    for k in ("peer_only_fraction", "ego_visible_fraction", "invisible_fraction", "mean_cars_per_ego_range", "n_pairs"):
        print(f"{k}: {pooled[k]:.3f}" if isinstance(pooled[k], float) else f"{k}: {pooled[k]}")
    for row in res["per_scene"]:
        print(f"  scene {row['scene']}: peer-only {row['peer_only_fraction']:.3f}, ego-visible "
              f"{row['ego_visible_fraction']:.3f}, invisible {row['invisible_fraction']:.3f}, "
              f"cars/ego {row['mean_cars_per_ego_range']:.1f}, {row['seconds']} s")
    print("distance (m)   n   median visible px @800x450   median length px @800x450 / @400x225")
    for r in pooled["px_vs_distance"]:
        lo, hi = r["distance_m"]
        print(f"  {lo:>3}-{hi:<3} {r['n']:>6}   {r['median_visible_px_native']:>8.0f}   "
              f"{r['median_length_px_native']:>6.1f} / {r['median_length_px_native'] / 2:.1f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
