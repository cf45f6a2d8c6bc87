#!/usr/bin/env python
"""Benchmark the camera kernels at association/tracking sizes; prints a table and writes JSON.

    python tools/bench_cameras.py [--views 5] [--people 4] [--repeats 20] [--out bench_cameras.json]

One "frame" = the kernel calls association + tracking make per frame: undistortion and rays once
per view, epipolar and ray distances for all joints of all person pairs of all view pairs, and
triangulation of all people's joints (with a few gross outliers to exercise the rejection loop).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np

from streamcap.cameras import Camera, Rig
from streamcap.cameras.geometry import epipolar_distance_undistorted, fundamental_matrix, line_distance
from streamcap.cameras.triangulation import triangulate

JOINTS = 135


def make_rig(views: int, rng: np.random.Generator) -> Rig:
    cams = []
    for i in range(views):
        a = 2 * np.pi * i / views
        c = np.array([4 * np.cos(a), 4 * np.sin(a), 2.0])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(Camera(f"c{i}", [[1000, 0, 960], [0, 1000, 540], [0, 0, 1]], [-0.2, 0.05, 1e-3, -1e-3, 0.0], R, -R @ c, (1920, 1080)))
    return Rig(tuple(cams))


def timeit(fn, repeats: int, rounds: int = 5) -> float:
    """ms per call: the best of rounds means over repeats calls (robust to other load on the machine)."""
    fn()
    best = np.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - t0) / repeats * 1e3)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--people", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default="bench_cameras.json")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    rig = make_rig(args.views, rng)
    X = rng.uniform([-1, -1, 0], [1, 1, 2], size=(args.people * JOINTS, 3))
    uv = rig.project(X)
    kp = np.concatenate([uv + rng.normal(scale=2.0, size=uv.shape), rng.uniform(0.2, 1, uv.shape[:2] + (1,))], axis=-1)
    kp[0, ::7, :2] += 150.0  # some gross outliers for the rejection loop
    pairs = list(itertools.combinations(range(args.views), 2))
    people = uv.reshape(args.views, args.people, JOINTS, 2)
    Fs = {(a, b): fundamental_matrix(rig[a], rig[b]) for a, b in pairs}
    undist = rig.undistort_points(people)
    origins, dirs = rig.rays(people)

    def epipolar():
        for a, b in pairs:
            epipolar_distance_undistorted(Fs[a, b], undist[a][:, None], undist[b][None])

    def rays():
        for a, b in pairs:
            line_distance(origins[a][:, None], dirs[a][:, None], origins[b][None], dirs[b][None])

    ia, ib = np.array(pairs).T
    F_all = np.stack([Fs[p] for p in pairs])[:, None, None, None]  # (pairs, 1, 1, 1, 3, 3)

    def epipolar_batched():
        epipolar_distance_undistorted(F_all, undist[ia][:, :, None], undist[ib][:, None])

    def rays_batched():
        line_distance(origins[ia][:, :, None], dirs[ia][:, :, None], origins[ib][:, None], dirs[ib][:, None])

    rows = {
        "Rig.undistort_points (all views, people x joints)": timeit(lambda: rig.undistort_points(people), args.repeats),
        "Rig.rays (all views, people x joints)": timeit(lambda: rig.rays(people), args.repeats),
        "epipolar_distance_undistorted (loop over pairs)": timeit(epipolar, args.repeats),
        "line_distance (loop over pairs)": timeit(rays, args.repeats),
        "epipolar_distance_undistorted (all pairs, one call)": timeit(epipolar_batched, args.repeats),
        "line_distance (all pairs, one call)": timeit(rays_batched, args.repeats),
        "triangulate (people x joints, outlier rejection)": timeit(lambda: triangulate(rig, kp), args.repeats),
    }
    # a frame uses one variant of each pair kernel: the batched one
    total = sum(ms for name, ms in rows.items() if "loop over pairs" not in name)
    print(f"views={args.views} people={args.people} joints={JOINTS}")
    print(f"{'kernel':60s} {'ms/frame':>10s}")
    for name, ms in rows.items():
        print(f"{name:60s} {ms:10.3f}")
    print(f"{'total (batched pair kernels)':60s} {total:10.3f}   ({1e3 / total:.0f} frames/s)")
    with open(args.out, "w") as f:
        json.dump({"views": args.views, "people": args.people, "joints": JOINTS, "ms_per_frame": rows,
                   "total_ms": total, "frames_per_s": 1e3 / total}, f, indent=2)


if __name__ == "__main__":
    main()
