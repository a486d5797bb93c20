"""One emulated PX4-like vehicle replaying a trajectory over MAVLink.

It streams telemetry at PX4's onboard-link rates (DESIGN §6), stamps each message
with an integer ``time_boot_ms`` and reports the pose of exactly that millisecond (so
a receiver's interpolation sees no 1 ms quantisation error), sends a CAMERA_TRIGGER
(capture time since boot, image index) at each keyframe, and answers TIMESYNC,
MAV_CMD_SET_MESSAGE_INTERVAL (the rate really changes), MAV_CMD_GET_MESSAGE_INTERVAL,
MAV_CMD_REQUEST_MESSAGE (AUTOPILOT_VERSION and any streamed message),
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, REQUEST_DATA_STREAM and every other
COMMAND_LONG/COMMAND_INT with a COMMAND_ACK.

Playback time: the trajectory time at boot time ``b`` is ``start + speed * b``
(``speed = 0`` holds the first keyframe, useful to check a client against the dataset).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

import numpy as np

from lifcore.geodesy import DEFAULT_ORIGIN, GeoOrigin, geodetic_from_enu
from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.secure_link import FrameSplitter
from lifcore.mavlink.transport import Transport
from lifcore.rotations import FLU_FROM_FRD, NED_FROM_ENU, frd_attitude_from_enu, matrix_to_quat, ned_from_enu_xyz
from sim_link.replay.trajectory import BodyState, Trajectory

# PX4 onboard (API) link defaults, Hz
PX4_ONBOARD_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "TIMESYNC": 10.0,
    "GIMBAL_DEVICE_ATTITUDE_STATUS": 5.0,
    "SYSTEM_TIME": 1.0,
}
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_ACTIVE = 4
# PX4 custom mode: main mode AUTO (4) << 16 | sub mode MISSION (4) << 24 -- a vehicle flying a route
PX4_CUSTOM_MODE_AUTO_MISSION = (4 << 16) | (4 << 24)
MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED = 0, 2, 3
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
GIMBAL_FLAGS_DOWN = 4 | 8 | 32  # ROLL_LOCK | PITCH_LOCK | YAW_IN_VEHICLE_FRAME
# ArduPilot stream groups -> the messages we make of them
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    0: tuple(PX4_ONBOARD_RATES_HZ),  # MAV_DATA_STREAM_ALL
    2: ("SYSTEM_TIME",),  # EXTENDED_STATUS
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),  # POSITION
    10: ("ATTITUDE", "ATTITUDE_QUATERNION"),  # EXTRA1
}
# the gimbal points straight down: pitch -90 deg relative to the horizon, yaw with the vehicle
GIMBAL_Q_DOWN = (math.cos(-math.pi / 4), 0.0, math.sin(-math.pi / 4), 0.0)


class ReplayVehicle:
    """Streams one trajectory as a PX4-like autopilot with system id ``sysid``.

    ``boot_clock_us`` gives the vehicle's time since boot (µs); ``keyframe_index`` the
    image index of each keyframe of the trajectory (CAMERA_TRIGGER.seq).
    """

    def __init__(
        self,
        sysid: int,
        trajectory: Trajectory,
        transport: Transport,
        boot_clock_us: Callable[[], int],
        speed: float = 1.0,
        loop: bool = False,
        origin: GeoOrigin = DEFAULT_ORIGIN,
        keyframe_index: Sequence[int] | None = None,
        boot_unix_us: int = 0,
        dialect: ModuleType | None = None,
    ) -> None:
        if dialect is None:
            dialect = mavlink_module()
        if speed < 0 or not math.isfinite(speed):
            raise ValueError(f"replay speed must be finite and >= 0, got {speed}")
        self.d = dialect
        self.sysid = sysid
        self.trajectory = trajectory
        self.transport = transport
        self.clock_us = boot_clock_us
        self.speed = speed
        self.loop = loop
        self.origin = origin
        self.boot_unix_us = boot_unix_us
        self.mav: Any = dialect.MAVLink(_Sink(transport), sysid, 1)  # component 1 = the autopilot
        self.mav.protocol_marker = dialect.PROTOCOL_MARKER_V2
        self.rates_hz = dict(PX4_ONBOARD_RATES_HZ)
        self._next_due_us: dict[str, int] = dict.fromkeys(self.rates_hz, 0)
        kf = list(range(len(trajectory.t_us))) if keyframe_index is None else list(keyframe_index)
        self._triggers = [(self.boot_us_of(int(t)), kf[k]) for k, t in enumerate(trajectory.t_us)]
        self._next_trigger = 0
        self.sent: Counter[str] = Counter()
        self._splitter = FrameSplitter(datagram=getattr(transport, "is_datagram", True))
        self.received: Counter[str] = Counter()

    # --- time -----------------------------------------------------------------------

    @property
    def duration_us(self) -> int:
        """Boot time at which the last keyframe is reached (0 when holding still)."""
        span = self.trajectory.end_us - self.trajectory.start_us
        return 0 if self.speed == 0 else int(span / self.speed)

    def trajectory_time_us(self, boot_us: int) -> float:
        """Trajectory (dataset) time shown at a boot time."""
        span = self.trajectory.end_us - self.trajectory.start_us
        dt = self.speed * boot_us
        if self.loop and span > 0:
            dt = dt % span
        return self.trajectory.start_us + dt

    def boot_us_of(self, t_traj_us: int) -> int:
        """Boot time at which a trajectory time is shown (first pass)."""
        if self.speed == 0:
            return 0 if t_traj_us == self.trajectory.start_us else -1
        return round((t_traj_us - self.trajectory.start_us) / self.speed)

    def state_at_boot_ms(self, boot_ms: int) -> BodyState:
        return self.trajectory.state(self.trajectory_time_us(boot_ms * 1000))

    def set_rates(self, rates_hz: dict[str, float], only: bool = False) -> None:
        """Change stream rates (Hz, 0 = off); ``only`` turns every other stream off."""
        if only:
            self.rates_hz = dict.fromkeys(self.rates_hz, 0.0)
        for name, hz in rates_hz.items():
            if name not in PX4_ONBOARD_RATES_HZ:
                raise KeyError(f"the replay vehicle does not stream {name}")
            self.rates_hz[name] = float(hz)
            self._next_due_us[name] = self.clock_us()

    # --- sending ----------------------------------------------------------------------

    def step(self) -> int:
        """Send every message that is due now; returns the boot time (µs) of the next one."""
        now = self.clock_us()
        for name, due in self._next_due_us.items():
            hz = self.rates_hz.get(name, 0.0)
            if hz <= 0 or now < due:
                continue
            self.send_message(name, now // 1000)
            interval = int(1e6 / hz)
            # keep the cadence, but never burst to catch up after a stall
            self._next_due_us[name] = due + interval if now - due < interval else now + interval
        while self._next_trigger < len(self._triggers) and 0 <= self._triggers[self._next_trigger][0] <= now:
            t_boot_us, index = self._triggers[self._next_trigger]
            self._send(self.mav.camera_trigger_encode(t_boot_us, index))
            self._next_trigger += 1
        upcoming = [d for n, d in self._next_due_us.items() if self.rates_hz.get(n, 0) > 0]
        if self._next_trigger < len(self._triggers) and self._triggers[self._next_trigger][0] >= 0:
            upcoming.append(self._triggers[self._next_trigger][0])
        return min(upcoming) if upcoming else now + 100_000

    def _send(self, msg: Any) -> None:
        self.mav.send(msg)
        self.sent[msg.get_type()] += 1

    def encode(self, name: str, boot_ms: int) -> Any:
        """The message ``name`` as this vehicle would send it at ``boot_ms``."""
        m = self.mav
        if name == "HEARTBEAT":
            return m.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4,
                                      MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_SAFETY_ARMED,
                                      PX4_CUSTOM_MODE_AUTO_MISSION, MAV_STATE_ACTIVE)
        if name == "SYSTEM_TIME":
            return m.system_time_encode(self.boot_unix_us + boot_ms * 1000, boot_ms)
        if name == "TIMESYNC":
            return m.timesync_encode(0, boot_ms * 1_000_000)
        if name == "AUTOPILOT_VERSION":
            caps = self.d.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | self.d.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            return m.autopilot_version_encode(caps, 0x010F0000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)
        s = self.state_at_boot_ms(boot_ms)
        R_ned_from_frd = NED_FROM_ENU @ s.R_world_from_body @ FLU_FROM_FRD
        rates_frd = FLU_FROM_FRD @ s.omega_body_rad_s
        if name == "ATTITUDE":
            roll, pitch, yaw = frd_attitude_from_enu(s.R_world_from_body)
            return m.attitude_encode(boot_ms, roll, pitch, yaw, *rates_frd)
        if name == "ATTITUDE_QUATERNION":
            q = matrix_to_quat(R_ned_from_frd)
            return m.attitude_quaternion_encode(boot_ms, *q, *rates_frd, [0.0] * 4)
        p_ned = ned_from_enu_xyz(s.xyz_world_m)
        v_ned = ned_from_enu_xyz(s.vel_world_m_s)
        if name == "LOCAL_POSITION_NED":
            return m.local_position_ned_encode(boot_ms, *p_ned, *v_ned)
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = geodetic_from_enu(s.xyz_world_m, self.origin)
            yaw_ned = frd_attitude_from_enu(s.R_world_from_body)[2]
            hdg_cdeg = round(math.degrees(yaw_ned) * 100) % 36000
            v_cm = np.round(v_ned * 100).astype(int)
            return m.global_position_int_encode(boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                                round(s.xyz_world_m[2] * 1000), *v_cm.tolist(), hdg_cdeg)
        if name == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            nan = float("nan")
            return m.gimbal_device_attitude_status_encode(0, 0, boot_ms, GIMBAL_FLAGS_DOWN, list(GIMBAL_Q_DOWN),
                                                          0.0, 0.0, 0.0, 0, nan, nan, 0)
        raise KeyError(f"the replay vehicle does not produce {name}")

    def send_message(self, name: str, boot_ms: int) -> None:
        self._send(self.encode(name, boot_ms))

    # --- receiving --------------------------------------------------------------------

    def handle_bytes(self, data: bytes) -> None:
        """Parse received bytes and answer; a malformed packet is counted, never raised."""
        for frame in self._splitter.feed(data):  # one datagram at a time: junk cannot swallow the next
            try:
                msg = self.mav.decode(bytearray(frame))
            except Exception:  # a malformed packet must never stop the vehicle
                self.received["parse_errors"] += 1
                continue
            self.handle(msg)

    def _msg_name(self, msg_id: float) -> str | None:
        cls = self.d.mavlink_map.get(int(msg_id))
        return None if cls is None else cls.msgname

    def handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        self.received[mtype] += 1
        if mtype == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answer with our boot time in ns
                self._send(self.mav.timesync_encode(self.clock_us() * 1000, msg.ts1))
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system not in (0, self.sysid):
                return
            result = self._command(int(msg.command), msg.param1, msg.param2)
            self._send(self.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                   msg.get_srcComponent()))
            if result == MAV_RESULT_ACCEPTED:
                self._after_command(int(msg.command), msg.param1)
            return
        if mtype == "REQUEST_DATA_STREAM" and msg.target_system in (0, self.sysid):
            for name in DATA_STREAMS.get(int(msg.req_stream_id), ()):
                self.rates_hz[name] = float(msg.req_message_rate) if msg.start_stop else 0.0
                self._next_due_us.setdefault(name, 0)

    def _command(self, command: int, param1: float, param2: float) -> int:
        if command == MAV_CMD_SET_MESSAGE_INTERVAL:
            name = self._msg_name(param1)
            if name is None or (name not in PX4_ONBOARD_RATES_HZ and name != "CAMERA_TRIGGER"):
                return MAV_RESULT_DENIED
            if name == "CAMERA_TRIGGER":
                return MAV_RESULT_ACCEPTED  # sent at keyframes, not at a rate
            if param2 < 0:
                self.rates_hz[name] = 0.0
            elif param2 == 0:
                self.rates_hz[name] = PX4_ONBOARD_RATES_HZ[name]
            else:
                self.rates_hz[name] = 1e6 / float(param2)
            self._next_due_us[name] = self.clock_us()
            return MAV_RESULT_ACCEPTED
        if command == MAV_CMD_GET_MESSAGE_INTERVAL:
            return MAV_RESULT_ACCEPTED if self._msg_name(param1) in PX4_ONBOARD_RATES_HZ else MAV_RESULT_DENIED
        if command == MAV_CMD_REQUEST_MESSAGE:
            name = self._msg_name(param1)
            ok = name in PX4_ONBOARD_RATES_HZ or name == "AUTOPILOT_VERSION"
            return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        if command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _after_command(self, command: int, param1: float) -> None:
        now_ms = self.clock_us() // 1000
        if command == MAV_CMD_REQUEST_MESSAGE:
            self.send_message(self._msg_name(param1) or "", now_ms)
        elif command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.send_message("AUTOPILOT_VERSION", now_ms)
        elif command == MAV_CMD_GET_MESSAGE_INTERVAL:
            name = self._msg_name(param1) or ""
            hz = self.rates_hz.get(name, 0.0)
            self._send(self.mav.message_interval_encode(int(param1), int(1e6 / hz) if hz > 0 else -1))


class _Sink:
    def __init__(self, transport: Transport) -> None:
        self.transport = transport

    def write(self, data: bytes) -> None:
        self.transport.send(bytes(data))
