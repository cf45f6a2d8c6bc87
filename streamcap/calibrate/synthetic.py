"""Synthetic board takes with known truth: a ChArUco or checkerboard rendered through cameras with
known intrinsics, distortion and poses (exact distortion by inverse mapping, 2x supersampling,
blur, noise, occluders, boards partly out of view). For tests and tools/bench_calibration.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from streamcap.calibrate.board import BoardSpec
from streamcap.calibrate.board_rig import BOARD_TO_FLOOR
from streamcap.calibrate.kernels import rotation_angle_deg, similarity
from streamcap.cameras.camera import Camera, Rig
from streamcap.frames import Detection2D, MultiViewFrame

SUPERSAMPLE = 2


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World -> camera rotation of a camera at centre looking at target, image y down (world Z up)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def ring_rig(num_cameras: int, size: tuple[int, int] = (640, 480), radius: float = 2.6, height: float = 1.9,
             seed: int = 0) -> Rig:
    """Cameras on a circle looking at (0, 0, 0.7), each with its own focal length, principal point and distortion."""
    rng = np.random.default_rng(seed)
    w, h = size
    cams = []
    for i in range(num_cameras):
        a = 2 * np.pi * i / num_cameras + rng.uniform(-0.15, 0.15)
        centre = np.array([radius * np.cos(a), radius * np.sin(a), height + rng.uniform(-0.2, 0.2)])
        R = look_at(centre, np.array([0.0, 0.0, 0.7]) + rng.uniform(-0.1, 0.1, 3))
        f = w * rng.uniform(0.85, 1.05)
        K = np.array([[f, 0, w / 2 + rng.uniform(-12, 12)], [0, f * rng.uniform(0.998, 1.002), h / 2 + rng.uniform(-12, 12)], [0, 0, 1]])
        dist = np.array([rng.uniform(-0.25, -0.05), rng.uniform(0.0, 0.08), rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0])
        cams.append(Camera(f"cam{i + 1:02d}", K, dist, R, -R @ centre, size))
    return Rig(tuple(cams))


def _facing(normal_out: np.ndarray, roll: float) -> np.ndarray:
    """Board -> world rotation of a board whose printed face looks along normal_out, rolled about it."""
    z_b = -normal_out / np.linalg.norm(normal_out)  # board z points into the board, away from its viewers
    x_b = np.cross([0.0, 0.0, 1.0], z_b)
    x_b /= np.linalg.norm(x_b)
    y_b = np.cross(z_b, x_b)
    c, s = np.cos(roll), np.sin(roll)
    return np.stack([c * x_b + s * y_b, -s * x_b + c * y_b, z_b], axis=1)


def board_poses(spec: BoardSpec, rig: Rig, near_per_camera: int, shared: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board -> world poses of a calibration take: first the board face up on the floor with its
    first outer corner at the origin (it defines the world); then, per camera, near_per_camera
    poses held 0.9-1.5 m in front of it, tilted up to ~40 degrees, spread over its image (for the
    intrinsics); then `shared` poses around the room centre facing between neighbouring cameras
    (seen by two or more: for the extrinsics)."""
    rng = np.random.default_rng(seed)
    centre_b = spec.outline().mean(0)
    poses = [(BOARD_TO_FLOOR, np.zeros(3))]
    for cam in rig:
        w, h = cam.size
        for _ in range(near_per_camera):
            depth = rng.uniform(0.9, 1.5)
            uv = np.array([rng.uniform(0.25, 0.75) * w, rng.uniform(0.25, 0.75) * h])
            ray = cam.R.T @ np.append(np.linalg.solve(cam.K[:2, :2], uv - cam.K[:2, 2]), 1.0)
            position = cam.center + depth * ray / np.linalg.norm(ray)
            tilt = rng.uniform(-0.7, 0.7, 2)
            normal = -ray / np.linalg.norm(ray) + cam.R[0] * np.sin(tilt[0]) + cam.R[1] * np.sin(tilt[1])
            R = _facing(normal, rng.uniform(-0.6, 0.6))
            poses.append((R, position - R @ centre_b))
    centres = np.stack([c.center for c in rig])
    for _ in range(shared):
        i = rng.integers(len(rig))
        between = centres[i] + centres[(i + 1) % len(rig)]
        normal = between / np.linalg.norm(between[:2]) * np.array([1.0, 1.0, 0.0]) + [0, 0, rng.uniform(0.0, 0.5)]
        R = _facing(normal + rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.5, 0.5))
        position = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0.5, 1.2)])
        poses.append((R, position - R @ centre_b))
    return poses


@dataclass
class _CameraMap:
    xn: np.ndarray  # (H*s, W*s, 2) undistorted normalized coordinates of the supersampled pixel centres


def camera_map(camera: Camera, step: int = 4) -> _CameraMap:
    """Undistorted normalized coordinates of every supersampled pixel: exact on a grid every step
    pixels, bilinear in between (the map is smooth: < 0.01 px off)."""
    w, h = camera.size
    s = SUPERSAMPLE
    W, H = w * s, h * s
    gu = np.append(np.arange(0, W, step), W - 1).astype(np.float64)
    gv = np.append(np.arange(0, H, step), H - 1).astype(np.float64)
    v, u = np.meshgrid(gv, gu, indexing="ij")
    coarse = camera.pixels_to_normalized(np.stack([(u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5], axis=-1)).astype(np.float32)
    # fractional grid coordinates of every fine pixel (the last grid cell is shorter)
    fu = np.interp(np.arange(W), gu, np.arange(len(gu))).astype(np.float32)
    fv = np.interp(np.arange(H), gv, np.arange(len(gv))).astype(np.float32)
    mu, mv = np.meshgrid(fu, fv)
    return _CameraMap(xn=cv2.remap(coarse, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))


def render_view(spec: BoardSpec, camera: Camera, pose: tuple[np.ndarray, np.ndarray], texture: np.ndarray,
                cmap: _CameraMap, rng: np.random.Generator, blur_px: float = 0.7, noise: float = 2.0,
                occluder: bool = False) -> np.ndarray:
    """The board at pose (board -> world) seen by camera: uint8 grey image (H, W); the board's back is blank."""
    Rwb, twb = pose
    Rcb, tcb = camera.R @ Rwb, camera.R @ twb + camera.t
    H = np.column_stack([Rcb[:, 0], Rcb[:, 1], tcb])
    Hinv = np.linalg.inv(H)
    pps = texture.shape[1] / spec.squares[0]
    to_texture = np.diag([pps / spec.square_m, pps / spec.square_m, 1.0]) @ Hinv
    to_texture[:2] -= 0.5 * to_texture[2]  # pixel centres
    m = cv2.perspectiveTransform(cmap.xn, to_texture)
    ahead = cmap.xn[..., 0] * np.float32(Hinv[2, 0]) + cmap.xn[..., 1] * np.float32(Hinv[2, 1]) + np.float32(Hinv[2, 2]) > 0
    if Rwb[:, 2] @ (camera.center - twb) > 0:  # the camera looks at the blank back of the board
        ahead[:] = False
    mx = np.where(ahead, m[..., 0], -1e6).astype(np.float32)
    my = np.where(ahead, m[..., 1], -1e6).astype(np.float32)
    # a white margin of one square around the printed pattern, then a grey room
    margin = int(pps)
    padded = cv2.copyMakeBorder(texture, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    img = cv2.remap(padded, mx + margin, my + margin, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=110)
    w, h = camera.size
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    if occluder:
        x0, y0 = rng.integers(0, w - w // 5), rng.integers(0, h - h // 5)
        img[y0 : y0 + h // 5, x0 : x0 + w // 8] = 60
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img += rng.standard_normal(img.shape, dtype=np.float32) * noise
    return np.clip(img, 0, 255).round().astype(np.uint8)


def true_corners(spec: BoardSpec, camera: Camera, pose: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(num_corners, 2) true pixel positions of the board's corners (NaN behind the camera)."""
    Rwb, twb = pose
    return camera.project(spec.object_points() @ Rwb.T + twb)


def render_take(spec: BoardSpec, rig: Rig, poses, seed: int = 0, blur_px: float = 0.7, noise: float = 2.0,
                occluder_every: int = 5):
    """Yields (frame, {camera: image}) for every pose; every occluder_every-th view has an occluder."""
    rng = np.random.default_rng(seed)
    texture = spec.image(64)
    maps = {c.name: camera_map(c) for c in rig}
    for f, pose in enumerate(poses):
        images = {}
        for i, cam in enumerate(rig):
            occ = occluder_every > 0 and (f * len(rig) + i) % occluder_every == occluder_every - 1 and f > 0
            images[cam.name] = render_view(spec, cam, pose, texture, maps[cam.name], rng, blur_px, noise, occ)
        yield f, images


def write_take(root, spec: BoardSpec, rig: Rig, poses, seed: int = 0, **render) -> dict[str, str]:
    """Render a take into root/<camera>/<frame>.png; returns {camera: folder}."""
    root = Path(root)
    folders = {c.name: root / c.name for c in rig}
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)
    for f, images in render_take(spec, rig, poses, seed=seed, **render):
        for name, image in images.items():
            cv2.imwrite(str(folders[name] / f"{f:04d}.png"), image)
    return {k: str(v) for k, v in folders.items()}


def rig_errors(estimate: Rig, truth: Rig, align: bool = False) -> dict[str, dict[str, float]]:
    """Per camera: focal error (%), principal point error (px), rotation error (deg), position error (mm).
    align: first move the estimate rigidly (no scale) onto the truth's camera centres."""
    Ra, ta = np.eye(3), np.zeros(3)
    if align:
        _, Ra, ta = similarity(np.stack([c.center for c in estimate]), np.stack([c.center for c in truth]))
    out = {}
    for e, t in zip(estimate, truth):
        R = e.R @ Ra.T
        centre = Ra @ e.center + ta
        out[t.name] = {
            "focal_pct": float(100 * max(abs(e.K[0, 0] / t.K[0, 0] - 1), abs(e.K[1, 1] / t.K[1, 1] - 1))),
            "principal_px": float(np.linalg.norm(e.K[:2, 2] - t.K[:2, 2])),
            "rotation_deg": float(rotation_angle_deg(R, t.R)),
            "position_mm": float(1000 * np.linalg.norm(centre - t.center)),
        }
    return out


# BODY_25 keypoints of a standing person in its own frame (x forward, y left, z up), metres
_STANDING = np.array([
    [0.08, 0.0, 1.62], [0.0, 0.0, 1.45], [0.0, -0.18, 1.42], [0.0, -0.21, 1.15], [0.0, -0.22, 0.90],
    [0.0, 0.18, 1.42], [0.0, 0.21, 1.15], [0.0, 0.22, 0.90], [0.0, 0.0, 0.95], [0.0, -0.10, 0.93],
    [0.0, -0.10, 0.50], [0.0, -0.10, 0.08], [0.0, 0.10, 0.93], [0.0, 0.10, 0.50], [0.0, 0.10, 0.08],
    [0.07, -0.03, 1.68], [0.07, 0.03, 1.68], [0.0, -0.07, 1.66], [0.0, 0.07, 1.66], [0.15, 0.08, 0.02],
    [0.13, 0.13, 0.02], [-0.05, 0.10, 0.03], [0.15, -0.08, 0.02], [0.13, -0.13, 0.02], [-0.05, -0.10, 0.03],
])
_RIGHT_LEG, _LEFT_LEG = [10, 11, 22, 23, 24], [13, 14, 19, 20, 21]
_RIGHT_ARM, _LEFT_ARM = [3, 4], [6, 7]
_RIGHT_FOOT, _LEFT_FOOT = [11, 22, 23, 24], [14, 19, 20, 21]


def walking_body(num_frames: int, fps: float, seed: int = 0, radius: float = 0.8) -> np.ndarray:
    """(T, 25, 3) BODY_25 keypoints (world, metres, floor Z = 0) of a person walking a loop around the
    origin at a varying pace with pauses (so that the motion has a time signature), feet lifting in swing."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) / fps
    pace = 1.0 + 0.5 * np.sin(0.9 * t + rng.uniform(0, 6)) * np.sin(0.37 * t + rng.uniform(0, 6))  # steps/s, varying
    for start in rng.uniform(0, t[-1], max(1, int(t[-1] / 3))):  # pauses of 0.3-0.8 s
        pace[(t >= start) & (t < start + rng.uniform(0.3, 0.8))] = 0.0
    phase = 2 * np.pi * np.cumsum(pace) / fps
    travel = np.cumsum(0.55 * pace) / fps / radius  # angle along the loop
    out = np.empty((num_frames, 25, 3))
    planted = {}
    for i in range(num_frames):
        body = _STANDING.copy()
        for leg, ph in ((_RIGHT_LEG, phase[i]), (_LEFT_LEG, phase[i] + np.pi)):
            body[leg, 0] += 0.25 * np.sin(ph) * np.array([0.5, 1, 1, 1, 1])
            body[leg, 2] += 0.10 * max(0.0, np.cos(ph)) * np.array([0.5, 1, 1, 1, 1])
        for arm, ph in ((_RIGHT_ARM, phase[i] + np.pi), (_LEFT_ARM, phase[i])):
            body[arm, 0] += 0.2 * np.sin(ph) * np.array([0.5, 1])
        body[:, 2] += 0.02 * np.cos(2 * phase[i])
        a = travel[i]
        heading = a + np.pi / 2
        R = np.array([[np.cos(heading), -np.sin(heading), 0], [np.sin(heading), np.cos(heading), 0], [0, 0, 1]])
        out[i] = body @ R.T + [radius * np.cos(a), radius * np.sin(a), 0.0]
        # a foot in stance stays where it was put down (a swing starts from the formula's position again)
        for leg, ph, foot in ((_RIGHT_LEG, phase[i], _RIGHT_FOOT), (_LEFT_LEG, phase[i] + np.pi, _LEFT_FOOT)):
            if np.cos(ph) <= 0:
                out[i, foot] = planted.setdefault(leg[0], out[i, foot].copy())
            else:
                planted.pop(leg[0], None)
    return out


def body_frames(rig: Rig, body: np.ndarray, fps: float, offsets_frames: dict[str, float] | None = None,
                noise_px: float = 1.5, seed: int = 0) -> list:
    """MultiViewFrames of `body` seen by rig with Gaussian pixel noise; camera c's frame m shows the
    instant of common frame m - offsets_frames[c] (linear interpolation of the motion)."""
    rng = np.random.default_rng(seed)
    T = len(body)
    frames = []
    for m in range(T):
        views = {}
        for cam in rig:
            tc = m - (offsets_frames or {}).get(cam.name, 0.0)
            if tc < 0 or tc > T - 1:
                views[cam.name] = []
                continue
            lo = int(np.floor(tc))
            hi = min(lo + 1, T - 1)
            a = tc - lo
            X = (1 - a) * body[lo] + a * body[hi]
            uv = cam.project(X) + rng.normal(0, noise_px, (25, 2))
            w, h = cam.size
            inside = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            kp = np.zeros((135, 3))
            kp[:25, :2] = np.where(inside[:, None], uv, 0.0)
            kp[:25, 2] = np.where(inside, 0.8, 0.0)
            views[cam.name] = [Detection2D(kp)] if inside.sum() >= 8 else []
        frames.append(MultiViewFrame(index=m, timestamp_ns=round(m * 1e9 / fps), views=views))
    return frames
