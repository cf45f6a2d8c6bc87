#!/usr/bin/env python
"""Render a synthetic multi-view capture and write it as OpenPose JSON folders + calibration + ground truth.

    python tools/make_synthetic_dataset.py OUT_DIR [--preset handshake] [--people 2] [--views 8]
        [--frames 300] [--fps 30] [--seed 0] [--detector realistic|clean] [--model default|PATH]
        [--calibration pose2sim|easymocap] [--distortion 0.0]

The output layout is described in streamcap/io/synthetic_dataset.py; read it back with
streamcap.io.openpose.read_openpose_folder(OUT_DIR/openpose, load_calibration(OUT_DIR/calibration.toml), fps=FPS).
"""

from __future__ import annotations

import argparse
import sys
import time

from streamcap.io.synthetic_dataset import write_dataset
from streamcap.studio import PRESETS, make_rig, render_scene
from streamcap.console import run_tool


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--preset", default="handshake", choices=PRESETS)
    ap.add_argument("--people", type=int, default=2)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--detector", default="realistic", choices=("realistic", "clean"))
    ap.add_argument("--model", default="default", help='"default" or an SMPL-X .npz/.pkl file')
    ap.add_argument("--calibration", default="pose2sim", choices=("pose2sim", "easymocap"))
    ap.add_argument("--distortion", type=float, default=0.0, help="typical |k1| of the virtual lenses")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rig = make_rig(args.views, distortion=args.distortion, seed=args.seed)
    capture = render_scene(args.preset, args.people, args.views, args.frames, args.fps, args.seed,
                           detector=args.detector, rig=rig, model=args.model)
    t1 = time.perf_counter()
    out = write_dataset(capture, args.out_dir, calibration_format=args.calibration)
    t2 = time.perf_counter()
    dets = sum(f.num_detections for f in capture.frames)
    print(f"{args.preset}: {args.people} people x {args.views} views x {args.frames} frames, {dets} detections; "
          f"rendered in {t1 - t0:.2f} s, written to {out} in {t2 - t1:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/make_synthetic_dataset.py", main))
