"""Virtual camera rigs: calibrated cameras on a ring or dome looking at the capture area (z up, m)."""

from __future__ import annotations

import numpy as np

from streamcap.cameras.camera import Camera, Rig


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,), target (3,) world, z up -> (R (3, 3), t (3,)) OpenCV (x right, y down,
    z forward) with a level horizon."""
    forward = target - center
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight down: pick any horizon
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ center


def make_rig(num_views: int = 8, radius: float = 4.5, height: float = 2.2,
             image_size: tuple[int, int] = (1280, 720), focal: float | None = None,
             distortion: float = 0.0, seed: int = 0, layout: str = "ring",
             target: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> Rig:
    """`num_views` (2..16) cameras evenly around the centre at `radius` m, `height` m up, aimed at
    `target` with small seeded jitter of position and aim. focal in px (default: 70 deg horizontal
    field of view); distortion: typical |k1| of the lenses (0 = pinhole; seeded k1, k2, p1, p2 of
    that size); layout "ring" (one height) or "dome" (alternate cameras 1 m higher, looking down)."""
    if not 2 <= num_views <= 16:
        raise ValueError(f"make_rig: num_views must be 2..16, got {num_views}")
    if layout not in ("ring", "dome"):
        raise ValueError(f"make_rig: layout must be 'ring' or 'dome', got {layout!r}")
    if radius <= 0 or height <= 0:
        raise ValueError(f"make_rig: radius and height must be > 0, got radius={radius}, height={height}")
    rng = np.random.default_rng(seed)
    W, Hh = int(image_size[0]), int(image_size[1])
    fx = float(focal) if focal is not None else (W / 2) / np.tan(np.radians(35.0))
    cams = []
    for i in range(num_views):
        az = 2 * np.pi * i / num_views + rng.normal(0, 0.04)
        r = radius * (1 + rng.normal(0, 0.03))
        z = height + rng.normal(0, 0.05) + (1.0 if layout == "dome" and i % 2 else 0.0)
        center = np.array([r * np.cos(az), r * np.sin(az), z])
        aim = np.asarray(target, dtype=np.float64) + rng.normal(0, 0.1, 3) * [1, 1, 0.3]
        R, t = look_at(center, aim)
        f = fx * (1 + rng.normal(0, 0.01))
        K = np.array([[f, 0, W / 2 + rng.normal(0, 4)], [0, f * (1 + rng.normal(0, 0.002)), Hh / 2 + rng.normal(0, 4)],
                      [0, 0, 1]])
        dist = np.zeros(5)
        if distortion > 0:
            dist[:4] = [-distortion * rng.uniform(0.5, 1.5), distortion * rng.uniform(-0.5, 0.5),
                        distortion * rng.normal(0, 0.01), distortion * rng.normal(0, 0.01)]
        cams.append(Camera(f"cam{i:02d}", K, dist, R, t, (W, Hh)))
    return Rig(tuple(cams))
