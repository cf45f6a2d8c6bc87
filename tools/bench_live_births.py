"""What a live session's birth rules cost in accuracy, on real people: Shelf scored with both scorers.

    .venv/bin/python tools/bench_live_births.py [--frames N] [--json out/bench_live_births.json]

A live session fits a person new to the fitter only in a frame with slack, one at a time, and
splits the birth over five frames (3D alignment, three annealing stages, joint solve;
docs/LIVE.md); the person goes out triangulated until then. Replay fits every birth in its first
frame. This runs Shelf (../shared/data/shelf-4dassoc) through the real tracker and fitter in frame
order, in one thread, twice:
- "one frame": births in their first frame (what replay does);
- "live": `[engine] live_birth_stages_per_frame` = 1 with `live_births_per_frame` = 1 in every
  frame (every frame has slack: the births start as early as a live session's can).

It scores both with the reference scorer (../shared/bench/shelf_pcp.py) and the project's
(tools/bench_shelf.py), and counts the body frames by status. It prints a table and writes JSON.
Without ../shared it says so and exits 0.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does: one BLAS thread

import argparse
import json
import sys
import tempfile
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))
from streamcap.console import run_tool  # noqa: E402

import bench_realdata as BR  # noqa: E402  (tools/ is a folder of scripts: its scorers by path)


def run(frames, rig, stages_per_frame: int, births_per_frame: int | None, jsonl: Path) -> Counter:
    """Tracker + fitter over the frames in order; JSON Lines as the CLI's sink writes them -> statuses."""
    from streamcap.engine.config import FitConfig  # lazy: torch only once the data is there
    from streamcap.engine.stages import create_fitter, create_tracker
    from streamcap.io.jsonl import frame_to_json

    tracker = create_tracker(rig)
    fitter, _ = create_fitter(FitConfig(), rig=rig, birth_stages_per_frame=stages_per_frame)
    statuses: Counter = Counter()
    with open(jsonl, "w", encoding="utf-8") as f:
        for frame in frames:
            tracked = tracker.step(frame)
            fits = fitter.fit(list(getattr(tracked, "people", tracked)), frame, max_births=births_per_frame)
            statuses.update(p.status.value for p in fits)
            f.write(frame_to_json(frame.index, frame.timestamp_ns, {p.track_id: p.keypoints3d for p in fits},
                                  {p.track_id: p.keypoint_evidence for p in fits if p.keypoint_evidence is not None}) + "\n")
    return statuses


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=0, help="the first N frames of Shelf (0: all)")
    ap.add_argument("--data", type=Path, default=BR.DEFAULT_DATA, help="the shared data folder (default ../shared/data)")
    ap.add_argument("--bench", type=Path, default=BR.DEFAULT_BENCH, help="the reference scorers (default ../shared/bench)")
    ap.add_argument("--json", type=Path, default=REPO / "out" / "bench_live_births.json")
    args = ap.parse_args(argv)
    root, ref_path = args.data / "shelf-4dassoc", args.bench / "shelf_pcp.py"
    for need in (root, ref_path):
        if not need.exists():
            print(f"bench_live_births: {need} not found (../shared is not beside this checkout): nothing measured")
            return 0
    from streamcap.io.fourdassoc import load_fourdassoc_dataset  # lazy: after the data check

    rig, frames = load_fourdassoc_dataset(root, fps=25.0)
    frames = list(frames)[:args.frames or None]
    reference = BR._load_module("shelf_pcp", ref_path)
    project = BR._load_module("bench_shelf", REPO / "tools" / "bench_shelf.py")
    from streamcap.engine.config import EngineConfig

    live = EngineConfig()  # the live session's defaults
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for label, stages, births in (("one frame", 0, None), ("live", live.live_birth_stages_per_frame, live.live_births_per_frame)):
            jsonl = Path(d) / f"{label.replace(' ', '_')}.jsonl"
            statuses = run(frames, rig, stages, births, jsonl)
            rows.append({"births": label, "stages_per_frame": stages, "births_per_frame": births, "frames": len(frames),
                         "statuses": dict(statuses),
                         "metrics": BR.score_shelf(BR.read_jsonl(jsonl), root / "gt.txt", len(frames), reference, project)})
    print(f"\nShelf, {len(frames)} frames, tracker + fitter in frame order (PCP %, actors 1-3 and average; MPJPE mm)")
    print(f"{'births':10s} {'reference PCP':>28s} {'MPJPE':>6s} {'project PCP':>28s} {'MPJPE':>6s} {'id sw':>5s}  statuses")
    for r in rows:
        ref, own = r["metrics"]["reference"], r["metrics"]["project"]
        pcp = [" / ".join("-" if x is None else f"{x:.2f}" for x in m["pcp_per_actor"]) + f" | {m['pcp_average']:.2f}" for m in (ref, own)]
        print(f"{r['births']:10s} {pcp[0]:>28s} {ref['mpjpe_mm']:6.1f} {pcp[1]:>28s} {own['mpjpe_mm']:6.1f} "
              f"{own['id_switches']:5d}  {r['statuses']}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"shelf": rows}, indent=1, default=BR._json_default))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_live_births.py", main))
