"""Runs inside Blender's Python (the `bpy` module, `make blender` puts it in .cache/bpy-venv):
import one of our BVH/FBX files with Blender's own importers, report what Blender made of it, or
convert a BVH to FBX.

    .cache/bpy-venv/bin/python tools/blender_bvh.py joints IN.bvh|IN.fbx --frames 0,10,20 --out joints.json
    .cache/bpy-venv/bin/python tools/blender_bvh.py fbx IN.bvh OUT.fbx

joints: JSON {"fps", "frames" (the animation's length), "bones": {name: {"head": [[x, y, z] per
asked frame], "tail": ...}}}: every bone's world position in metres, Blender's frame (Z up), at
the asked animation frames (0 = the file's first frame). A BVH is imported at 1/100 (its units are
centimetres) with Blender's default axes (BVH Y up -> Blender Z up); an FBX as it says.

fbx: the BVH imported as above and written as an FBX for Unity and Unreal: Y up / -Z forward
(both engines' FBX importers convert from it), scale applied to the file (1 unit = 1 m), every
bone keyed on every frame (no key reduction), no extra leaf bones (the BVH End Sites are the leaf
bones' tails), the BVH's frame rate.

Nothing here imports numpy or streamcap: Blender's Python has its own packages.
"""

from __future__ import annotations

import argparse
import json
import sys

import bpy


def _fresh_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _import(path: str) -> bpy.types.Object:
    _fresh_scene()
    if path.lower().endswith(".bvh"):
        result = bpy.ops.import_anim.bvh(filepath=path, global_scale=0.01, update_scene_fps=True, update_scene_duration=True)
    elif path.lower().endswith(".fbx"):
        result = bpy.ops.import_scene.fbx(filepath=path)
    else:
        raise SystemExit(f"blender_bvh: {path}: expected a .bvh or .fbx file")
    if result != {"FINISHED"}:
        raise SystemExit(f"blender_bvh: Blender could not import {path}: {result}")
    armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if len(armatures) != 1:
        raise SystemExit(f"blender_bvh: {path}: expected one armature, Blender made {len(armatures)}")
    return armatures[0]


def _animation(obj: bpy.types.Object) -> tuple[int, int]:
    """(first, last) keyed frame of the armature's action."""
    action = obj.animation_data.action if obj.animation_data else None
    if action is None:
        raise SystemExit(f"blender_bvh: the armature {obj.name} has no animation")
    first, last = action.frame_range
    return round(first), round(last)


def joints(path: str, frames: list[int]) -> dict:
    obj = _import(path)
    scene = bpy.context.scene
    first, last = _animation(obj)
    bones: dict[str, dict[str, list]] = {b.name: {"head": [], "tail": []} for b in obj.pose.bones}
    for f in frames:
        scene.frame_set(first + f)
        world = obj.matrix_world
        for b in obj.pose.bones:
            bones[b.name]["head"].append(list(world @ b.head))
            bones[b.name]["tail"].append(list(world @ b.tail))
    return {"fps": scene.render.fps / scene.render.fps_base, "frames": last - first + 1, "bones": bones}


def to_fbx(path: str, out: str) -> None:
    obj = _import(path)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = _animation(obj)  # the FBX bakes the scene's range: exactly the BVH's frames
    result = bpy.ops.export_scene.fbx(
        filepath=out, object_types={"ARMATURE"}, axis_forward="-Z", axis_up="Y", apply_scale_options="FBX_SCALE_ALL",
        add_leaf_bones=True, bake_anim=True, bake_anim_use_all_bones=True, bake_anim_use_nla_strips=False,
        bake_anim_use_all_actions=False, bake_anim_force_startend_keying=True, bake_anim_simplify_factor=0.0)
    if result != {"FINISHED"}:
        raise SystemExit(f"blender_bvh: Blender could not write {out}: {result}")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    j = sub.add_parser("joints")
    j.add_argument("path")
    j.add_argument("--frames", required=True, help="comma-separated animation frames, 0 = the first")
    j.add_argument("--out", required=True)
    f = sub.add_parser("fbx")
    f.add_argument("bvh")
    f.add_argument("out")
    args = p.parse_args(argv)
    if args.command == "joints":
        with open(args.out, "w") as fh:
            json.dump(joints(args.path, [int(v) for v in args.frames.split(",")]), fh)
    else:
        to_fbx(args.bvh, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
