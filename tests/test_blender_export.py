"""BVH and FBX that a real tool imports: Blender's own importers (bpy, its own environment:
`make blender`) read tools/retarget_bvh.py's BVH and tools/export_fbx.py's FBX of an engine session,
and the armature Blender builds has the engine's fitted joints, the source's frame rate and frame
count, and stands on the floor. A second FBX reader, independent of Blender's (assimp, `make
assimp`), finds the same joints in the FBX, in the axes and units Unity and Unreal convert from.

Frames: the project's world is Z up (the studio's floor is z = 0); a BVH is Y up (the tool maps
the world's up onto +y); Blender is Z up again (its importer maps BVH +y to +z), so Blender's
world coordinates are the session's world coordinates, in metres at import scale 1/100.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import load_tool
from streamcap.body import load_model_data
from streamcap.body.skeleton import JOINT_NAMES
from streamcap.client import open_stream
from streamcap.session import run_session

REPO = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = Path(os.environ.get("STREAMCAP_BLENDER_PYTHON") or REPO / ".cache" / "bpy-venv" / "bin" / "python")
pytestmark = pytest.mark.skipif(not BLENDER_PYTHON.is_file(),
                                reason=f"no Blender Python at {BLENDER_PYTHON} (`make blender` installs bpy 5.0.1 there)")
ASSIMP = Path(os.environ.get("STREAMCAP_ASSIMP") or REPO / ".cache" / "assimp" / "cmeel.prefix" / "bin" / "assimp")

# Joints the default model moves with facial expression (its expression blend shapes reach the
# joint regressor): the BVH gives them position channels, so they must match like the others.
EXPRESSION_JOINTS = ("head", "jaw", "left_eye", "right_eye")
FRAMES, VIEWS = 40, 4


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A fitted studio session (2 people, 4 views) recorded to MCAP, with the engine's own fitted
    world joints per (frame, track) taken from the pipeline as it ran."""
    d = tmp_path_factory.mktemp("blender")
    joints: dict[tuple[int, int], np.ndarray] = {}

    def on_frame(result, metrics):
        for p in result.people:
            joints[(result.frame.index, p.track_id)] = np.array(p.joints3d)

    rec = d / "session.mcap"
    run_session(({"session": {"id": "blender"}, "sinks": {"mcap": {"path": str(rec)}},
                                 "source": {"kind": "studio", "scene": "hug", "frames": FRAMES, "views": VIEWS, "people": 2}}),
                on_frame=on_frame, handle_signals=False)
    with open_stream(str(rec)) as stream:
        tracks: dict[int, list] = {}
        for b in stream:
            tracks.setdefault(b.track_id, []).append(b)
        skeletons = {t: stream.skeleton(t) for t in tracks}
    revisions = {t: skeleton["revision"] for t, skeleton in skeletons.items()}
    return {"dir": d, "recording": rec, "joints": joints, "tracks": tracks, "revisions": revisions, "skeletons": skeletons}


@pytest.fixture(scope="module")
def fbx_dir(session):
    """tools/export_fbx.py's output for the session: track_<id>.bvh and track_<id>.fbx."""
    out = session["dir"] / "fbx"
    assert load_tool("export_fbx").main([str(session["recording"]), "--out", str(out), "--blender", str(BLENDER_PYTHON)]) == 0
    return out


def blender_joints(path: Path, frames: list[int], out: Path) -> dict:
    done = subprocess.run([str(BLENDER_PYTHON), str(REPO / "tools" / "blender_bvh.py"), "joints", str(path),
                           "--frames", ",".join(map(str, frames)), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(out.read_text())


def sampled_frames(samples: list, revision: int) -> list[int]:
    """BVH frame numbers (0 = the track's first frame) of frames posed with the track's latest
    skeleton revision, four of them spread over the clip."""
    first = samples[0].frame_index
    at = [s.frame_index - first for s in samples if s.skeleton_revision == revision]
    assert len(at) >= 4, f"only {len(at)} frames posed with the final skeleton"
    return [at[i] for i in np.linspace(0, len(at) - 1, 4).round().astype(int)]


def test_blender_imports_the_bvh_with_the_engines_joints_rate_length_and_floor(session, tmp_path):
    retarget = load_tool("retarget_bvh")
    out = tmp_path / "bvh"
    assert retarget.main([str(session["recording"]), "--out", str(out)]) == 0
    names = [retarget.BVH_NAMES[n] for n in JOINT_NAMES]
    for track_id, samples in session["tracks"].items():
        assert session["revisions"][track_id] >= 1  # the engine published the track's own skeleton
        frames = sampled_frames(samples, session["revisions"][track_id])
        got = blender_joints(out / f"track_{track_id}.bvh", frames, tmp_path / f"joints_{track_id}.json")
        ts = np.array([s.timestamp_ns for s in samples], dtype=np.float64)
        assert got["fps"] == pytest.approx(1e9 / np.median(np.diff(ts)), rel=1e-5)  # the studio's 30 frames/s
        assert got["frames"] == samples[-1].frame_index - samples[0].frame_index + 1 == FRAMES
        blender = np.stack([np.array(got["bones"][n]["head"]) for n in names], axis=1)  # (F, 55, 3) metres, Z up
        engine = np.stack([session["joints"][(samples[0].frame_index + f, track_id)] for f in frames])
        err_mm = np.linalg.norm(blender - engine, axis=-1) * 1000
        assert err_mm.max() < 1.0, (track_id, dict(zip(JOINT_NAMES, err_mm.max(axis=0).round(3))))
        # and not trivially: this take's expressions move those joints' offsets by millimetres
        dirs = retarget.expression_offsets(load_model_data("default"), session["skeletons"][track_id])
        expression = np.stack([samples[f].params["expression"] for f in frames])
        shift_mm = np.linalg.norm(np.einsum("jkl,fl->fjk", dirs[:, :, :expression.shape[1]], expression), axis=-1) * 1000
        face = [JOINT_NAMES.index(n) for n in EXPRESSION_JOINTS]
        assert shift_mm[:, face].max() > 5.0, shift_mm[:, face].max()
        # on the floor: the lowest bone end of each frame (toe tips, heels of the End Sites) at z ~ 0
        ends = np.stack([np.array(b[k]) for b in got["bones"].values() for k in ("head", "tail")], axis=1)
        lowest = ends[..., 2].min(axis=1)
        assert np.all(np.abs(lowest) < 0.04), lowest


def test_export_fbx_gives_blender_the_same_armature_and_animation(session, fbx_dir, tmp_path):
    out = fbx_dir
    track_id = min(session["tracks"])
    samples = session["tracks"][track_id]
    frames = sorted({0, FRAMES - 1, *sampled_frames(samples, session["revisions"][track_id])})
    bvh = blender_joints(out / f"track_{track_id}.bvh", frames, tmp_path / "bvh.json")
    fbx = blender_joints(out / f"track_{track_id}.fbx", frames, tmp_path / "fbx.json")
    # the FBX's joints are the engine's fitted joints too (at the frames posed with the final skeleton)
    final = [i for i, f in enumerate(frames) if samples[f].skeleton_revision == session["revisions"][track_id]]
    names = [load_tool("retarget_bvh").BVH_NAMES[n] for n in JOINT_NAMES]
    got = np.stack([np.array(fbx["bones"][n]["head"])[final] for n in names], axis=1)
    engine = np.stack([session["joints"][(samples[0].frame_index + frames[i], track_id)] for i in final])
    err_mm = np.linalg.norm(got - engine, axis=-1) * 1000
    assert len(final) >= 4 and err_mm.max() < 1.0, dict(zip(JOINT_NAMES, err_mm.max(axis=0).round(3)))
    assert fbx["frames"] == bvh["frames"] == FRAMES and fbx["fps"] == pytest.approx(bvh["fps"], rel=1e-6)
    leaves = {n for n in bvh["bones"] if f"{n}_end" in fbx["bones"]}
    assert set(fbx["bones"]) == set(bvh["bones"]) | {f"{n}_end" for n in leaves} and len(leaves) == 15
    for name, bone in bvh["bones"].items():
        np.testing.assert_allclose(fbx["bones"][name]["head"], bone["head"], atol=1e-3, err_msg=name)
        if name in leaves:  # the BVH End Site, kept as a leaf bone
            np.testing.assert_allclose(fbx["bones"][f"{name}_end"]["head"], bone["tail"], atol=1e-3, err_msg=name)



def fbx_properties(path: Path, names: tuple[str, ...]) -> dict:
    """Values of the named properties (GlobalSettings: UpAxis, UnitScaleFactor...) of a binary FBX:
    each is a property record "name", type, label, flags (strings), then an int32 or a double."""
    data = path.read_bytes()
    assert data.startswith(b"Kaydara FBX Binary"), f"{path}: not a binary FBX"
    out = {}
    for name in names:
        i = data.find(b"S" + struct.pack("<I", len(name)) + name.encode())
        assert i >= 0, f"{path}: no property {name}"
        i += 5 + len(name)
        for _ in range(3):
            assert data[i:i + 1] == b"S", name
            i += 5 + struct.unpack_from("<I", data, i + 1)[0]
        out[name] = struct.unpack_from({b"I": "<i", b"D": "<d"}[data[i:i + 1]], data, i + 1)[0]
    return out


def assimp_joints(fbx: Path, out: Path, fps: float, frames: int) -> dict[str, np.ndarray]:
    """Every node's position (frames, 3) in the FBX file's own frame and units, as assimp reads the
    file (its JSON export: node hierarchy, rest transforms, one animation with per-node keys),
    composed here from the root down."""
    env = dict(os.environ, LD_LIBRARY_PATH=str(ASSIMP.parents[1] / "lib"))  # the wheel's libassimp
    done = subprocess.run([str(ASSIMP), "export", str(fbx), str(out), "-fassjson"], capture_output=True, text=True,
                          timeout=120, env=env)
    assert done.returncode == 0, (done.stdout + done.stderr)[-2000:]
    scene = json.loads(out.read_text())
    assert len(scene["animations"]) == 1, [a["name"] for a in scene["animations"]]
    anim = scene["animations"][0]
    ticks = np.arange(frames) * anim["tickspersecond"] / fps
    channels = {c["name"]: c for c in anim["channels"]}

    def keyed(keys):  # one key per source frame, at that frame's time
        assert len(keys) == frames and np.allclose([k[0] for k in keys], ticks), (len(keys), keys[:2])
        return np.array([k[1] for k in keys], dtype=np.float64)

    def local(node) -> np.ndarray:  # (frames, 4, 4)
        c = channels.get(node["name"])
        if c is None:
            return np.repeat(np.array(node["transformation"], dtype=np.float64).reshape(1, 4, 4), frames, axis=0)
        wxyz = keyed(c["rotationkeys"])
        m = np.tile(np.eye(4), (frames, 1, 1))
        m[:, :3, :3] = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_matrix() * keyed(c["scalingkeys"])[:, None, :]
        m[:, :3, 3] = keyed(c["positionkeys"])
        return m

    positions: dict[str, np.ndarray] = {}

    def walk(node, parent: np.ndarray) -> None:
        world = parent @ local(node)
        positions[node["name"]] = world[:, :3, 3]
        for child in node.get("children", []):
            walk(child, world)

    walk(scene["rootnode"], np.tile(np.eye(4), (frames, 1, 1)))
    return positions


@pytest.mark.skipif(not ASSIMP.is_file(), reason=f"no assimp at {ASSIMP} (`make assimp` installs it from the cmeel-assimp wheel)")
def test_assimp_reads_the_fbx_with_the_engines_joints_in_y_up_metres(session, fbx_dir, tmp_path):
    names = [load_tool("retarget_bvh").BVH_NAMES[n] for n in JOINT_NAMES]
    for track_id, samples in session["tracks"].items():
        fbx = fbx_dir / f"track_{track_id}.fbx"
        # what Unity's and Unreal's importers convert from: Y up, Z front, X right (right-handed),
        # 1 file unit = 100 cm
        settings = fbx_properties(fbx, ("UpAxis", "UpAxisSign", "FrontAxis", "FrontAxisSign", "CoordAxis",
                                        "CoordAxisSign", "UnitScaleFactor"))
        assert settings == {"UpAxis": 1, "UpAxisSign": 1, "FrontAxis": 2, "FrontAxisSign": 1, "CoordAxis": 0,
                            "CoordAxisSign": 1, "UnitScaleFactor": 100.0}
        ts = np.array([s.timestamp_ns for s in samples], dtype=np.float64)
        got = assimp_joints(fbx, tmp_path / f"track_{track_id}.json", 1e9 / np.median(np.diff(ts)), FRAMES)
        assert set(names) <= set(got) and sum(n.endswith("_end") for n in got) == 15
        frames = sampled_frames(samples, session["revisions"][track_id])
        fbx_xyz = np.stack([got[n][frames] for n in names], axis=1)  # (F, 55, 3) metres, FBX frame
        world = fbx_xyz @ np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # (X, Y, Z) -> world (X, -Z, Y): Z up
        engine = np.stack([session["joints"][(samples[0].frame_index + f, track_id)] for f in frames])
        err_mm = np.linalg.norm(world - engine, axis=-1) * 1000
        assert err_mm.max() < 1.0, (track_id, dict(zip(JOINT_NAMES, err_mm.max(axis=0).round(3))))
        bones = names + [n for n in got if n.endswith("_end")]
        lowest = np.stack([got[n] for n in bones], axis=1)[..., 1].min(axis=1)  # per frame: toe tips on the floor, FBX y = 0
        assert np.all(np.abs(lowest) < 0.04), lowest
