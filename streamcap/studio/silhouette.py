"""Cheap per-view images of the studio's people: each body capsule painted in the person's clothing
colour, far to near (painter's algorithm), on a grey floor-less background. Enough for appearance
descriptors (colour histograms inside a detection box) and for looking at a scene."""

from __future__ import annotations

import cv2
import numpy as np

from streamcap.cameras.camera import Rig
from streamcap.studio.occlusion import CAPSULE_RADII, CAPSULES, capsule_endpoints

_BOTTOM = np.array([a.endswith(("hip", "knee", "ankle")) and not b.endswith("collar") for a, b, _ in CAPSULES])
_SKIN = np.array([a.startswith("head") or a == "neck" or "wrist" in a for a, _, _ in CAPSULES])
SKIN_BGR = (140, 170, 210)
BACKGROUND = 96


def render_silhouettes(rig: Rig, people, frame: int, colors: np.ndarray) -> dict[str, np.ndarray]:
    """people: streamcap.studio.people.People; colors (P, 2, 3) uint8 BGR (top, bottom) ->
    {camera: (H, W, 3) uint8 BGR image} for one frame."""
    present = np.nonzero(people.present[:, frame])[0]
    caps = capsule_endpoints(people.joints[present, frame], people.keypoints[present, frame])  # (p, K, 2, 3)
    out = {}
    for cam in rig:
        W, H = cam.size
        img = np.full((H, W, 3), BACKGROUND, np.uint8)
        uv = cam.project(caps)
        z = cam.to_camera(caps)[..., 2]
        ok = np.all(z > 0.1, axis=-1) & np.all(np.isfinite(uv), axis=(-1, -2))
        thickness = np.maximum(1, np.round(2 * CAPSULE_RADII * cam.K[0, 0] / np.maximum(z.mean(axis=-1), 0.1)))
        pts = np.round(np.where(ok[..., None, None], uv, 0)).astype(np.int64).tolist()
        thickness = thickness.astype(np.int64).tolist()
        for flat in np.argsort(-z.mean(axis=-1), axis=None):  # farthest capsule first
            p, k = divmod(int(flat), len(CAPSULES))
            if not ok[p, k]:
                continue
            color = SKIN_BGR if _SKIN[k] else tuple(int(c) for c in colors[present[p], 1 if _BOTTOM[k] else 0])
            (ax, ay), (bx, by) = pts[p][k]
            cv2.line(img, (ax, ay), (bx, by), color, thickness[p][k], cv2.LINE_AA)
        out[cam.name] = img
    return out
