"""Cameras and rigs as values: projection, triangulation, calibration formats."""

from streamcap.cameras.calibration import (
    FORMATS,
    CalibrationError,
    check_camera_names,
    check_capture_rig,
    detect_format,
    load_calibration,
    save_calibration,
)
from streamcap.cameras.camera import Camera, Rig
from streamcap.cameras.geometry import epipolar_distance, fundamental_matrix, ray_distance
from streamcap.cameras.triangulation import Triangulation, reprojection_error, triangulate, triangulate_dlt

__all__ = [
    "FORMATS",
    "CalibrationError",
    "Camera",
    "Rig",
    "Triangulation",
    "check_camera_names",
    "check_capture_rig",
    "detect_format",
    "epipolar_distance",
    "fundamental_matrix",
    "load_calibration",
    "ray_distance",
    "reprojection_error",
    "save_calibration",
    "triangulate",
    "triangulate_dlt",
]
