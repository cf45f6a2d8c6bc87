"""The built-in detector on real video: accuracy against OpenPose and speed per stage.

Accuracy (item 5 of issue 11): on the Pose2Sim demo (../shared/data/pose2sim-demo, 4 views,
real person + bystander, OpenPose BODY_25B JSON beside the videos), per BODY_25 joint the median
pixel distance between our keypoints and OpenPose's and PCK at 5 % and 10 % of OpenPose's person
box (longer side). People are paired by box IoU; OpenPose people we do not find count as misses.

Speed (item 6): milliseconds per image by stage (person detection, body, hands, face) on one core
(one TFLite thread), body-only and whole-body, for images holding 1, 2 and 4 people (side-by-side
copies of a demo frame, resized to 720p), and frames/s per camera.

    python tools/bench_detect.py [--frames N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamcap.detect.detector import DetectorConfig, WholeBodyDetector  # noqa: E402
from streamcap.detect.evaluate import body_distances, pair_people, pck  # noqa: E402
from streamcap.io.openpose import parse_openpose_json  # noqa: E402
from streamcap.keypoints.wholebody135 import BODY_25_NAMES  # noqa: E402

DEMO = Path(os.environ.get("STREAMCAP_SHARED_DATA", REPO.parent / "shared" / "data")) / "pose2sim-demo" / "single_person_balancing"
CAMERAS = ("cam01", "cam02", "cam03", "cam04")


def read_frames(video: Path, step: int, count: int) -> list[tuple[int, np.ndarray]]:
    cap = cv2.VideoCapture(str(video))
    out, index = [], 0
    while len(out) < count:
        ok, image = cap.read()
        if not ok:
            break
        if index % step == 0:
            out.append((index, image))
        index += 1
    cap.release()
    return out


def accuracy(frames_per_camera: int, config: DetectorConfig) -> dict:
    distances, sizes = [], []
    reference_people = found = 0
    for cam in CAMERAS:
        detector = WholeBodyDetector(config)
        for index, image in read_frames(DEMO / "videos" / f"{cam}.mp4", max(1, 100 // frames_per_camera), frames_per_camera):
            ours = detector.detect(image)
            reference = parse_openpose_json(DEMO / "pose" / f"{cam}_json" / f"{cam}.{index:04d}.json", "body25b")
            reference_people += len(reference)
            for i, j in pair_people(ours, reference):
                d, size = body_distances(ours[i].keypoints, reference[j].keypoints)
                distances.append(d)
                sizes.append(size)
                found += 1
    d, s = np.array(distances), np.array(sizes)
    joints = {}
    for k, name in enumerate(BODY_25_NAMES):
        col = d[:, k][~np.isnan(d[:, k])]
        if len(col):
            joints[name] = {"median_px": float(np.median(col)), "pck05": float(pck(d[:, k:k + 1], s, 0.05)[0]),
                            "pck10": float(pck(d[:, k:k + 1], s, 0.10)[0]), "samples": int(len(col))}
    every = d[~np.isnan(d)]
    return {"reference_people": reference_people, "found": found, "joints": joints,
            "all": {"median_px": float(np.median(every)),
                    "pck05": float(np.nanmean(np.where(np.isnan(d), np.nan, d <= 0.05 * s[:, None]))),
                    "pck10": float(np.nanmean(np.where(np.isnan(d), np.nan, d <= 0.10 * s[:, None])))},
            "median_box_px": float(np.median(s))}


def people_image(image: np.ndarray, people: int) -> np.ndarray:
    """`people` side-by-side copies of the demo frame's subject, 1280 x 720."""
    person = image[300:1300, 100:820]  # cam01 frame 50: the subject, head to feet
    tile = cv2.resize(person, (1280 // max(people, 2), 720)) if people > 1 else cv2.resize(person, (640, 720))
    row = np.concatenate([tile] * people, axis=1)
    canvas = np.zeros((720, 1280, 3), np.uint8)
    x0 = (1280 - row.shape[1]) // 2
    canvas[:, x0:x0 + row.shape[1]] = row
    return canvas


def speed(repeats: int) -> list[dict]:
    frame = read_frames(DEMO / "videos" / "cam01.mp4", 1, 51)[-1][1]
    rows = []
    for people in (1, 2, 4):
        image = people_image(frame, people)
        for whole in (False, True):
            detector = WholeBodyDetector(DetectorConfig(hands=whole, face=whole))
            detector.detect(image)
            stages = {k: [] for k in detector.timings}
            totals, cpu, found = [], [], 0
            for _ in range(repeats):
                t, c = time.perf_counter(), time.thread_time()
                found = len(detector.detect(image))
                totals.append((time.perf_counter() - t) * 1e3)
                cpu.append((time.thread_time() - c) * 1e3)
                for k, v in detector.timings.items():
                    stages[k].append(v)
            rows.append({"people": people, "found": found, "whole_body": whole,
                         **{f"{k}_ms": float(np.median(v)) for k, v in stages.items()},
                         "total_ms": float(np.median(totals)), "fps": 1000.0 / float(np.median(totals)),
                         "cpu_ms": float(np.median(cpu)), "fps_per_core": 1000.0 / float(np.median(cpu))})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=25, help="frames per camera for the accuracy part (of 100)")
    p.add_argument("--repeats", type=int, default=10, help="timed runs per speed row")
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)
    if not DEMO.is_dir():
        print(f"Pose2Sim demo not found at {DEMO}", file=sys.stderr)
        return 1
    result = {"accuracy": accuracy(args.frames, DetectorConfig(hands=False, face=False)), "speed": speed(args.repeats)}
    acc = result["accuracy"]
    print(f"accuracy vs OpenPose BODY_25B, Pose2Sim demo, {args.frames} frames x 4 cameras: "
          f"{acc['found']} of {acc['reference_people']} OpenPose people found; median box {acc['median_box_px']:.0f} px")
    print(f"{'joint':16s} {'median px':>9s} {'PCK@5%':>7s} {'PCK@10%':>8s} {'n':>4s}")
    for name, j in acc["joints"].items():
        print(f"{name:16s} {j['median_px']:9.1f} {j['pck05']:7.2f} {j['pck10']:8.2f} {j['samples']:4d}")
    a = acc["all"]
    print(f"{'all':16s} {a['median_px']:9.1f} {a['pck05']:7.2f} {a['pck10']:8.2f}")
    print("\nspeed, one TFLite thread, 1280x720 images, median ms per image: wall clock by stage, and the")
    print("thread's CPU time (what one free core would take; the wall clock includes waiting for a busy machine)")
    print(f"{'people':>6s} {'found':>5s} {'whole':>5s} {'person':>7s} {'body':>6s} {'hands':>6s} {'face':>6s} {'wall':>7s} "
          f"{'cpu':>7s} {'fps/core':>8s}")
    for r in result["speed"]:
        print(f"{r['people']:6d} {r['found']:5d} {str(r['whole_body']):>5s} {r['person_ms']:7.1f} {r['body_ms']:6.1f} "
              f"{r['hands_ms']:6.1f} {r['face_ms']:6.1f} {r['total_ms']:7.1f} {r['cpu_ms']:7.1f} {r['fps_per_core']:8.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
