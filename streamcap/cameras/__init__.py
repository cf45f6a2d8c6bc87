"""Cameras and rigs as values: projection, triangulation, calibration formats."""

from streamcap.cameras.camera import Camera, Rig

__all__ = ["Camera", "Rig"]
