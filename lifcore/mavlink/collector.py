"""The parts of split frames, grouped per frame: the one part collector every receiver uses.

A sender's frame that does not fit one MAVLink packet travels as parts (``part_index`` of ``part_count``,
see :mod:`lifcore.mavlink.codec`), each usable alone. :class:`PartCollector` groups received parts by
:class:`FrameKey` (sender, capture time, frame counter, and a ``channel`` for receivers that keep several
kinds of frame per sender), knows when a frame is complete and when it is too old, and bounds its memory.
The edge inbox (:mod:`edge.inbox`) and the ground station (:mod:`gcs.station`) both use it.

Within a frame, parts are kept per *stream* (the message kind, e.g. ``"boxes_3d"`` and ``"centers_2d"`` of
one frame): each stream has its own part_count, fixed by its first part. A frame is complete when every
stream that arrived has all its parts.

It never raises on what it is handed: a part is kept, or dropped and counted in
:attr:`PartCollector.counters` under one reason (:data:`DROP_REASONS`):

* ``invalid`` -- not a :class:`FrameKey` of integers in range, an index not in ``[0, part_count)``, a
  part_count outside 1..255, a stream the collector was not built for, or a non-integer arrival time;
* ``inconsistent`` -- a part_count other than the one the stream's first part announced;
* ``duplicate`` -- that part of that stream is already held (the radio duplicates packets);
* ``stale`` -- captured more than ``max_age_us`` before its arrival;
* ``evicted`` -- parts of frames dropped by the memory bound (counted when dropped, so every part
  handed in is held, or counted exactly once).

Memory: at most ``max_frames`` frames, each at most 255 parts per stream of ``streams``. When a new frame
would exceed that, frames older than ``max_age_us`` are forgotten first, then the oldest frame (smallest
key) of the sender holding the most frames (ties: the larger sysid) is evicted, so one flooding sender
cannot push the others out. Times are µs: ``t_capture_us`` on the sender's (synchronised) clock, arrivals on
the receiver's.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Generic, NamedTuple, TypeVar

import numpy as np

P = TypeVar("P")

MAX_PART_COUNT = 255  # part_index and part_count are uint8 on the wire
UINT16_MAX = 2**16 - 1
UINT64_MAX = 2**64 - 1

ADDED, COMPLETED = "added", "completed"
KEPT = (ADDED, COMPLETED)  # outcomes of :meth:`PartCollector.add` that keep the part
DROP_REASONS = ("invalid", "inconsistent", "duplicate", "stale", "evicted")


class FrameKey(NamedTuple):
    """Which frame a part belongs to. Keys order by sender, then capture time, frame counter, channel."""

    sender_sysid: int
    t_capture_us: int
    frame_seq: int
    channel: str = ""  # one kind of frame per sender: ""; several (the inbox's answers and requests): a name


@dataclass
class CollectedFrame(Generic[P]):
    """The parts of one frame received so far."""

    key: FrameKey
    first_arrival_us: int
    last_arrival_us: int
    part_counts: dict[str, int] = field(default_factory=dict)  # stream -> part_count of its first part
    parts: dict[tuple[str, int], P] = field(default_factory=dict)  # (stream, part_index) -> part, arrival order

    @property
    def n_parts(self) -> int:
        return len(self.parts)

    @property
    def complete(self) -> bool:
        """Every stream that arrived has all its parts (so at least one part arrived)."""
        return len(self.parts) == sum(self.part_counts.values())

    @property
    def missing_parts(self) -> int:
        """Parts announced by the streams' part_count that have not arrived."""
        return sum(self.part_counts.values()) - len(self.parts)

    def parts_of(self, stream: str = "") -> list[P]:
        """The parts of one stream held, in part order (empty if none arrived)."""
        count = self.part_counts.get(stream, 0)
        return [self.parts[(stream, k)] for k in range(count) if (stream, k) in self.parts]


def _is_int(v: object) -> bool:
    return type(v) is int or (isinstance(v, int | np.integer) and not isinstance(v, bool))


def _is_uint(v: object, top: int) -> bool:
    return _is_int(v) and 0 <= int(v) <= top


def _checked_key(key: object) -> FrameKey | None:
    """``key`` with plain int fields if it is a FrameKey of integers in range, else None."""
    if not isinstance(key, FrameKey):
        return None
    sender, t, seq, channel = key
    if type(sender) is int and type(t) is int and type(seq) is int:  # the common case: plain ints, kept as they are
        ok = 0 <= sender <= 255 and 0 <= t <= UINT64_MAX and 0 <= seq <= UINT16_MAX and isinstance(channel, str)
        return key if ok else None
    if not (_is_uint(sender, 255) and _is_uint(t, UINT64_MAX) and _is_uint(seq, UINT16_MAX)
            and isinstance(channel, str)):
        return None
    return FrameKey(int(sender), int(t), int(seq), channel)  # numpy integers would hash alike but print differently


class PartCollector(Generic[P]):
    """Received parts grouped by :class:`FrameKey`; see the module docstring for what is kept and dropped.

    ``streams``: the stream names parts may carry; ``max_frames``: frames held at most (>= 1);
    ``max_age_us``: parts captured longer ago than that (relative to their arrival) are stale, and
    :meth:`prune` forgets such frames (None: no age limit).
    """

    def __init__(self, max_frames: int = 256, max_age_us: int | None = None, streams: tuple[str, ...] = ("",)) -> None:
        if max_frames < 1 or (max_age_us is not None and max_age_us < 0) or not streams:
            raise ValueError(f"max_frames must be >= 1, max_age_us >= 0 or None and streams not empty, got "
                             f"{max_frames}, {max_age_us}, {streams!r}")
        self.max_frames = int(max_frames)
        self.max_age_us = None if max_age_us is None else int(max_age_us)
        self.streams = frozenset(streams)
        self.counters: Counter[str] = Counter()  # dropped parts by reason (DROP_REASONS)
        self._by_sender: dict[int, dict[FrameKey, CollectedFrame[P]]] = {}
        self._complete: Counter[int] = Counter()  # sender -> its complete frames held
        self._n_frames = 0
        self._n_parts = 0

    def __len__(self) -> int:
        """Frames held (what ``max_frames`` bounds)."""
        return self._n_frames

    @property
    def n_parts(self) -> int:
        """Parts held, over all frames."""
        return self._n_parts

    def senders(self) -> list[int]:
        """Sysids with a frame held, ascending."""
        return sorted(self._by_sender)

    def frames(self, sender: int | None = None) -> list[CollectedFrame[P]]:
        """The frames held (of one sender, or of all), by key."""
        if sender is not None:
            return sorted(self._by_sender.get(sender, {}).values(), key=lambda f: f.key)
        return [f for s in self.senders() for f in self.frames(s)]

    def __iter__(self) -> Iterator[CollectedFrame[P]]:
        return iter(self.frames())

    def get(self, key: FrameKey) -> CollectedFrame[P] | None:
        return self._by_sender.get(key.sender_sysid, {}).get(key)

    def n_complete(self, sender: int) -> int:
        """Complete frames of ``sender`` held (O(1))."""
        return self._complete.get(sender, 0)

    # --- input ---------------------------------------------------------------------------------------------------

    def _drop(self, reason: str, n: int = 1) -> str:
        self.counters[reason] += n
        return reason

    def add(self, key: FrameKey, part: P, part_index: int, part_count: int, now_us: int, stream: str = "") -> str:
        """Take one part of frame ``key`` that arrived at ``now_us``. Never raises.

        Returns :data:`ADDED`, :data:`COMPLETED` (this part completed its frame) or the reason it was dropped
        (counted): one of :data:`DROP_REASONS`, ``evicted`` meaning its own new frame was the one the bound
        dropped.
        """
        k = _checked_key(key)
        if type(part_index) is int and type(part_count) is int and type(now_us) is int:  # plain: ranges only
            valid = 1 <= part_count <= MAX_PART_COUNT and 0 <= part_index < part_count
        else:
            valid = (_is_uint(part_count, MAX_PART_COUNT) and int(part_count) >= 1
                     and _is_uint(part_index, int(part_count) - 1) and _is_int(now_us))
        if k is None or not valid or not isinstance(stream, str) or stream not in self.streams:
            return self._drop("invalid")
        index, count, now = int(part_index), int(part_count), int(now_us)
        if self.max_age_us is not None and k.t_capture_us < now - self.max_age_us:
            return self._drop("stale")
        frames = self._by_sender.setdefault(k.sender_sysid, {})
        frame = frames.get(k)
        new = frame is None
        if frame is None:
            frame = CollectedFrame(k, now, now)
            frames[k] = frame
            self._n_frames += 1
            was_complete = False
        elif frame.part_counts.get(stream, count) != count:
            return self._drop("inconsistent")
        elif (stream, index) in frame.parts:
            return self._drop("duplicate")
        else:
            was_complete = frame.complete
            frame.first_arrival_us = min(frame.first_arrival_us, now)
            frame.last_arrival_us = max(frame.last_arrival_us, now)
        frame.part_counts.setdefault(stream, count)
        frame.parts[(stream, index)] = part
        self._n_parts += 1
        now_complete = frame.complete
        if now_complete != was_complete:
            self._complete[k.sender_sysid] += 1 if now_complete else -1
        if new and self._n_frames > self.max_frames and not self._bound(now, k):
            return "evicted"
        return COMPLETED if now_complete and not was_complete else ADDED

    def _remove(self, frame: CollectedFrame[P]) -> None:
        k = frame.key
        frames = self._by_sender[k.sender_sysid]
        del frames[k]
        if not frames:
            del self._by_sender[k.sender_sysid]
        if frame.complete:
            self._complete[k.sender_sysid] -= 1
            if not self._complete[k.sender_sysid]:
                del self._complete[k.sender_sysid]
        self._n_frames -= 1
        self._n_parts -= frame.n_parts

    def _bound(self, now_us: int, added: FrameKey) -> bool:
        """Enforce ``max_frames``: stale frames first, then the flooder's oldest; False if ``added`` went."""
        self.prune(now_us)
        kept = True
        while self._n_frames > self.max_frames:
            sender = max(self._by_sender, key=lambda s: (len(self._by_sender[s]), s))
            frame = self._by_sender[sender][min(self._by_sender[sender])]
            self._remove(frame)
            self._drop("evicted", frame.n_parts)
            kept = kept and frame.key != added
        return kept

    # --- output --------------------------------------------------------------------------------------------------

    def pop(self, key: FrameKey) -> CollectedFrame[P] | None:
        """Remove and return one frame (None if it is not held); not counted as a drop."""
        frame = self.get(key)
        if frame is not None:
            self._remove(frame)
        return frame

    def prune(self, now_us: int) -> int:
        """Forget frames captured more than ``max_age_us`` before ``now_us`` (not counted: they were used or
        had their chance); returns how many. Nothing is too old without ``max_age_us``."""
        if self.max_age_us is None:
            return 0
        oldest = int(now_us) - self.max_age_us
        old = [f for frames in self._by_sender.values() for f in frames.values() if f.key.t_capture_us < oldest]
        for f in old:
            self._remove(f)
        return len(old)
