"""A small, fast synthetic capture for the engine tests (independent of the studio): two stick
figures (BODY_25 points of a standing adult, z up) walking slowly in front of a ring of cameras,
projected exactly, with a little seeded pixel noise. Not a test module."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from conftest import ring_rig
from streamcap.cameras.camera import Rig
from streamcap.frames import Detection2D, MultiViewFrame

# BODY_25 of a standing adult facing +y, metres, z up
BODY25_STANDING = np.array([
    [0, .08, 1.60], [0, 0, 1.45], [-.18, 0, 1.42], [-.22, 0, 1.15], [-.24, .02, .90], [.18, 0, 1.42],
    [.22, 0, 1.15], [.24, .02, .90], [0, 0, .95], [-.10, 0, .93], [-.11, .02, .50], [-.11, 0, .08],
    [.10, 0, .93], [.11, .02, .50], [.11, 0, .08], [-.03, .07, 1.64], [.03, .07, 1.64], [-.07, 0, 1.62],
    [.07, 0, 1.62], [.12, .15, .02], [.15, .13, .02], [.11, -.05, .03], [-.12, .15, .02], [-.15, .13, .02],
    [-.11, -.05, .03],
])
FPS = 30.0




def people_at(frame: int) -> list[np.ndarray]:
    """(25, 3) BODY_25 world points of each person at `frame` (two people, slow walk, sway)."""
    t = frame / FPS
    a = BODY25_STANDING + [-0.8 + 0.3 * np.sin(0.5 * t), 0.1 * np.cos(0.5 * t), 0]
    b = BODY25_STANDING * [1, 1, 0.95] + [0.8, -0.4 + 0.4 * np.sin(0.3 * t), 0]
    return [a, b]


def capture(num_frames: int = 40, num_views: int = 6, seed: int = 0, noise_px: float = 0.5) -> tuple[Rig, list[MultiViewFrame]]:
    rig = ring_rig(num_views, radius=4.0, height=1.6, focal=800.0, image_size=(1280, 720))
    rng = np.random.default_rng(seed)
    frames = []
    for f in range(num_frames):
        views = {}
        for cam in rig:
            dets = []
            for body in people_at(f):
                kp = np.zeros((135, 3))
                kp[:25, :2] = cam.project(body) + rng.normal(0, noise_px, (25, 2))
                kp[:25, 2] = 0.9
                dets.append(Detection2D(kp))
            views[cam.name] = dets[::-1] if f % 2 else dets  # no identity in detection order
        frames.append(MultiViewFrame(index=f, timestamp_ns=int(round(f * 1e9 / FPS)), views=views))
    return rig, frames


def write_openpose_dataset(out: Path, num_frames: int = 40, num_views: int = 6, seed: int = 0) -> tuple[Path, Path]:
    """OpenPose JSON folders + a Pose2Sim TOML calibration -> (pose dir, calibration file)."""
    from streamcap.cameras.calibration import save_calibration
    from streamcap.io.openpose import write_openpose_json

    rig, frames = capture(num_frames, num_views, seed)
    pose = Path(out) / "pose"
    for cam in rig.names:
        (pose / cam).mkdir(parents=True, exist_ok=True)
    for fr in frames:
        for cam, dets in fr.views.items():
            write_openpose_json(pose / cam / f"{cam}_{fr.index:06d}_keypoints.json", dets)
    calib = Path(out) / "calibration.toml"
    save_calibration(rig, calib, "pose2sim")
    return pose, calib


_RECORDINGS: dict[int, Path] = {}


def cached_recording(num_frames: int = 45) -> Path:
    """An engine recording (MCAP) of `capture(num_frames)` run through the real tracker with no
    fit, made once per test process (several test modules replay it)."""
    if num_frames not in _RECORDINGS:
        import atexit
        import shutil
        import tempfile

        from streamcap.session import run_session

        d = Path(tempfile.mkdtemp(prefix="streamcap-engine-test-"))
        atexit.register(shutil.rmtree, d, True)
        pose, calib = write_openpose_dataset(d, num_frames=num_frames)
        out = d / "session.mcap"
        run_session({"session": {"id": "rec"}, "fit": {"enabled": False}, "engine": {"stats_every": 10},
                     "source": {"kind": "openpose", "path": str(pose), "calibration": str(calib)},
                     "sinks": {"mcap": {"path": str(out)}}}, handle_signals=False)
        _RECORDINGS[num_frames] = out
    return _RECORDINGS[num_frames]
