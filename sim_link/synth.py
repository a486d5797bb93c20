"""Synthetic UAV3D data two ways: generated to disk, or streamed in memory for training.

Both go through the same records (:func:`sim_link.uav3d.writer.frame_records`) and
the same sample assembly (:func:`lifcore.uav3d.reader.build_sample`), so a streamed
sample equals the one written and loaded back — boxes, cameras, poses, tokens,
visibility, and images (PNG is lossless).

    for sample in stream_samples(seed=0, scenes=range(10)):
        imgs = [cam.image() for cam in sample.uavs[0].cameras]   # rendered on demand

    generate_dataset("data/synth", scenes=10, n_frames=20, seed=0)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lifcore.uav3d import layout
from lifcore.uav3d.reader import TableIndex, build_sample
from lifcore.uav3d.records import CAMERA_NAMES, Sample
from sim_link.uav3d.writer import Uav3dWriter, frame_records, static_records, write_frame_images
from sim_link.world.synth_frame import SynthFrame, SynthUav

# scene_source(scene_index, seed, n_frames, image_size, config) -> the frames of one scene
SceneSource = Callable[..., Iterable[SynthFrame]]


def default_scene_source() -> SceneSource:
    """The synthetic world's ``generate_scene``; ImportError when the world is not in this build."""
    from sim_link.world.scene import generate_scene  # lazy: sim_link.world.scene imports cv2

    return generate_scene


def _scene_list(scenes: int | Iterable[int]) -> list[int]:
    if isinstance(scenes, int):
        if scenes < 0:
            raise ValueError(f"scenes must be >= 0, got {scenes}")
        return list(range(scenes))
    return [int(s) for s in scenes]


def _frames(source: SceneSource, scene: int, seed: int, n_frames: int, image_size: tuple[int, int],
            config: Any) -> Iterator[SynthFrame]:
    n = 0
    for frame in source(scene, seed, n_frames=n_frames, image_size=image_size, config=config):
        if frame.scene_index != scene:
            raise ValueError(f"scene source gave scene {frame.scene_index} when asked for scene {scene}")
        yield frame
        n += 1
        if n >= n_frames:  # bounded even if a source yields more than asked
            return


def _image_sources(uavs: tuple[SynthUav, ...]) -> dict[tuple[int, int], Callable[[], NDArray[np.uint8]]]:
    """Per-camera image functions that render each UAV once, on the first request."""
    out = {}
    for uav in uavs:
        render = lru_cache(maxsize=1)(uav.render)
        for c in range(len(CAMERA_NAMES)):
            out[(uav.uav_index, c)] = (lambda r=render, c=c: r()[c])
    return out


def sample_from_frame(frame: SynthFrame, seed: int) -> Sample:
    """The Sample a written-and-loaded frame gives, built in memory; images render lazily."""
    recs = frame_records(frame, seed)
    tables = {**recs.tables, **static_records(len(frame.uavs), frame.category_names)}
    tables["scene"] = []
    index = TableIndex(tables)
    (sample_rec,) = tables["sample"]
    return build_sample(index, sample_rec, layout.scene_name(frame.scene_index), frame.frame_index, root=None,
                        image_sources=_image_sources(frame.uavs))


def stream_samples(
    seed: int,
    scenes: int | Iterable[int],
    n_frames: int = 20,
    image_size: tuple[int, int] = (800, 450),
    config: Any = None,
    scene_source: SceneSource | None = None,
    split: str | None = None,
) -> Iterator[Sample]:
    """Samples of the synthetic world in memory, scene by scene (``scenes``: a count or indices).

    ``split`` ('train'/'val'/'test') keeps only the scenes of that split, as on disk.
    """
    source = scene_source or default_scene_source()
    for s in _scene_list(scenes):
        if split is not None and layout.split_of_scene(s) != split:
            continue
        for frame in _frames(source, s, seed, n_frames, image_size, config):
            yield sample_from_frame(frame, seed)


def _write_scene(job: tuple) -> list:
    """Worker: render one scene, write its PNGs, return its table records (for the parent's writer)."""
    out_dir, s, seed, n_frames, image_size, config, source, png_compression = job
    recs = []
    for frame in _frames(source, s, seed, n_frames, image_size, config):
        r = frame_records(frame, seed)
        write_frame_images(Path(out_dir), frame, r, None, png_compression)
        recs.append(r)
    return recs


def generate_dataset(
    out_dir: str | Path,
    scenes: int | Iterable[int],
    n_frames: int = 20,
    seed: int = 0,
    image_size: tuple[int, int] = (800, 450),
    config: Any = None,
    scene_source: SceneSource | None = None,
    progress: bool = True,
    workers: int = 1,
) -> dict[str, Any]:
    """Render and write a UAV3D-layout dataset; returns counts and timing (scenes/s, images/s).

    With ``workers`` > 1, scenes render in that many processes (each writes its own
    PNGs); the tables are still written by this process, in scene order, so the files
    are identical to a single-process run.
    """
    import multiprocessing as mp

    from tqdm import tqdm

    source = scene_source or default_scene_source()
    scene_list = _scene_list(scenes)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    writer = Uav3dWriter(out_dir, seed)
    try:
        with tqdm(total=len(scene_list) * n_frames, desc="synth frames", unit="frame", disable=not progress) as bar:
            if workers == 1 or len(scene_list) == 1:
                for s in scene_list:
                    for frame in _frames(source, s, seed, n_frames, image_size, config):
                        writer.add_frame(frame)
                        bar.update(1)
            else:
                jobs = [(out_dir, s, seed, n_frames, image_size, config, source, writer.png_compression)
                        for s in scene_list]
                # spawn, not fork: a fork of a process with threads (onnxruntime's, torch's, a station's) can
                # copy a lock another thread held, and the child then waits on it for ever (seen in the suite)
                with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
                    for recs in pool.imap(_write_scene, jobs):  # in scene order
                        for r in recs:
                            writer.add_written_frame(r)
                        bar.update(len(recs))
    except BaseException:
        writer.abort()  # no tables: a half set must not look complete
        raise
    counts = writer.close()
    dt = max(time.perf_counter() - t0, 1e-9)
    return {
        "out_dir": str(out_dir), "scenes": len(scene_list), "samples": writer.n_samples, "images": writer.n_images,
        "splits": counts, "seconds": dt, "scenes_per_s": len(scene_list) / dt, "images_per_s": writer.n_images / dt,
    }
