"""Start-up of the `streamcap` command: seconds from launch to the first frame, to the summary and
to the process's exit, and whether the kernel-compilation note was printed.

    python tools/bench_startup.py [--runs 3] [--repo DIR ...] [--json OUT]

Each run is `python -m streamcap.cli demo --frames 2 --no-zenoh` (progress bar on) from DIR (default
this checkout; several --repo alternate run by run, for a before/after on one machine at one time).
The first frame is when the progress bar first shows 1/N on stderr. Run it once beforehand so
numba's cache is warm: that is the start-up a user has every day.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import selectors
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def one_run(repo: Path, out: Path) -> dict:
    """Launch the demo once from `repo` -> {"first_frame_s", "summary_s", "exit_s", "compile_note"}."""
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "streamcap.cli", "demo", "--frames", "2", "--no-zenoh", "--mcap", str(out)],
                            cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(repo), "OMP_NUM_THREADS": "1"})
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    sel.register(proc.stderr, selectors.EVENT_READ)
    marks: dict = {"compile_note": False}
    err = out_text = b""
    while sel.get_map():
        for key, _ in sel.select():
            chunk = os.read(key.fileobj.fileno(), 65536)
            now = time.monotonic() - t0
            if not chunk:
                sel.unregister(key.fileobj)
            elif key.fileobj is proc.stderr:
                err += chunk
                if "first_frame_s" not in marks and re.search(rb"\b1/\d+", err):
                    marks["first_frame_s"] = now
                # the note's wording before and after it was tied to numba's compile event
                marks["compile_note"] |= b"first run on this machine" in err
            else:
                out_text += chunk
                if "summary_s" not in marks and b"session " in out_text:
                    marks["summary_s"] = now
    if proc.wait() != 0:
        raise RuntimeError(f"{repo}: streamcap demo failed: {err.decode(errors='replace')[-500:]}")
    marks["exit_s"] = time.monotonic() - t0
    return marks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--repo", action="append", type=Path, help="a checkout to time (repeatable; default this one)")
    ap.add_argument("--json", type=Path, metavar="OUT")
    args = ap.parse_args(argv)
    repos = args.repo or [REPO]
    runs: dict[str, list[dict]] = {str(r): [] for r in repos}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.runs):
            for r in repos:
                runs[str(r)].append(one_run(r, Path(tmp) / "demo.mcap"))
    print(f"{'checkout':40s} {'first frame s':>14s} {'summary s':>10s} {'exit s':>7s} {'after summary s':>16s} compile note")
    table = {}
    for r, rs in runs.items():
        med = {k: statistics.median(x[k] for x in rs) for k in ("first_frame_s", "summary_s", "exit_s")}
        med["exit_after_summary_s"] = statistics.median(x["exit_s"] - x["summary_s"] for x in rs)
        med["compile_note_runs"] = sum(x["compile_note"] for x in rs)
        table[r] = {"median": med, "runs": rs}
        print(f"{r:40s} {med['first_frame_s']:14.2f} {med['summary_s']:10.2f} {med['exit_s']:7.2f} "
              f"{med['exit_after_summary_s']:16.2f} {med['compile_note_runs']}/{len(rs)} runs")
    if args.json:
        args.json.write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
