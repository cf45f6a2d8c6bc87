"""The built-in detector on real video: accuracy against OpenPose and speed per stage.

Accuracy (item 5 of issue 11): on the Pose2Sim demo (../shared/data/pose2sim-demo, 4 views,
real person + bystander, OpenPose BODY_25B JSON beside the videos), per BODY_25 joint the median
pixel distance between our keypoints and OpenPose's and PCK at 5 % and 10 % of OpenPose's person
box (longer side). People are paired by box IoU; OpenPose people we do not find count as misses.

Engine (item 5, 3D): the engine (no fit: triangulated BODY_25) on our detections and on
OpenPose's, through the same `openpose:` source: per camera the median reprojection error of the
main person's 3D keypoints against that camera's own 2D input, and per limb bone the median
length and its frame-to-frame spread (std, mm). Needs our detections as OpenPose folders
(`streamcap detect <videos> --out DIR`, or --ours DIR); without --ours this part is skipped.

Speed (item 6): milliseconds per image by stage (person detection, body, hands, face) on one core
(one TFLite thread), body-only and whole-body, for images holding 1, 2 and 4 people (copies of the
demo subject in a 1280 x 720 image), and frames/s per camera (one core each), for the speed levers
(following people instead of detecting them, the lite hand model, hands and face every 2nd / 3rd
frame, the body model every 2nd / 3rd frame, two interpreter threads), checked against issue 11's
targets; the body-only rates again on real two-person video (the flow has real motion to follow).
Then each model's invoke on its own (one thread, a batch of two, XNNPACK off / with its latest
features) and the crops.

People in contact (DetectorConfig.separate_contacts), on the composited two-person demo
(multi_person_SEMISYNTHETIC: the balancing video with a rendered woman composited in): the
references are single-person detections, the woman's on her pixels alone (composite minus the
real video, dilated, on grey) and the subject's on the real video without her; per person the
BODY_25 distances to them with the contact separation off and on, and the CPU time of the
re-runs.

Carrying hands and face forward (DetectorConfig.hands_face_every): on real consecutive demo
frames (60 and 30 frames/s), the share of hand / face results carried and their distance to what
the models give on that frame, as a fraction of the hand crop's width.

Carrying the body by optical flow (DetectorConfig.body_every): on real consecutive demo frames,
the carried BODY_25 points' distance to what the body model gives on that frame (px and fraction
of the box), for the flow's patch size and forward-backward threshold, and the detector's own
schedule (body_every 2, 3). Accuracy against OpenPose with it: --body-every N.

    python tools/bench_detect.py [--frames N] [--redetect-every N] [--body-every N] [--ours DIR]
        [--skip-speed] [--skip-carry] [--skip-body-carry] [--skip-contact] [--json out.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ai_edge_litert.interpreter import Interpreter, OpResolverType  # noqa: E402

from streamcap.detect import blazepose as bp  # noqa: E402
from streamcap.detect import flow  # noqa: E402
from streamcap.detect.detector import FLOW_MARGIN, DetectorConfig, Person, WholeBodyDetector, crop  # noqa: E402
from streamcap.detect.models import model_path  # noqa: E402
from streamcap.detect.evaluate import body_distances, pair_people, pck  # noqa: E402
from streamcap.frames import Detection2D  # noqa: E402
from streamcap.io.openpose import parse_openpose_json  # noqa: E402
from streamcap.keypoints.wholebody135 import BODY_25_NAMES  # noqa: E402

DEMO = Path(os.environ.get("STREAMCAP_SHARED_DATA", REPO.parent / "shared" / "data")) / "pose2sim-demo" / "single_person_balancing"
CAMERAS = ("cam01", "cam02", "cam03", "cam04")
CALIBRATION = DEMO.parent / "calibration" / "Calib_qualisys.toml"
TRACKER_MIN_CONFIDENCE = 0.2  # TrackerConfig.min_confidence: keypoints at or below it are not triangulated
COMPOSITED = DEMO.parent / "multi_person_SEMISYNTHETIC" / "videos_with_CG_avatar_composited"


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
        # frames evenly spread over the 100: consecutive at 100 (60 frames/s), every 2nd at 50 (30 frames/s)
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


BONES = {"right upper arm": ("right_shoulder", "right_elbow"), "right forearm": ("right_elbow", "right_wrist"),
         "left upper arm": ("left_shoulder", "left_elbow"), "left forearm": ("left_elbow", "left_wrist"),
         "right thigh": ("right_hip", "right_knee"), "right shank": ("right_knee", "right_ankle"),
         "left thigh": ("left_hip", "left_knee"), "left shank": ("left_knee", "left_ankle"),
         "shoulders": ("right_shoulder", "left_shoulder"), "hips": ("right_hip", "left_hip")}


def engine_run(folder: Path, layout: str, out: Path) -> dict[int, np.ndarray]:
    """The engine (triangulated, no fit) on an OpenPose folder tree -> {frame: (135, 4) main person}."""
    from streamcap.cli import config_for_run
    from streamcap.session import run_session_async

    config = config_for_run(["--source", f"openpose:{folder}", "--calibration", str(CALIBRATION), "--layout", layout,
                             "--no-fit", "--jsonl", str(out), "--quiet", "--set", "source.fps=60"])
    asyncio.run(run_session_async(config, handle_signals=False))
    frames: dict[int, dict[int, np.ndarray]] = {}
    for line in out.read_text().splitlines():
        row = json.loads(line)
        frames[row["frame"]] = {p["id"]: np.array([k if k is not None else [np.nan] * 3 + [0.0] for k in p["keypoints3d"]])
                                for p in row["people"]}  # null: a missing keypoint
    counts: dict[int, int] = {}
    for people in frames.values():
        for t in people:
            counts[t] = counts.get(t, 0) + 1
    main = max(counts, key=counts.get)
    return {f: people[main] for f, people in frames.items() if main in people}


def engine_comparison(ours: Path, tmp: Path) -> dict:
    from streamcap.cameras.calibration import load_calibration
    from streamcap.io.openpose import read_openpose_folder

    rig = load_calibration(CALIBRATION)
    idx = {n: i for i, n in enumerate(BODY_25_NAMES)}
    result = {}
    for name, folder, layout in (("ours", ours, "body25"), ("openpose", DEMO / "pose", "body25b")):
        track = engine_run(folder, layout, tmp / f"{name}.jsonl")
        seq = read_openpose_folder(folder, rig, layout=layout, fps=60)
        reprojection = {cam: [] for cam in rig.names}
        for frame in seq:
            X = track.get(frame.index)
            if X is None:
                continue
            body = X[:25]
            ok = np.isfinite(body[:, :3]).all(1) & (body[:, 3] > 0)
            for cam in rig.names:
                dets = frame.views.get(cam) or []
                if not dets or not ok.any():
                    continue
                uv = rig[cam].project(body[ok, :3])
                errors = []
                for d in dets:
                    kp = d.keypoints[:25][ok]
                    seen = kp[:, 2] > 0
                    if seen.sum() >= 5:
                        errors.append(float(np.median(np.linalg.norm(uv[seen] - kp[seen, :2], axis=1))))
                if errors:
                    reprojection[cam].append(min(errors))  # the input detection of this person
        bones = {}
        for bone, (a, b) in BONES.items():
            lengths = [float(np.linalg.norm(X[idx[a], :3] - X[idx[b], :3])) * 1000 for X in track.values()
                       if X[idx[a], 3] > 0 and X[idx[b], 3] > 0]
            if lengths:
                bones[bone] = {"median_mm": float(np.median(lengths)), "std_mm": float(np.std(lengths)), "frames": len(lengths)}
        result[name] = {"frames_with_main_person": len(track),
                        "reprojection_px": {c: float(np.median(v)) for c, v in reprojection.items() if v},
                        "bones": bones}
    return result


def people_image(image: np.ndarray, people: int) -> np.ndarray:
    """A 1280 x 720 image of `people` copies of the demo subject (cam01 frame 50, head to feet),
    side by side (1, 2) or in a 2 x 2 grid (4), each scaled to fit its cell with its aspect kept."""
    person = image[300:1300, 100:820]
    rows = 2 if people > 2 else 1
    cols = -(-people // rows)
    cell_w, cell_h = 1280 // cols, 720 // rows
    scale = min(cell_w / person.shape[1], cell_h / person.shape[0])
    tile = cv2.resize(person, (int(person.shape[1] * scale), int(person.shape[0] * scale)))
    canvas = np.full((720, 1280, 3), 200, np.uint8)
    for k in range(people):
        r, c = divmod(k, cols)
        y = r * cell_h + (cell_h - tile.shape[0]) // 2
        x = c * cell_w + (cell_w - tile.shape[1]) // 2
        canvas[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
    return canvas


FOLLOW = 1_000_000  # redetect_every: the person detector on the first image only
VARIANTS = {  # name: detector options ("1/N": hands and face every N-th frame)
    "body": dict(hands=False, face=False),
    "body, follow": dict(hands=False, face=False, redetect_every=FOLLOW),
    "body, follow, body 1/2": dict(hands=False, face=False, redetect_every=FOLLOW, body_every=2),
    "body, follow, body 1/3": dict(hands=False, face=False, redetect_every=FOLLOW, body_every=3),
    "whole": dict(),
    "whole, follow": dict(redetect_every=FOLLOW),
    "whole, follow, 1/2": dict(redetect_every=FOLLOW, hands_face_every=2),
    "lite, follow": dict(hand_model="lite", redetect_every=FOLLOW),
    "lite, follow, 1/2": dict(hand_model="lite", redetect_every=FOLLOW, hands_face_every=2),
    "lite, follow, 1/3": dict(hand_model="lite", redetect_every=FOLLOW, hands_face_every=3),
    "whole, follow, body 1/2, 1/2": dict(redetect_every=FOLLOW, body_every=2, hands_face_every=2),
    "lite, follow, body 1/2, 1/2": dict(hand_model="lite", redetect_every=FOLLOW, body_every=2, hands_face_every=2),
    "body, follow, 2 thr": dict(hands=False, face=False, redetect_every=FOLLOW, threads=2),
    "lite, follow, 1/2, 2 thr": dict(hand_model="lite", redetect_every=FOLLOW, hands_face_every=2, threads=2),
}
TARGETS = {"body": 25.0, "whole": 10.0}  # issue 11: frames/s per camera per core, 2 people, 720p


def speed(repeats: int) -> list[dict]:
    cv2.setNumThreads(1)  # one core: OpenCV's own worker threads would escape the CPU-time count
    frame = read_frames(DEMO / "videos" / "cam01.mp4", 1, 51)[-1][1]
    rows = []
    for people in (1, 2, 4):
        image = people_image(frame, people)
        # 4 people of 360 px in a 720 px image are too small for the whole-image detector (it finds
        # none): the 4-person rows also search 640 px tiles (6 more detector runs)
        tiles = 640 if people == 4 else 0
        for variant, options in VARIANTS.items():
            detector = WholeBodyDetector(DetectorConfig(**options, tile_size=tiles))
            detector.detect(image)
            stages = {k: [] for k in detector.timings}
            totals, cpu, found = [], [], 0
            for _ in range(repeats):
                # process time: all the interpreter's threads (the "2 thr" rows) and nothing else runs
                t, c = time.perf_counter(), time.process_time()
                found = len(detector.detect(image))
                totals.append((time.perf_counter() - t) * 1e3)
                cpu.append((time.process_time() - c) * 1e3)
                for k, v in detector.timings.items():
                    stages[k].append(v)
            rows.append({"people": people, "found": found, "variant": variant, "tile_size": tiles,
                         "threads": detector.config.threads,
                         **{f"{k}_ms": float(np.mean(v)) for k, v in stages.items()},
                         "total_ms": float(np.mean(totals)), "fps": 1000.0 / float(np.mean(totals)),
                         "cpu_ms": float(np.mean(cpu)), "fps_per_core": 1000.0 / float(np.mean(cpu))})
    return rows


VIDEO_VARIANTS = {"body, redetect 10": dict(hands=False, face=False, redetect_every=10),
                  "body, redetect 10, body 1/2": dict(hands=False, face=False, redetect_every=10, body_every=2),
                  "body, redetect 10, body 1/3": dict(hands=False, face=False, redetect_every=10, body_every=3)}


def video_speed(frames: int) -> list[dict]:
    """Body-only CPU ms per frame on real consecutive video with 2 people (the composited
    two-person demo, cam04, scaled to 720 x 1280: 720p portrait), people found every 10th frame."""
    cv2.setNumThreads(1)
    video = DEMO.parent / "multi_person_SEMISYNTHETIC" / "videos_with_CG_avatar_composited" / "cam04.mp4"
    images = [cv2.resize(im, (720, 1280), interpolation=cv2.INTER_AREA) for _, im in read_frames(video, 1, frames)]
    rows = []
    for variant, options in VIDEO_VARIANTS.items():
        detector = WholeBodyDetector(DetectorConfig(**options))
        detector.detect(images[0])
        cpu, found, carried = [], [], 0
        for image in images[1:]:
            c = time.process_time()
            people = detector.detect_people(image)
            cpu.append((time.process_time() - c) * 1e3)
            found.append(len(people))
            carried += sum("body" in p.carried for p in people)
        rows.append({"variant": variant, "frames": len(cpu), "mean_people": float(np.mean(found)),
                     "carried_share": carried / max(sum(found), 1), "cpu_ms": float(np.mean(cpu)),
                     "fps_per_core": 1000.0 / float(np.mean(cpu))})
    return rows


def invoke_cpu_ms(name: str, repeats: int, batch: int = 1, threads: int = 1, **options) -> float:
    """Median CPU ms of one invoke of a model on random input (per image when batch > 1)."""
    it = Interpreter(model_path=str(model_path(name)), num_threads=threads, **options)
    index = it.get_input_details()[0]["index"]
    if batch > 1:
        it.resize_tensor_input(index, [batch, *it.get_input_details()[0]["shape"][1:]])
    it.allocate_tensors()
    x = np.random.default_rng(0).random(it.get_input_details()[0]["shape"], dtype=np.float32)
    times = []
    for k in range(repeats + 2):  # the first two set the interpreter up
        c = time.process_time()
        it.set_tensor(index, x)
        it.invoke()
        if k >= 2:
            times.append((time.process_time() - c) * 1e3 / batch)
    return float(np.median(times))


MODELS = ("pose_detection", "pose_landmark_full", "hand_landmark_full", "hand_landmark_lite", "face_landmark")


def model_costs(repeats: int) -> dict:
    """Each model's invoke alone (CPU ms per image): the levers that need no pipeline change."""
    cv2.setNumThreads(1)
    rows = {}
    for name in MODELS:
        rows[name] = {
            "xnnpack": invoke_cpu_ms(name, repeats),
            "batch2_per_image": invoke_cpu_ms(name, repeats, batch=2),
            "threads2": invoke_cpu_ms(name, repeats, threads=2),
            "latest_features": invoke_cpu_ms(name, repeats, experimental_default_delegate_latest_features=True),
            "no_xnnpack": invoke_cpu_ms(name, max(3, repeats // 3),
                                        experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES),
        }
    image = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)

    def cpu_ms(f) -> float:
        times = []
        for _ in range(50):
            c = time.process_time()
            f()
            times.append((time.process_time() - c) * 1e3)
        return float(np.median(times))

    roi = bp.Roi(640.0, 360.0, 500.0, 500.0, 0.1)
    crops = {"body crop 256 (warpAffine, RGB, float)": cpu_ms(lambda: crop(image, roi, 256, (0.0, 1.0))),
             "whole image 224 (warpAffine letterbox)": cpu_ms(lambda: crop(image, bp.image_roi(1280, 720), 224, (-1.0, 1.0))),
             "whole image 224 (cv2.resize, linear)": cpu_ms(lambda: cv2.resize(image, (224, 126), interpolation=cv2.INTER_LINEAR)),
             "whole image 224 (cv2.resize, area)": cpu_ms(lambda: cv2.resize(image, (224, 126), interpolation=cv2.INTER_AREA))}
    return {"models": rows, "crops": crops}


CARRY_VARIANTS = {"1/2": dict(hands_face_every=2), "1/2, any motion": dict(hands_face_every=2, refresh_motion=float("inf")),
                  "1/3": dict(hands_face_every=3), "1/3, any motion": dict(hands_face_every=3, refresh_motion=float("inf"))}


def carry_accuracy(frames: int) -> list[dict]:
    """Hands and face carried forward vs the models run on every frame, on consecutive demo frames
    of each camera (the subject; people followed in both): the share of parts carried and the
    carried points' median distance to the fresh ones, as a fraction of the fresh crop's width."""
    cv2.setNumThreads(1)
    rows = []
    for step, fps in ((1, 60), (2, 30)):
        images = {cam: [im for _, im in read_frames(DEMO / "videos" / f"{cam}.mp4", step, frames)] for cam in CAMERAS}
        fresh = {}
        for cam in CAMERAS:
            detector = WholeBodyDetector(DetectorConfig(redetect_every=10))
            fresh[cam] = [detector.detect_people(image) for image in images[cam]]
        for variant, options in CARRY_VARIANTS.items():
            errors, carried, parts = [], 0, 0
            for cam in CAMERAS:
                other = WholeBodyDetector(DetectorConfig(redetect_every=10, **options))
                for image, ref in zip(images[cam], fresh[cam]):
                    ours = other.detect_people(image)
                    for i, j in pair_people([_as_detection(p) for p in ours], [_as_detection(p) for p in ref]):
                        a, b = ours[i], ref[j]
                        for name in a.parts:
                            parts += 1
                            carried += name in a.carried
                            pa, pb = a.parts[name], b.parts.get(name)
                            if name in a.carried and pa.points is not None and pb is not None and pb.points is not None:
                                roi = other.part_roi(a, name)
                                d = np.linalg.norm(bp.roi_to_image(pa.points, roi) - bp.roi_to_image(pb.points, pb.roi), axis=1)
                                errors.append(float(np.median(d)) / pb.roi.width)
            e = np.array(errors)
            rows.append({"fps": fps, "variant": variant, "parts": parts, "carried_share": carried / max(parts, 1),
                         "compared": len(e), "median_error": float(np.median(e)) if len(e) else float("nan"),
                         "p90_error": float(np.percentile(e, 90)) if len(e) else float("nan")})
    return rows


def composited_alone(composite: np.ndarray, real: np.ndarray, dilate: int = 41) -> np.ndarray:
    """The composited person alone: the pixels where the composite differs from the real video
    (the largest blob, dilated so that the floor around the feet stays), on grey. The composites
    of cam01 and cam02 are 8 px wider than the real videos (1088 vs 1080): the real video matches
    their left part (fewest differing pixels of left, right, centred and resized)."""
    composite = composite[:, :real.shape[1]]
    diff = np.abs(composite.astype(np.int16) - real.astype(np.int16)).max(axis=2)
    mask = cv2.morphologyEx((diff > 30).astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
    out = np.full_like(composite, 127)
    if n > 1:
        blob = (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
        keep = cv2.dilate(blob, np.ones((dilate, dilate), np.uint8)) > 0
        out[keep] = composite[keep]
    return out


def contact_accuracy(frames: int) -> dict:
    """The composited woman and the subject against their single-person references (see the
    module docstring), with DetectorConfig.separate_contacts off and on, on the points the
    tracker uses (confidence above its 0.2). Per person, on all images and on the images where
    the two settings differ (elsewhere the keypoints are the same): the median distance and PCK
    over all BODY_25 points, the ankles used and how many of them lie more than 10 % of the box
    from the reference; per differing image both people's median and worst ankle distance and the
    body-model re-runs; the CPU ms of detect_people on the differing images."""
    cv2.setNumThreads(1)
    body = dict(hands=False, face=False)
    samples: dict = {(key, who): [] for key in ("off", "on") for who in ("woman", "subject")}
    images, cpu, changed = 0, {"off": [], "on": []}, []
    ankles = [BODY_25_NAMES.index("right_ankle"), BODY_25_NAMES.index("left_ankle")]
    for cam in CAMERAS:
        single = WholeBodyDetector(DetectorConfig(**body, separate_contacts=False))
        detectors = {"off": WholeBodyDetector(DetectorConfig(**body, separate_contacts=False)),
                     "on": WholeBodyDetector(DetectorConfig(**body))}
        pairs = zip(read_frames(COMPOSITED / f"{cam}.mp4", max(1, 100 // frames), frames),
                    read_frames(DEMO / "videos" / f"{cam}.mp4", max(1, 100 // frames), frames))
        for (index, composite), (_, real) in pairs:
            woman = max(single.detect_people(composited_alone(composite, real)), key=lambda p: p.score, default=None)
            subject = max(single.detect_people(real), key=lambda p: p.score, default=None)
            if woman is None or subject is None:
                continue
            images += 1
            references = [_as_detection(woman), _as_detection(subject)]
            reruns = detectors["on"].contact_reruns
            here, found, ms = {}, {}, {}
            for key, detector in detectors.items():
                t = time.process_time()
                people = [_as_detection(p) for p in detector.detect_people(composite)]
                ms[key] = (time.process_time() - t) * 1e3
                found[key] = np.array([p.keypoints for p in people])
                for p in people:
                    p.keypoints[p.keypoints[:, 2] <= TRACKER_MIN_CONFIDENCE] = 0.0
                for i, j in pair_people(people, references):
                    who = "woman" if j == 0 else "subject"
                    d, size = body_distances(people[i].keypoints, references[j].keypoints)
                    here[(key, who)] = (d, size)
            differs = found["on"].shape != found["off"].shape or not np.array_equal(found["on"], found["off"])
            for k, (d, size) in here.items():
                samples[k].append((d, size, differs))
            if differs:
                for key in cpu:
                    cpu[key].append(ms[key])
                worst = {f"{who}_{key}": [round(float(np.nanmedian(d)), 1),
                                          round(float(np.nanmax(d[ankles])), 1) if np.isfinite(d[ankles]).any() else None]
                         for (key, who), (d, _) in here.items()}
                changed.append({"image": f"{cam}:{index}", "reruns": detectors["on"].contact_reruns - reruns,
                                "median_and_worst_ankle_px": worst})
    out: dict = {"images": images, "changed_images": len(changed), "changed_at": changed,
                 "cpu_ms_changed_images": {k: float(np.mean(v)) if v else float("nan") for k, v in cpu.items()}}
    for (key, who), rows in samples.items():
        for subset in ("all", "changed"):
            picked = [(d, size) for d, size, differs in rows if subset == "all" or differs]
            if not picked:
                continue
            d, s = np.array([r[0] for r in picked]), np.array([r[1] for r in picked])
            a = d[:, ankles]
            out[f"{who}_{key}_{subset}"] = {
                "samples": len(d), "median_px": float(np.nanmedian(d)),
                "pck05": float(np.nanmean(np.where(np.isnan(d), np.nan, d <= 0.05 * s[:, None]))),
                "pck10": float(np.nanmean(np.where(np.isnan(d), np.nan, d <= 0.10 * s[:, None]))),
                "ankles": int((~np.isnan(a)).sum()), "ankles_over_10pct": int((a > 0.10 * s[:, None]).sum())}
    return out


def _subject_frames(cam: str, step: int, count: int, **options) -> tuple[list[np.ndarray], list[Person | None], WholeBodyDetector]:
    """Consecutive frames of one demo camera and the subject (the best-scored person) in each, body
    model on every frame, people followed (redetect_every 10)."""
    images = [im for _, im in read_frames(DEMO / "videos" / f"{cam}.mp4", step, count)]
    detector = WholeBodyDetector(DetectorConfig(hands=False, face=False, redetect_every=10, **options))
    subjects = []
    for image in images:
        people = detector.detect_people(image)
        subjects.append(max(people, key=lambda q: q.score) if people else None)
    return images, subjects, detector


def _body_points(landmarks: np.ndarray, confidence: np.ndarray, image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return bp.blazepose_to_body25(landmarks, confidence, (w, h))


BODY_FLOW = {"256 px, fb 1": dict(flow_size=256, flow_fb_error=1.0), "128 px, fb 1": dict(flow_size=128, flow_fb_error=1.0),
             "512 px, fb 1": dict(flow_size=512, flow_fb_error=1.0), "256 px, fb 0.5": dict(flow_size=256, flow_fb_error=0.5),
             "256 px, fb 2": dict(flow_size=256, flow_fb_error=2.0)}


def body_carry_accuracy(frames: int) -> dict:
    """Body landmarks carried by optical flow (DetectorConfig.body_every) vs the body model on
    that frame, on consecutive demo frames of each camera (the subject), at 60 and 30 frames/s.

    kernels: the flow kernels alone carry the model's landmarks of frame t - k (k = 1: what
    body_every 2 carries, k = 2: body_every 3) to frame t, for several patch sizes and
    forward-backward thresholds; error per BODY_25 point, px and as a fraction of the subject's box,
    split into points that passed the forward-backward check (all k steps) and those that did not
    (moved with the body); 'stale' = frame t - k's points as they are (no flow), for scale.
    detector: the detector itself with body_every 2 and 3 against body_every 1 (share of the
    subject's frames carried, error of the carried points)."""
    cv2.setNumThreads(1)
    kernels, detector_rows = [], []
    for step, fps in ((1, 60), (2, 30)):
        runs = {cam: _subject_frames(cam, step, frames) for cam in CAMERAS}
        for k in (1, 2):
            for variant, options in {"stale": None, **BODY_FLOW}.items():
                errors = {"trusted": [], "untrusted": []}
                sizes = {"trusted": [], "untrusted": []}
                lost = total = 0
                for cam, (images, subjects, _) in runs.items():
                    for t in range(k, len(images)):
                        chain = subjects[t - k:t + 1]
                        if any(c is None for c in chain):
                            continue
                        total += 1
                        carried = (chain[0].landmarks, np.ones(33, bool)) if options is None else \
                            _carry_through(images[t - k:t + 1], chain[0].landmarks, **options)
                        if carried is None:
                            lost += 1
                            continue
                        points, trusted = carried
                        ref = chain[-1]
                        ours = _body_points(points, np.where(trusted, 1.0, 0.5), images[t])
                        fresh = _body_points(ref.landmarks, ref.confidence, images[t])
                        both = (ours[:, 2] > 0) & (fresh[:, 2] > 0)
                        d = np.linalg.norm(ours[:, :2] - fresh[:, :2], axis=1)
                        box = _box_size(ref)
                        for kind, mask in (("trusted", both & (ours[:, 2] == 1.0)), ("untrusted", both & (ours[:, 2] == 0.5))):
                            errors[kind] += d[mask].tolist()
                            sizes[kind] += [box] * int(mask.sum())
                row = {"fps": fps, "carried_frames": k, "variant": variant, "carries": total, "lost": lost}
                for kind in ("trusted", "untrusted", "all"):
                    e = np.array(errors["trusted"] + errors["untrusted"] if kind == "all" else errors[kind])
                    b = np.array(sizes["trusted"] + sizes["untrusted"] if kind == "all" else sizes[kind])
                    row[kind] = _spread(e, e / b if len(e) else e)
                kernels.append(row)
        for every in (2, 3):
            errors, boxes, carried, compared = [], [], 0, 0
            for cam, (images, subjects, _) in runs.items():
                _, ours, _ = _subject_frames(cam, step, frames, body_every=every)
                for a, ref in zip(ours, subjects):
                    if a is None or ref is None:
                        continue
                    compared += 1
                    if "body" not in a.carried:
                        continue
                    carried += 1
                    both = (a.keypoints[:25, 2] > 0) & (ref.keypoints[:25, 2] > 0)
                    d = np.linalg.norm(a.keypoints[:25, :2][both] - ref.keypoints[:25, :2][both], axis=1)
                    errors += d.tolist()
                    boxes += [_box_size(ref)] * len(d)
            e, b = np.array(errors), np.array(boxes)
            detector_rows.append({"fps": fps, "body_every": every, "frames": compared, "carried_share": carried / max(compared, 1),
                                  **_spread(e, e / b if len(e) else e)})
    return {"kernels": kernels, "detector": detector_rows}


def _carry_through(images: list[np.ndarray], landmarks: np.ndarray, flow_size: int,
                   flow_fb_error: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The landmarks of images[0] carried by the flow kernels through the following images, as the
    detector carries them (-> points, trusted in every step), or None when the flow lost them."""
    points, trusted = landmarks, np.ones(33, bool)
    for previous, current in zip(images, images[1:]):
        h, w = previous.shape[:2]
        region = flow.flow_region(points[:33], (w, h), FLOW_MARGIN, flow_size)
        carried = flow.carry_landmarks(flow.grey_patch(previous, region), flow.grey_patch(current, region), points, 33,
                                       region, flow_fb_error)
        if carried is None:
            return None
        points, trusted = carried[0], trusted & carried[1]
    return points, trusted


def _spread(px: np.ndarray, fraction: np.ndarray) -> dict:
    if not len(px):
        return {"points": 0}
    return {"points": int(len(px)), "median_px": float(np.median(px)), "p90_px": float(np.percentile(px, 90)),
            "median_box": float(np.median(fraction)), "p90_box": float(np.percentile(fraction, 90))}


def _box_size(person: Person) -> float:
    return float(max(person.bbox[2:] - person.bbox[:2]))


def _as_detection(person: Person) -> Detection2D:
    return Detection2D(person.keypoints, bbox=person.bbox)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=25, help="frames per camera for the accuracy part (of 100)")
    p.add_argument("--repeats", type=int, default=12,
                   help="timed runs per speed row (a multiple of 6: whole cycles of the 1/2 and 1/3 rows)")
    p.add_argument("--ours", metavar="DIR", help="our detections as OpenPose folders (streamcap detect ... --out DIR)")
    p.add_argument("--redetect-every", type=int, default=1,
                   help="accuracy part: find people every N frames and follow them in between (use with --frames 100)")
    p.add_argument("--body-every", type=int, default=1,
                   help="accuracy part: the body model every N frames per person, carried by flow in between "
                        "(use with --frames 100 or 50 and --redetect-every 10)")
    p.add_argument("--skip-body-carry", action="store_true", help="skip the body carry-forward (optical flow) part")
    p.add_argument("--body-carry-frames", type=int, default=100, help="consecutive frames per camera for the body carry part")
    p.add_argument("--video-frames", type=int, default=60, help="frames of real two-person video for the video speed part")
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--skip-carry", action="store_true", help="skip the hands/face carry-forward accuracy part")
    p.add_argument("--carry-frames", type=int, default=20, help="consecutive frames per camera for the carry part")
    p.add_argument("--skip-contact", action="store_true", help="skip the people-in-contact part (composited demo)")
    p.add_argument("--contact-frames", type=int, default=100, help="frames per camera for the contact part (of 100)")
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)
    if not DEMO.is_dir():
        print(f"Pose2Sim demo not found at {DEMO}", file=sys.stderr)
        return 1
    result = {} if args.skip_accuracy else {"accuracy": accuracy(args.frames, DetectorConfig(hands=False, face=False,
                                                                                          redetect_every=args.redetect_every,
                                                                                          body_every=args.body_every))}
    if args.ours:
        with tempfile.TemporaryDirectory() as tmp:
            result["engine"] = engine_comparison(Path(args.ours), Path(tmp))
    if not args.skip_carry:
        result["carry"] = carry_accuracy(args.carry_frames)
    if not args.skip_contact:
        result["contact"] = contact_accuracy(args.contact_frames)
    if not args.skip_body_carry:
        result["body_carry"] = body_carry_accuracy(args.body_carry_frames)
    if not args.skip_speed:
        result["speed"] = speed(args.repeats)
        result["video_speed"] = video_speed(args.video_frames)
        result["stages"] = model_costs(args.repeats)
    if "accuracy" in result:
        print_accuracy(result["accuracy"], args.frames, args.redetect_every, args.body_every)
    if "engine" in result:
        print_engine(result["engine"])
    if "carry" in result:
        print_carry(result["carry"])
    if "contact" in result:
        print_contact(result["contact"])
    if "body_carry" in result:
        print_body_carry(result["body_carry"])
    if "speed" in result:
        print_speed(result["speed"])
        print_video_speed(result["video_speed"])
        print_stages(result["stages"])
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


def print_accuracy(acc: dict, frames: int, redetect_every: int, body_every: int) -> None:
    print(f"accuracy vs OpenPose BODY_25B, Pose2Sim demo, {frames} frames x 4 cameras, people found every "
          f"{redetect_every} frame(s), body model every {body_every} frame(s): "
          f"{acc['found']} of {acc['reference_people']} OpenPose people found; median box {acc['median_box_px']:.0f} px")
    print(f"{'joint':16s} {'median px':>9s} {'PCK@5%':>7s} {'PCK@10%':>8s} {'n':>4s}")
    for name, j in acc["joints"].items():
        print(f"{name:16s} {j['median_px']:9.1f} {j['pck05']:7.2f} {j['pck10']:8.2f} {j['samples']:4d}")
    a = acc["all"]
    print(f"{'all':16s} {a['median_px']:9.1f} {a['pck05']:7.2f} {a['pck10']:8.2f}")


def print_engine(e: dict) -> None:
    print("\nengine (triangulated BODY_25, main person) on our detections vs OpenPose's")
    print("reprojection px (median) per camera: " + "; ".join(
        f"{n}: " + ", ".join(f"{c} {v:.1f}" for c, v in e[n]["reprojection_px"].items()) for n in e))
    print(f"{'bone':16s} {'ours median/std mm':>19s} {'OpenPose median/std mm':>23s}")

    def fmt(b):
        return f"{b['median_mm']:.0f} / {b['std_mm']:.1f}" if b else "-"

    for bone in BONES:
        print(f"{bone:16s} {fmt(e['ours']['bones'].get(bone)):>19s} {fmt(e['openpose']['bones'].get(bone)):>23s}")


def print_speed(rows: list[dict]) -> None:
    print("\nspeed, one TFLite thread, 1280x720 images, mean ms per image (means: the 1/N rows alternate full and")
    print("carried frames): wall clock by stage, and the process's CPU time (what one free core would take; the wall")
    print("clock includes waiting for a busy machine); a still image, so the 1/N rows carry every time they may")
    print("(on real video a moving hand is refreshed early: see the carry table for the share carried);")
    print("'follow': people followed from their landmarks, no person detection (redetect_every large); "
          "'lite': the lite hand model, following; '1/N': hands and face every N-th frame, carried in between; "
          "'body 1/N': the body model every N-th frame per person, carried by optical flow in between; '2 thr': two interpreter threads (fps/core = frames per CPU-second, the camera gets 1000/wall)")
    print(f"{'people':>6s} {'found':>5s} {'tiles':>5s} {'variant':>24s} {'person':>7s} {'body':>6s} {'hands':>6s} {'face':>6s} {'wall':>7s} "
          f"{'cpu':>7s} {'fps/core':>8s}")
    for r in rows:
        print(f"{r['people']:6d} {r['found']:5d} {r['tile_size']:5d} {r['variant']:>24s} {r['person_ms']:7.1f} {r['body_ms']:6.1f} "
              f"{r['hands_ms']:6.1f} {r['face_ms']:6.1f} {r['total_ms']:7.1f} {r['cpu_ms']:7.1f} {r['fps_per_core']:8.1f}")
    print("\nissue 11 targets, 2 people at 720p, frames/s per camera per core (CPU time):")
    for kind, target in TARGETS.items():
        candidates = [r for r in rows if r["people"] == 2 and r["threads"] == 1
                      and (r["variant"].startswith("body") == (kind == "body"))]
        best = max(candidates, key=lambda r: r["fps_per_core"])
        verdict = "met" if best["fps_per_core"] >= target else "NOT met"
        print(f"  {kind}: target {target:.0f}, best '{best['variant']}' {best['fps_per_core']:.1f} -> {verdict}")


def print_stages(stages: dict) -> None:
    print("\neach model alone, CPU ms per image (median): one thread with XNNPACK (the default); per image of a batch")
    print("of two; two threads (CPU of both); XNNPACK's latest features; TFLite's built-in kernels without XNNPACK")
    print(f"{'model':>20s} {'xnnpack':>8s} {'batch 2':>8s} {'2 thr':>8s} {'latest':>8s} {'no xnn':>8s}")
    for name, r in stages["models"].items():
        print(f"{name:>20s} {r['xnnpack']:8.1f} {r['batch2_per_image']:8.1f} {r['threads2']:8.1f} {r['latest_features']:8.1f} "
              f"{r['no_xnnpack']:8.1f}")
    print("crops from a 1280 x 720 image, CPU ms: " + "; ".join(f"{k} {v:.2f}" for k, v in stages["crops"].items()))


def print_contact(c: dict) -> None:
    print(f"\npeople in contact, composited two-person demo, {c['images']} images (4 cameras): distances to the "
          "single-person references, contact separation off / on, points above the tracker's 0.2")
    print(f"keypoints differ on {c['changed_images']} images; CPU ms per image there: "
          f"{c['cpu_ms_changed_images']['off']:.1f} off, {c['cpu_ms_changed_images']['on']:.1f} on; "
          "per person [median, worst ankle] px off -> on:")
    for r in c["changed_at"]:
        d = r["median_and_worst_ankle_px"]
        print(f"  {r['image']:>9s} re-runs {r['reruns']} " + "; ".join(
            f"{who} {d.get(who + '_off')} -> {d.get(who + '_on')}" for who in ("woman", "subject")))
    print(f"{'images':>8s} {'person':>8s} {'sep.':>4s} {'n':>4s} {'median':>7s} {'PCK@5%':>7s} {'PCK@10%':>8s} "
          f"{'ankles':>6s} {'>10% box':>8s}")
    for subset in ("all", "changed"):
        for who in ("woman", "subject"):
            for key in ("off", "on"):
                r = c.get(f"{who}_{key}_{subset}")
                if r:
                    print(f"{subset:>8s} {who:>8s} {key:>4s} {r['samples']:4d} {r['median_px']:7.1f} {r['pck05']:7.2f} "
                          f"{r['pck10']:8.2f} {r['ankles']:6d} {r['ankles_over_10pct']:8d}")


def print_body_carry(r: dict) -> None:
    print("\nbody landmarks carried by optical flow vs the body model on that frame (demo subject, consecutive frames,")
    print("4 cameras; BODY_25 points; px of the 1080 x 1920 videos and fraction of the subject's box, median / 90th pct)")
    print("kernels: the model's points of frame t - k carried to frame t (k = 1: body_every 2, k = 2: body_every 3);")
    print("'stale': not moved; trusted / untrusted: passed / failed the forward-backward check (untrusted move with the body)")
    print(f"{'fps':>4s} {'k':>2s} {'variant':>15s} {'lost':>5s} {'all px':>12s} {'all box':>13s} {'trusted px':>12s} "
          f"{'untrusted px':>12s} {'untrusted':>9s}")

    def pair(d, unit):
        return f"{d[f'median_{unit}']:.{1 if unit == 'px' else 4}f}/{d[f'p90_{unit}']:.{1 if unit == 'px' else 4}f}" if d["points"] else "-"

    for row in r["kernels"]:
        share = row["untrusted"]["points"] / max(row["all"]["points"], 1)
        print(f"{row['fps']:4d} {row['carried_frames']:2d} {row['variant']:>15s} {row['lost']:5d} {pair(row['all'], 'px'):>12s} "
              f"{pair(row['all'], 'box'):>13s} {pair(row['trusted'], 'px'):>12s} {pair(row['untrusted'], 'px'):>12s} {share:9.3f}")
    print("detector, body_every N vs 1 (people followed, redetect 10): carried frames' points")
    print(f"{'fps':>4s} {'N':>2s} {'carried':>8s} {'px':>12s} {'box':>13s}")
    for row in r["detector"]:
        print(f"{row['fps']:4d} {row['body_every']:2d} {row['carried_share']:8.2f} {pair(row, 'px'):>12s} {pair(row, 'box'):>13s}")


def print_video_speed(rows: list[dict]) -> None:
    print("\nbody only on real video: the composited two-person demo (cam04) at 720 x 1280, consecutive frames, CPU ms per frame")
    print(f"{'variant':>30s} {'frames':>6s} {'people':>6s} {'carried':>7s} {'cpu':>7s} {'fps/core':>8s}")
    for r in rows:
        print(f"{r['variant']:>30s} {r['frames']:6d} {r['mean_people']:6.2f} {r['carried_share']:7.2f} {r['cpu_ms']:7.1f} "
              f"{r['fps_per_core']:8.1f}")


def print_carry(rows: list[dict]) -> None:
    print("\nhands and face carried forward vs run on every frame (demo subject, consecutive frames, 4 cameras):")
    print("error = carried points' median distance to the fresh ones / the fresh hand or face crop's width")
    print(f"{'fps':>4s} {'variant':>16s} {'parts':>6s} {'carried':>8s} {'compared':>8s} {'median':>7s} {'p90':>6s}")
    for r in rows:
        print(f"{r['fps']:4d} {r['variant']:>16s} {r['parts']:6d} {r['carried_share']:8.2f} {r['compared']:8d} "
              f"{r['median_error']:7.3f} {r['p90_error']:6.3f}")


if __name__ == "__main__":
    sys.exit(main())
