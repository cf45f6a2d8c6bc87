"""Write a SyntheticCapture to disk in the formats the real readers take.

Layout of `out_dir`:
    openpose/<camera>/<camera>_<frame:012d>_keypoints.json   OpenPose 1.3 JSON (BODY_25, hands, face)
    calibration.toml                                          Pose2Sim calibration (or easymocap/ ...)
    gt/keypoints3d.jsonl                                      ground truth, issue 4 JSON Lines
    gt/truth.npz                                              keypoints3d (F, P, 135, 4), present (F, P),
                                                              SMPL-X params <name> (P, F, ...)
    gt/labels.jsonl                                           per frame {camera: person id per detection}
    meta.json                                                 preset, fps, seed, people, cameras
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from streamcap.cameras.calibration import save_calibration
from streamcap.io.jsonl import KeypointsFrame, write_keypoints_jsonl
from streamcap.io.openpose import write_openpose_json
from streamcap.studio.capture import SyntheticCapture

CALIBRATION_FILES = {"pose2sim": "calibration.toml", "easymocap": "easymocap"}


def openpose_file_name(camera: str, frame: int) -> str:
    return f"{camera}_{frame:012d}_keypoints.json"


def write_dataset(capture: SyntheticCapture, out_dir: str | Path, calibration_format: str = "pose2sim") -> Path:
    """Write OpenPose JSON folders, a calibration, ground truth and labels under out_dir -> out_dir.
    calibration_format: "pose2sim" (calibration.toml) or "easymocap" (easymocap/intri.yml, extri.yml)."""
    if calibration_format not in CALIBRATION_FILES:
        raise ValueError(f"write_dataset: calibration_format must be one of {tuple(CALIBRATION_FILES)}, "
                         f"got {calibration_format!r}")
    out = Path(out_dir)
    (out / "gt").mkdir(parents=True, exist_ok=True)
    for cam in capture.rig.names:
        folder = out / "openpose" / cam
        folder.mkdir(parents=True, exist_ok=True)
        for frame in capture.frames:
            write_openpose_json(folder / openpose_file_name(cam, frame.index), frame.views[cam])
    save_calibration(capture.rig, out / CALIBRATION_FILES[calibration_format], calibration_format)

    write_keypoints_jsonl(out / "gt" / "keypoints3d.jsonl",
                          (KeypointsFrame(t.index, t.timestamp_ns, {p: pt.keypoints3d for p, pt in t.people.items()})
                           for t in capture.truth))
    params = {name: np.stack([p[name] for p in capture.people.params]) for name in capture.people.params[0]}
    np.savez_compressed(out / "gt" / "truth.npz", keypoints3d=capture.keypoints3d(),
                        present=capture.people.present.T, timestamp_ns=np.array([t.timestamp_ns for t in capture.truth]),
                        colors=capture.colors, **params)
    with open(out / "gt" / "labels.jsonl", "w", encoding="utf-8") as f:
        for t in capture.truth:
            f.write(json.dumps({"frame": t.index, "timestamp_ns": t.timestamp_ns, "labels": t.labels},
                               separators=(",", ":")) + "\n")
    meta = {"preset": capture.preset, "fps": capture.fps, "seed": capture.seed, "num_people": capture.num_people,
            "num_frames": len(capture.frames), "cameras": capture.rig.names,
            "calibration": CALIBRATION_FILES[calibration_format], "openpose_layout": "body25",
            "false_positive_label": -1}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return out
