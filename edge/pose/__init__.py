"""Pose ingestion: autopilot telemetry over MAVLink -> a time-indexed pose of the UAV and its cameras.

* :mod:`lifcore.geodesy` (shared core) -- geodetic <-> local ENU on a flat-earth tangent plane.
* :mod:`edge.pose.convert` -- MAVLink NED/FRD telemetry (and gimbal attitude) -> world ENU transforms;
  plausibility checks on every field.
* :mod:`edge.pose.clock` -- the autopilot clock offset from TIMESYNC (low-RTT replies kept), else from
  telemetry arrival times, else SYSTEM_TIME.
* :mod:`edge.pose.gates` -- speed and acceleration gates: positions no multirotor could fly are rejected.
* :mod:`edge.pose.buffer` -- the bounded pose buffer: pose at any time (lerp position, slerp attitude).
* :mod:`edge.pose.source` -- the MAVLink source: connects, locks onto the autopilot's address (and its
  signing key), requests rates, feeds the buffer, refuses poses older than the age limit.
"""
