"""Start-up of the `streamcap` command: seconds from launch to the first frame, to the summary and
to the process's exit, the process's CPU seconds, its import time, and whether the
kernel-compilation note was printed.

    python tools/bench_startup.py [--runs 5] [--case demo|4da|pose2sim ...] [--repo DIR ...] [--json OUT]

Cases (each a fresh process, progress bar on, no Zenoh):
  demo      `streamcap demo --frames 2 --no-zenoh` (the built-in studio scene, 2 people x 8 views)
  4da       `streamcap run --source 4da:<data>/shelf-4dassoc --max-frames 5` (Shelf, 5 views)
  pose2sim  `streamcap run pipelines/openpose.toml --max-frames 5` (the Pose2Sim demo with its videos)
<data> is ../shared/data beside each checkout; a file case whose data is missing is skipped, said so.
Each run is launched (with --debug, whose `start-up:` line gives the session's stages) from DIR (default this checkout; several --repo alternate run by run, for a
before/after on one machine at one time). The first frame is when the progress bar first shows
1/N on stderr. CPU seconds (user + system of the whole process, from wait4) move less with the
machine's load than wall-clock seconds. Import time is a second launch of the same command under
`python -X importtime`: the sum of its top-level imports' cumulative times (every import of the
run, including those a session makes lazily), and each package's share (its modules' own times). Run each case once beforehand so numba's cache is
warm: that is the start-up a user has every day.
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
sys.path.insert(0, str(REPO))  # streamcap.console of this checkout, without an install

from streamcap.console import run_tool  # noqa: E402
CASES = ("demo", "4da", "pose2sim")
_IMPORT_LINE = re.compile(rb"^import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)$")


def case_command(case: str, repo: Path, out: Path) -> list[str] | None:
    """The streamcap arguments of `case` run from `repo` (None: its data is not beside `repo`)."""
    data = repo.parent / "shared" / "data"
    if case == "demo":
        return ["demo", "--frames", "2", "--no-zenoh", "--mcap", str(out / "demo.mcap")]
    if case == "4da":
        shelf = data / "shelf-4dassoc"
        return ["run", "--source", f"4da:{shelf}", "--max-frames", "5", "--mcap", str(out / "shelf.mcap")] if shelf.is_dir() else None
    if case == "pose2sim":
        if not (data / "pose2sim-demo").is_dir():
            return None
        return ["run", "pipelines/openpose.toml", "--max-frames", "5", "--mcap", str(out / "p2s.mcap"),
                "--jsonl", str(out / "p2s.jsonl"), "--npz", str(out / "p2s_tracks")]
    raise ValueError(f"unknown case {case!r}; expected one of {CASES}")


def one_run(repo: Path, args: list[str], importtime: bool = False) -> dict:
    """Launch `streamcap <args>` once from `repo` -> {"first_frame_s", "summary_s", "exit_s",
    "cpu_s", "compile_note"} (+ "import_s" under -X importtime)."""
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, *(["-X", "importtime"] if importtime else []), "-m", "streamcap.cli", *args, "--debug"],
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
                if "first_frame_s" not in marks and re.search(rb"\| 1/\d+ \[", err):
                    marks["first_frame_s"] = now
                # the note's wording before and after it was tied to numba's compile event
                marks["compile_note"] |= b"first run on this machine" in err
            else:
                out_text += chunk
                if "summary_s" not in marks and b"session " in out_text:
                    marks["summary_s"] = now
    _, status, usage = os.wait4(proc.pid, 0)
    marks["exit_s"] = time.monotonic() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0 or "first_frame_s" not in marks:
        text = b"\n".join(ln for ln in err.splitlines() if not ln.startswith(b"import time:")).decode(errors="replace")
        raise RuntimeError(f"{repo}: streamcap {' '.join(args)} failed (exit {code}): {text[-500:]}")
    marks["cpu_s"] = usage.ru_utime + usage.ru_stime
    stages = re.search(rb"start-up: (.*)", err)
    if stages:  # "NAME W s wall C s CPU" or "NAME C s CPU", comma-separated
        marks["stages_cpu_s"] = {m.group(1).decode(): float(m.group(2))
                                 for m in re.finditer(rb"([a-zA-Z ]+?) (?:[\d.]+ s wall )?([\d.]+) s CPU(?:, |$)", stages.group(1))}
    if importtime:
        lines = [m for ln in err.splitlines() if (m := _IMPORT_LINE.match(ln))]
        marks["import_s"] = sum(int(m.group(2)) for m in lines if len(m.group(3)) == 1) * 1e-6  # top level: cumulative
        by_package: dict[str, float] = {}
        for m in lines:  # each module's own time, by top-level package
            package = m.group(4).decode().split(".")[0]
            by_package[package] = by_package.get(package, 0.0) + int(m.group(1)) * 1e-6
        marks["import_by_package_s"] = by_package
    return marks


def p90(xs: list[float]) -> float:
    return statistics.quantiles(xs, n=10, method="inclusive")[8] if len(xs) > 1 else xs[0]


KEYS = ("first_frame_s", "summary_s", "exit_s", "cpu_s", "import_s")


def summarise(runs: list[dict]) -> dict:
    out = {}
    for k in KEYS:
        xs = [r[k] for r in runs if k in r]
        if xs:
            out[k] = {"median": statistics.median(xs), "p90": p90(xs), "min": min(xs), "max": max(xs)}
    out["exit_after_summary_s"] = statistics.median(r["exit_s"] - r["summary_s"] for r in runs if "summary_s" in r)
    out["compile_note_runs"] = sum(r["compile_note"] for r in runs)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="launches per case and checkout (and as many under -X importtime)")
    ap.add_argument("--case", action="append", choices=CASES, help="repeatable; default demo")
    ap.add_argument("--repo", action="append", type=Path, help="a checkout to time (repeatable; default this one)")
    ap.add_argument("--no-imports", action="store_true", help="skip the -X importtime launches")
    ap.add_argument("--json", type=Path, metavar="OUT")
    args = ap.parse_args(argv)
    repos = [r.resolve() for r in args.repo or [REPO]]
    cases = args.case or ["demo"]
    table: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        commands = {}
        for case in cases:
            for r in repos:
                cmd = case_command(case, r, Path(tmp))
                if cmd is None:
                    print(f"{case}: skipped for {r}: its data is not in {r.parent / 'shared' / 'data'}", file=sys.stderr)
                else:
                    commands[case, r] = cmd
        runs: dict = {key: [] for key in commands}
        for _ in range(args.runs):
            for key, cmd in commands.items():  # alternate checkouts and cases, so load changes hit all alike
                runs[key].append(one_run(key[1], cmd))
                if not args.no_imports:
                    runs[key].append({**one_run(key[1], cmd, importtime=True), "importtime_launch": True})
    print(f"{'case':9s} {'checkout':28s} {'first frame s':>19s} {'CPU s':>11s} {'imports s':>11s} {'summary s':>10s} "
          f"{'exit s':>7s} {'after summary':>14s} compile note")
    print(f"{'':9s} {'':28s} {'median (p90)':>19s} {'median':>11s} {'median':>11s} {'median':>10s} {'median':>7s}")
    for (case, r), rs in runs.items():
        plain = [x for x in rs if not x.get("importtime_launch")]
        timed = [x for x in rs if x.get("importtime_launch")]
        s = summarise(plain)
        if all("stages_cpu_s" in x for x in plain):
            s["stages_cpu_median_s"] = {k: statistics.median(x["stages_cpu_s"][k] for x in plain) for k in plain[0]["stages_cpu_s"]}
        if timed:
            s["import_s"] = summarise(timed)["import_s"]
            packages = {p for x in timed for p in x["import_by_package_s"]}
            s["import_by_package_median_s"] = dict(sorted(
                ((p, statistics.median(x["import_by_package_s"].get(p, 0.0) for x in timed)) for p in packages),
                key=lambda kv: -kv[1]))
        table.setdefault(case, {})[str(r)] = {"summary": s, "runs": rs}
        imports = f"{s['import_s']['median']:11.2f}" if "import_s" in s else f"{'-':>11s}"
        print(f"{case:9s} {str(r)[-28:]:28s} {s['first_frame_s']['median']:11.2f} ({s['first_frame_s']['p90']:5.2f}) "
              f"{s['cpu_s']['median']:11.2f} {imports} {s['summary_s']['median']:10.2f} {s['exit_s']['median']:7.2f} "
              f"{s['exit_after_summary_s']:14.2f} {s['compile_note_runs']}/{len(plain)} runs")
    print("\nstart-up stages (median CPU s; `streamcap ... --debug` prints them as `start-up:`)")
    for case, repos_ in table.items():
        for r, entry in repos_.items():
            stages = entry["summary"].get("stages_cpu_median_s")
            print(f"{case:9s} {r[-28:]:28s} " + ("  ".join(f"{k} {v:.2f}" for k, v in stages.items()) if stages else "not reported by this checkout"))
    if not args.no_imports:
        print("\nimport time by package (median s, each module's own time; -X importtime launches)")
        for case, repos_ in table.items():
            for r, entry in repos_.items():
                top = list(entry["summary"].get("import_by_package_median_s", {}).items())[:8]
                print(f"{case:9s} {r[-28:]:28s} " + "  ".join(f"{p} {t:.2f}" for p, t in top))
    if args.json:
        args.json.write_text(json.dumps({"runs_per_case": args.runs, "load_average": os.getloadavg(), "cases": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_startup.py", main))
