"""Shared numpy-only core: frames, camera, BEV grid, boxes, CARLA/UAV3D conventions.

Imports nothing else of ours, so the edge, the ground station, training and the
simulator all stand on it without pulling each other in.
"""

__version__ = "0.1.0"  # the package's (pyproject.toml); the ONNX files record it as their producer
