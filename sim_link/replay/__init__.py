"""Replay a UAV3D-format dataset as MAVLink autopilots (the flight controller's stand-in in tests).

* :mod:`sim_link.replay.trajectory` -- a smooth trajectory through keyframe poses
  (cubic Hermite / Catmull-Rom positions, squad attitudes).
* :mod:`sim_link.replay.vehicle` -- one emulated PX4-like vehicle: telemetry at PX4
  onboard rates, CAMERA_TRIGGER at keyframes, answers to TIMESYNC and commands.
* :mod:`sim_link.replay.swarm` -- one vehicle per UAV of a scene, on one bounded loop.
* :mod:`lif.pose_accuracy` -- pose interpolation error through the whole MAVLink path.
"""
