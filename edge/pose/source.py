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
from edge.pose.buffer import Pose, PoseBuffer, PoseUnavailableError
from edge.pose.clock import ClockSync
from lifcore.background import BackgroundThread
from lifcore.geodesy import GeoOrigin, enu_from_geodetic
from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.secure_link import FrameSplitter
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
    ) -> None:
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
        self.mav: Any = dialect.MAVLink(_Sink(transport), srcsystem, srccomponent)
        self.mav.protocol_marker = dialect.PROTOCOL_MARKER_V2
        self.counters: Counter[str] = Counter()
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
                for m in self.decode(data):
                    self.handle(m, t_rx)
                    handled += 1
            if time.monotonic() >= t_end:
                return handled

    def decode(self, data: bytes) -> list[Any]:
        """The messages in one received chunk. Each datagram is parsed on its own, so a truncated
        or corrupt one cannot swallow the next (pymavlink's stream parser would wait for the
        missing bytes); a malformed frame is counted, never raised.
        """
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

    def handle(self, msg: Any, t_rx_local_ns: int) -> None:
        """Use one decoded message (pure apart from replies it sends); telemetry errors are counted."""
        mtype = msg.get_type()
        self.counters[f"rx_{mtype}"] += 1
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            self.counters["parse_errors"] += 1
            return
        sysid = msg.get_srcSystem()
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, sysid)
            return
        if self.target_system is None or sysid != self.target_system:
            return  # not our autopilot (a GCS, a peer, a camera)
        try:
            with self._lock:
                self._dispatch(mtype, msg, t_rx_local_ns)
        except convert.TelemetryRejectedError as exc:
            self.counters[f"rejected_{exc.reason}"] += 1

    def _on_heartbeat(self, msg: Any, sysid: int) -> None:
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type == MAV_TYPE_GCS:
            return
        if self.target_system is None:
            self.target_system = sysid
        if sysid == self.target_system:
            self.autopilot = int(msg.autopilot)

    def _boot_us(self, time_boot_ms: int) -> int:
        t = int(time_boot_ms) * 1000
        if self._newest_boot_us - t > REBOOT_BACKSTEP_US:
            self.counters["autopilot_reboots"] += 1
            self.buffer.clear()
            self.clock.reset()
            self._have_local = self._have_quat = False
            self._newest_boot_us = -1
        self._newest_boot_us = max(self._newest_boot_us, t)
        return t

    def _dispatch(self, mtype: str, m: Any, t_rx: int) -> None:
        if mtype == "ATTITUDE_QUATERNION":
            q = convert.check_quaternion([m.q1, m.q2, m.q3, m.q4])
            self._have_quat = True
            self.buffer.add_attitude(self._boot_us(m.time_boot_ms), convert.quat_world_from_body_from_ned_quat(q))
        elif mtype == "ATTITUDE":
            r, p, y = convert.check_euler(m.roll, m.pitch, m.yaw)
            if not self._have_quat:  # the quaternion is the better-conditioned of the two
                q_wb = convert.quat_world_from_body_from_euler(r, p, y)
                self.buffer.add_attitude(self._boot_us(m.time_boot_ms), q_wb)
        elif mtype == "LOCAL_POSITION_NED":
            xyz = convert.check_position_ned([m.x, m.y, m.z])
            convert.check_velocity([m.vx, m.vy, m.vz], mtype)
            self._have_local = True
            self.buffer.add_position(self._boot_us(m.time_boot_ms), enu_from_ned_xyz(xyz))
        elif mtype == "GLOBAL_POSITION_INT":
            lat, lon, alt = convert.check_global_position(m.lat, m.lon, m.alt)
            convert.check_velocity([m.vx * 0.01, m.vy * 0.01, m.vz * 0.01], mtype)
            self.last_global = (lat, lon, alt)
            if not self._have_local and self.origin is not None:
                self.buffer.add_position(self._boot_us(m.time_boot_ms), enu_from_geodetic([lat, lon, alt], self.origin))
        elif mtype == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            q = convert.check_quaternion(m.q, mtype)
            self.gimbal = (self._boot_us(m.time_boot_ms), q, int(m.flags))
        elif mtype == "TIMESYNC":
            if m.tc1 == 0:  # the autopilot asks us: answer with our time
                self.mav.send(self.mav.timesync_encode(self.clock_ns(), m.ts1))
            elif not self.clock.on_reply(m.tc1, m.ts1, t_rx):
                self.counters["timesync_ignored"] += 1
        elif mtype == "SYSTEM_TIME":
            self.clock.on_system_time(m.time_unix_usec, m.time_boot_ms, t_rx)
        elif mtype == "CAMERA_TRIGGER":
            if len(self._camera_triggers) == self._camera_triggers.maxlen:
                self.counters["camera_triggers_dropped"] += 1  # nobody collected them: the oldest goes
            self._camera_triggers.append((int(m.time_usec), int(m.seq)))
            self.counters["camera_triggers"] += 1
        elif mtype == "COMMAND_ACK":
            if m.command == MAV_CMD_SET_MESSAGE_INTERVAL and m.result == MAV_RESULT_ACCEPTED:
                self._rates_acked.add(-1)  # at least one accepted; which one the ack does not say

    # --- requests ----------------------------------------------------------------------

    def _periodic(self) -> None:
        if self.target_system is None:
            return
        now_s = time.monotonic()
        if now_s >= self._next_timesync_s:
            self._next_timesync_s = now_s + TIMESYNC_PERIOD_S
            ts1 = self.clock_ns()
            self.clock.note_request(ts1)
            self.mav.send(self.mav.timesync_encode(0, ts1))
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
            self.mav.send(self.mav.command_long_encode(self.target_system, 1, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                       msg_id, interval_us, 0, 0, 0, 0, 0))
        if self.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            for stream_id, hz in ARDUPILOT_STREAMS.items():
                self.mav.send(self.mav.request_data_stream_encode(self.target_system, 1, stream_id, hz, 1))

    # --- queries -----------------------------------------------------------------------

    def autopilot_time_us(self, t_local_us: int) -> int:
        """Autopilot boot time for a local (Unix, µs) time; LookupError before the clock is synced."""
        return int(t_local_us) + self.clock.offset_ns() // 1000

    def local_time_us(self, t_autopilot_boot_us: int) -> int:
        """Local (Unix, µs) time of an autopilot boot time: the inverse of :meth:`autopilot_time_us`.

        LookupError before the clock is synced.
        """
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
        """Body -> world pose at a local capture time (µs, Unix clock); PoseUnavailableError if not covered."""
        try:
            t_ap = self.autopilot_time_us(t_local_us)
        except LookupError as exc:
            raise PoseUnavailableError(str(exc)) from None
        with self._lock:
            return self.buffer.at(t_ap)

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
        return {
            "target_system": self.target_system,
            "autopilot": self.autopilot,
            "clock_synced": self.clock.synced,
            "clock_precise": self.clock.precise,
            "timesync_best_rtt_us": None if self.clock.best_rtt_ns() is None else self.clock.best_rtt_ns() / 1000,
            "pose_out_of_order": self.buffer.out_of_order,
            "malformed_chunks": self._splitter.malformed,
            **dict(self.counters),
        }


class _Sink:
    def __init__(self, transport: Transport) -> None:
        self.transport = transport

    def write(self, data: bytes) -> None:
        self.transport.send(bytes(data))
