"""Calibration file formats: readers and writers for the rigs users actually have.

Formats (all read into the OpenCV convention of streamcap.cameras.camera, metres):
- "easymocap":  a directory with intri.yml (names, K_<cam>, dist_<cam>, optional H_/W_) and
                extri.yml (names, R_<cam> Rodrigues, Rot_<cam> 3x3, T_<cam> metres), OpenCV FileStorage YAML.
- "pose2sim":   TOML, one table per camera: name, size [w, h], matrix, distortions [k1, k2, p1, p2(, k3)],
                rotation (Rodrigues), translation (m), fisheye (must be false); plus [metadata].
- "fourdassoc": 4D Association / Shelf calibration.json {"<cam>": {"K": 9, "RT": 12 (3x4 row-major), "imgSize": [w, h]}};
                no distortion.
- "panoptic":   CMU Panoptic calibration_<seq>.json {"cameras": [{name, type, resolution, panel, node, K, distCoef, R, t}]}.
                Panoptic's t is in CENTIMETRES: it is divided by 100 on reading and multiplied on writing.
- "voxelpose":  VoxelPose Shelf/Campus JSON {"<cam>": {R, T, fx, fy, cx, cy, k (3x1), p (2x1)}}: T is the camera
                centre in MILLIMETRES (x_cam = R (X_mm - T)), so t = -R T / 1000; no image size (read as (0, 0)).
                k -> (k1, k2, k3), p -> (p1, p2). VoxelPose's own project_point_radial uses a slightly different
                tangential formula than OpenCV, so files with p != 0 project differently by O(p r^2) (the
                public Shelf and Campus files have p = 0).
Formats without an image size give size (0, 0), meaning unknown. Writers keep full float precision,
so save -> load reproduces a rig to ~1e-12. Writing a camera a format cannot hold (distortion into
fourdassoc, skew into voxelpose, ...) raises unless allow_lossy=True, which drops it with a warning.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from streamcap.cameras.camera import Camera, Rig

FORMATS = ("easymocap", "pose2sim", "fourdassoc", "panoptic", "voxelpose")

# Max |R R^T - I| accepted: real files print R with 4-8 decimals, a wrong matrix is off by far more.
ROTATION_TOLERANCE = 1e-3
# Plausible ranges: focal lengths and principal points in pixels, translations in metres. Beyond
# them a value is a unit or format mistake, and projecting with it overflows.
FOCAL_RANGE_PX = (1.0, 1e6)
MAX_PRINCIPAL_PX = 1e6
MAX_TRANSLATION_M = 1e5
# Two cameras whose centres are closer than this (m) and that look the same way are one pose given twice.
SAME_POSE_M = 1e-3
SAME_POSE_DEG = 0.1


class CalibrationError(ValueError):
    """A calibration file (or detections against it) is malformed or inconsistent."""


class _Where:
    """Error context: which file and camera; fail(field, what) raises CalibrationError naming all three."""

    def __init__(self, path: Path | str, camera: str | None = None):
        self.path = str(path)
        self.camera = camera

    def at(self, camera: str) -> _Where:
        return _Where(self.path, camera)

    def fail(self, field: str, what: str) -> CalibrationError:
        cam = f", camera {self.camera!r}" if self.camera is not None else ""
        return CalibrationError(f"{self.path}{cam}, field {field!r}: {what}")


def _array(where: _Where, field: str, value: Any, shapes: Iterable[tuple[int, ...]], shape: tuple[int, ...]) -> np.ndarray:
    """value as float64 reshaped to shape, if its own shape is one of shapes; finite."""
    shapes = tuple(shapes)
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise where.fail(field, f"expected numbers of shape {' or '.join(map(str, shapes))}, got {value!r:.80}") from None
    if a.shape not in shapes:
        raise where.fail(field, f"expected shape {' or '.join(map(str, shapes))}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise where.fail(field, f"expected finite numbers, got {a.ravel().tolist()}")
    return a.reshape(shape)


def _number(where: _Where, field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise where.fail(field, f"expected a finite number, got {value!r}")
    return float(value)


def _key(where: _Where, table: dict, field: str) -> Any:
    if not isinstance(table, dict):
        raise where.fail(field, f"expected a table/object holding {field!r}, got {type(table).__name__}")
    if field not in table:
        raise where.fail(field, f"missing (keys present: {sorted(table)})")
    return table[field]


def _distortion(where: _Where, field: str, value: Any) -> np.ndarray:
    try:
        d = np.asarray(value, dtype=np.float64) if isinstance(value, (list, tuple, np.ndarray)) else None
    except (TypeError, ValueError):
        d = None
    if d is None or d.size not in (0, 4, 5, 8, 12, 14) or (d.ndim > 1 and sorted(d.shape)[:-1] != [1] * (d.ndim - 1)):
        raise where.fail(field, f"expected 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {value!r:.80}")
    d = d.ravel()
    if not np.all(np.isfinite(d)):
        raise where.fail(field, f"expected finite numbers, got {d.tolist()}")
    if np.any(d[5:] != 0):
        raise where.fail(field, "rational / thin-prism / tilt terms beyond k3 are not supported")
    out = np.zeros(5)
    out[: min(5, d.size)] = d[:5]
    return out


def _camera(where: _Where, name: str, K, dist, R, t, size, fields: dict[str, str], where_R: _Where | None = None) -> Camera:
    """Validate and build a Camera; fields maps "K", "R", "size" to the format's own field names.

    where_R: context of the extrinsics when they live in another file (EasyMocap's extri.yml).
    """
    K = np.asarray(K, dtype=np.float64)
    lo, hi = FOCAL_RANGE_PX
    if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi):
        raise where.fail(fields["K"], f"focal lengths must be positive pixels in [{lo:g}, {hi:g}], got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if np.abs(K[:2, 2]).max() > MAX_PRINCIPAL_PX or abs(K[0, 1]) > hi:
        raise where.fail(fields["K"], f"principal point / skew must be pixels within {MAX_PRINCIPAL_PX:g}, got {K[:2].tolist()}")
    if abs(K[1, 0]) > 1e-9 or np.abs(K[2] - [0, 0, 1]).max() > 1e-6:
        raise where.fail(fields["K"], f"expected an upper-triangular intrinsic matrix with last row (0, 0, 1), got {K.tolist()}")
    R = np.asarray(R, dtype=np.float64)
    ortho = np.abs(R @ R.T - np.eye(3)).max()
    if ortho > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise (where_R or where).fail(
            fields["R"],
            f"not a rotation: max |R R^T - I| = {ortho:.3g} (tolerance {ROTATION_TOLERANCE}), det = {np.linalg.det(R):.6g}",
        )
    if np.abs(np.asarray(t, dtype=np.float64)).max() > MAX_TRANSLATION_M:
        raise (where_R or where).fail("translation", f"expected metres within {MAX_TRANSLATION_M:g}, got {np.asarray(t).tolist()}")
    w, h = size
    if w < 0 or h < 0 or w != int(w) or h != int(h):
        raise where.fail(fields["size"], f"expected non-negative integer (width, height), got {size}")
    return Camera(name=name, K=K, dist=dist, R=R, t=t, size=(int(w), int(h)))


def _rig(where: _Where, cameras: list[Camera]) -> Rig:
    if not cameras:
        raise where.fail("cameras", "the file holds no camera")
    names = [c.name for c in cameras]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise where.at(dup[0]).fail("name", f"camera names must be unique, duplicated: {dup}")
    return Rig(tuple(cameras))


def _rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def _matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


def _lossy(allow_lossy: bool, fmt: str, camera: Camera, what: str) -> None:
    msg = f"save_calibration({fmt}): camera {camera.name!r}: the format cannot hold {what}"
    if not allow_lossy:
        raise CalibrationError(msg + " (pass allow_lossy=True to drop it)")
    warnings.warn(msg + "; dropped", stacklevel=3)


def _read_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{path}: not valid JSON: {e}") from None


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


# ---------------------------------------------------------------- 4D Association / Shelf

def _read_fourdassoc(path: Path) -> Rig:
    data = _read_json(path)
    where = _Where(path)
    if not isinstance(data, dict):
        raise where.fail("<root>", "expected an object of cameras keyed by name")
    cams = []
    for name, c in data.items():
        w = where.at(name)
        K = _array(w, "K", _key(w, c, "K"), [(9,), (3, 3)], (3, 3))
        RT = _array(w, "RT", _key(w, c, "RT"), [(12,), (3, 4)], (3, 4))
        size = _array(w, "imgSize", _key(w, c, "imgSize"), [(2,)], (2,))
        cams.append(_camera(w, name, K, np.zeros(5), RT[:, :3], RT[:, 3], size, {"K": "K", "R": "RT", "size": "imgSize"}))
    return _rig(where, cams)


def _write_fourdassoc(rig: Rig, path: Path, allow_lossy: bool) -> None:
    out = {}
    for c in rig:
        if c.has_distortion:
            _lossy(allow_lossy, "fourdassoc", c, f"distortion {c.dist.tolist()}")
        out[c.name] = {
            "K": c.K.ravel().tolist(),
            "RT": np.hstack([c.R, c.t[:, None]]).ravel().tolist(),
            "imgSize": list(c.size),
        }
    _write_json(path, out)


# ---------------------------------------------------------------- VoxelPose

def _read_voxelpose(path: Path) -> Rig:
    data = _read_json(path)
    where = _Where(path)
    if not isinstance(data, dict):
        raise where.fail("<root>", "expected an object of cameras keyed by name")
    cams = []
    for name, c in data.items():
        w = where.at(name)
        R = _array(w, "R", _key(w, c, "R"), [(3, 3)], (3, 3))
        T = _array(w, "T", _key(w, c, "T"), [(3, 1), (3,)], (3,))
        fx, fy, cx, cy = (_number(w, f, _key(w, c, f)) for f in ("fx", "fy", "cx", "cy"))
        k = _array(w, "k", c.get("k", np.zeros(3)), [(3, 1), (3,)], (3,))
        p = _array(w, "p", c.get("p", np.zeros(2)), [(2, 1), (2,)], (2,))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.array([k[0], k[1], p[0], p[1], k[2]])
        t = -(R @ T) / 1000.0
        cams.append(_camera(w, name, K, dist, R, t, (0, 0), {"K": "fx", "R": "R", "size": "size"}))
    return _rig(where, cams)


def _write_voxelpose(rig: Rig, path: Path, allow_lossy: bool) -> None:
    out = {}
    for c in rig:
        if c.K[0, 1] != 0:
            _lossy(allow_lossy, "voxelpose", c, f"skew K[0, 1] = {c.K[0, 1]}")
        k1, k2, p1, p2, k3 = c.dist
        # solve rather than R.T: files print R to ~6 digits, and t must come back exactly
        T = -np.linalg.solve(c.R, c.t) * 1000.0
        out[c.name] = {
            "k": [[k1], [k2], [k3]],
            "p": [[p1], [p2]],
            "R": c.R.tolist(),
            "T": T.reshape(3, 1).tolist(),
            "fx": c.K[0, 0], "fy": c.K[1, 1], "cx": c.K[0, 2], "cy": c.K[1, 2],
        }
    _write_json(path, out)


# ---------------------------------------------------------------- CMU Panoptic

_PANOPTIC_NAME = re.compile(r"^(\d+)_(\d+)$")


def _read_panoptic(path: Path) -> Rig:
    data = _read_json(path)
    where = _Where(path)
    cameras = _key(where, data, "cameras")
    if not isinstance(cameras, list):
        raise where.fail("cameras", f"expected a list of cameras, got {type(cameras).__name__}")
    cams = []
    for i, c in enumerate(cameras):
        name = _key(where.at(f"#{i}"), c, "name")
        w = where.at(str(name))
        K = _array(w, "K", _key(w, c, "K"), [(3, 3)], (3, 3))
        dist = _distortion(w, "distCoef", _key(w, c, "distCoef"))
        R = _array(w, "R", _key(w, c, "R"), [(3, 3)], (3, 3))
        t_cm = _array(w, "t", _key(w, c, "t"), [(3, 1), (3,)], (3,))
        size = _array(w, "resolution", _key(w, c, "resolution"), [(2,)], (2,))
        cams.append(_camera(w, str(name), K, dist, R, t_cm / 100.0, size, {"K": "K", "R": "R", "size": "resolution"}))
    return _rig(where, cams)


def _write_panoptic(rig: Rig, path: Path, allow_lossy: bool) -> None:
    cams = []
    for c in rig:
        m = _PANOPTIC_NAME.match(c.name)
        panel, node = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
        # Panoptic's naming: panel 0 holds the HD cameras, panel 50 the Kinects, 1..20 the VGA panels
        kind = "hd" if panel == 0 else "kinect-color" if panel == 50 else "vga"
        cams.append({
            "name": c.name, "type": kind, "resolution": list(c.size), "panel": panel, "node": node,
            "K": c.K.tolist(), "distCoef": c.dist.tolist(), "R": c.R.tolist(),
            "t": (c.t * 100.0).reshape(3, 1).tolist(),
        })
    _write_json(path, {"calibDataSource": "streamcap", "cameras": cams})


# ---------------------------------------------------------------- Pose2Sim TOML

def _read_pose2sim(path: Path) -> Rig:
    where = _Where(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(f"{path}: not valid TOML: {e}") from None
    cams = []
    for section, c in data.items():
        if section == "metadata":
            continue
        w = where.at(section)
        if not isinstance(c, dict):
            raise w.fail(section, f"expected a camera table, got {type(c).__name__}")
        name = c.get("name", section)
        if not isinstance(name, str) or not name:
            raise w.fail("name", f"expected a non-empty string, got {name!r}")
        w = where.at(name)
        if c.get("fisheye", False):
            raise w.fail("fisheye", "fisheye cameras are not supported (OpenCV pinhole model only)")
        size = _array(w, "size", _key(w, c, "size"), [(2,)], (2,))
        K = _array(w, "matrix", _key(w, c, "matrix"), [(3, 3)], (3, 3))
        dist = _distortion(w, "distortions", _key(w, c, "distortions"))
        rvec = _array(w, "rotation", _key(w, c, "rotation"), [(3,)], (3,))
        t = _array(w, "translation", _key(w, c, "translation"), [(3,)], (3,))
        R = _rodrigues_to_matrix(rvec)
        cams.append(_camera(w, name, K, dist, R, t, size, {"K": "matrix", "R": "rotation", "size": "size"}))
    return _rig(where, cams)


def _toml_float(x: float) -> str:
    return repr(float(x))


def _toml_list(values) -> str:
    return "[ " + ", ".join(_toml_float(v) for v in values) + "]"


def _toml_key(name: str) -> str:
    return name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else json.dumps(name)


def _write_pose2sim(rig: Rig, path: Path, allow_lossy: bool) -> None:
    lines = []
    for c in rig:
        dist = c.dist if c.dist[4] != 0 else c.dist[:4]
        # Pose2Sim stores a rotation vector: a rig R that is not exactly orthonormal is re-orthonormalised
        lines += [
            f"[{_toml_key(c.name)}]",
            f"name = {json.dumps(c.name)}",
            f"size = {_toml_list(c.size)}",
            "matrix = [ " + ", ".join(_toml_list(row) for row in c.K) + "]",
            f"distortions = {_toml_list(dist)}",
            f"rotation = {_toml_list(_matrix_to_rodrigues(c.R))}",
            f"translation = {_toml_list(c.t)}",
            "fisheye = false",
            "",
        ]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines), encoding="utf-8")


# ---------------------------------------------------------------- EasyMocap / OpenCV YAML

def _fs_open(path: Path) -> cv2.FileStorage:
    if not path.is_file():
        raise CalibrationError(f"{path}: file not found (an EasyMocap calibration needs intri.yml and extri.yml)")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise CalibrationError(f"{path}: not a readable OpenCV YAML file: {str(e).strip().splitlines()[-1]}") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV YAML file")
    return fs


def _fs_names(where: _Where, fs: cv2.FileStorage) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise where.fail("names", "missing or not a list of camera names")
    names = []
    for i in range(node.size()):
        item = node.at(i)
        names.append(item.string() if item.isString() else str(int(item.real())))
    return names


def _fs_mat(where: _Where, fs: cv2.FileStorage, field: str, required: bool = True) -> np.ndarray | None:
    node = fs.getNode(field)
    if node.empty():
        if required:
            raise where.fail(field, "missing")
        return None
    m = node.mat()
    if m is None:
        raise where.fail(field, "expected an !!opencv-matrix")
    return np.asarray(m, dtype=np.float64)


def _read_easymocap(directory: Path) -> Rig:
    intri_path, extri_path = directory / "intri.yml", directory / "extri.yml"
    intri, extri = _fs_open(intri_path), _fs_open(extri_path)
    wi, we = _Where(intri_path), _Where(extri_path)
    names = _fs_names(wi, intri)
    extri_names = _fs_names(we, extri)
    if sorted(extri_names) != sorted(names):
        raise we.fail("names", f"cameras differ from intri.yml: intri {names}, extri {extri_names}")
    cams = []
    for name in names:
        ci, ce = wi.at(name), we.at(name)
        K = _array(ci, f"K_{name}", _fs_mat(ci, intri, f"K_{name}"), [(3, 3)], (3, 3))
        dist = _fs_mat(ci, intri, f"dist_{name}", required=False)
        if dist is None:
            dist = _fs_mat(ci, intri, f"D_{name}", required=False)
        dist = np.zeros(5) if dist is None else _distortion(ci, f"dist_{name}", dist)
        size = [0, 0]
        for j, key in enumerate((f"W_{name}", f"H_{name}")):
            node = intri.getNode(key)
            if not node.empty():
                size[j] = _number(ci, key, node.real())
        T = _array(ce, f"T_{name}", _fs_mat(ce, extri, f"T_{name}"), [(3, 1), (1, 3)], (3,))
        Rot = _fs_mat(ce, extri, f"Rot_{name}", required=False)
        Rvec = _fs_mat(ce, extri, f"R_{name}", required=Rot is None)
        field = f"Rot_{name}" if Rot is not None else f"R_{name}"
        if Rot is not None:
            R = _array(ce, field, Rot, [(3, 3)], (3, 3))
        else:
            R = _rodrigues_to_matrix(_array(ce, field, Rvec, [(3, 1), (1, 3)], (3,)))
        fields = {"K": f"K_{name}", "R": field, "size": f"W_{name}/H_{name}"}
        cams.append(_camera(ci, name, K, dist, R, T, size, fields, where_R=ce))
        if Rot is not None and Rvec is not None:  # EasyMocap itself reads R_, so both must agree
            R_from_vec = _rodrigues_to_matrix(_array(ce, f"R_{name}", Rvec, [(3, 1), (1, 3)], (3,)))
            if np.abs(R_from_vec - R).max() > ROTATION_TOLERANCE:
                raise ce.fail(f"R_{name}", f"Rodrigues vector disagrees with Rot_{name} by {np.abs(R_from_vec - R).max():.3g}")
    intri.release()
    extri.release()
    return _rig(wi, cams)


def _yaml_matrix(key: str, m: np.ndarray) -> list[str]:
    m = np.atleast_2d(m)
    return [
        f"{key}: !!opencv-matrix",
        f"  rows: {m.shape[0]}",
        f"  cols: {m.shape[1]}",
        "  dt: d",
        "  data: [" + ", ".join(repr(float(v)) for v in m.ravel()) + "]",
    ]


def _write_easymocap(rig: Rig, directory: Path, allow_lossy: bool) -> None:
    for c in rig:
        if not re.fullmatch(r"[A-Za-z0-9_-]+", c.name):
            raise CalibrationError(
                f"save_calibration(easymocap): camera name {c.name!r} cannot form the YAML keys K_<name>; use letters, digits, _ or -"
            )
    header = ["%YAML:1.0", "---", "names:"] + [f"  - {json.dumps(c.name)}" for c in rig]
    intri, extri = list(header), list(header)
    for c in rig:
        intri += _yaml_matrix(f"K_{c.name}", c.K) + _yaml_matrix(f"dist_{c.name}", c.dist[None])
        if c.size != (0, 0):
            intri += [f"H_{c.name}: {c.size[1]}", f"W_{c.name}: {c.size[0]}"]
        extri += _yaml_matrix(f"R_{c.name}", _matrix_to_rodrigues(c.R)[:, None])
        extri += _yaml_matrix(f"Rot_{c.name}", c.R) + _yaml_matrix(f"T_{c.name}", c.t[:, None])
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "intri.yml").write_text("\n".join(intri) + "\n", encoding="utf-8")
    (directory / "extri.yml").write_text("\n".join(extri) + "\n", encoding="utf-8")


# ---------------------------------------------------------------- entry points

_READERS = {
    "easymocap": _read_easymocap,
    "pose2sim": _read_pose2sim,
    "fourdassoc": _read_fourdassoc,
    "panoptic": _read_panoptic,
    "voxelpose": _read_voxelpose,
}
_WRITERS = {
    "easymocap": _write_easymocap,
    "pose2sim": _write_pose2sim,
    "fourdassoc": _write_fourdassoc,
    "panoptic": _write_panoptic,
    "voxelpose": _write_voxelpose,
}


def _easymocap_dir(path: Path) -> Path | None:
    if path.is_dir() and (path / "intri.yml").is_file() and (path / "extri.yml").is_file():
        return path
    if path.is_file() and path.name in ("intri.yml", "extri.yml"):
        return path.parent
    return None


def detect_format(path: str | Path) -> str:
    """The format name of a calibration at path (a file, or an EasyMocap directory), from its layout and keys."""
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"{path}: calibration not found")
    if _easymocap_dir(path) is not None:
        return "easymocap"
    if path.is_dir():
        raise CalibrationError(f"{path}: a directory, but without intri.yml and extri.yml (EasyMocap)")
    if path.suffix.lower() == ".toml":
        return "pose2sim"
    if path.suffix.lower() == ".json":
        data = _read_json(path)
        if isinstance(data, dict) and "cameras" in data:
            return "panoptic"
        if isinstance(data, dict) and data and all(isinstance(v, dict) for v in data.values()):
            first = next(iter(data.values()))
            if {"K", "RT"} <= first.keys():
                return "fourdassoc"
            if {"R", "T", "fx"} <= first.keys():
                return "voxelpose"
        raise CalibrationError(
            f"{path}: JSON calibration of unknown layout (expected {{'cameras': [...]}} for Panoptic, "
            "{'<cam>': {'K', 'RT', 'imgSize'}} for 4D Association, {'<cam>': {'R', 'T', 'fx', ...}} for VoxelPose)"
        )
    raise CalibrationError(f"{path}: unknown calibration type (expected a .toml, a .json or an intri.yml/extri.yml directory)")


def load_calibration(path: str | Path, format: str | None = None) -> Rig:
    """Read a calibration (file, or EasyMocap directory) into a Rig; format is one of FORMATS or detected."""
    path = Path(path)
    fmt = detect_format(path) if format is None else format
    if fmt not in _READERS:
        raise CalibrationError(f"{path}: unknown calibration format {fmt!r}; expected one of {FORMATS}")
    if fmt == "easymocap":
        directory = _easymocap_dir(path) or path
        return _read_easymocap(directory)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    return _READERS[fmt](path)


def save_calibration(rig: Rig, path: str | Path, format: str, allow_lossy: bool = False) -> None:
    """Write rig to path (for "easymocap", a directory receiving intri.yml and extri.yml) in format."""
    if format not in _WRITERS:
        raise CalibrationError(f"save_calibration: unknown format {format!r}; expected one of {FORMATS}")
    _WRITERS[format](rig, Path(path), allow_lossy)


def check_capture_rig(rig: Rig, source: str) -> None:
    """Raise CalibrationError if rig cannot triangulate anything: fewer than two cameras, or two
    cameras with the same pose (a calibration that repeats one camera)."""
    if len(rig) < 2:
        raise CalibrationError(f"{source}: the calibration has {len(rig)} camera(s) {rig.names}; 3D capture needs at least 2")
    centres = np.stack([c.center for c in rig])
    for i in range(len(rig)):
        for j in range(i + 1, len(rig)):
            turn = np.degrees(np.arccos(np.clip((np.trace(rig[i].R @ rig[j].R.T) - 1) / 2, -1.0, 1.0)))
            if np.linalg.norm(centres[i] - centres[j]) < SAME_POSE_M and turn < SAME_POSE_DEG:
                raise CalibrationError(f"{source}: cameras {rig[i].name!r} and {rig[j].name!r} have the same pose "
                                       f"(centres {np.linalg.norm(centres[i] - centres[j]) * 1000:.2f} mm apart, {turn:.3f} deg): "
                                       "nothing can be triangulated from them; is one camera's calibration copied to the other?")


def check_camera_names(rig: Rig, names: Iterable[str], source: str) -> None:
    """Raise CalibrationError if any camera name used by source (e.g. a detection folder) is not in rig."""
    names = list(names)
    unknown = [n for n in names if n not in rig.names]
    if unknown:
        raise CalibrationError(
            f"{source}: camera(s) {unknown} not in the calibration; detections have {names}, calibration has {rig.names}"
        )
