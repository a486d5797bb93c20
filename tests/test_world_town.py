"""The procedural town is a pure function of its seed: pinned digests of two towns.

``build_town`` draws every random number of a town in one fixed order; splitting it into steps, or any
other change that moves a draw, changes these digests. If a change is meant to change the towns, regenerate
the pins with ``python tests/test_world_town.py`` and say in the commit why the towns changed (every
synthetic dataset, the training stream and the README's numbers change with them).
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

from sim_link.world.scene import WorldConfig
from sim_link.world.town import build_town

# seed -> sha256 of its town (see town_digest); the same before and after build_town became named steps
PINNED = {
    0: "0e7475bee3d15041dfc518fb01eaac409e7febc949dc9c1a044302d5a99065dc",
    5: "8647b6f8958cbca672f9e626eac2b97c0d135b6341ba72e910cda17013f525c1",
}
PATH_X = {0: (-40.0, 60.0), 5: (-35.0, 75.0)}


def town_digest(seed: int) -> str:
    """sha256 of every field of the town of ``seed`` (arrays rounded to 1e-9, so a last-bit difference of a
    platform's cos/sin does not count) and of the generator's next draw (the draws after the town)."""
    rng = np.random.default_rng(seed)
    town = build_town(rng, WorldConfig(), PATH_X[seed], 40, 0.5)
    h = hashlib.sha256()

    def feed(x: object) -> None:
        if isinstance(x, np.ndarray):
            h.update(str(x.shape).encode())
            h.update(np.round(np.asarray(x, np.float64), 9).tobytes())
        elif isinstance(x, list | tuple):
            h.update(b"[%d" % len(x))
            for v in x:
                feed(v)
        elif dataclasses.is_dataclass(x):
            for f in dataclasses.fields(x):
                feed(getattr(x, f.name))
        else:
            h.update(repr(round(x, 9) if isinstance(x, float) else x).encode())

    feed(town)
    feed(rng.random())
    return h.hexdigest()


def test_towns_are_those_of_their_seeds():
    assert {seed: town_digest(seed) for seed in PINNED} == PINNED


if __name__ == "__main__":
    for seed in PINNED:
        print(f"    {seed}: \"{town_digest(seed)}\",")
