"""Wire and recording sizes of the streamcap schema: bytes per BodyFrame and per MultiViewFrame.

    .venv/bin/python tools/bench_schema_sizes.py [--frames 300] [--people 2] [--views 8] [--json OUT]

Data: people walking smoothly (random walk, seeded) in a ring of cameras, keypoints projected with
1 px noise, hands/face partly missing (in the body frames: placed by the model, evidence MODEL),
body-model parameters drifting smoothly; the float values
have realistic, noisy mantissas, so compression here is what real sessions get. MCAP figures are
the recording's whole file size over the frame count (zstd chunks of the default size, schemas,
indexes and summary included).
"""

from __future__ import annotations

import argparse
import sys
import json
import tempfile
from pathlib import Path

import numpy as np

from streamcap.cameras import Camera, Rig
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io import convert
from streamcap.io import recording as rec
from streamcap.console import run_tool


def ring_rig(views: int, radius: float = 4.0, height: float = 1.5) -> Rig:
    cams = []
    for v in range(views):
        a = 2 * np.pi * v / views
        centre = np.array([radius * np.cos(a), radius * np.sin(a), height])
        forward = -centre * np.array([1, 1, 0]) / np.linalg.norm(centre[:2])  # look at the z axis, level
        right = np.cross(forward, [0, 0, 1.0])
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])
        K = np.array([[1100.0, 0, 960], [0, 1100.0, 540], [0, 0, 1]])
        cams.append(Camera(f"cam_{v:02d}", K, np.zeros(5), R, -R @ centre, (1920, 1080)))
    return Rig(tuple(cams))


def session(frames: int, people: int, views: int, seed: int = 0):
    """Yield (MultiViewFrame proto, [BodyFrame proto per person]) for each frame."""
    rng = np.random.default_rng(seed)
    rig = ring_rig(views)
    shape = rng.normal(scale=[0.25, 0.15, 0.45], size=(people, 135, 3)) + [0, 0, 0.9]  # body-sized clouds
    pos = rng.normal(scale=0.8, size=(people, 3)) * [1, 1, 0]
    params = rng.normal(scale=0.2, size=(people, 165))
    betas = rng.normal(size=(people, 10))
    missing = rng.random((people, 135)) < np.r_[np.full(25, 0.05), np.full(110, 0.25)]
    for i in range(frames):
        pos += rng.normal(scale=0.01, size=pos.shape) * [1, 1, 0]
        params += rng.normal(scale=0.01, size=params.shape)
        X = shape + pos[:, None, :] + rng.normal(scale=0.005, size=shape.shape)
        conf = np.where(missing, 0.0, rng.uniform(0.4, 1.0, size=missing.shape))
        ts = i * 33_333_333
        views_dets = {}
        for cam in rig:
            dets = []
            for p in range(people):
                uv = cam.project(X[p]) + rng.normal(scale=1.0, size=(135, 2))
                kp = np.column_stack([uv, conf[p]])
                kp[conf[p] == 0] = 0.0
                dets.append(Detection2D(kp, source_index=p))
            views_dets[cam.name] = dets
        frame = convert.frame_to_proto(MultiViewFrame(index=i, timestamp_ns=ts, views=views_dets))
        bodies = []
        for p in range(people):
            q = np.column_stack([rng.normal(scale=0.1, size=(55, 3)), np.ones(55)])
            pr = params[p]
            bodies.append(convert.body_frame_to_proto(
                session_id="bench", track_id=p, frame_index=i, timestamp_ns=ts,
                global_orient=pr[0:3], body_pose=pr[3:66], left_hand_pose=pr[66:111], right_hand_pose=pr[111:156],
                jaw_pose=pr[156:159], leye_pose=pr[159:162], reye_pose=pr[162:165], betas=betas[p],
                expression=np.zeros(10), transl=pos[p], keypoints3d=np.column_stack([X[p], conf[p]]),
                local_rotations=q / np.linalg.norm(q, axis=1, keepdims=True), root_translation=X[p, 8],
                keypoint_evidence=np.where(missing[p], 1, 3).astype(np.uint8),  # unseen: MODEL, seen: MEASURED
                quality={"reprojection_body_px": 2.0, "reprojection_hands_px": 3.0, "reprojection_face_px": 2.5,
                         "views_used": views, "iterations": 4, "converged": True, "status": "fitted"},
                latency_ns={"sync": 50_000, "associate": 400_000, "track": 200_000, "fit": 6_000_000, "publish": 300_000, "total": 8_000_000},
                skeleton_revision=1, track_state="confirmed",
            ))
        yield rig, frame, bodies


def measure(frames: int, people: int, views: int) -> dict:
    data = list(session(frames, people, views))
    rig = data[0][0]
    body_bytes = [len(b.SerializeToString()) for _, _, bodies in data for b in bodies]
    frame_bytes = [len(f.SerializeToString()) for _, f, _ in data]
    info = convert.session_info_to_proto("bench", 0, rig)
    with tempfile.TemporaryDirectory() as tmp:
        sizes = {}
        for name, topic, pick in (("body", rec.TOPIC_BODY, lambda f, b: b), ("frames", rec.TOPIC_INPUT_FRAMES, lambda f, b: [f])):
            path = Path(tmp) / f"{name}.mcap"
            with rec.RecordingWriter(path, info) as w:
                for _, f, bodies in data:
                    for m in pick(f, bodies):
                        w.write(topic, m, f.timestamp_ns)
            empty = Path(tmp) / "empty.mcap"
            rec.RecordingWriter(empty, info).close()
            sizes[name] = (path.stat().st_size - empty.stat().st_size) / frames
    return {
        "frames": frames, "people": people, "views": views,
        "body_frame_bytes": float(np.mean(body_bytes)),
        "multiview_frame_bytes": float(np.mean(frame_bytes)),
        "mcap_body_bytes_per_person_frame": sizes["body"] / people,
        "mcap_multiview_bytes_per_frame": sizes["frames"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--people", type=int, default=2)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--json", type=Path, default=Path("bench_schema_sizes.json"))
    args = parser.parse_args()
    r = measure(args.frames, args.people, args.views)
    p, v = r["people"], r["views"]
    print(f"{'message':<40} {'protobuf B':>11} {'MCAP zstd B':>12}")
    print(f"{'BodyFrame (one person, one frame)':<40} {r['body_frame_bytes']:>11.0f} {r['mcap_body_bytes_per_person_frame']:>12.0f}")
    print(f"{f'MultiViewFrame ({p} people x {v} views)':<40} {r['multiview_frame_bytes']:>11.0f} {r['mcap_multiview_bytes_per_frame']:>12.0f}")
    args.json.write_text(json.dumps(r, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_schema_sizes.py", main))
