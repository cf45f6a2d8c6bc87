"""The arguments of `streamcap calibrate` (argparse only: building the CLI parser stays cheap)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="calibrate_command", metavar="STEP", required=True)

    board = sub.add_parser("board", help="a calibration from one video or image folder per camera of a ChArUco board or checkerboard",
                           description="Intrinsics per camera, extrinsics from frames where >= 2 cameras see the board, one global "
                                       "bundle adjustment; the world is the board lying on the floor (origin at its first outer "
                                       "corner, Z up, metres). Frames are matched across cameras by index.")
    board.add_argument("inputs", nargs="+", metavar="[NAME=]PATH", help="one video file or image folder per camera (NAME: the camera's name; default the file stem)")
    board.add_argument("--board", dest="kind", choices=("charuco", "checkerboard"), default="charuco")
    board.add_argument("--squares", metavar="COLSxROWS", help="squares of the board, e.g. 7x5")
    board.add_argument("--square", type=float, metavar="M", help="square side in metres")
    board.add_argument("--marker", type=float, metavar="M", help="ChArUco marker side in metres")
    board.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco ArUco dictionary (default DICT_4X4_50)")
    board.add_argument("--board-file", metavar="TOML", help="board spec file instead of the flags: kind, squares = [c, r], square_m, marker_m, dictionary")
    board.add_argument("--floor-frame", type=int, metavar="N",
                       help="frame where the board lies on the floor (default: the first frame two cameras see it in)")
    board.add_argument("--every", type=int, default=1, metavar="N", help="read every N-th frame (default 1)")
    board.add_argument("--k3", action="store_true", help="also estimate the k3 distortion term (wide lenses)")
    _add_output(board)

    refine = sub.add_parser("refine", help="refine extrinsics (optionally focal lengths) from people in a recorded session",
                            description="Bundle adjustment over triangulated body keypoints of confident frames; the scale and "
                                        "world frame of the input calibration are kept.")
    _add_people_input(refine)
    refine.add_argument("--focal", action="store_true", help="also refine focal lengths")
    refine.add_argument("--focal-prior-pct", type=float, metavar="PCT",
                        help="with --focal: how far (%%, a Gaussian prior's deviation) a focal length may move where the session "
                             "constrains it little (default streamcap.calibrate.people.FOCAL_PRIOR_PCT, 10)")
    _add_output(refine)

    floor = sub.add_parser("floor", help="set the world floor (Z = 0, Z up) from people's feet during a walk")
    _add_people_input(floor)
    _add_output(floor)

    sync = sub.add_parser("sync", help="time offsets between unsynchronised cameras from keypoint motion",
                          description="Writes a time offsets file (TOML; format in README 'Your own cameras'); apply it with "
                                      "`streamcap run ... --set source.time_offsets=FILE`.")
    sync.add_argument("--detections", required=True, metavar="openpose:DIR", help="OpenPose JSON folders, one per camera")
    sync.add_argument("--calibration", metavar="FILE|DIR",
                      help="names the cameras (default: the folder names) and refines each offset to the sub-frame lag that fits its epipolar geometry")
    sync.add_argument("--refine-calibration", action="store_true",
                      help="with --calibration: refine its extrinsics from the people of the roughly aligned frames, then measure again "
                           "(for a calibration whose epipolar geometry fits the detections only roughly)")
    sync.add_argument("--layout", choices=("body25", "body25b"), default="body25")
    sync.add_argument("--fps", type=float, required=True, help="the cameras' frame rate")
    sync.add_argument("--reference", help="camera the others are aligned to (default: the first)")
    sync.add_argument("--max-lag-s", type=float, default=2.0, help="largest offset searched, seconds (default 2)")
    sync.add_argument("--out", required=True, metavar="OFFSETS.toml")


def _add_people_input(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", required=True, metavar="FILE|DIR", help="the calibration to start from")
    p.add_argument("--detections", required=True, metavar="openpose:DIR", help="OpenPose JSON folders, one per camera")
    p.add_argument("--layout", choices=("body25", "body25b"), default="body25")
    p.add_argument("--max-frames", type=int, default=400, metavar="N", help="use at most N frames spread over the take")


def _add_output(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, metavar="PATH", help="calibration to write (.toml: Pose2Sim; a path without suffix: an EasyMocap folder; others: give --format)")
    p.add_argument("--format", help="output format: pose2sim, easymocap, fourdassoc, panoptic or voxelpose (default from --out)")
    p.add_argument("--report", metavar="PREFIX", help="write PREFIX.json and PREFIX.png (default: beside --out, <name>_report)")
