"""Where a Shelf run loses PCP, and whether the detector's candidate peaks could have given it.

    .venv/bin/python tools/shelf_failures.py out/bench_realdata/shelf_fitted.jsonl [--data ../shared/data]
                                              [--bench ../shared/bench] [--radius 25,15]

Reads the JSON Lines of a `streamcap run --source 4da:<shelf>` run (tools/bench_realdata.py keeps them
in out/bench_realdata) and scores them with the reference scorer (../shared/bench/shelf_pcp.py, its own
functions). Prints, per actor (1-3) and limb, the limb-frames it counts wrong, and for the arm and leg
limbs how many of those have, at BOTH ends, candidate peaks of the right joint type (any peak the
bottom-up detector found, not only those its per-view assembly used) within each radius (px) of the
projected ground truth in >= 2 views: only those could a different choice of peaks fix. Head and torso
limbs are built from nose, ears and shoulders by the scorer, so they are split into "a head point
missing" (NaN: an ear or the nose not triangulated) and "present but off".
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from streamcap.console import run_tool  # noqa: E402
from streamcap.io.fourdassoc import load_fourdassoc_dataset  # noqa: E402

# SHELF15 joint -> BODY_25 joint (the limb ends; 12 and 13, the head points, are constructed)
SHELF_TO_BODY25 = {0: 11, 1: 10, 2: 9, 3: 12, 4: 13, 5: 14, 6: 4, 7: 3, 8: 2, 9: 5, 10: 6, 11: 7, 14: 8}
HEAD_LIMBS = (8, 9)  # head, torso


def _bench_realdata():
    """tools/bench_realdata.py as a module (its JSON Lines reader and script loader)."""
    spec = importlib.util.spec_from_file_location("bench_realdata", REPO / "tools" / "bench_realdata.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_realdata"] = mod
    spec.loader.exec_module(mod)
    return mod


def wrong_limbs(reference, gt, predictions) -> list[tuple[int, int, int, np.ndarray | None]]:
    """The reference scorer's per-limb verdicts, unrolled -> [(actor, frame, limb, matched BODY_25 joints or None)]
    of every wrong limb-frame (same matching and rule as shelf_pcp.pcp)."""
    out = []
    for f, gts in enumerate(gt):
        people = predictions.get(f, [])
        shelf = [reference.body25_to_shelf(p) for p in people]
        for a in (0, 1, 2):
            if a not in gts:
                continue
            g = gts[a]
            errs = [np.nanmean(np.linalg.norm(s[:14] - g[:14], axis=1)) for s in shelf]
            best = int(np.nanargmin(errs)) if any(np.isfinite(errs)) else None
            for li, (s0, e0) in enumerate(reference.LIMBS):
                if best is None:
                    out.append((a, f, li, None))
                    continue
                s = shelf[best]
                err = (np.linalg.norm(s[s0] - g[s0]) + np.linalg.norm(s[e0] - g[e0])) / 2
                if not (np.isfinite(err) and err <= 0.5 * np.linalg.norm(g[s0] - g[e0])):
                    out.append((a, f, li, people[best]))
    return out


def views_with_peak(rig, detections, frame: int, joint: int, point: np.ndarray, radius: float) -> int:
    """Views with a candidate peak of BODY_25 `joint` within `radius` px of `point`'s projection."""
    uv = rig.project(point[None])[:, 0]
    n = 0
    for v, cam in enumerate(rig.names):
        peaks = detections[cam][frame].joints[joint]
        n += bool(len(peaks)) and float(np.min(np.linalg.norm(peaks[:, :2] - uv[v], axis=1))) <= radius
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("jsonl", type=Path)
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--bench", type=Path, default=REPO.parent / "shared" / "bench")
    ap.add_argument("--radius", default="25,15", help="comma-separated radii, px")
    args = ap.parse_args(argv)
    radii = [float(r) for r in args.radius.split(",")]
    root = args.data / "shelf-4dassoc"
    bench = _bench_realdata()
    reference = bench._load_module("shelf_pcp", args.bench / "shelf_pcp.py")
    _, gt = reference.parse_skel_file(str(root / "gt.txt"))
    predictions = {f: [p["joints"] for p in ps] for f, ps in bench.read_jsonl(args.jsonl).items()}
    rig, frames = load_fourdassoc_dataset(root)
    wrong = wrong_limbs(reference, gt, predictions)
    frames_of = {a: sum(1 for g in gt if a in g) for a in (0, 1, 2)}
    print(f"{args.jsonl}: wrong limb-frames of actors 1-3 (of {[10 * frames_of[a] for a in (0, 1, 2)]} limb-frames)")
    head = "limb".ljust(13) + "".join(f"actor{a + 1}".rjust(8) for a in (0, 1, 2))
    print(head + "   arms/legs: both ends with peaks in >= 2 views within " + " / ".join(f"{r:g}" for r in radii) + " px; "
          "head/torso: a head point missing")
    for li, name in enumerate(reference.LIMB_NAMES):
        rows = [w for w in wrong if w[2] == li]
        counts = [sum(1 for w in rows if w[0] == a) for a in (0, 1, 2)]
        if li in HEAD_LIMBS:
            missing = [sum(1 for w in rows if w[0] == a and (w[3] is None or not np.isfinite(reference.body25_to_shelf(w[3])[12]).all()))
                       for a in (0, 1, 2)]
            note = "missing " + "/".join(map(str, missing))
        else:
            s0, e0 = reference.LIMBS[li]
            supported = []
            for r in radii:
                supported.append([sum(1 for w in rows if w[0] == a and all(
                    views_with_peak(rig, frames.detections, w[1], SHELF_TO_BODY25[j], gt[w[1]][a][j], r) >= 2 for j in (s0, e0)))
                    for a in (0, 1, 2)])
            note = " | ".join("/".join(map(str, s)) for s in supported)
        print(name.ljust(13) + "".join(f"{c:8d}" for c in counts) + "   " + (note if any(counts) else ""))
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/shelf_failures.py", main))
