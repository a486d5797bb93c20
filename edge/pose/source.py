"""Autopilot telemetry over MAVLink -> :class:`~edge.pose.buffer.PoseBuffer` (one class per link).

    src = MavlinkPoseSource.open("udpin:0.0.0.0:14540")   # PX4 onboard link
    src.start()                                           # background thread, bounded polls
    pose = src.pose_at(t_capture_local_us)                # PoseUnavailableError if not covered
    world_from_cam = pose.world_from_body @ body_from_cam  # a fixed mount (edge.node.frame_cameras)

The source locks onto the first autopilot that sends a HEARTBEAT (or ``target_system``),
asks for the rates it needs (MAV_CMD_SET_MESSAGE_INTERVAL, plus REQUEST_DATA_STREAM for
ArduPilot), runs TIMESYNC against it, and stores positions and attitudes in autopilot
time; :meth:`pose_at` maps the local (Unix) capture time through the clock offset, so a
later, better offset also corrects older frames. Implausible telemetry is dropped and
counted; a malformed packet never raises.

Trust in the link, in the order a frame meets it:

* signing (``key``): with the autopilot's MAVLink 2 key every frame is checked by
  :class:`~lifcore.mavlink.secure_link.SecureLink` before it is parsed; unsigned, forged and
  replayed frames are counted in ``status()["signing"]`` and go no further;
* source lock: the link locks to the transport address (UDP host and port) of the autopilot's
  first message -- in practice the HEARTBEAT that selected it -- and replies go only there. A
  frame claiming the autopilot's system id from anywhere else is counted (``foreign_source``),
  logged once per address, and ignored: it can neither feed the buffer nor pass for a reboot.
  Only after the locked source has been silent for :data:`RELOCK_SILENCE_NS` may a HEARTBEAT
  from a new address take the lock over (an autopilot restarted on another port), logged;
* motion gates (:mod:`edge.pose.gates`): positions no multirotor could reach are rejected;
* clock (:mod:`edge.pose.clock`): TIMESYNC, else telemetry arrival times (an autopilot that
  does not answer TIMESYNC), else SYSTEM_TIME; the choice is logged and in ``status()``;
* age: :meth:`pose_at` refuses (:class:`~edge.pose.buffer.PoseTooOldError`, counted as
  ``pose_too_old``) a pose made of telemetry that arrived more than ``max_pose_age_ms`` before
  the capture time, so a wrong clock offset can never return an old pose as current.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge.pose import convert
from edge.pose.buffer import Pose, PoseBuffer, PoseTooOldError, PoseUnavailableError
from edge.pose.clock import ClockSync
from edge.pose.gates import REANCHOR_AFTER_US, MotionGate, MotionLimits
from lifcore.background import BackgroundThread
from lifcore.geodesy import GeoOrigin, enu_from_geodetic
from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.secure_link import FrameSplitter, SecureLink
from lifcore.mavlink.transport import Transport, open_transport
from lifcore.rotations import enu_from_ned_xyz

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
# ArduPilot stream groups: POSITION carries LOCAL/GLOBAL position, EXTRA1 the attitude
ARDUPILOT_STREAMS = {6: 50, 10: 50, 2: 2}

# what the pose needs, Hz (PX4 onboard defaults are already close: DESIGN §6)
DEFAULT_RATES_HZ: dict[str, float] = {
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 50.0,
    "GLOBAL_POSITION_INT": 10.0,
    "GIMBAL_DEVICE_ATTITUDE_STATUS": 10.0,
    "SYSTEM_TIME": 1.0,
}
TIMESYNC_PERIOD_S = 0.2
RATE_REQUEST_PERIOD_S = 2.0
RATE_REQUEST_TRIES = 5
REBOOT_BACKSTEP_US = 1_000_000  # time_boot going back more than this: the autopilot restarted
CAMERA_TRIGGER_QUEUE = 64  # pending CAMERA_TRIGGERs kept (32 s at 2 Hz); the oldest go first, counted
# a pose made of telemetry that arrived longer than this before the capture is refused: with a right clock
# the newest sample around a capture arrives after it, so only a wrong clock offset comes near this
DEFAULT_MAX_POSE_AGE_MS = 200
RELOCK_SILENCE_NS = 10_000_000_000  # the locked source silent this long: a HEARTBEAT from elsewhere may take over
FOREIGN_SOURCES_LOGGED = 16  # distinct foreign addresses named in the log (all are counted)
GATE_LOG_PERIOD_NS = 1_000_000_000  # at most one log line a second about rejected jumps


def _now_ns() -> int:
    return time.time_ns()


class MavlinkPoseSource(BackgroundThread):
    """Reads one autopilot's pose telemetry from a transport into a pose buffer."""

    def __init__(
        self,
        transport: Transport,
        dialect: ModuleType | None = None,
        target_system: int | None = None,
        srcsystem: int = 1,
        srccomponent: int = 191,  # MAV_COMP_ID_ONBOARD_COMPUTER
        rates_hz: dict[str, float] | None = None,
        buffer: PoseBuffer | None = None,
        origin: GeoOrigin | None = None,
        clock_ns: Callable[[], int] = _now_ns,
        max_pose_age_ms: int = DEFAULT_MAX_POSE_AGE_MS,
        limits: MotionLimits | None = None,
        key: bytes | None = None,
        link_id: int = 0,
        log: Callable[[str], None] | None = None,
    ) -> None:
        """``key``: the autopilot link's 32-byte MAVLink 2 signing key (None: unsigned link), with our
        outgoing ``link_id``; ``limits``: the motion gates; ``log``: one line per link event (lock,
        foreign source, clock choice, reboot, rejected jumps)."""
        if dialect is None:
            dialect = mavlink_module()
        self.dialect = dialect
        self.transport = transport
        self.target_system = target_system
        self.autopilot: int | None = None
        self.rates_hz = dict(DEFAULT_RATES_HZ if rates_hz is None else rates_hz)
        self.buffer = buffer or PoseBuffer()
        self.origin = origin  # needed only to use GLOBAL_POSITION_INT when no LOCAL_POSITION_NED comes
        self.clock_ns = clock_ns
        self.clock = ClockSync()
        self.max_pose_age_us = int(max_pose_age_ms) * 1000
        self.limits = limits or MotionLimits()
        self._gates = {"local": MotionGate(self.limits, "LOCAL_POSITION_NED"),
                       "global": MotionGate(self.limits, "GLOBAL_POSITION_INT")}
        self.log = log or (lambda line: None)
        self.secure: SecureLink | None = None
        if key is not None:
            # every frame verified (HMAC first, replays refused) before it is parsed; our requests are signed
            self.secure = SecureLink(transport, key, link_id, srcsystem, srccomponent, dialect=dialect)
            self.mav: Any = self.secure.mav
        else:
            self.mav = dialect.MAVLink(_Sink(transport), srcsystem, srccomponent)
            self.mav.protocol_marker = dialect.PROTOCOL_MARKER_V2
        self.counters: Counter[str] = Counter()
        self._locked = False
        self.locked_source: Any = None  # transport address of the autopilot (UDP: (host, port)); None for a stream
        self._locked_rx_ns = 0
        self._foreign_logged: set[Any] = set()
        self._clock_source_logged = "none"
        self._last_gate_log_ns: int | None = None
        self._splitter = FrameSplitter(datagram=transport.is_datagram)
        self.gimbal: tuple[int, NDArray[np.float64], int] | None = None  # (t_us, q, flags)
        self.last_global: tuple[float, float, float] | None = None  # (lat_deg, lon_deg, alt_m)
        self._have_local = False
        self._have_quat = False
        self._newest_boot_us = -1
        self._lock = threading.Lock()
        # (time_usec as sent: autopilot boot µs, seq = image index), oldest first; see camera_triggers()
        self._camera_triggers: deque[tuple[int, int]] = deque(maxlen=CAMERA_TRIGGER_QUEUE)
        self._next_timesync_s = 0.0
        self._next_rate_request_s = 0.0
        self._rate_tries = 0
        self._rates_acked: set[int] = set()
        BackgroundThread.__init__(self)

    @classmethod
    def open(cls, url: str, **kwargs: Any) -> MavlinkPoseSource:
        """Connect to a pymavlink-style URL (``udpin:0.0.0.0:14540``, ``tcp:127.0.0.1:5760``, ...)."""
        return cls(open_transport(url), **kwargs)

    # --- receive ---------------------------------------------------------------------

    def poll(self, timeout_s: float) -> int:
        """Receive and handle messages for up to ``timeout_s``; returns how many were handled."""
        t_end = time.monotonic() + max(0.0, timeout_s)
        handled = 0
        while True:  # bounded by t_end
            self._periodic()
            data = self.transport.recv(min(0.05, max(0.0, t_end - time.monotonic())))
            if data:
                t_rx = self.clock_ns()
                # UDP says who sent this datagram; a stream (TCP, serial) has one peer and says None
                source = getattr(self.transport, "last_source", None)
                for m in self.decode(data):
                    self.handle(m, t_rx, source)
                    handled += 1
            if time.monotonic() >= t_end:
                return handled

    def decode(self, data: bytes) -> list[Any]:
        """The messages in one received chunk. Each datagram is parsed on its own, so a truncated
        or corrupt one cannot swallow the next (pymavlink's stream parser would wait for the
        missing bytes); a malformed frame is counted, never raised. On a signed link only the
        frames :class:`SecureLink` accepts come out (its counters say why the others did not).
        """
        if self.secure is not None:
            return self.secure.accept_frames(data)
        out = []
        for frame in self._splitter.feed(data):
            try:
                out.append(self.mav.decode(bytearray(frame)))
            except Exception:  # a malformed packet must never stop the source
                self.counters["parse_errors"] += 1
        return out

    def start(self) -> None:
        """Poll in a background thread until :meth:`stop`."""
        if self._thread is None:
            self._start_thread(self._run, "mavlink-pose")

    def _run(self) -> None:
        while not self._stop.is_set():
            self.poll(0.1)

    def close(self) -> None:
        self.stop()
        self.transport.close()

    def handle(self, msg: Any, t_rx_local_ns: int, source: Any = None) -> None:
        """Use one decoded message (pure apart from replies it sends); telemetry errors are counted.

        ``source``: the transport address it came from (UDP ``(host, port)``; None for a stream or
        a message handed over in memory) -- what the source lock compares.
        """
        mtype = msg.get_type()
        self.counters[f"rx_{mtype}"] += 1
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            self.counters["parse_errors"] += 1
            return
        sysid = msg.get_srcSystem()
        heartbeat = mtype == "HEARTBEAT"
        if heartbeat:
            if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type == MAV_TYPE_GCS:
                return  # a GCS or a companion: never the autopilot
            if self.target_system is None:
                self.target_system = sysid
        if self.target_system is None or sysid != self.target_system:
            return  # not our autopilot (a GCS, a peer, a camera)
        if not self._admit(source, t_rx_local_ns, heartbeat):
            return
        if heartbeat:
            self.autopilot = int(msg.autopilot)
            return
        try:
            with self._lock:
                self._dispatch(mtype, msg, t_rx_local_ns)
        except convert.TelemetryRejectedError as exc:
            self.counters[f"rejected_{exc.reason}"] += 1
            if exc.reason in ("speed", "accel"):
                self._log_rejected_jump(str(exc), t_rx_local_ns)
        self._note_clock()

    # --- who may speak for the autopilot ---------------------------------------------------

    def _admit(self, source: Any, t_rx: int, heartbeat: bool) -> bool:
        """The source lock: True for the locked address (locking onto the first one), False (counted) otherwise."""
        if not self._locked:
            self._locked, self.locked_source, self._locked_rx_ns = True, source, t_rx
            self._pin_replies(source)
            self.log(f"autopilot link: system {self.target_system} locked to {_where(source)}; "
                     f"other sources claiming it will be ignored")
            return True
        if source == self.locked_source:
            self._locked_rx_ns = t_rx
            return True
        if heartbeat and t_rx - self._locked_rx_ns > RELOCK_SILENCE_NS:
            self.log(f"autopilot link: {_where(self.locked_source)} silent for "
                     f"{(t_rx - self._locked_rx_ns) / 1e9:.0f} s; system {self.target_system} now heartbeats from "
                     f"{_where(source)}: locked to it")
            self.counters["relocks"] += 1
            self.locked_source, self._locked_rx_ns = source, t_rx
            self._pin_replies(source)
            return True
        self.counters["foreign_source"] += 1
        if source not in self._foreign_logged and len(self._foreign_logged) < FOREIGN_SOURCES_LOGGED:
            self._foreign_logged.add(source)
            self.log(f"autopilot link: {_where(source)} claims system {self.target_system}, which is locked to "
                     f"{_where(self.locked_source)}: ignored and counted (foreign_source); a spoofer or a second "
                     f"route to the autopilot")
        return False

    def _pin_replies(self, source: Any) -> None:
        # a udpin transport answers whoever spoke last; pinned, a spoofer cannot draw our requests away
        pin = getattr(self.transport, "pin_peer", None)
        if source is not None and callable(pin):
            pin(source)

    def _log_rejected_jump(self, why: str, t_rx: int) -> None:
        if self._last_gate_log_ns is None or t_rx - self._last_gate_log_ns >= GATE_LOG_PERIOD_NS:
            self._last_gate_log_ns = t_rx
            self.log(f"autopilot telemetry rejected: {why} (counted as rejected_speed / rejected_accel)")

    def _note_clock(self) -> None:
        src = self.clock.source
        if src == self._clock_source_logged:
            return
        self._clock_source_logged = src
        sysid = self.target_system
        if src == "timesync":
            rtt = self.clock.best_rtt_ns() or 0
            self.log(f"autopilot clock: TIMESYNC with system {sysid} (RTT {rtt / 1e6:.1f} ms)")
        elif src == "arrival":
            self.log(f"autopilot clock: telemetry arrival times (system {sysid} has not answered TIMESYNC; "
                     f"late by the link latency)")
        elif src == "system_time":
            self.log("autopilot clock: SYSTEM_TIME (coarse; needs this computer on Unix time)")
        else:
            self.log("autopilot clock: none (reset)")

    # --- telemetry ---------------------------------------------------------------------

    def _boot_us(self, time_boot_ms: int, t_rx: int) -> int:
        """A message's time on the autopilot clock (µs); a backstep of over a second is a reboot."""
        if time_boot_ms == 0 and self.clock.synced:
            # no stamp at all (MAVSDK's ATTITUDE unless the publisher gives one): place it at its arrival
            self.counters["stamped_at_arrival"] += 1
            return (int(t_rx) + self.clock.offset_ns()) // 1000
        # only the locked source gets here (see _admit), so a forged future stamp cannot fake a reboot
        t = int(time_boot_ms) * 1000
        if self._newest_boot_us - t > REBOOT_BACKSTEP_US:
            self.counters["autopilot_reboots"] += 1
            self.log(f"autopilot system {self.target_system} rebooted (boot time went back from "
                     f"{self._newest_boot_us / 1e6:.1f} s to {t / 1e6:.1f} s): pose buffer and clock cleared")
            self.buffer.clear()
            self.clock.reset()
            for gate in self._gates.values():
                gate.reset()
            self._have_local = self._have_quat = False
            self._newest_boot_us = -1
        self._newest_boot_us = max(self._newest_boot_us, t)
        return t

    def _gate(self, stream: str, t_us: int, xyz_world_m: Any, vel_world_m_s: Any) -> None:
        gate = self._gates[stream]
        if gate.check(t_us, xyz_world_m, vel_world_m_s):
            self.counters["position_reanchored"] += 1
            self.log(f"autopilot {gate.name}: every position for {REANCHOR_AFTER_US / 1e6:g} s after a jump agrees "
                     f"with the new track: following it (an estimator reset; counted as position_reanchored)")

    def _dispatch(self, mtype: str, m: Any, t_rx: int) -> None:
        rx_us = t_rx // 1000
        if mtype == "ATTITUDE_QUATERNION":
            q = convert.check_quaternion([m.q1, m.q2, m.q3, m.q4])
            t = self._boot_us(m.time_boot_ms, t_rx)
            self._have_quat = True
            self.buffer.add_attitude(t, convert.quat_world_from_body_from_ned_quat(q), rx_us)
            self.clock.on_telemetry(int(m.time_boot_ms) * 1000, t_rx)  # its own stamp: never one we made
        elif mtype == "ATTITUDE":
            r, p, y = convert.check_euler(m.roll, m.pitch, m.yaw)
            t = self._boot_us(m.time_boot_ms, t_rx)
            if not self._have_quat:  # the quaternion is the better-conditioned of the two
                self.buffer.add_attitude(t, convert.quat_world_from_body_from_euler(r, p, y), rx_us)
            self.clock.on_telemetry(int(m.time_boot_ms) * 1000, t_rx)  # its own stamp: never one we made
        elif mtype == "LOCAL_POSITION_NED":
            xyz = convert.check_position_ned([m.x, m.y, m.z])
            v = convert.check_velocity([m.vx, m.vy, m.vz], mtype)
            t = self._boot_us(m.time_boot_ms, t_rx)
            xyz_w, v_w = enu_from_ned_xyz(xyz), enu_from_ned_xyz(v)
            self._gate("local", t, xyz_w, v_w)
            self._have_local = True
            self.buffer.add_position(t, xyz_w, rx_us)
            self.clock.on_telemetry(int(m.time_boot_ms) * 1000, t_rx)  # its own stamp: never one we made
        elif mtype == "GLOBAL_POSITION_INT":
            lat, lon, alt = convert.check_global_position(m.lat, m.lon, m.alt)
            v = convert.check_velocity([m.vx * 0.01, m.vy * 0.01, m.vz * 0.01], mtype)
            t = self._boot_us(m.time_boot_ms, t_rx)
            self.last_global = (lat, lon, alt)
            if not self._have_local and self.origin is not None:
                xyz_w = enu_from_geodetic([lat, lon, alt], self.origin)
                self._gate("global", t, xyz_w, enu_from_ned_xyz(v))
                self.buffer.add_position(t, xyz_w, rx_us)
            self.clock.on_telemetry(int(m.time_boot_ms) * 1000, t_rx)  # its own stamp: never one we made
        elif mtype == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            q = convert.check_quaternion(m.q, mtype)
            self.gimbal = (self._boot_us(m.time_boot_ms, t_rx), q, int(m.flags))
        elif mtype == "TIMESYNC":
            if m.tc1 == 0:  # the autopilot asks us: answer with our time
                self._send(self.mav.timesync_encode(self.clock_ns(), m.ts1))
            elif not self.clock.on_reply(m.tc1, m.ts1, t_rx):
                self.counters["timesync_ignored"] += 1
        elif mtype == "SYSTEM_TIME":
            if not self.clock.on_system_time(m.time_unix_usec, m.time_boot_ms, t_rx):
                self.counters["system_time_ignored"] += 1  # MAVSDK sends time_boot_ms = 0
        elif mtype == "CAMERA_TRIGGER":
            if len(self._camera_triggers) == self._camera_triggers.maxlen:
                self.counters["camera_triggers_dropped"] += 1  # nobody collected them: the oldest goes
            self._camera_triggers.append((int(m.time_usec), int(m.seq)))
            self.counters["camera_triggers"] += 1
        elif mtype == "COMMAND_ACK":
            if m.command == MAV_CMD_SET_MESSAGE_INTERVAL and m.result == MAV_RESULT_ACCEPTED:
                self._rates_acked.add(-1)  # at least one accepted; which one the ack does not say

    # --- requests ----------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        if self.secure is not None:
            self.secure.send(msg)  # signed, its timestamp kept increasing
        else:
            self.mav.send(msg)

    def _periodic(self) -> None:
        if self.target_system is None:
            return
        now_s = time.monotonic()
        if now_s >= self._next_timesync_s:
            self._next_timesync_s = now_s + TIMESYNC_PERIOD_S
            ts1 = self.clock_ns()
            self.clock.note_request(ts1)
            self._send(self.mav.timesync_encode(0, ts1))
        if now_s >= self._next_rate_request_s and self._rate_tries < RATE_REQUEST_TRIES and not self._rates_acked:
            self._next_rate_request_s = now_s + RATE_REQUEST_PERIOD_S
            self._rate_tries += 1
            self.request_rates()

    def request_rates(self) -> None:
        """Ask the autopilot for :attr:`rates_hz` (SET_MESSAGE_INTERVAL; REQUEST_DATA_STREAM on ArduPilot)."""
        assert self.target_system is not None
        for name, hz in self.rates_hz.items():
            msg_id = getattr(self.dialect, f"MAVLINK_MSG_ID_{name}")
            interval_us = -1 if hz <= 0 else int(1e6 / hz)
            self._send(self.mav.command_long_encode(self.target_system, 1, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                    msg_id, interval_us, 0, 0, 0, 0, 0))
        if self.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            for stream_id, hz in ARDUPILOT_STREAMS.items():
                self._send(self.mav.request_data_stream_encode(self.target_system, 1, stream_id, hz, 1))

    # --- queries -----------------------------------------------------------------------

    def autopilot_time_us(self, t_local_us: int) -> int:
        """Autopilot boot time for a local (Unix, µs) time; LookupError before the clock is synced."""
        with self._lock:  # the receive thread updates the clock under the same lock
            return int(t_local_us) + self.clock.offset_ns() // 1000

    def local_time_us(self, t_autopilot_boot_us: int) -> int:
        """Local (Unix, µs) time of an autopilot boot time: the inverse of :meth:`autopilot_time_us`.

        LookupError before the clock is synced.
        """
        with self._lock:
            return int(t_autopilot_boot_us) - self.clock.offset_ns() // 1000

    def camera_triggers(self) -> list[tuple[int, int]]:
        """Take the pending CAMERA_TRIGGERs of the target autopilot, oldest first.

        Each is ``(time_usec, seq)`` as sent: the capture time (autopilot boot µs on PX4 and the
        replay; map it with :meth:`local_time_us`) and the image index. They are removed.
        """
        with self._lock:
            out = list(self._camera_triggers)
            self._camera_triggers.clear()
        return out

    def pose_at(self, t_local_us: int) -> Pose:
        """Body -> world pose at a local capture time (µs, Unix clock); PoseUnavailableError if not covered.

        PoseTooOldError (a PoseUnavailableError, counted as ``pose_too_old``) when the telemetry it would
        be made of arrived more than ``max_pose_age_ms`` before ``t_local_us``: the clock offset is wrong,
        and waiting will not help.
        """
        with self._lock:
            try:
                t_ap = int(t_local_us) + self.clock.offset_ns() // 1000
            except LookupError as exc:
                raise PoseUnavailableError(str(exc)) from None
            pose = self.buffer.at(t_ap)
            if pose.received_local_us is not None and t_local_us - pose.received_local_us > self.max_pose_age_us:
                self.counters["pose_too_old"] += 1
                raise PoseTooOldError(
                    f"the telemetry for t={t_local_us} us arrived {(t_local_us - pose.received_local_us) / 1000:.0f} "
                    f"ms before it (limit {self.max_pose_age_us // 1000} ms, autopilot.max_pose_age_ms): the "
                    f"autopilot clock ({self.clock.source}) does not match its telemetry")
            return pose

    def gimbal_camera_at(self, t_local_us: int, mount_xyz_body_m: ArrayLike = (0.0, 0.0, 0.0),
                         max_age_us: int = 500_000) -> NDArray[np.float64]:
        """``world_from_cam`` of the gimbal camera, from the latest GIMBAL_DEVICE_ATTITUDE_STATUS."""
        pose = self.pose_at(t_local_us)
        if self.gimbal is None:
            raise PoseUnavailableError("no GIMBAL_DEVICE_ATTITUDE_STATUS received yet")
        t_g, q, flags = self.gimbal
        if abs(pose.t_us - t_g) > max_age_us:
            raise PoseUnavailableError(f"gimbal attitude is {(pose.t_us - t_g) / 1000:.0f} ms away from the frame time")
        return convert.world_from_gimbal_camera(pose.world_from_body, q, flags, mount_xyz_body_m)

    def status(self) -> dict[str, Any]:
        """Counters and link state for the node status."""
        out: dict[str, Any] = {
            "target_system": self.target_system,
            "autopilot": self.autopilot,
            "locked_source": _where(self.locked_source) if self._locked else None,
            "clock_source": self.clock.source,
            "clock_synced": self.clock.synced,
            "clock_precise": self.clock.precise,
            "clock_boot_times_ignored": self.clock.ignored_boot_times,
            "timesync_best_rtt_us": None if self.clock.best_rtt_ns() is None else self.clock.best_rtt_ns() / 1000,
            "max_pose_age_ms": self.max_pose_age_us // 1000,
            "pose_out_of_order": self.buffer.out_of_order,
            "malformed_chunks": self._splitter.malformed,
            **dict(self.counters),
        }
        if self.secure is not None:
            out["signing"] = self.secure.counters()
        return out


def _where(source: Any) -> str:
    """A transport address for the log: ``host:port``, or the stream itself."""
    if isinstance(source, tuple) and len(source) >= 2:
        return f"{source[0]}:{source[1]}"
    return "its stream" if source is None else str(source)


class _Sink:
    def __init__(self, transport: Transport) -> None:
        self.transport = transport

    def write(self, data: bytes) -> None:
        self.transport.send(bytes(data))
