"""The procedural town is a pure function of its seed: pinned summaries of two towns.

``build_town`` draws every random number of a town in one fixed order; splitting it into steps, or any
other change that moves a draw, changes these summaries. Each field's numbers are summarised by sums compared
with a relative tolerance of 1e-9 (a last-bit difference of a platform's cos/sin does not count, any moved
draw does); its integers, strings and shapes are hashed exactly. If a change is meant to change the towns,
regenerate the pins with ``python tests/test_world_town.py`` and say in the commit why the towns changed
(every synthetic dataset, the training stream and the README's numbers change with them).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from sim_link.world.scene import WorldConfig
from sim_link.world.town import build_town

PINS = Path(__file__).resolve().parent / "golden" / "town_summaries.json"
PATH_X = {0: (-40.0, 60.0), 5: (-35.0, 75.0)}


def _feed(x: object, floats: list[np.ndarray], exact: hashlib._Hash) -> None:
    """Float numbers of ``x`` into ``floats`` (traversal order); everything else, and shapes, into ``exact``."""
    if isinstance(x, np.ndarray) and x.dtype.kind == "f":
        exact.update(str(x.shape).encode())
        floats.append(np.asarray(x, np.float64).ravel())
    elif isinstance(x, np.ndarray):
        exact.update(str(x.shape).encode() + np.ascontiguousarray(x).tobytes())
    elif isinstance(x, list | tuple):
        exact.update(b"[%d" % len(x))
        for v in x:
            _feed(v, floats, exact)
    elif dataclasses.is_dataclass(x):
        for g in dataclasses.fields(x):
            _feed(getattr(x, g.name), floats, exact)
    elif isinstance(x, float):
        floats.append(np.array([x]))
    else:
        exact.update(repr(x).encode())


def town_summary(seed: int) -> dict:
    """Per field of the town of ``seed``: its numbers in traversal order summarised as [count, sum, sum of
    squares, index-weighted mean] (a moved draw or a reordering changes them), and the sha256 of its
    integers, strings and shapes (exact); then the generator's next draw (the draws after the town)."""
    rng = np.random.default_rng(seed)
    town = build_town(rng, WorldConfig(), PATH_X[seed], 40, 0.5)
    out: dict = {}
    for f in dataclasses.fields(town):
        floats: list[np.ndarray] = []
        exact = hashlib.sha256()
        _feed(getattr(town, f.name), floats, exact)
        a = np.concatenate(floats) if floats else np.zeros(0)
        i = np.arange(len(a), dtype=np.float64)
        out[f.name] = [len(a), float(a.sum()), float((a * a).sum()), float((a * i).sum() / max(1, len(a))),
                       exact.hexdigest()]
    out["next_draw"] = float(rng.random())
    return out


def _close(got: object, want: object) -> bool:
    if isinstance(want, float):
        return isinstance(got, float) and got == pytest.approx(want, rel=1e-9, abs=1e-9)
    if isinstance(want, list):
        return isinstance(got, list) and len(got) == len(want) and all(map(_close, got, want))
    return got == want


def test_towns_are_those_of_their_seeds():
    pins = json.loads(PINS.read_text())
    for seed in PATH_X:
        got = json.loads(json.dumps(town_summary(seed)))  # the same float/list types as the file
        want = pins[str(seed)]
        assert sorted(got) == sorted(want), f"seed {seed}: the town has other fields"
        bad = [k for k in want if not _close(got[k], want[k])]
        assert not bad, f"seed {seed}: the town changed in {bad}"


if __name__ == "__main__":
    PINS.write_text(json.dumps({str(s): town_summary(s) for s in PATH_X}) + "\n")
    print(f"wrote {PINS}")
