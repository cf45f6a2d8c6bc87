#!/usr/bin/env python
"""Fitting benchmark on real motion and another body: how close the engine's pipeline gets to the truth.

tools/bench_fit.py renders its ground truth with the body model the fitter fits ("default") and
with motions the pose prior knows, so it measures self-consistency. Here the truth differs:

- body: the SMPL-X-layout synthetic model of tools/make_synthetic_smplx.py (a different mesh,
  skeleton, shape space, skinning and keypoint definitions; written to a temp dir at run time),
  with several random shapes (betas) per case; scored on the truth model's own keypoints;
- motion: real CMU mocap clips (../shared/data/motion-prior, BVH) retargeted here to SMPL-X joint
  rotations, a window per clip where the case's pose holds (sit, squat, kneel, lie, bend,
  reach_overhead, walk as the control); hug: the studio's two-person "hug" preset on that body.
  Without the clips (a fresh clone) scripted poses of the same kinds are used (--motion scripted);
- detections: the studio's realistic detector (noise, outliers, occlusion, per-view visibility)
  on a studio ring rig with 2, 4 and 8 views;
- pipeline: what the engine runs: streamcap.tracking.Tracker(rig).step(frame) (association,
  tracking, triangulation), then EngineFitter("streaming", "default").fit(confirmed tracks, frame);
  plus the same fitter on oracle association (detections grouped by the truth labels).

Scores per case and view count (mean over clips x shapes x frames): body MPJPE (BODY_25, mm) of the
fitted keypoints, of the tracker's triangulated keypoints and of the oracle fit, per joint group
(torso, head, arms, legs, feet), the 95th percentile over person-frames of the per-frame body
error (bad frames, not only the mean), the triangulation's joint coverage (it includes the
tracker's short gap fills), recall / precision of people
(a published track matches a truth person when the median body-joint distance is < 0.5 m),
fitter status counts and ms per frame (CPU, median over frames).

    python tools/bench_fit_real_motion.py [--quick] [--json OUT] [--views 2 4 8] [--cases sit lie]
        [--shapes 2] [--frames 96] [--motion real|scripted] [--no-oracle]

The mocap: "The data used in this project was obtained from mocap.cs.cmu.edu. The database was
created with funding from NSF EIA-0196217."
"""

from __future__ import annotations

import os

# One BLAS thread (see tools/bench_fit.py: idle OpenBLAS threads steal the fitter's core).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from streamcap.body.skeleton import JOINT_NAMES, PARENTS  # noqa: E402
sys.path.insert(0, str(Path(__file__).resolve().parent))
from learn_pose_prior import Bvh, bvh_forward_kinematics, bvh_local_rotations, read_bvh  # noqa: E402

from streamcap.fitting.initialise import min_rotation  # noqa: E402
from streamcap.keypoints import wholebody135 as wb  # noqa: E402
from streamcap.console import run_tool  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("STREAMCAP_SHARED_DATA", REPO.parent / "shared" / "data"))
MOTION_DIR = SHARED_DATA / "motion-prior"
J = {n: i for i, n in enumerate(JOINT_NAMES)}

# ----------------------------------------------------------------------------- scoring

GROUPS = {  # BODY_25 indices per joint group
    "torso": [wb.index(n) for n in ("neck", "right_shoulder", "left_shoulder", "mid_hip", "right_hip", "left_hip")],
    "head": [wb.index(n) for n in ("nose", "right_eye", "left_eye", "right_ear", "left_ear")],
    "arms": [wb.index(n) for n in ("right_elbow", "right_wrist", "left_elbow", "left_wrist")],
    "legs": [wb.index(n) for n in ("right_knee", "right_ankle", "left_knee", "left_ankle")],
    "feet": [wb.index(n) for n in ("left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe",
                                   "right_heel")],
}
BODY = np.arange(25)
MATCH_GATE_M = 0.5  # a prediction is this person when the median body-joint distance is below it


def _valid(kp: np.ndarray) -> np.ndarray:
    """(135, 4) -> (135,) bool: confidence > 0 and finite coordinates."""
    return (kp[:, 3] > 0) & np.isfinite(kp[:, :3]).all(axis=1)


def match_people(truth: dict[int, np.ndarray], pred: dict[int, np.ndarray],
                 gate: float = MATCH_GATE_M) -> list[tuple[int, int]]:
    """truth / pred: id -> (135, 4) keypoints -> [(truth id, pred id)], one to one (Hungarian on the
    median distance of the body joints valid in both), pairs farther than `gate` m left out."""
    tids, pids = sorted(truth), sorted(pred)
    if not tids or not pids:
        return []
    cost = np.full((len(tids), len(pids)), 1e6)
    for a, t in enumerate(tids):
        for b, p in enumerate(pids):
            ok = _valid(truth[t][:25]) & _valid(pred[p][:25])
            if ok.sum() >= 3:
                cost[a, b] = float(np.median(np.linalg.norm(truth[t][:25][ok, :3] - pred[p][:25][ok, :3], axis=1)))
    rows, cols = linear_sum_assignment(cost)
    return [(tids[r], pids[c]) for r, c in zip(rows, cols) if cost[r, c] < gate]


def joint_errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(135, 4) prediction, (135, 4) truth -> (25,) body-joint error in m, NaN where either lacks it."""
    ok = _valid(pred[:25]) & _valid(truth[:25])
    e = np.full(25, np.nan)
    e[ok] = np.linalg.norm(pred[:25][ok, :3] - truth[:25][ok, :3], axis=1)
    return e


def summarize_errors(err: np.ndarray) -> dict[str, float]:
    """(N, 25) per-joint errors (m, NaN = missing) -> mean mm for the body and each group, and the
    fraction of joints present (coverage)."""
    err = np.asarray(err, dtype=np.float64).reshape(-1, 25)
    out = {"body": _nanmean_mm(err)}
    for g, idx in GROUPS.items():
        out[g] = _nanmean_mm(err[:, idx])
    out["coverage"] = float(np.isfinite(err).mean()) if err.size else float("nan")
    # bad frames, not just the mean: per person-frame mean body error, its 95th percentile and max
    with np.errstate(invalid="ignore"):
        per = np.array([np.nanmean(r) for r in err if np.isfinite(r).any()])
    out["body_p95"] = 1000 * float(np.percentile(per, 95)) if per.size else float("nan")
    out["body_max"] = 1000 * float(per.max()) if per.size else float("nan")
    return out


def _nanmean_mm(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return 1000 * float(a.mean()) if a.size else float("nan")


class Scorer:
    """Accumulates one variant's per-frame predictions against truth: per-joint errors of the
    matched people, true / false positives and misses."""

    def __init__(self):
        self.err: list[np.ndarray] = []
        self.truth_people = 0
        self.pred_people = 0
        self.matched = 0

    def add(self, truth: dict[int, np.ndarray], pred: dict[int, np.ndarray]) -> list[tuple[int, int]]:
        pairs = match_people(truth, pred)
        self.truth_people += len(truth)
        self.pred_people += len(pred)
        self.matched += len(pairs)
        for t, p in pairs:
            self.err.append(joint_errors(pred[p], truth[t]))
        return pairs

    def result(self) -> dict:
        out = summarize_errors(np.stack(self.err) if self.err else np.full((0, 25), np.nan))
        out["recall"] = self.matched / self.truth_people if self.truth_people else float("nan")
        out["precision"] = self.matched / self.pred_people if self.pred_people else float("nan")
        return out


# ----------------------------------------------------------------------------- BVH (CMU, cgspeed Daz skeleton)
# One BVH reader and forward kinematics for the project's tools: tools/learn_pose_prior.py's.


def bvh_world(bvh: Bvh, local: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """FK -> world rotations Q (F, J, 3, 3), joint positions (F, J, 3), end-site positions (F, E, 3)
    (file units, BVH world: y up, facing +z)."""
    Q, X, ends = bvh_forward_kinematics(bvh, local, root)
    return Q, X, np.stack(list(ends.values()), axis=1)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F, 3), (F, 3) -> (F,) angle in degrees."""
    c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-12)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def pose_tags(bvh: Bvh, X: np.ndarray, E: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame pose rules of the motion-prior README (file units ~ cm) -> tag -> (F,) bool."""
    k = {n: i for i, n in enumerate(bvh.names)}
    lowest = np.minimum(X[..., 1].min(1), E[..., 1].min(1))
    pelvis = X[:, k["hip"], 1] - lowest
    knee = np.stack([_angle(X[:, k[f"{s}Shin"]] - X[:, k[f"{s}Thigh"]], X[:, k[f"{s}Foot"]] - X[:, k[f"{s}Shin"]])
                     for s in "lr"], 1)
    trunk = _angle(X[:, k["neck"]] - X[:, k["hip"]], np.broadcast_to([0.0, 1.0, 0.0], X[:, 0].shape))
    hands = np.maximum(X[:, k["lHand"], 1], X[:, k["rHand"], 1]) - X[:, k["head"], 1]
    knee_low = np.minimum(X[:, k["lShin"], 1], X[:, k["rShin"], 1]) - lowest
    speed = np.r_[0.0, np.linalg.norm(np.diff(X[:, k["hip"]][:, [0, 2]], axis=0), axis=1) / bvh.frame_time]
    return {
        "sit": ((knee > 60) & (knee < 135)).all(1) & (trunk < 45) & (pelvis > 30) & (pelvis < 72),
        "squat": (knee.max(1) > 110) & (pelvis < 45) & (trunk < 60),
        "kneel": (knee_low < 6) & (pelvis > 30) & (trunk < 60),
        "lie": (trunk > 60) & (pelvis < 30),
        "bend": (trunk > 45) & (pelvis > 60),
        "reach_overhead": hands > 15,
        "walk": speed > 50,
    }


# BVH joint whose world rotation each SMPL-X body joint takes (spine2: half way abdomen -> chest),
# and, for the limbs, the SMPL-X child joint / BVH child (joint or "end:<joint>") whose rest bone
# directions are aligned (the Daz T-pose is not SMPL-X's: e.g. its forearms point 17 deg forward)
BVH_JOINT = {
    "pelvis": "hip", "spine1": "abdomen", "spine3": "chest", "neck": "neck", "head": "head",
    "left_collar": "lCollar", "right_collar": "rCollar", "left_shoulder": "lShldr", "right_shoulder": "rShldr",
    "left_elbow": "lForeArm", "right_elbow": "rForeArm", "left_wrist": "lHand", "right_wrist": "rHand",
    "left_hip": "lThigh", "right_hip": "rThigh", "left_knee": "lShin", "right_knee": "rShin",
    "left_ankle": "lFoot", "right_ankle": "rFoot",
}
ALIGN_BONES = {  # SMPL-X joint: (SMPL-X child joint, BVH child)
    "left_shoulder": ("left_elbow", "lForeArm"), "right_shoulder": ("right_elbow", "rForeArm"),
    "left_elbow": ("left_wrist", "lHand"), "right_elbow": ("right_wrist", "rHand"),
    "left_hip": ("left_knee", "lShin"), "right_hip": ("right_knee", "rShin"),
    "left_knee": ("left_ankle", "lFoot"), "right_knee": ("right_ankle", "rFoot"),
    "left_ankle": ("left_foot", "end:lFoot"), "right_ankle": ("right_foot", "end:rFoot"),
}
# BVH (y up, facing +z, left +x) -> studio world (z up): x -> x, y -> z, z -> -y
BVH_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def retarget_bvh(bvh: Bvh, Q: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """BVH world rotations Q (F, J, 3, 3) -> SMPL-X local rotations (F, 55, 3, 3) for a body with rest
    joints (55, 3) (model frame = BVH frame: y up, facing +z, left +x; T-pose rest). Each body joint
    takes its BVH joint's world rotation (a limb times the rest-bone alignment); spine2 half of
    the abdomen->chest rotation; fingers, toes, jaw, eyes stay at rest."""
    k = {n: i for i, n in enumerate(bvh.names)}
    ends = bvh.end_sites
    F = Q.shape[0]
    G = np.tile(np.eye(3), (F, 55, 1, 1))
    for name, src in BVH_JOINT.items():
        G[:, J[name]] = Q[:, k[src]]
        if name in ALIGN_BONES:
            child, bchild = ALIGN_BONES[name]
            d_smplx = rest_joints[J[child]] - rest_joints[J[name]]
            d_bvh = ends[k[bchild[4:]]] if bchild.startswith("end:") else bvh.offsets[k[bchild]]
            G[:, J[name]] = G[:, J[name]] @ min_rotation(d_smplx, d_bvh)
    a, c = Q[:, k["abdomen"]], Q[:, k["chest"]]
    half = Rotation.from_matrix(np.swapaxes(a, -1, -2) @ c).as_rotvec() * 0.5
    G[:, J["spine2"]] = a @ Rotation.from_rotvec(half).as_matrix()
    for j in range(22, 55):  # jaw, eyes, fingers: rest relative to their parent
        G[:, j] = G[:, PARENTS[j]]
    for j in (J["left_foot"], J["right_foot"]):
        G[:, j] = G[:, PARENTS[j]]
    local = np.empty_like(G)
    local[:, 0] = G[:, 0]
    for j in range(1, 55):
        local[:, j] = np.swapaxes(G[:, PARENTS[j]], -1, -2) @ G[:, j]
    return local


# ----------------------------------------------------------------------------- truth motion


@dataclass(frozen=True)
class Case:
    """A benchmark case: name (also the pose_tags rule its mocap windows are chosen by, and the
    SCRIPTED_POSES entry of the fallback), its clips (the first one only in --quick); source "bvh"
    (real motion, scripted fallback) or "preset" (the studio's script of that name)."""

    name: str
    clips: tuple[str, ...] = ()
    source: str = "bvh"
    people: int = 1


CASES = (
    Case("sit", ("143_18", "114_05")),  # sit down on a chair and get up / sitting in a chair
    Case("squat", ("139_09", "14_14")),  # ducking / squats
    Case("kneel", ("23_03",)),  # kneels beside a seated partner (the only dedicated kneel clip)
    Case("lie", ("113_08", "114_02")),  # lie down and get up / get up from lying
    Case("bend", ("111_17", "26_11")),  # bend from the waist to pick up
    Case("reach_overhead", ("13_10", "111_32")),  # jump up to grab, reach, tiptoe / stretch and yawn
    Case("hug", source="preset", people=2),  # the studio's two-person hug on the other body
    Case("walk", ("16_15", "16_11")),  # the control: plain walking
)
CASE_NAMES = tuple(c.name for c in CASES)
BETA_STD = 1.0  # truth shapes: betas ~ N(0, 1) on the synthetic model's 10 components, clipped to +-2


def motion_available(motion_dir: Path = MOTION_DIR) -> bool:
    return (motion_dir / "index.csv").is_file() and (motion_dir / "bvh").is_dir()


@functools.lru_cache(maxsize=None)
def _clip_index(motion_dir: Path) -> dict[str, dict]:
    with open(motion_dir / "index.csv", newline="") as fh:
        return {r["clip_id"]: r for r in csv.DictReader(fh)}


def suspect_frames(ranges: str, num_frames: int) -> np.ndarray:
    """index.csv pose_suspect_frame_ranges ("a-b c-d", inclusive) -> (F,) bool."""
    bad = np.zeros(num_frames, bool)
    for part in ranges.replace(",", " ").replace(";", " ").split():
        a, _, b = part.partition("-")
        bad[int(a):int(b or a) + 1] = True
    return bad


def choose_window(tag: np.ndarray, bad: np.ndarray, length: int) -> int | None:
    """First frame of the `length`-frame window holding the most tagged frames and no suspect frame
    (the middle one of equally good windows); None if every window has a suspect frame."""
    F = tag.size
    length = min(length, F)
    starts = np.arange(F - length + 1)
    csum = np.r_[0, np.cumsum(tag)]
    bsum = np.r_[0, np.cumsum(bad)]
    score = np.where(bsum[starts + length] - bsum[starts] > 0, -1, csum[starts + length] - csum[starts])
    if score.max() < 0:
        return None
    best = starts[score == score.max()]
    return int(best[len(best) // 2])


@functools.lru_cache(maxsize=32)
def load_clip(motion_dir: Path, clip: str) -> tuple[Bvh, np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """-> (bvh, world rotations Q, root positions (file units), pose tags, suspect frames)."""
    row = _clip_index(motion_dir)[clip]
    bvh = read_bvh(motion_dir / row["file"])
    local, root = bvh_local_rotations(bvh)
    Q, X, E = bvh_world(bvh, local, root)
    return bvh, Q, root, pose_tags(bvh, X, E), suspect_frames(row.get("pose_suspect_frame_ranges", ""), len(root))


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def to_params(local: np.ndarray, pelvis_yup: np.ndarray, rest_pelvis: np.ndarray, betas: np.ndarray,
              yaw: float, offset_xy: np.ndarray) -> dict[str, np.ndarray]:
    """Local rotations (F, 55, 3, 3) in the model frame (y up, facing +z; local[:, 0] = pelvis
    orientation in that frame) and pelvis positions (F, 3) m in it -> SMPL-X params in the studio
    world (z up), turned by `yaw`, the pelvis path centred on `offset_xy`. Height is left to the
    studio's floor contact."""
    F = local.shape[0]
    R = _yaw(yaw) @ BVH_TO_WORLD
    pelvis = pelvis_yup @ R.T
    pelvis[:, :2] += offset_xy - pelvis[:, :2].mean(axis=0)
    aa = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(F, 55, 3)
    return {"betas": np.asarray(betas, dtype=np.float64),
            "global_orient": Rotation.from_matrix(R @ local[:, 0]).as_rotvec(),
            "body_pose": aa[:, 1:22].reshape(F, 63), "transl": pelvis - rest_pelvis}


def bvh_case_motion(clip: str, tag: str, length: int, rest_joints: np.ndarray, betas: np.ndarray, yaw: float,
                    offset_xy: np.ndarray, motion_dir: Path = MOTION_DIR) -> tuple[dict, dict]:
    """A window of a real clip where `tag` holds, retargeted onto a body with rest joints (55, 3)
    -> (SMPL-X params, info {clip, start, frames, fps, tagged_fraction})."""
    bvh, Q, root, tags, bad = load_clip(motion_dir, clip)
    start = choose_window(tags[tag], bad, length)
    if start is None:
        raise ValueError(f"clip {clip}: every {length}-frame window has suspect (glitch) frames")
    sl = slice(start, start + min(length, len(root)))
    local = retarget_bvh(bvh, Q[sl], rest_joints)
    params = to_params(local, root[sl] / 100.0, rest_joints[0], betas, yaw, offset_xy)
    info = {"clip": clip, "start": start, "frames": sl.stop - sl.start, "fps": round(1.0 / bvh.frame_time, 3),
            "tagged_fraction": float(tags[tag][sl].mean())}
    return params, info


def _rx(deg):
    return Rotation.from_euler("x", deg, degrees=True).as_matrix()


def _ry(deg):
    return Rotation.from_euler("y", deg, degrees=True).as_matrix()


def _rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


# scripted target poses (model frame: x = subject's left, y up, z forward; SMPL-X signs: +x about
# the knee flexes it, -x about the hip flexes it, +z raises the left arm, -z the right, from the
# T-pose rest: +-75 deg is overhead, -+75 deg hanging)
_ARMS_DOWN = {"left_shoulder": _rz(-75), "right_shoulder": _rz(75), "left_elbow": _ry(-15), "right_elbow": _ry(15)}
SCRIPTED_POSES = {
    "stand": {**_ARMS_DOWN},
    "sit": {**_ARMS_DOWN, "left_hip": _rx(-90), "right_hip": _rx(-90), "left_knee": _rx(90), "right_knee": _rx(90),
            "left_elbow": _ry(-60), "right_elbow": _ry(60), "spine1": _rx(5)},
    "squat": {"left_hip": _rx(-115) @ _rz(10), "right_hip": _rx(-115) @ _rz(-10), "left_knee": _rx(135),
              "right_knee": _rx(135), "left_ankle": _rx(-20), "right_ankle": _rx(-20), "spine1": _rx(15),
              "spine2": _rx(10), "left_shoulder": _ry(-80), "right_shoulder": _ry(80)},
    "kneel": {**_ARMS_DOWN, "left_hip": _rx(-90), "left_knee": _rx(90), "right_hip": _rx(0), "right_knee": _rx(90),
              "right_ankle": _rx(40), "spine1": _rx(5)},
    "lie": {"pelvis": _rx(-90), "left_shoulder": _rz(-80), "right_shoulder": _rz(80), "left_knee": _rx(10),
            "right_knee": _rx(10), "left_ankle": _rx(20), "right_ankle": _rx(20)},
    "bend": {"pelvis": _rx(60), "left_hip": _rx(-60), "right_hip": _rx(-60), "spine1": _rx(10), "spine2": _rx(10),
             "spine3": _rx(5), "left_shoulder": _rz(-75) @ _ry(-40), "right_shoulder": _rz(75) @ _ry(40),
             "neck": _rx(-20)},
    "reach_overhead": {"left_shoulder": _rz(75), "right_shoulder": _rz(-75),  # from the T-pose: 15 deg off vertical "left_elbow": _ry(-10),
                       "right_elbow": _ry(10), "spine2": _rx(-5), "neck": _rx(-15)},
}


def scripted_case_motion(tag: str, length: int, fps: float, rest_joints: np.ndarray, betas: np.ndarray, yaw: float,
                         offset_xy: np.ndarray, rng: np.random.Generator) -> tuple[dict, dict]:
    """Fallback without the mocap: from standing into the case's scripted pose (first 40 % of the
    window), held with a slow sway of spine, hips and arms (+-6 deg) -> (SMPL-X params, info)."""
    F = length
    t = np.arange(F) / fps
    w = np.clip(t / max(0.4 * t[-1], 1e-6), 0, 1) if F > 1 else np.ones(1)
    w = w * w * (3 - 2 * w)
    target, stand = SCRIPTED_POSES[tag], SCRIPTED_POSES["stand"]
    local = np.tile(np.eye(3), (F, 55, 1, 1))
    for name in set(target) | set(stand):
        a = Rotation.from_matrix(stand.get(name, np.eye(3)))
        b = Rotation.from_matrix(target.get(name, np.eye(3)))
        rel = (a.inv() * b).as_rotvec()
        local[:, J[name]] = (a * Rotation.from_rotvec(w[:, None] * rel)).as_matrix()
    for name in ("spine2", "left_hip", "right_hip", "left_shoulder", "right_shoulder", "neck"):
        sway = np.radians(6.0) * np.sin(2 * np.pi * rng.uniform(0.2, 0.5) * t + rng.uniform(0, 2 * np.pi))
        axis = rng.normal(size=3)
        local[:, J[name]] = local[:, J[name]] @ Rotation.from_rotvec(sway[:, None] * axis / np.linalg.norm(axis)).as_matrix()
    pelvis = np.zeros((F, 3))
    params = to_params(local, pelvis, rest_joints[0], betas, yaw, offset_xy)
    return params, {"clip": f"scripted:{tag}", "start": 0, "frames": F, "fps": fps, "tagged_fraction": 1.0}


# ----------------------------------------------------------------------------- the pipeline on a take


def truth_model(tmp_dir: str | os.PathLike, seed: int = 0):
    """The truth body: the SMPL-X-layout synthetic model (NOT SMPL-X, NOT the fitter's "default")."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from make_synthetic_smplx import write_synthetic_smplx

    from streamcap.body import load_model

    return load_model(write_synthetic_smplx(tmp_dir, fmt="npz", seed=seed))


def rest_joints_of(model, betas: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        b = torch.zeros(1, model.num_betas, dtype=next(iter(model.buffers())).dtype)
        b[0, :len(betas)] = torch.as_tensor(np.asarray(betas)[:model.num_betas])
        return model.forward(betas=b, keypoints_only=True).joints[0].double().numpy()


def oracle_people(capture, f: int, min_views: int = 2) -> list:
    """Frame f's detections grouped by the truth labels as tracked-person-like objects (track_id,
    detections {camera: index}, keypoints3d (135, 4) robustly triangulated, its inlier_views (V, 135),
    root_velocity None): what the tracker hands the fitter, with perfect association."""
    from types import SimpleNamespace

    from streamcap.cameras.triangulation import triangulate

    frame, truth = capture.frames[f], capture.truth[f]
    out = []
    for pid in sorted(truth.people):
        dets = {cam: i for cam in capture.rig.names for i, lab in enumerate(truth.labels[cam]) if lab == pid}
        if len(dets) < min_views:
            continue
        kp2 = np.zeros((len(capture.rig), 135, 3))
        for cam, i in dets.items():
            kp2[capture.rig.index(cam)] = frame.views[cam][i].keypoints
        tri = triangulate(capture.rig, kp2, min_views=min_views, outlier_px=25.0, min_confidence=0.1)
        kp3 = np.concatenate([tri.points, tri.confidence[:, None]], axis=1)
        out.append(SimpleNamespace(track_id=pid, detections=dets, keypoints3d=kp3, inlier_views=tri.inliers, root_velocity=None))
    return out


def _masked(fit_kp: np.ndarray, tri_kp: np.ndarray) -> np.ndarray:
    out = fit_kp.copy()
    out[~_valid(tri_kp), 3] = 0.0
    return out


@dataclass
class RunScore:
    """One take's scorers: fit (published fits), tri (the tracker's triangulation of the same
    confirmed tracks), fit_on_tri (the fits on the joints the triangulation has), oracle (the
    fitter on oracle association); CPU ms per frame; fitter status counts."""

    fit: Scorer
    tri: Scorer
    fit_on_tri: Scorer
    oracle: Scorer | None
    ms_track: list[float]
    ms_fit: list[float]
    ms_oracle: list[float]
    statuses: dict[str, int]


@functools.lru_cache(maxsize=2)
def _fitted_model(spec: str, num_betas: int, num_expression: int):
    from streamcap.body import load_model

    return load_model(spec, num_betas=num_betas, num_expression=num_expression)


def run_pipeline(capture, oracle: bool = True, solver: str = "streaming", body_model: str = "default") -> RunScore:
    """The engine's stages on a take: Tracker.step -> EngineFitter.fit(confirmed tracks), scored
    against the truth model's keypoints; with oracle, a second EngineFitter on oracle association."""
    from streamcap.results import is_published
    from streamcap.engine.fit_stage import EngineFitter
    from streamcap.tracking import Tracker

    tracker = Tracker(capture.rig)

    def engine_fitter():
        f = EngineFitter(solver, body_model)
        f._model = _fitted_model(body_model, f.num_betas, f.num_expression)  # loaded once, as the engine does per session
        f.set_rig(capture.rig)
        return f

    fitter = engine_fitter()
    ofitter = engine_fitter() if oracle else None
    s = RunScore(Scorer(), Scorer(), Scorer(), Scorer() if oracle else None, [], [], [], {})
    for f, frame in enumerate(capture.frames):
        truth = {pid: pt.keypoints3d for pid, pt in capture.truth[f].people.items()}
        t0 = time.process_time()
        res = tracker.step(frame)
        t1 = time.process_time()
        confirmed = [p for p in res.people if is_published(p)]  # what the engine's fit stage gets
        fits = fitter.fit(confirmed, frame) if confirmed else []
        t2 = time.process_time()
        s.ms_track.append(1000 * (t1 - t0))
        s.ms_fit.append(1000 * (t2 - t1))
        for r in fits:
            st = getattr(r.status, "value", str(r.status))
            s.statuses[st] = s.statuses.get(st, 0) + 1
        fit_kp = {r.track_id: r.keypoints3d for r in fits}
        tri_kp = {p.track_id: p.keypoints3d for p in confirmed}
        s.fit.add(truth, fit_kp)
        s.tri.add(truth, tri_kp)
        s.fit_on_tri.add(truth, {k: _masked(v, tri_kp[k]) for k, v in fit_kp.items() if k in tri_kp})
        if ofitter is not None:
            people = oracle_people(capture, f)
            t3 = time.process_time()
            ofits = ofitter.fit(people, frame) if people else []
            s.ms_oracle.append(1000 * (time.process_time() - t3))
            s.oracle.add(truth, {r.track_id: r.keypoints3d for r in ofits})
    return s


def render_case(case: Case, views: int, shape: int, clip: str | None, frames: int, model, motion: str,
                seed: int = 0):
    """-> (SyntheticCapture, info) of one case take: `shape` picks the truth shape, yaw, placement
    and detector noise (seeded); the rig is make_rig(views, seed=0) for every case."""
    from streamcap.studio import make_rig, render_scene

    rig = make_rig(views, seed=0)
    take_seed = 1000 * seed + 17 * shape + CASE_NAMES.index(case.name)
    rng = np.random.default_rng(take_seed)
    betas = np.clip(rng.normal(0.0, BETA_STD, model.num_betas), -2.0, 2.0)
    yaw, offset = float(rng.uniform(0, 2 * np.pi)), rng.normal(0.0, 0.3, 2)
    if case.source == "preset":
        cap = render_scene(case.name, num_people=case.people, num_views=views, num_frames=frames, fps=30.0,
                           seed=take_seed, rig=rig, model=model)
        info = {"clip": f"studio:{case.name}", "start": 0, "frames": frames, "fps": 30.0, "tagged_fraction": float("nan"),
                "betas": [cap.people.params[p]["betas"][0].tolist() for p in range(cap.num_people)]}
        return cap, info
    rest = rest_joints_of(model, betas)
    if motion == "real":
        params, info = bvh_case_motion(clip, case.name, frames, rest, betas, yaw, offset)
    elif case.name == "walk":  # scripted control: the studio's walk script, one person
        cap = render_scene("walk", num_people=1, num_views=views, num_frames=frames, fps=30.0, seed=take_seed, rig=rig,
                           model=model)
        return cap, {"clip": "studio:walk", "start": 0, "frames": frames, "fps": 30.0, "tagged_fraction": 1.0,
                     "betas": [cap.people.params[0]["betas"][0].tolist()]}
    else:
        params, info = scripted_case_motion(case.name, frames, 30.0, rest, betas, yaw, offset, rng)
    cap = render_scene(case.name, num_views=views, fps=info["fps"], seed=take_seed, rig=rig, model=model,
                       motion=[params])
    info["betas"] = [betas.tolist()]
    return cap, info


# ----------------------------------------------------------------------------- driver


def _merge(scorers: list[Scorer]) -> Scorer:
    out = Scorer()
    for sc in scorers:
        out.err += sc.err
        out.truth_people += sc.truth_people
        out.pred_people += sc.pred_people
        out.matched += sc.matched
    return out


def _median(v: list[float]) -> float:
    return float(np.median(v)) if v else float("nan")


def summarize(runs: list[RunScore]) -> dict:
    """Several takes' scores -> the pooled numbers of one table row."""
    out = {"fit": _merge([r.fit for r in runs]).result(), "tri": _merge([r.tri for r in runs]).result(),
           "fit_on_tri_joints": _merge([r.fit_on_tri for r in runs]).result()}
    if all(r.oracle is not None for r in runs):
        out["oracle"] = _merge([r.oracle for r in runs]).result()
    out["ms_per_frame"] = {"tracker": _median(sum((r.ms_track for r in runs), [])),
                           "fitter": _median(sum((r.ms_fit for r in runs), [])),
                           "oracle_fitter": _median(sum((r.ms_oracle for r in runs), []))}
    st: dict[str, int] = {}
    for r in runs:
        for k, v in r.statuses.items():
            st[k] = st.get(k, 0) + v
    out["statuses"] = st
    return out


def _f(x: float, w: int = 5) -> str:
    return f"{x:{w}.0f}" if np.isfinite(x) else " " * (w - 1) + "-"


HEADER = ("case            views takes frames | recall prec | body MPJPE mm: fit   tri oracle | p95 fit  tri | "
          "fit/tri mm: torso     head     arms     legs     feet | tri cov | ms/frame trk fit")


def format_row(case: str, views: int, takes: int, frames: int, row: dict) -> str:
    fit, tri = row["fit"], row["tri"]
    orc = row.get("oracle", {}).get("body", float("nan"))
    groups = " ".join(f"{_f(fit[g], 4)}/{_f(tri[g], 3)}" for g in GROUPS)
    ms = row["ms_per_frame"]
    return (f"{case:15s} {views:5d} {takes:5d} {frames:6d} | {fit['recall']:6.2f} {fit['precision']:4.2f} | "
            f"{'':13s}{_f(fit['body'])} {_f(tri['body'])} {_f(orc, 6)} | {_f(fit['body_p95'], 7)} {_f(tri['body_p95'], 4)} | "
            f"{'':10s} {groups} | "
            f"{100 * tri['coverage']:5.0f} % | {ms['tracker']:6.1f} {ms['fitter']:5.1f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="first clip per case, one shape, 36 frames")
    ap.add_argument("--json", default=None, metavar="OUT", help="write every take's and row's numbers here")
    ap.add_argument("--views", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--cases", nargs="+", choices=CASE_NAMES, default=list(CASE_NAMES))
    ap.add_argument("--shapes", type=int, default=None, help="truth shapes per clip (default 2, quick 1)")
    ap.add_argument("--frames", type=int, default=None, help="frames per take (default 96, quick 36)")
    ap.add_argument("--clips", type=int, default=None, help="clips per case (default all listed, quick 1)")
    ap.add_argument("--motion", choices=("auto", "real", "scripted"), default="auto",
                    help="auto: real mocap when ../shared/data/motion-prior exists, else scripted poses")
    ap.add_argument("--no-oracle", action="store_true", help="skip the oracle-association fit")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solver", default="streaming", choices=("streaming", "paper"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    shapes = args.shapes or (1 if args.quick else 2)
    frames = args.frames or (36 if args.quick else 96)
    nclips = args.clips or (1 if args.quick else 99)
    motion = args.motion
    if motion == "auto":
        motion = "real" if motion_available() else "scripted"
        if motion == "scripted":
            print(f"note: real motion clips not found at {MOTION_DIR} (set STREAMCAP_SHARED_DATA); "
                  "using scripted poses instead", flush=True)
    elif motion == "real" and not motion_available():
        print(f"error: --motion real needs the mocap clips at {MOTION_DIR}", file=sys.stderr)
        return 2
    cases = [c for c in CASES if c.name in args.cases]
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        model = truth_model(tmp)
        print(f"truth: synthetic SMPL-X-layout body (tools/make_synthetic_smplx.py), {shapes} shape(s) per clip, "
              f"betas ~ N(0, {BETA_STD}); motion: {motion}; fitted: EngineFitter({args.solver!r}, 'default'); "
              f"{frames} frames per take", flush=True)
        print(HEADER, flush=True)
        takes_out, rows_out = [], []
        for case in cases:
            clips = (case.clips[:nclips] if motion == "real" else (None,)) if case.source == "bvh" else (None,)
            for views in args.views:
                runs, nframes = [], 0
                for clip in clips:
                    for shape in range(shapes):
                        cap, info = render_case(case, views, shape, clip, frames, model, motion, args.seed)
                        r = run_pipeline(cap, oracle=not args.no_oracle, solver=args.solver)
                        runs.append(r)
                        nframes += len(cap.frames)
                        takes_out.append({"case": case.name, "views": views, "shape": shape, "people": cap.num_people,
                                          **info, **summarize([r])})
                row = summarize(runs)
                rows_out.append({"case": case.name, "views": views, "takes": len(runs), "frames": nframes, **row})
                print(format_row(case.name, views, len(runs), nframes, row), flush=True)
        for views in args.views:
            sel = [r for r in rows_out if r["views"] == views and r["case"] != "walk"]
            if sel:
                fit = np.nanmean([r["fit"]["body"] for r in sel])
                tri = np.nanmean([r["tri"]["body"] for r in sel])
                print(f"{views} views, mean over the non-walk cases: body fit {fit:.0f} mm, triangulated {tri:.0f} mm")
    elapsed = time.perf_counter() - t_start
    print(f"{elapsed:.0f} s")
    if args.json:
        out = {"config": {"motion": motion, "shapes": shapes, "frames": frames, "views": args.views,
                          "cases": [c.name for c in cases], "seed": args.seed, "solver": args.solver,
                          "truth_model": "tools/make_synthetic_smplx.py seed 0", "fitted_model": "default",
                          "match_gate_m": MATCH_GATE_M, "groups": {g: v for g, v in GROUPS.items()},
                          "elapsed_s": elapsed},
               "rows": rows_out, "takes": takes_out}
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_fit_real_motion.py", main))
