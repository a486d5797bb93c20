"""Signed MAVLink links: each reject reason over real UDP on 127.0.0.1, and pymavlink's two gaps."""

from __future__ import annotations

import os
import struct
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as pymav_common

from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.secure_link import (
    FrameSplitter,
    FrameVerifier,
    KeyFileError,
    SecureLink,
    TimestampStore,
    generate_key_file,
    load_key,
    sign_frame,
    signing_timestamp_from_unix,
)
from lifcore.mavlink.transport import UdpTransport

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
UNKNOWN_ID = 60500  # above every id upstream allocates: no dialect of ours knows it


def dialect():
    """The LIF dialect (common.xml + LIF messages)."""
    return mavlink_module()


class _Buf:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, b: bytes) -> None:
        self.frames.append(bytes(b))


def _packer(key: bytes | None, sysid: int = 1, link_id: int = 0, timestamp: int | None = None):
    """A plain pymavlink MAVLink object that packs (signed with ``key``, or unsigned) into a buffer."""
    d = dialect()
    buf = _Buf()
    mav = d.MAVLink(buf, sysid, 1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp if timestamp is not None else signing_timestamp_from_unix(time.time())
    return mav, buf


def _status(mav, uptime_ms: int = 1000):
    """A LIF_NODE_STATUS message (one of our dialect's own messages)."""
    return mav.lif_node_status_encode(uptime_ms=uptime_ms, frames_done=7, frames_dropped=0, bytes_in=1, bytes_out=2,
                                      msgs_in=3, msgs_out=4, frame_rate_chz=1000, latency_p50_ms=50,
                                      latency_max_ms=90, peers_heard=4, state=1)


def _lif_frame(mav, uptime_ms: int = 1000) -> bytes:
    return bytes(_status(mav, uptime_ms).pack(mav))


def _frame(msg_id: int, payload: bytes, sysid: int = 9, flags: int = 0, crc_extra: int = 0) -> bytes:
    """A hand-made MAVLink 2 frame (for ids no dialect knows)."""
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, 0, sysid, 1, msg_id & 0xFFFF, msg_id >> 16)
    crc = pymav_common.x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return hdr + payload + struct.pack("<H", crc.crc)


@pytest.fixture
def link_pair():
    """(receiver, sender, raw attacker socket) on 127.0.0.1, same key."""
    rx = SecureLink(UdpTransport(("127.0.0.1", 0), None), KEY, link_id=0, srcsystem=250, srccomponent=1,
                    dialect=dialect())
    addr = rx.transport.local_address
    tx = SecureLink(UdpTransport(None, addr), KEY, link_id=3, srcsystem=1, srccomponent=1, dialect=dialect())
    raw = UdpTransport(None, addr)
    yield rx, tx, raw
    for x in (rx, tx, raw):
        x.close()


def _send_genuine(tx) -> None:
    tx.send(_status(tx.mav))


def _recv_types(rx, timeout_s: float = 2.0) -> list[str]:
    msgs = rx.recv(timeout_s)
    return [m.get_type() for m in msgs]


def test_genuine_accepted(link_pair):
    rx, tx, _ = link_pair
    _send_genuine(tx)
    msgs = rx.recv(2.0)
    assert [m.get_type() for m in msgs] == ["LIF_NODE_STATUS"]
    assert msgs[0].get_srcSystem() == 1 and msgs[0]._signed and msgs[0]._link_id == 3
    assert rx.counters()["accepted"] == 1


@pytest.mark.parametrize(
    ("bad_frame", "reason"),
    [
        (lambda: _lif_frame(_packer(None)[0]), "unsigned"),
        (lambda: _lif_frame(_packer(OTHER_KEY)[0]), "bad_signature"),
        (lambda: _frame(UNKNOWN_ID, b"\x01\x02\x03"), "unsigned"),  # gap (a): unsigned unknown id
        (lambda: b"\x00garbage\x17", "malformed"),
    ],
    ids=["unsigned", "wrong_key", "unsigned_unknown_id", "junk"],
)
def test_bad_frames_rejected_then_genuine_still_accepted(link_pair, bad_frame, reason):
    rx, tx, raw = link_pair
    raw.send(bad_frame())
    _send_genuine(tx)
    assert _recv_types(rx) == ["LIF_NODE_STATUS"]  # the bad frame gave nothing
    c = rx.counters()
    assert c[reason] == 1 and c["accepted"] == 1


def test_wrong_key_unknown_id_rejected_and_authentic_unknown_id_counted(link_pair):
    rx, tx, raw = link_pair
    unknown = bytearray(_frame(UNKNOWN_ID, b"\x05\x06", flags=0x01))
    ts = signing_timestamp_from_unix(time.time())
    raw.send(sign_frame(OTHER_KEY, bytes(unknown), 3, ts))
    raw.send(sign_frame(KEY, bytes(unknown), 3, ts + 1))
    _send_genuine(tx)
    assert _recv_types(rx) == ["LIF_NODE_STATUS"]
    c = rx.counters()
    assert c["bad_signature"] == 1 and c["unknown_id"] == 1


def test_replayed_frame_rejected(link_pair):
    rx, tx, raw = link_pair
    mav, _ = _packer(KEY, sysid=7, link_id=2)
    frame = _lif_frame(mav)
    raw.send(frame)
    assert _recv_types(rx) == ["LIF_NODE_STATUS"]
    raw.send(frame)  # the same bytes again: a replay
    _send_genuine(tx)
    assert _recv_types(rx) == ["LIF_NODE_STATUS"]
    assert rx.counters()["replay"] == 1


def test_corrupted_frame_counted_as_crc(link_pair):
    rx, tx, raw = link_pair
    mav, _ = _packer(KEY)
    frame = bytearray(_lif_frame(mav))
    frame[11] ^= 0x40  # a payload bit flipped on the radio
    raw.send(bytes(frame))
    _send_genuine(tx)
    assert _recv_types(rx) == ["LIF_NODE_STATUS"]
    assert rx.counters()["crc"] == 1


def _forged_future_frame(sysid: int, link_id: int) -> bytes:
    """A frame claiming to come from (link_id, sysid) with a far-future timestamp and a bad signature."""
    future = signing_timestamp_from_unix(time.time() + 10 * 365 * 86400)
    mav, _ = _packer(OTHER_KEY, sysid=sysid, link_id=link_id, timestamp=future)
    return _lif_frame(mav)


def test_forged_future_timestamp_does_not_block_genuine_sender(link_pair):
    rx, tx, raw = link_pair
    _send_genuine(tx)
    assert _recv_types(rx) == ["LIF_NODE_STATUS"]
    raw.send(_forged_future_frame(sysid=1, link_id=3))  # the genuine sender's stream
    for _ in range(3):
        _send_genuine(tx)
        assert _recv_types(rx) == ["LIF_NODE_STATUS"]
    c = rx.counters()
    assert c["bad_signature"] == 1 and c["accepted"] == 4 and c["replay"] == 0


def _plain_pymavlink_parse(mav, frame: bytes) -> list[str]:
    try:
        return [m.get_type() for m in (mav.parse_buffer(frame) or [])]
    except dialect().MAVError:
        return ["MAVError"]


def test_gap_b_documented_plain_pymavlink_is_blocked_by_forged_future_frame():
    """pymavlink stores the timestamp before the HMAC: one forged frame locks the genuine sender out."""
    rx = dialect().MAVLink(None, 250, 1)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = signing_timestamp_from_unix(time.time())
    genuine, _ = _packer(KEY, sysid=1, link_id=3)
    assert _plain_pymavlink_parse(rx, _lif_frame(genuine)) == ["LIF_NODE_STATUS"]
    assert _plain_pymavlink_parse(rx, _forged_future_frame(sysid=1, link_id=3)) != ["LIF_NODE_STATUS"]
    assert "LIF_NODE_STATUS" not in _plain_pymavlink_parse(rx, _lif_frame(genuine))  # the gap
    # ... while our verifier, fed the same three frames, accepts both genuine ones
    v = FrameVerifier(KEY, dialect(), lambda: signing_timestamp_from_unix(time.time()))
    genuine2, _ = _packer(KEY, sysid=1, link_id=3)
    results = [v.verify(f) for f in (_lif_frame(genuine2), _forged_future_frame(1, 3), _lif_frame(genuine2))]
    assert results == [None, "bad_signature", None]


def test_gap_a_documented_plain_pymavlink_passes_unsigned_unknown_id():
    rx = dialect().MAVLink(None, 250, 1)
    rx.signing.secret_key = KEY
    assert _plain_pymavlink_parse(rx, _frame(UNKNOWN_ID, b"\x01\x02")) == [f"UNKNOWN_{UNKNOWN_ID}"]
    v = FrameVerifier(KEY, dialect(), lambda: 0)
    assert v.verify(_frame(UNKNOWN_ID, b"\x01\x02")) == "unsigned"


def test_restart_with_persisted_timestamp_is_accepted(tmp_path, link_pair):
    """A companion computer without a real-time clock boots with the same old time twice."""
    rx, _, _ = link_pair
    addr = rx.transport.local_address
    boot_unix_s = time.time()
    state = tmp_path / "signing.ts"

    def run_sender(store: TimestampStore | None, n: int) -> list[str]:
        tx = SecureLink(UdpTransport(None, addr), KEY, link_id=5, srcsystem=4, srccomponent=1, dialect=dialect(),
                        timestamp_store=store, clock=lambda: boot_unix_s)
        got = []
        for _ in range(n):
            _send_genuine(tx)
            got += _recv_types(rx, 0.5)
        tx.close()
        return got

    assert run_sender(TimestampStore(state), 5) == ["LIF_NODE_STATUS"] * 5
    assert run_sender(None, 1) == []  # without the state file the restart replays old timestamps
    assert rx.counters()["replay"] == 1
    assert run_sender(TimestampStore(state), 5) == ["LIF_NODE_STATUS"] * 5  # with it: accepted
    assert oct(os.stat(state).st_mode & 0o777) == "0o600"


def test_timestamp_store_writes_rarely_and_ahead(tmp_path):
    store = TimestampStore(tmp_path / "ts", reserve_units=1000)
    store.reserve_through(5000)
    assert store.load() == 6000
    mtime = os.stat(tmp_path / "ts").st_mtime_ns
    store.reserve_through(5999)
    assert os.stat(tmp_path / "ts").st_mtime_ns == mtime and store.load() == 6000
    store.reserve_through(6000)
    assert store.load() == 7000
    (tmp_path / "bad").write_text("x1")
    with pytest.raises(ValueError, match="bad"):
        TimestampStore(tmp_path / "bad")


def test_key_file_permissions(tmp_path):
    p = tmp_path / "swarm.key"
    key = generate_key_file(p)
    assert len(key) == 32 and load_key(p) == key
    assert os.stat(p).st_mode & 0o777 == 0o600
    with pytest.raises(FileExistsError):
        generate_key_file(p)
    os.chmod(p, 0o640)
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_key(p)
    os.chmod(p, 0o600)
    p.write_bytes(b"short")
    with pytest.raises(KeyFileError, match="64 hex"):
        load_key(p)
    with pytest.raises(KeyFileError, match="does not exist"):
        load_key(tmp_path / "missing.key")


def test_splitter_reassembles_a_stream_cut_anywhere():
    mav, _ = _packer(KEY)
    frames = [_lif_frame(mav) for _ in range(3)]
    stream = b"".join(frames)
    for cut in range(1, len(stream)):
        s = FrameSplitter(datagram=False)
        assert s.feed(stream[:cut]) + s.feed(stream[cut:]) == frames
        assert s.malformed == 0


@settings(max_examples=60, deadline=None)
@given(
    key=st.binary(min_size=32, max_size=32),
    link_id=st.integers(0, 255),
    timestamp=st.integers(0, 2**48 - 2),
    sysid=st.integers(1, 255),
    custom_mode=st.integers(0, 2**32 - 1),
    flip=st.integers(0, 10_000),
)
def test_signature_matches_pymavlink_and_any_bit_flip_is_rejected(key, link_id, timestamp, sysid, custom_mode, flip):
    mav, _ = _packer(key, sysid=sysid, link_id=link_id, timestamp=timestamp)
    frame = _lif_frame(mav, custom_mode)
    # our signing reproduces pymavlink's bytes exactly
    assert sign_frame(key, frame[:-13], link_id, timestamp) == frame
    v = FrameVerifier(key, dialect(), lambda: 0)
    assert v.verify(frame) is None
    bad = bytearray(frame)
    bit = flip % (8 * len(bad))
    bad[bit // 8] ^= 1 << (bit % 8)
    v2 = FrameVerifier(key, dialect(), lambda: 0)
    assert v2.verify(bytes(bad)) is not None


def test_signed_traffic_through_the_radio_emulator_drops_duplicates_as_replays():
    """The radio duplicates frames; the signing layer hands each message over once."""
    from lifcore.link_model import LinkParams
    from sim_link.radio.emulator import RadioEmulator

    emu = RadioEmulator(["uav1", "uav2"], params=LinkParams(latency_ms=2.0, duplicate=0.5), seed=3)
    ports = emu.ports
    tx = SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", ports[0])), KEY, link_id=1, srcsystem=1,
                    srccomponent=191, dialect=dialect())
    rx = SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", ports[1])), KEY, link_id=2, srcsystem=2,
                    srccomponent=191, dialect=dialect())
    emu.start(10.0)
    try:
        rx.send(_status(rx.mav))  # lets the emulator learn rx's address
        time.sleep(0.05)
        for k in range(40):
            tx.send(_status(tx.mav, uptime_ms=k))
            time.sleep(0.002)
        got = []
        t_end = time.monotonic() + 2.0
        while len(got) < 40 and time.monotonic() < t_end:
            got += [m.uptime_ms for m in rx.recv(0.2) if m.get_type() == "LIF_NODE_STATUS"]
        time.sleep(0.05)
        rx.recv(0.05)
    finally:
        emu.close()
        tx.close()
        rx.close()
    dups = emu.stats()["uav1->uav2"]["duplicated"]
    assert got == list(range(40))
    assert dups > 5 and rx.counters()["replay"] == dups


def test_lif_mavlink_keygen_writes_a_private_key(tmp_path, capsys):
    import stat

    from lif.cli import main

    key = tmp_path / "swarm.key"
    assert main(["mavlink", "keygen", str(key)]) == 0
    from lifcore.mavlink.secure_link import load_key

    assert len(load_key(key)) == 32 and stat.S_IMODE(key.stat().st_mode) == 0o600
    assert main(["mavlink", "keygen", str(key)]) == 2  # never overwrites silently
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err and "overwrite=True" not in err  # the command's switch, not Python's
    old = key.read_bytes()
    assert main(["mavlink", "keygen", str(key), "--force"]) == 0 and key.read_bytes() != old


def test_a_missing_key_file_names_the_command_that_makes_one(tmp_path):
    with pytest.raises(KeyFileError) as exc:
        load_key(tmp_path / "swarm.key")
    assert f"lif mavlink keygen {tmp_path / 'swarm.key'}" in str(exc.value)
    assert "generate_key_file" not in str(exc.value)  # a newcomer reads the message, not the Python API
