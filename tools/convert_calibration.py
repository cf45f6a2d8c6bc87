#!/usr/bin/env python
"""Convert a camera calibration between formats (easymocap, pose2sim, fourdassoc, panoptic, voxelpose).

    python tools/convert_calibration.py SRC DST --to pose2sim [--from fourdassoc] [--allow-lossy]

SRC is a file, or for EasyMocap a directory holding intri.yml and extri.yml (the format is detected
unless --from is given); DST is the file (or EasyMocap directory) to write. Units are converted
(Panoptic centimetres, VoxelPose millimetre camera centres); names are kept.
"""

from __future__ import annotations

import argparse
import sys

from streamcap.cameras.calibration import FORMATS, CalibrationError, load_calibration, save_calibration
from streamcap.console import run_tool


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", help="calibration file, or EasyMocap directory")
    ap.add_argument("dst", help="output file, or EasyMocap directory")
    ap.add_argument("--to", required=True, choices=FORMATS, help="output format")
    ap.add_argument("--from", dest="src_format", choices=FORMATS, help="input format (default: detected)")
    ap.add_argument("--allow-lossy", action="store_true",
                    help="drop what the output format cannot hold (e.g. distortion for fourdassoc) with a warning")
    args = ap.parse_args(argv)
    try:
        rig = load_calibration(args.src, args.src_format)
        save_calibration(rig, args.dst, args.to, allow_lossy=args.allow_lossy)
    except CalibrationError as e:
        print(f"convert_calibration: {e}", file=sys.stderr)
        return 2
    print(f"wrote {len(rig)} cameras {rig.names} to {args.dst} ({args.to})")
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/convert_calibration.py", main))
