"""The calibration report: a table per camera and a picture (camera positions and frusta, board
poses, the floor) drawn with OpenCV, as a person checks a rig at a glance."""

from __future__ import annotations

import cv2
import numpy as np

from streamcap.cameras.camera import Rig

PANEL = 520
VIEWS = (("top (X right, Y up)", 0, 1), ("front (X right, Z up)", 0, 2), ("side (Y right, Z up)", 1, 2))
COLOURS = [(230, 120, 40), (40, 160, 40), (40, 40, 220), (200, 40, 200), (20, 180, 200), (120, 120, 0), (0, 120, 240), (160, 80, 80)]


def frustum(camera, depth: float) -> np.ndarray:
    """(5, 3) world points: the camera centre and its image corners at `depth` metres."""
    w, h = camera.size if camera.size != (0, 0) else (2 * camera.K[0, 2], 2 * camera.K[1, 2])
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    xn = camera.pixels_to_normalized(corners)
    rays = np.concatenate([xn, np.ones((4, 1))], axis=1) * depth
    return np.vstack([camera.center, (rays - camera.t) @ camera.R])


def draw_rig(rig: Rig, boards: list[np.ndarray] = (), lines: list[str] = (), title: str = "streamcap calibration",
             floor_board: np.ndarray | None = None) -> np.ndarray:
    """BGR image: three orthographic views of the rig (frusta, board outlines in grey, the board that
    defines the floor in black, the floor grid at Z = 0 and the world axes X red, Y green, Z blue) and text lines."""
    centres = np.stack([c.center for c in rig])
    extent = np.ptp(np.vstack([centres, np.zeros((1, 3))] + [b for b in boards]), axis=0).max()
    depth = max(0.15 * extent, 0.1)
    frusta = [frustum(c, depth) for c in rig]
    pts = np.vstack([centres, np.zeros((1, 3))] + frusta + list(boards))  # the view fits all of it
    lo, hi = pts.min(0) - 0.1 * extent, pts.max(0) + 0.1 * extent
    text_h = 24 * (len(lines) + 2)
    img = np.full((PANEL + 40 + text_h, PANEL * 3, 3), 255, np.uint8)
    for k, (name, a, b) in enumerate(VIEWS):
        span = max(hi[a] - lo[a], hi[b] - lo[b])
        scale = (PANEL - 40) / span

        def px(X, a=a, b=b, k=k, scale=scale):
            X = np.atleast_2d(X)
            u = 20 + k * PANEL + (X[:, a] - lo[a]) * scale
            v = 40 + PANEL - 20 - (X[:, b] - lo[b]) * scale
            return np.stack([u, v], axis=1).round().astype(np.int32)

        cv2.rectangle(img, (k * PANEL + 5, 35), ((k + 1) * PANEL - 5, PANEL + 35), (200, 200, 200), 1)
        cv2.putText(img, name, (k * PANEL + 12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        # the floor: a 1 m grid at Z = 0 over the rig's extent (a line in the front and side views)
        gx = np.arange(np.floor(lo[0]), np.ceil(hi[0]) + 1)
        gy = np.arange(np.floor(lo[1]), np.ceil(hi[1]) + 1)
        for x in gx:
            cv2.line(img, *map(tuple, px([[x, gy[0], 0], [x, gy[-1], 0]])), (215, 215, 215), 1)
        for y in gy:
            cv2.line(img, *map(tuple, px([[gx[0], y, 0], [gx[-1], y, 0]])), (215, 215, 215), 1)
        o = px([0, 0, 0])[0]
        for axis, colour in ((0, (0, 0, 255)), (1, (0, 170, 0)), (2, (255, 0, 0))):
            end = np.zeros(3)
            end[axis] = 0.5
            cv2.arrowedLine(img, tuple(o), tuple(px(end)[0]), colour, 2, cv2.LINE_AA, tipLength=0.15)
        for board in boards:
            cv2.polylines(img, [px(board)], True, (150, 150, 150), 1, cv2.LINE_AA)
        if floor_board is not None:
            cv2.polylines(img, [px(floor_board)], True, (0, 0, 0), 2, cv2.LINE_AA)
        for i, (cam, fr) in enumerate(zip(rig, frusta)):
            colour = COLOURS[i % len(COLOURS)]
            p = px(fr)
            for j in range(1, 5):
                cv2.line(img, tuple(p[0]), tuple(p[j]), colour, 1, cv2.LINE_AA)
            cv2.polylines(img, [p[1:]], True, colour, 2, cv2.LINE_AA)
            cv2.circle(img, tuple(p[0]), 4, colour, -1, cv2.LINE_AA)
            cv2.putText(img, cam.name, tuple(p[0] + [6, -6]), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    y = PANEL + 65
    cv2.putText(img, title, (12, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for line in lines:
        y += 24
        cv2.putText(img, line, (12, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img
