"""Association + tracking on the synthetic studio's close-interaction scenes, and its speed scaling.

For each scene (hug, crossing, occlusion, reentry by default) at 2/4/8 views, with the studio's
realistic detector (noise, outliers, left/right swaps, dropouts, misses, false positives):
- identity switches: per ground-truth person, the track owning most of its detections each frame;
  a change of that track between consecutive frames where it is owned counts one switch;
- association precision / recall over cross-view detection pairs: a pair grouped into one track is
  correct when both detections carry the same true person label (false positives are label -1);
  recall counts the true same-person pairs (detections of visible people) that were grouped;
- MPJPE (mm) of the triangulated BODY_25 joints against the truth, for matched person-frames;
- coverage: share of (person, frame) with the person owned in >= 2 views that got a 3D skeleton.
The speed table runs the "walk" preset for several people x views counts and reports frames/s of
Tracker.step (association + triangulation + tracking).

usage: python tools/bench_association.py [--frames N] [--scenes a,b] [--views 2,4,8] [--matching multiway|reference]
       [--json OUT] [--seed S]
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamcap.studio import render_scene  # noqa: E402
from streamcap.association import AssociationConfig  # noqa: E402
from streamcap.tracking import Tracker, TrackerConfig  # noqa: E402
from streamcap.console import run_tool  # noqa: E402


def evaluate(capture, results) -> dict:
    """capture: studio SyntheticCapture; results: TrackedFrame per frame -> metrics dict."""
    names = capture.rig.names
    tp = fp = gt_pairs = 0
    owner_hist: dict[int, list[int | None]] = {}
    errors, covered, coverable = [], 0, 0
    for truth, res in zip(capture.truth, results):
        label = {(c, i): lab for c, labs in truth.labels.items() for i, lab in enumerate(labs)}
        # ground-truth same-person pairs across views
        per_person = Counter(lab for lab in label.values() if lab >= 0)
        gt_pairs += sum(n * (n - 1) // 2 for n in per_person.values())
        owned_by: dict[int, Counter] = {}
        for p in res.people:
            labs = [label[(c, i)] for c, i in p.detections.items()]
            for a in range(len(labs)):
                for b in range(a + 1, len(labs)):
                    if labs[a] == labs[b] and labs[a] >= 0:
                        tp += 1
                    else:
                        fp += 1
            for lab in labs:
                if lab >= 0:
                    owned_by.setdefault(lab, Counter())[p.track_id] += 1
        tracks = {p.track_id: p for p in res.people}
        for pid, person in truth.people.items():
            counts = owned_by.get(pid)
            best = counts.most_common(1)[0][0] if counts else None
            owner_hist.setdefault(pid, []).append(best)
            if per_person.get(pid, 0) >= 2:
                coverable += 1
                if best is not None and tracks[best].observed:
                    covered += 1
            if best is not None and tracks[best].observed:
                gt = person.keypoints3d[:25]
                est = tracks[best].keypoints3d[:25]
                ok = (gt[:, 3] > 0) & (est[:, 3] > 0)
                if ok.any():
                    errors.append(np.linalg.norm(est[ok, :3] - gt[ok, :3], axis=-1).mean())
    switches = 0
    for hist in owner_hist.values():
        seen = [h for h in hist if h is not None]
        switches += sum(1 for a, b in zip(seen, seen[1:]) if a != b)
    return dict(
        id_switches=switches,
        precision=tp / max(tp + fp, 1),
        recall=tp / max(gt_pairs, 1),
        mpjpe_mm=float(np.mean(errors) * 1000) if errors else float("nan"),
        coverage=covered / max(coverable, 1),
        people=len(owner_hist),
        tracks=len({p.track_id for r in results for p in r.people if p.status == "confirmed"}),
        cameras=len(names),
    )


def run(capture, matching: str = "multiway") -> tuple[list, float, float, float]:
    """-> (results, frames/s wall clock, frames/s of this process's CPU time (steadier on a shared
    machine), frames/s per CPU second of the association stage alone)."""
    tracker = Tracker(capture.rig, TrackerConfig(association=AssociationConfig(matching=matching)))
    associate = tracker.associator.associate
    spent = [0.0]

    def timed(*args):
        c = time.process_time()
        out = associate(*args)
        spent[0] += time.process_time() - c
        return out

    tracker.associator.associate = timed
    # a full garbage collection now, so that one (~0.1 s with this heap, about once a minute) does not
    # land in a short timed run and halve its rate
    gc.collect()
    t0, c0 = time.perf_counter(), time.process_time()
    results = [tracker.step(f) for f in capture.frames]
    n = len(capture.frames)
    return results, n / (time.perf_counter() - t0), n / (time.process_time() - c0), n / max(spent[0], 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--scenes", default="hug,crossing,occlusion,reentry")
    ap.add_argument("--views", default="2,4,8")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--speed-people", default="1,2,4,6")
    ap.add_argument("--speed-views", default="2,5,8,16")
    ap.add_argument("--matching", choices=("multiway", "reference"), default="multiway")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    views = [int(v) for v in args.views.split(",")]
    out = {"matching": args.matching, "scenes": [], "speed": []}
    print(f"{'scene':10s} {'views':>5s} {'id sw':>6s} {'prec':>6s} {'recall':>6s} {'MPJPE mm':>9s} {'cover':>6s} "
          f"{'people':>6s} {'tracks':>6s} {'fps':>6s}")
    for scene in args.scenes.split(","):
        for v in views:
            capture = render_scene(scene, num_people=2, num_views=v, num_frames=args.frames, seed=args.seed)
            results, fps, cpu_fps, _ = run(capture, args.matching)
            m = evaluate(capture, results)
            m.update(scene=scene, views=v, fps=fps, cpu_fps=cpu_fps)
            out["scenes"].append(m)
            print(f"{scene:10s} {v:5d} {m['id_switches']:6d} {m['precision']:6.3f} {m['recall']:6.3f} {m['mpjpe_mm']:9.1f} "
                  f"{m['coverage']:6.3f} {m['people']:6d} {m['tracks']:6d} {fps:6.0f}")
    people = [int(p) for p in args.speed_people.split(",")]
    sviews = [int(v) for v in args.speed_views.split(",")]
    print("\nframes per CPU second ('walk', realistic detector; wall clock in the JSON): "
          "Tracker.step | association alone; rows people, columns views")
    print(f"{'people':>6s}" + "".join(f"{v:>14d}" for v in sviews))
    for p in people:
        row = []
        for v in sviews:
            capture = render_scene("walk", num_people=p, num_views=v, num_frames=60, seed=args.seed)
            _, fps, cpu_fps, assoc_fps = run(capture, args.matching)
            row.append(f"{cpu_fps:6.0f} |{assoc_fps:6.0f}")
            out["speed"].append(dict(people=p, views=v, fps=fps, cpu_fps=cpu_fps, association_cpu_fps=assoc_fps))
        print(f"{p:6d}" + "".join(f"{r:>14s}" for r in row))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_association.py", main))
