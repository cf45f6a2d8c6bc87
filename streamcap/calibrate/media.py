"""Reading board takes: one video file or image folder per camera, frames aligned by index."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from streamcap.calibrate.board import BoardDetector, BoardView
from streamcap.cameras.calibration import CalibrationError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def camera_inputs(items: list[str]) -> dict[str, Path]:
    """["cam1=a.mp4", "b/"] -> {"cam1": a.mp4, "b": b/}: NAME=PATH, or PATH named by its stem."""
    out: dict[str, Path] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep:
            path, name = item, Path(item.rstrip("/")).stem
        p = Path(path)
        if not p.exists():
            raise CalibrationError(f"camera {name!r}: input {p} not found (expected a video file or a folder of images)")
        if name in out:
            raise CalibrationError(f"camera {name!r}: given twice ({out[name]} and {p}); name inputs NAME=PATH")
        out[name] = p
    return out


def read_frames(path: Path, every: int = 1) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, grey image) of a video or an image folder (sorted by name), every `every`-th frame."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise CalibrationError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        for i, f in enumerate(files):
            if i % every == 0:
                image = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                if image is None:
                    raise CalibrationError(f"{f}: not a readable image")
                yield i, image
        return
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CalibrationError(f"{path}: cannot open the video")
    try:
        i = 0
        while True:
            if i % every == 0:
                ok, image = cap.read()
                if not ok:
                    break
                yield i, cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            elif not cap.grab():
                break
            i += 1
    finally:
        cap.release()


def detect_take(inputs: dict[str, Path], detector: BoardDetector, every: int = 1, progress=None):
    """Board views of every camera -> (views {camera: {frame: BoardView}}, sizes {camera: (w, h)},
    frames_read {camera: n}, diagnoses {camera: why the board is not found} for cameras with no view)."""
    views: dict[str, dict[int, BoardView]] = {}
    sizes, counts, diagnoses = {}, {}, {}
    for name, path in inputs.items():
        views[name], samples = {}, []
        n = 0
        for f, image in read_frames(path, every):
            n += 1
            size = (image.shape[1], image.shape[0])
            if sizes.setdefault(name, size) != size:
                raise CalibrationError(f"camera {name!r}: {path} frame {f} is {size[0]}x{size[1]}, earlier frames "
                                       f"{sizes[name][0]}x{sizes[name][1]}: one camera, one image size")
            v = detector.detect(image)
            if v is not None:
                views[name][f] = v
            elif len(samples) < 8 and n % 5 == 1:
                samples.append(image)
            if progress:
                progress(name, f, v)
        if n == 0:
            raise CalibrationError(f"camera {name!r}: {path} has no frames")
        counts[name] = n
        if not views[name]:
            diagnoses[name] = detector.diagnose(samples)
    return views, sizes, counts, diagnoses
