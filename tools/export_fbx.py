"""FBX for Unity and Unreal: each tracked person of a session as an animated armature, through
Blender's own BVH importer and FBX exporter.

    make blender                                                  # once: bpy 5.0.1 in .cache/bpy-venv
    .venv/bin/python tools/export_fbx.py recordings/demo.mcap --out out/fbx       # or zenoh://<session>@<endpoint>

Writes out/fbx/track_<id>.fbx (and the track_<id>.bvh it was made from): tools/retarget_bvh.py's
BVH (same joint names, End Sites, frame rate; options after `--` go to it), imported by Blender at
1 unit = 1 m and written Y up / -Z forward with every bone keyed on every frame; the End Sites
become leaf bones named <joint>_end (tools/blender_bvh.py says how). Unity (Rig -> Animation
Type Humanoid: the joint names map automatically) and Unreal (animations onto a Skeleton): what
to set, and what was verified with which reader, in docs/CONVENTIONS.md ("BVH and FBX files").
Options after `--` go to tools/retarget_bvh.py (e.g. `-- --body-model PATH` for a session fitted
with an SMPL-X file). --blender names a Python with `bpy` (default: the one `make blender`
installs, or $STREAMCAP_BLENDER_PYTHON).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
DEFAULT_BLENDER_PYTHON = TOOLS.parent / ".cache" / "bpy-venv" / "bin" / "python"
sys.path.insert(0, str(TOOLS))

import retarget_bvh  # noqa: E402  (tools/ is scripts, not a package)


def blender_python(given: str | None = None) -> Path:
    """The Python with Blender's `bpy`: given, else $STREAMCAP_BLENDER_PYTHON, else `make blender`'s."""
    path = Path(given or os.environ.get("STREAMCAP_BLENDER_PYTHON") or DEFAULT_BLENDER_PYTHON)
    if not path.is_file():
        raise SystemExit(f"export_fbx: no Blender Python at {path}: run `make blender` (installs bpy 5.0.1 into "
                         f".cache/bpy-venv) or pass --blender <python with bpy>")
    return path


def bvh_to_fbx(bvh: Path, fbx: Path, python: Path, timeout_s: float = 300.0) -> None:
    done = subprocess.run([str(python), str(TOOLS / "blender_bvh.py"), "fbx", str(bvh), str(fbx)],
                          capture_output=True, text=True, timeout=timeout_s)
    if done.returncode != 0 or not fbx.is_file():
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise SystemExit(f"export_fbx: Blender could not convert {bvh} to {fbx}: {tail[0]}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ours, bvh_args = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("uri", help="zenoh://<session>@<endpoint> or a recording path")
    p.add_argument("--out", default="out/fbx", help="output folder")
    p.add_argument("--blender", help="a Python with bpy (default: .cache/bpy-venv/bin/python)")
    args = p.parse_args(ours)
    python = blender_python(args.blender)
    out = Path(args.out)
    retarget_bvh.main([args.uri, "--out", str(out), *bvh_args])
    for bvh in sorted(out.glob("track_*.bvh")):
        fbx = bvh.with_suffix(".fbx")
        bvh_to_fbx(bvh, fbx, python)
        print(f"{bvh} -> {fbx}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
