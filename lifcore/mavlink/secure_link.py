"""MAVLink 2 signed links that close pymavlink's two signing gaps (DESIGN §6).

Every frame is checked here, from its raw bytes, *before* pymavlink parses it:

1. split the bytes into frames (:class:`FrameSplitter`); junk and truncation -> ``malformed``;
2. MAVLink 1 frames and MAVLink 2 frames without the signed flag -> ``unsigned``;
3. a known message id whose CRC (with CRC_EXTRA) fails -> ``crc`` (radio corruption, told
   apart from an attack);
4. HMAC: SHA-256(key + header + payload + CRC + link_id + timestamp), first 6 bytes;
   a mismatch -> ``bad_signature``. Nothing is stored for such a frame, so a forged frame
   with a future timestamp cannot lock out the genuine sender (pymavlink gap b);
5. timestamp: must increase per (link_id, sysid, compid) stream; a new stream is accepted
   if at most 60 s behind our timestamp -> else ``replay``. The per-stream marks survive a
   restart where the owner persists them (:meth:`FrameVerifier.restore_streams`; the edge
   node's state file, the ground station's store): a stream seen before the restart gets no
   new-stream window again, so frames captured before it are ``replay``;
6. an authentic frame whose id our dialect does not know -> ``unknown_id`` (pymavlink
   would return it as ``UNKNOWN_<id>`` with no signature check at all: gap a);
7. only then does pymavlink decode it (with its own signing off: the check was ours).

Steps 4 and 5 run in the other order: a frame at or before its stream's mark is refused without an HMAC (a
cheap ``replay``), and the mark moves only after the HMAC matched. :meth:`SecureLink.accept_datagram` (the
ground station's path) puts cheaper checks in front: the datagram's first bytes (magic, length, signed flag:
junk and unsigned frames cost a few byte reads) and a per-source budget (:mod:`lifcore.mavlink.admission`),
and counts one reject per datagram.

Keys are 32 bytes in a file only the owner may read (:func:`load_key`,
:func:`generate_key_file`). The sending timestamp (10 µs units since 2015-01-01) is
persisted by :class:`TimestampStore` *ahead* of use, so a restart or a crash never
sends a timestamp the receivers have already seen, even on a computer whose clock
restarts from an old value. The same file keeps the receiver's per-stream marks
(written every :data:`STREAMS_SAVE_PERIOD_S` of traffic and on close).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

from lifcore.errors import LifError
from lifcore.mavlink.admission import Source, SourceBudgets
from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.transport import Transport, open_transport

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CRC_LEN = 2
SIGNATURE_BLOCK_LEN = 13  # link_id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01
KEY_LEN = 32
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
TIMESTAMP_UNITS_PER_S = 100_000  # 10 µs units
NEW_STREAM_WINDOW = 60 * TIMESTAMP_UNITS_PER_S  # a new stream may be at most 60 s behind
MAX_TIMESTAMP = (1 << 48) - 1  # the signature block carries 6 bytes of timestamp
STATE_FILE_VERSION = 1
STREAMS_SAVE_PERIOD_S = 1.0  # a link with a state file writes its receive marks at most this often (and on close)

Stream = tuple[int, int, int]  # (link_id, sysid, compid): what MAVLink keeps one timestamp for

# over_budget: a datagram dropped unchecked because its source had spent its budget (lifcore.mavlink.admission)
REJECT_REASONS: tuple[str, ...] = ("unsigned", "bad_signature", "replay", "unknown_id", "crc", "malformed",
                                   "over_budget")


class KeyFileError(LifError, ValueError):
    """A signing key file is missing, malformed or readable by others."""


class StateFileError(LifError, ValueError):
    """A signing state file (:class:`TimestampStore`) cannot be read or is corrupt: ``detail`` says what, ``fix``
    what to do."""

    def __init__(self, detail: str, fix: str) -> None:
        super().__init__(f"{detail}; {fix}")
        self.detail = detail
        self.fix = fix


# --- keys ------------------------------------------------------------------------


def generate_key_file(path: str | os.PathLike[str], overwrite: bool = False) -> bytes:
    """Write a fresh random 32-byte key to ``path`` with mode 0600 and return it.

    Refuses to replace an existing file unless ``overwrite``; the file is created with
    0600 from the start (never world-readable, not even for an instant).
    """
    p = Path(path)
    key = secrets.token_bytes(KEY_LEN)
    if p.exists() and not overwrite:
        raise FileExistsError(f"key file {p} exists; pass overwrite=True to replace it")
    tmp = p.with_name(p.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # O_CREAT's mode is filtered by the umask; be explicit
        os.write(fd, key.hex().encode() + b"\n")
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, p)
    return key


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte key: 64 hex characters (as :func:`generate_key_file` writes) or 32 raw bytes.

    Raises KeyFileError if the file is missing, has another size, or if group or others
    may read or write it (fix with ``chmod 600 FILE``).
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise KeyFileError(f"signing key file {p} does not exist (create one with `lif mavlink keygen {p}`)") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"signing key file {p} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(
            f"signing key file {p} has mode {stat.S_IMODE(st.st_mode):04o}: group/others may access it; "
            f"run `chmod 600 {p}`"
        )
    data = p.read_bytes()
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise KeyFileError(f"signing key file {p}: expected 64 hex characters or 32 raw bytes, got {len(data)} bytes")


# --- timestamps --------------------------------------------------------------------


def signing_timestamp_from_unix(unix_s: float) -> int:
    """MAVLink signing timestamp (10 µs units since 2015-01-01 UTC) for a Unix time in seconds."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S))


class TimestampStore:
    """A link's signing state in one small file: the sending timestamp, persisted ahead of use, and the
    receiver's per-stream high-water marks.

    :meth:`reserve_through` is called before a timestamp is used; it writes a value
    ``reserve_units`` ahead, so the file is written rarely and a restart resumes beyond anything
    already sent. :meth:`save_streams` records the last timestamp accepted per (link_id, sysid,
    compid) stream, which :class:`SecureLink` restores at start so that replays of frames from
    before a restart are rejected.

    The file is JSON ``{"version": 1, "send_timestamp": N, "streams": [[link_id, sysid, compid, T], ...]}``
    (timestamps in 10 µs units since 2015-01-01); a bare integer (the format before streams were
    kept) reads as the sending timestamp. Writes are atomic (temporary file, fsync, rename) and
    merge with the file (per value the larger wins), so two links sharing one file (a node's radio
    and GCS links) never lower each other's values.
    """

    def __init__(self, path: str | os.PathLike[str], reserve_units: int = 10 * TIMESTAMP_UNITS_PER_S) -> None:
        self.path = Path(path)
        self.reserve_units = int(reserve_units)
        self._reserved, self._streams = self._read()

    def _corrupt(self, why: str) -> StateFileError:
        return StateFileError(f"signing state file {self.path} is corrupt: {why}",
                              "restore it, or delete it to start afresh (sending then falls back to the clock, "
                              "receiving to MAVLink's 60 s window for streams it does not know)")

    def _read(self) -> tuple[int, dict[Stream, int]]:
        """(sending timestamp, per-stream marks) in the file; (0, {}) when there is none yet."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return 0, {}
        except (OSError, UnicodeDecodeError) as exc:
            raise StateFileError(f"signing state file {self.path} cannot be read: {exc}",
                                 "give the user the node runs as read and write access to it") from None
        try:
            data = json.loads(text)
        except ValueError:
            raise self._corrupt(f"neither JSON nor an integer: {text[:40]!r}") from None
        if type(data) is int:  # the older format: the sending timestamp alone (type(): a bool is not one)
            send, entries = data, []
        elif isinstance(data, dict) and data.get("version") == STATE_FILE_VERSION:
            send, entries = data.get("send_timestamp", 0), data.get("streams", [])
        else:
            raise self._corrupt(f"expected a version {STATE_FILE_VERSION} object, got {text[:40]!r}")
        if type(send) is not int or not 0 <= send <= MAX_TIMESTAMP:
            what = "a negative value" if type(send) is int and send < 0 else "a bad sending timestamp"
            raise self._corrupt(f"it holds {what} {send!r}")
        if not isinstance(entries, list):
            raise self._corrupt(f"streams must be a list, got {type(entries).__name__}")
        streams: dict[Stream, int] = {}
        for e in entries:
            if not (isinstance(e, list) and len(e) == 4 and all(type(v) is int for v in e)
                    and all(0 <= v <= 255 for v in e[:3]) and 0 <= e[3] <= MAX_TIMESTAMP):
                raise self._corrupt(f"bad stream entry {e!r} (want [link_id, sysid, compid, timestamp])")
            stream = (e[0], e[1], e[2])
            streams[stream] = max(e[3], streams.get(stream, 0))
        return send, streams

    def load(self) -> int:
        """The persisted sending timestamp, 0 when there is no file yet; StateFileError names a corrupt file."""
        return self._read()[0]

    def load_streams(self) -> dict[Stream, int]:
        """The persisted receive marks per stream ({} when there is no file yet)."""
        return self._read()[1]

    @property
    def reserved(self) -> int:
        return self._reserved

    @property
    def streams(self) -> dict[Stream, int]:
        """The receive marks loaded at start and saved since (a copy)."""
        return dict(self._streams)

    def reserve_through(self, timestamp: int) -> None:
        """Make sure the file holds a value > ``timestamp`` before that timestamp goes out."""
        if timestamp < self._reserved:
            return
        value = timestamp + self.reserve_units
        self._write(value)
        self._reserved = value  # only once it is on disk: a failed write is retried by the next send

    def save_streams(self, marks: Mapping[Stream, int]) -> None:
        """Record receive marks (per stream the larger of the file's and these is kept); one fsynced write."""
        for stream, ts in marks.items():
            if ts > self._streams.get(stream, -1):
                self._streams[stream] = int(ts)
        self._write(self._reserved)

    def _write(self, reserved: int) -> None:
        try:
            send, streams = self._read()
        except StateFileError:  # ours in memory holds at least what was loaded: write it over
            send, streams = 0, {}
        for stream, ts in self._streams.items():
            if ts > streams.get(stream, -1):
                streams[stream] = ts
        self._streams = streams
        text = json.dumps({"version": STATE_FILE_VERSION, "send_timestamp": max(send, reserved),
                           "streams": [[*k, v] for k, v in sorted(streams.items())]}, separators=(",", ":"))
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, text.encode() + b"\n")
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, self.path)


# --- frames --------------------------------------------------------------------------


def frame_length(buf: bytes | bytearray, start: int = 0) -> int | None:
    """Total length of the frame that starts at ``buf[start]`` (a magic byte), None if the header is incomplete."""
    magic = buf[start]
    if magic == MAGIC_V2:
        if len(buf) - start < 3:
            return None
        signed = bool(buf[start + 2] & IFLAG_SIGNED)
        return HEADER_LEN_V2 + buf[start + 1] + CRC_LEN + (SIGNATURE_BLOCK_LEN if signed else 0)
    if magic == MAGIC_V1:
        if len(buf) - start < 2:
            return None
        return HEADER_LEN_V1 + buf[start + 1] + CRC_LEN
    raise ValueError(f"byte 0x{magic:02x} is not a MAVLink magic byte")


class FrameSplitter:
    """Cuts a byte stream (or a sequence of datagrams) into whole MAVLink frames.

    Bytes that cannot start a frame are skipped; each skipped run and each truncated
    datagram counts one ``malformed``. For a stream, an incomplete frame waits for more
    bytes (bounded by ``max_buffer``).
    """

    def __init__(self, datagram: bool = True, max_buffer: int = 1 << 16) -> None:
        self.datagram = datagram
        self.max_buffer = max_buffer
        self.malformed = 0
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """The complete frames in ``data`` (plus what was left over from before, for a stream)."""
        buf = self._buf + data if not self.datagram else bytearray(data)
        frames: list[bytes] = []
        i, n = 0, len(buf)
        in_junk = False
        while i < n:  # every pass advances i by >= 1
            if buf[i] not in (MAGIC_V1, MAGIC_V2):
                if not in_junk:
                    self.malformed += 1
                    in_junk = True
                i += 1
                continue
            in_junk = False
            length = frame_length(buf, i)
            if length is None or i + length > n:
                break
            frames.append(bytes(buf[i : i + length]))
            i += length
        rest = buf[i:]
        if self.datagram:
            if rest:
                self.malformed += 1
            self._buf = bytearray()
        else:
            if len(rest) > self.max_buffer:
                self.malformed += 1
                rest = bytearray()
            self._buf = bytearray(rest)
        return frames


def first_frame_check(data: bytes, start: int = 0, accept_unsigned_ids: frozenset[int] = frozenset()
                      ) -> tuple[int, str | None]:
    """(length, None) of the frame at ``data[start]`` if its first bytes can be a frame we accept, else (0, reason).

    The cheap test before any HMAC or parse: a magic byte, a header that fits, a length that fits the rest of the
    datagram (``malformed`` otherwise), and the signed flag (``unsigned`` without it, unless the id is one of
    ``accept_unsigned_ids``). A handful of byte reads: a flood of junk or unsigned frames costs this much each.
    """
    n = len(data) - start
    magic = data[start] if n > 0 else -1
    if magic == MAGIC_V2:
        if n < HEADER_LEN_V2 + CRC_LEN:
            return 0, "malformed"
        signed = data[start + 2] & IFLAG_SIGNED
        length = HEADER_LEN_V2 + data[start + 1] + CRC_LEN + (SIGNATURE_BLOCK_LEN if signed else 0)
        if length > n:
            return 0, "malformed"
        if not signed and (data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16) not in accept_unsigned_ids:
            return 0, "unsigned"
        return length, None
    if magic == MAGIC_V1:
        if n < HEADER_LEN_V1 + CRC_LEN or HEADER_LEN_V1 + data[start + 1] + CRC_LEN > n:
            return 0, "malformed"
        if data[start + 5] not in accept_unsigned_ids:
            return 0, "unsigned"
        return HEADER_LEN_V1 + data[start + 1] + CRC_LEN, None
    return 0, "malformed"


def frame_signature(key: bytes, signed_part: bytes | bytearray) -> bytes:
    """The 6-byte MAVLink 2 signature of a frame: SHA-256(key + header..CRC + link_id + timestamp)[:6]."""
    return hashlib.sha256(bytes(key) + bytes(signed_part)).digest()[:6]


def sign_frame(key: bytes, unsigned_frame: bytes, link_id: int, timestamp: int) -> bytes:
    """Append link_id, timestamp and signature to a MAVLink 2 frame packed with the signed flag set.

    The flag is inside the CRC, so it must be set before the CRC is computed; pymavlink
    packs that way. Used to craft frames in tests and to check against pymavlink.
    """
    if unsigned_frame[0] != MAGIC_V2 or not unsigned_frame[2] & IFLAG_SIGNED:
        raise ValueError("sign_frame needs a MAVLink 2 frame packed with the signed flag set")
    body = bytes(unsigned_frame) + struct.pack("<BQ", link_id, timestamp)[:7]
    return body + frame_signature(key, body)


class FrameVerifier:
    """The receive-side checks of one link (pure: no sockets), with reject counters.

    ``verify(frame)`` returns the reason a frame is rejected, or None if it is accepted;
    ``dialect`` is a generated pymavlink module (``mavlink_map``, ``x25crc``).
    """

    def __init__(
        self,
        key: bytes,
        dialect: ModuleType,
        timestamp_ref: Callable[[], int],
        accept_unsigned_ids: Iterable[int] = (),
    ) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
        self.key = bytes(key)
        # SHA-256 with the key already absorbed: each frame's check copies it (hashlib's .copy()) instead of hashing
        # key + frame from scratch (the signature is SHA-256(key + frame)[:6], not an HMAC construction)
        self._keyed = hashlib.sha256(self.key)
        self.dialect = dialect
        # per known message id its CRC_EXTRA as the byte the CRC ends with (read once: a dict hit per frame)
        self._crc_extra: dict[int, bytes] = {i: bytes((c.crc_extra,)) for i, c in dialect.mavlink_map.items()}
        self._x25crc = dialect.x25crc
        self.timestamp_ref = timestamp_ref
        self.accept_unsigned_ids = frozenset(accept_unsigned_ids)
        self.stream_timestamps: dict[Stream, int] = {}
        self._unsaved: set[Stream] = set()  # streams whose mark moved since the owner last persisted them
        self.max_accepted_timestamp = 0
        self.counters: dict[str, int] = {"accepted": 0, **{r: 0 for r in REJECT_REASONS}}

    def _crc_ok(self, frame: bytes, sig_len: int, msg_id: int) -> bool:
        end = len(frame) - sig_len - CRC_LEN
        return self._x25crc(frame[1:end] + self._crc_extra[msg_id]).crc == frame[end] | frame[end + 1] << 8

    def verify(self, frame: bytes) -> str | None:
        """None if the frame is accepted, else the reject reason (counted)."""
        reason = self.check(frame)
        self.counters["accepted" if reason is None else reason] += 1
        return reason

    def check(self, frame: bytes) -> str | None:
        """:meth:`verify` without counting (a caller that counts per datagram, not per frame)."""
        n = len(frame)
        if n < HEADER_LEN_V1 + CRC_LEN:
            return "malformed"
        known = self._crc_extra
        magic = frame[0]
        if magic == MAGIC_V1:
            msg_id = frame[5]
            if msg_id in self.accept_unsigned_ids and msg_id in known and self._crc_ok(frame, 0, msg_id):
                return None
            return "unsigned"
        if magic != MAGIC_V2 or n < HEADER_LEN_V2 + CRC_LEN:
            return "malformed"
        signed = frame[2] & IFLAG_SIGNED
        sig_len = SIGNATURE_BLOCK_LEN if signed else 0
        if n != HEADER_LEN_V2 + frame[1] + CRC_LEN + sig_len:
            return "malformed"
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        is_known = msg_id in known
        if is_known and not self._crc_ok(frame, sig_len, msg_id):
            return "crc"
        if not signed:
            if is_known and msg_id in self.accept_unsigned_ids:
                return None
            return "unsigned"
        # the stream's mark is only read here (a replay needs no HMAC to be refused) ...
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                return "replay"
        elif timestamp + NEW_STREAM_WINDOW < max(self.timestamp_ref(), self.max_accepted_timestamp):
            return "replay"
        # ... and moved only once the HMAC matched (closes pymavlink gap b)
        h = self._keyed.copy()
        h.update(memoryview(frame)[:-6])
        if not hmac.compare_digest(h.digest()[:6], frame[-6:]):
            return "bad_signature"
        self.stream_timestamps[stream] = timestamp
        self._unsaved.add(stream)
        if timestamp > self.max_accepted_timestamp:
            self.max_accepted_timestamp = timestamp
        if not is_known:  # authentic, but we cannot decode it (closes pymavlink gap a)
            return "unknown_id"
        return None

    # --- persistence: the owner keeps the marks across restarts (MAVLink: per (link id, sysid, compid) stream)

    def restore_streams(self, marks: Mapping[Stream, int]) -> None:
        """Resume the streams of an earlier run: a frame at or before its stream's mark is a ``replay``, and
        those streams get no new-stream window. Per stream the larger of ours and ``marks`` is kept."""
        for stream, ts in marks.items():
            if ts > self.stream_timestamps.get(stream, -1):
                self.stream_timestamps[stream] = ts
            self.max_accepted_timestamp = max(self.max_accepted_timestamp, ts)

    @property
    def has_unsaved(self) -> bool:
        """Whether a mark moved since :meth:`mark_saved` (cheap: checked per datagram)."""
        return bool(self._unsaved)

    def unsaved_streams(self) -> dict[Stream, int]:
        """The marks that moved since :meth:`mark_saved` (what a persister must write; a copy)."""
        return {s: self.stream_timestamps[s] for s in self._unsaved}

    def mark_saved(self, saved: Mapping[Stream, int]) -> None:
        """Note that ``saved`` is durable; a stream that moved on since stays unsaved."""
        for s, ts in saved.items():
            if self.stream_timestamps.get(s) == ts:
                self._unsaved.discard(s)


def default_dialect() -> ModuleType:
    """The LIF dialect (common.xml + LIF messages) from :mod:`lifcore.mavlink.bindings`."""
    return mavlink_module()


class _SendSink:
    """The ``file`` pymavlink writes packed frames to: forwards them to the transport."""

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self.bytes_sent = 0

    def write(self, data: bytes) -> None:
        if self.transport.send(bytes(data)):
            self.bytes_sent += len(data)


class SecureLink:
    """One signed MAVLink 2 link over one transport: its own parser, key, link_id and counters.

    ``send(msg)`` signs and sends a message built with :attr:`mav` (``link.mav.heartbeat_encode(...)``);
    ``recv(timeout_s)`` returns the accepted messages of whatever arrives until the first
    accepted one or the timeout. Rejects are counted in :meth:`counters` by reason.
    """

    def __init__(
        self,
        transport: Transport,
        key: bytes,
        link_id: int,
        srcsystem: int,
        srccomponent: int,
        dialect: ModuleType | None = None,
        timestamp_store: TimestampStore | None = None,
        clock: Callable[[], float] = time.time,
        accept_unsigned_ids: Iterable[int] = (),
    ) -> None:
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be in 0..255, got {link_id}")
        self.transport = transport
        self.dialect = dialect if dialect is not None else default_dialect()
        self.link_id = link_id
        self.clock = clock
        self.timestamp_store = timestamp_store
        self._sink = _SendSink(transport)
        self.mav: Any = self.dialect.MAVLink(self._sink, srcsystem, srccomponent)
        self.mav.signing.secret_key = bytes(key)
        self.mav.signing.link_id = link_id
        self.mav.signing.sign_outgoing = True
        start = signing_timestamp_from_unix(clock())
        if timestamp_store is not None:
            start = max(start, timestamp_store.reserved)
        self.mav.signing.timestamp = start
        # the decoder never sees our key: every signature was checked by the verifier
        self._decoder: Any = self.dialect.MAVLink(None, 0, 0)
        self.verifier = FrameVerifier(key, self.dialect, self._timestamp_ref, accept_unsigned_ids)
        if timestamp_store is not None:  # replays of what the last run accepted stay replays
            self.verifier.restore_streams(timestamp_store.streams)
        self.splitter = FrameSplitter(datagram=transport.is_datagram)
        self.bytes_received = 0
        self.decode_errors = 0
        self.state_save_errors = 0
        self._next_streams_save = 0.0

    @classmethod
    def open(
        cls,
        url: str,
        key_file: str | os.PathLike[str],
        link_id: int,
        srcsystem: int,
        srccomponent: int,
        state_file: str | os.PathLike[str] | None = None,
        **kwargs: Any,
    ) -> SecureLink:
        """Open ``url`` (see :mod:`lifcore.mavlink.transport`) with the key in ``key_file``."""
        key = load_key(key_file)
        store = TimestampStore(state_file) if state_file is not None else None
        return cls(open_transport(url), key, link_id, srcsystem, srccomponent, timestamp_store=store, **kwargs)

    def _timestamp_ref(self) -> int:
        return max(self.mav.signing.timestamp, signing_timestamp_from_unix(self.clock()))

    def send(self, msg: Any) -> None:
        """Sign and send one message (the timestamp is persisted ahead first)."""
        signing = self.mav.signing
        # the link timestamp never lags the clock or what we accepted (MAVLink spec)
        signing.timestamp = max(signing.timestamp, signing_timestamp_from_unix(self.clock()),
                                self.verifier.max_accepted_timestamp)
        if self.timestamp_store is not None:
            self.timestamp_store.reserve_through(signing.timestamp)
        self.mav.send(msg)

    def accept_frames(self, data: bytes) -> list[Any]:
        """Check and decode the frames in one chunk of received bytes; returns the accepted messages."""
        self.bytes_received += len(data)
        out = []
        for frame in self.splitter.feed(data):
            if self.verifier.verify(frame) is not None:
                continue
            try:
                msg = self._decoder.decode(bytearray(frame))
            except Exception:  # a malformed packet must never crash the node
                self.decode_errors += 1
                self.verifier.counters["malformed"] += 1
                self.verifier.counters["accepted"] -= 1
                continue
            if frame[0] == MAGIC_V2 and frame[2] & IFLAG_SIGNED:
                msg._signed = True
                msg._link_id = frame[-13]
            out.append(msg)
        if self.timestamp_store is not None and self.verifier.has_unsaved:
            self.save_streams()
        return out

    def accept_datagram(self, data: bytes, source: Source | None = None, budgets: SourceBudgets | None = None
                        ) -> list[Any]:
        """Check and decode one whole datagram from ``source`` (host, port); returns the accepted messages.

        Unlike :meth:`accept_frames` (a byte stream, or a datagram scanned for frames), a datagram must be whole
        frames back to back from its first byte, and it is counted once: ``accepted`` counts its accepted frames,
        and a datagram that fails counts ONE reject, the reason of its first failing frame (the frames after that
        one are not looked at; those before it stay accepted). In order, cheapest first:

        1. :func:`first_frame_check` (magic, length, signed flag): junk and unsigned frames stop here;
        2. ``budgets`` (:class:`~lifcore.mavlink.admission.SourceBudgets`): one token of ``source``'s per frame
           to check, else ``over_budget``;
        3. :meth:`FrameVerifier.check` (CRC, stream mark, HMAC), then pymavlink's parse.

        A source with an accepted frame is marked verified in ``budgets`` and becomes the peer a ``udpin``
        transport replies to (:meth:`~lifcore.mavlink.transport.UdpTransport.reply_to`); nothing else moves it.
        """
        out: list[Any] = []
        self._accept_one(data, source, budgets, frozenset(), out, [])
        self._save_streams_if_moved()
        return [m for m, _ in out]

    def accept_datagrams(self, batch: Iterable[tuple[bytes, Source | None]], budgets: SourceBudgets | None = None,
                         raw_ids: frozenset[int] = frozenset()
                         ) -> tuple[list[tuple[Any, Source | None]], list[tuple[bytes, Source | None]]]:
        """:meth:`accept_datagram` for a batch of (datagram, source) pairs (what one ``recv_batch`` read), checked
        and counted exactly as one call per datagram would; -> (parsed messages, raw frames), each with its source,
        in arrival order. A frame whose message id is in ``raw_ids`` comes back as its verified bytes, not parsed
        (the caller decodes those a batch at a time: :func:`lifcore.mavlink.codec.decode_box_frames`)."""
        msgs: list[tuple[Any, Source | None]] = []
        raw: list[tuple[bytes, Source | None]] = []
        for data, source in batch:
            self._accept_one(data, source, budgets, raw_ids, msgs, raw)
        self._save_streams_if_moved()
        return msgs, raw

    def _accept_one(self, data: bytes, source: Source | None, budgets: SourceBudgets | None, raw_ids: frozenset[int],
                    msgs: list[tuple[Any, Source | None]], raw: list[tuple[bytes, Source | None]]) -> None:
        """One datagram of :meth:`accept_datagram` (its docstring): accepted frames appended to ``msgs`` (parsed)
        or ``raw`` (bytes, for an id in ``raw_ids``)."""
        self.bytes_received += len(data)
        counters = self.verifier.counters
        unsigned_ok = self.verifier.accept_unsigned_ids
        length, reason = first_frame_check(data, 0, unsigned_ok)
        if reason is not None:
            counters[reason] += 1
            return
        n_accepted = 0
        start, n = 0, len(data)
        while True:  # every pass consumes one frame (length >= 8) or ends: bounded by len(data)
            if budgets is not None and source is not None and not budgets.take(source):
                reason = "over_budget"
                break
            frame = data if length == n else data[start:start + length]
            reason = self.verifier.check(frame)
            if reason is not None:
                break
            if frame[0] == MAGIC_V2 and (frame[7] | frame[8] << 8 | frame[9] << 16) in raw_ids:
                raw.append((frame, source))
            else:
                try:
                    msg = self._decoder.decode(bytearray(frame))
                except Exception:  # a malformed packet must never crash the node
                    self.decode_errors += 1
                    reason = "malformed"
                    break
                if frame[0] == MAGIC_V2 and frame[2] & IFLAG_SIGNED:
                    msg._signed = True
                    msg._link_id = frame[-13]
                msgs.append((msg, source))
            n_accepted += 1
            start += length
            if start >= n:
                break
            length, reason = first_frame_check(data, start, unsigned_ok)
            if reason is not None:
                break
        if reason is not None:
            counters[reason] += 1
        if n_accepted:
            counters["accepted"] += n_accepted
            if source is not None:
                if budgets is not None:
                    budgets.mark_verified(source)
                reply_to = getattr(self.transport, "reply_to", None)
                if reply_to is not None:
                    reply_to(source)

    def _save_streams_if_moved(self) -> None:
        if self.timestamp_store is not None and self.verifier.has_unsaved:
            self.save_streams()

    def save_streams(self, force: bool = False) -> None:
        """Write the receive marks that moved to the state file, when :data:`STREAMS_SAVE_PERIOD_S` has passed
        since the last write (always with ``force``); a no-op without a state file.

        Not per frame (an fsync each would cost more than the frame): a crash (kill -9, power loss) loses the
        marks of at most the last period of traffic, so those frames -- and only those -- could be accepted
        once more after the restart (the node's inbox still drops them once older than ``timing.max_age_ms``).
        A write error is counted (``state_save_errors``) and retried at the next period, never raised.
        """
        if self.timestamp_store is None:
            return
        now = time.monotonic()
        if not force and now < self._next_streams_save:
            return
        self._next_streams_save = now + STREAMS_SAVE_PERIOD_S
        marks = self.verifier.unsaved_streams()
        if not marks:
            return
        try:
            self.timestamp_store.save_streams(marks)
        except OSError:  # a full or read-only disk must not stop the node; the marks stay unsaved
            self.state_save_errors += 1
            return
        self.verifier.mark_saved(marks)

    def recv(self, timeout_s: float) -> list[Any]:
        """Accepted messages received within ``timeout_s`` (returns as soon as there are some)."""
        t_end = time.monotonic() + max(0.0, timeout_s)
        while True:  # bounded by t_end
            data = self.transport.recv(max(0.0, t_end - time.monotonic()))
            if data:
                msgs = self.accept_frames(data)
                if msgs:
                    return msgs
            if time.monotonic() >= t_end:
                return []

    def counters(self) -> dict[str, int]:
        """Accepted and rejected frames by reason, plus bytes, for the node status."""
        c = dict(self.verifier.counters)
        c["malformed"] += self.splitter.malformed
        c["bytes_received"] = self.bytes_received
        c["bytes_sent"] = self._sink.bytes_sent
        if self.timestamp_store is not None:
            c["state_save_errors"] = self.state_save_errors
        return c

    def close(self) -> None:
        """Persist the receive marks (with a state file), then close the transport."""
        self.save_streams(force=True)
        self.transport.close()
