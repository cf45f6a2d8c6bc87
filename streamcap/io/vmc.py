"""VMC protocol out (Virtual Motion Capture over OSC/UDP) for Unity, Unreal (VMC4UE), VSeeFace, ...

Per frame and per fitted person, ONE OSC bundle (VSeeFace needs a frame's bones in one bundle) holding

    /VMC/Ext/Root/Pos  "root" px py pz qx qy qz qw      (the avatar root: origin, no rotation)
    /VMC/Ext/Bone/Pos  <Unity bone> px py pz qx qy qz qw (55 humanoid bones, local to the parent)
    /VMC/Ext/OK        1                                  (avatar loaded)
    /VMC/Ext/T         seconds since the session's first frame

in VMC's frame: Unity's left-handed, Y-up, metres. Conversions (docs/CONVENTIONS.md, "VMC"):

- world -> Unity: M = (mirror z) . (smallest rotation taking the world's up axis to +y); for the
  usual z-up world that is (x, y, z) -> (x, z, y);
- the SMPL-X model frame (y up, facing +z, the person's left +x) -> Unity's humanoid rest frame
  (y up, facing +z, the avatar's left -x): A = diag(-1, 1, 1);
- so a bone's local rotation L becomes A L A (quaternion (x, -y, -z, w)), its offset o from
  its parent (the person's own bone, from the fitted pose) becomes A o, and Hips (the root joint, placed in the Unity world) gets rotation M G A and
  position M p, G = global_orient and p the pelvis in world coordinates.

SMPL-X's rest pose is a T-pose with every joint frame aligned to the model frame, which is what
the VMC receivers' normalised humanoid (VRM) expects, so local rotations go across unchanged
apart from the handedness flip.

Several people: person slot k (in order of arrival) is sent to PORT + k, up to `max_people`
slots — one receiver (one avatar, e.g. one VMC4UE source or one VSeeFace) per port. A slot is
freed when its track has been absent for `release_s` of frame time. People beyond the slots, and
unfitted people (no local rotations: --no-fit), are not sent and are counted.

Sending never blocks the pipeline: a non-blocking UDP socket; a send the kernel refuses is
dropped and counted (`dropped`, merged into the session's statistics). UDP needs no connection,
so a receiver started late or restarted gets the next frame sent after it binds its port.
"""

from __future__ import annotations

import socket
from collections import Counter

import numba
import numpy as np
from pythonosc.osc_message_builder import OscMessageBuilder
from scipy.spatial.transform import Rotation

from streamcap.body.skeleton import JOINT_NAMES, PARENTS
from streamcap.fitting.initialise import min_rotation

# SMPL-X joint -> Unity HumanBodyBones name (the names VMC sends), in SMPL-X joint order.
_FINGERS = {"index": "Index", "middle": "Middle", "pinky": "Little", "ring": "Ring", "thumb": "Thumb"}
_PHALANGES = {"1": "Proximal", "2": "Intermediate", "3": "Distal"}
_BODY_BONES = {
    "pelvis": "Hips", "left_hip": "LeftUpperLeg", "right_hip": "RightUpperLeg", "spine1": "Spine",
    "left_knee": "LeftLowerLeg", "right_knee": "RightLowerLeg", "spine2": "Chest", "left_ankle": "LeftFoot",
    "right_ankle": "RightFoot", "spine3": "UpperChest", "left_foot": "LeftToes", "right_foot": "RightToes",
    "neck": "Neck", "left_collar": "LeftShoulder", "right_collar": "RightShoulder", "head": "Head",
    "left_shoulder": "LeftUpperArm", "right_shoulder": "RightUpperArm", "left_elbow": "LeftLowerArm",
    "right_elbow": "RightLowerArm", "left_wrist": "LeftHand", "right_wrist": "RightHand", "jaw": "Jaw",
    "left_eye": "LeftEye", "right_eye": "RightEye",
}


def _unity_bone(joint: str) -> str:
    if joint in _BODY_BONES:
        return _BODY_BONES[joint]
    side, finger = joint.split("_")
    return f"{side.capitalize()}{_FINGERS[finger[:-1]]}{_PHALANGES[finger[-1]]}"


UNITY_BONES: tuple[str, ...] = tuple(_unity_bone(j) for j in JOINT_NAMES)
# SMPL-X model frame -> Unity humanoid rest frame (the avatar's left is -x in Unity)
MODEL_TO_UNITY = np.diag([-1.0, 1.0, 1.0])


def world_to_unity(up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(3, 3) improper map from world coordinates (`up` = the world's up axis) to Unity's
    left-handed Y-up frame: up -> +y, then mirror z (z up: (x, y, z) -> (x, z, y))."""
    return np.diag([1.0, 1.0, -1.0]) @ min_rotation(np.asarray(up, dtype=np.float64), np.array([0.0, 1.0, 0.0]))


class UnityFrame:
    """World -> Unity for one session: `w2u` (3, 3) = M for positions and `hips_turn`, the xyzw
    quaternion of the proper rotation M A, so that Hips' rotation M G A = (M A)(A G A)."""

    def __init__(self, world_up=(0.0, 0.0, 1.0)) -> None:
        self.w2u = world_to_unity(world_up)
        self.hips_turn = Rotation.from_matrix(self.w2u @ MODEL_TO_UNITY).as_quat()


def _osc_message(address: str, args: list) -> bytes:
    b = OscMessageBuilder(address)
    for a in args:
        b.add_arg(a)
    return b.build().dgram


class BundleTemplate:
    """One person's VMC bundle with every float in a fixed place: built once with python-osc,
    then filled per frame by one vectorised copy (python-osc builds 57 messages in ~4 ms; this
    takes microseconds). Slots (in order): root pos+quat (7), 55 bones x pos+quat (385), T (1)."""

    def __init__(self, bones: tuple[str, ...] = UNITY_BONES) -> None:
        zeros = [0.0] * 7
        messages = [_osc_message("/VMC/Ext/Root/Pos", ["root", *zeros])]
        messages += [_osc_message("/VMC/Ext/Bone/Pos", [name, *zeros]) for name in bones]
        messages += [_osc_message("/VMC/Ext/OK", [1]), _osc_message("/VMC/Ext/T", [0.0])]
        floats_at_end = [7] * (1 + len(bones)) + [0, 1]
        buf = bytearray(b"#bundle\x00" + (1).to_bytes(8, "big"))  # time tag 1 = immediately
        offsets = []
        for dgram, n in zip(messages, floats_at_end):
            buf += len(dgram).to_bytes(4, "big")
            start = len(buf) + len(dgram) - 4 * n
            offsets += [start + 4 * k for k in range(n)]
            buf += dgram
        self._buffer = np.frombuffer(bytes(buf), dtype=np.uint8).copy()
        self._index = (np.asarray(offsets)[:, None] + np.arange(4)).ravel()
        self.num_slots = len(offsets)

    def fill(self, values: np.ndarray) -> bytes:
        """(num_slots,) floats -> the bundle's bytes (big-endian float32, as OSC wants)."""
        self._buffer[self._index] = np.asarray(values, dtype=">f4").view(np.uint8)
        return self._buffer.tobytes()


@numba.njit(cache=True, nogil=True)
def _bundle_values(q, p, parents, w2u, hips_turn, t_s):
    """The kernel of people_bundle_values (a few microseconds where numpy's per-call overhead on
    55 tiny rotations costs ~0.3 ms per person)."""
    P, J = q.shape[0], q.shape[1]
    out = np.zeros((P, 7 + 7 * J + 1))
    G = np.empty((J, 3, 3))
    R = np.empty((3, 3))
    for k in range(P):
        out[k, 6] = 1.0  # the root transform: origin, identity rotation
        for j in range(J):
            x, y, z, w = q[k, j, 0], q[k, j, 1], q[k, j, 2], q[k, j, 3]
            n = np.sqrt(x * x + y * y + z * z + w * w)
            x, y, z, w = x / n, y / n, z / n, w / n
            R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
            R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
            R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
            par = parents[j]
            base = 7 + 7 * j
            if par < 0:
                G[j] = R
                for r in range(3):  # Hips: position M p, rotation hips_turn (A G A)
                    out[k, base + r] = w2u[r, 0] * p[k, j, 0] + w2u[r, 1] * p[k, j, 1] + w2u[r, 2] * p[k, j, 2]
                ax, ay, az, aw = hips_turn[0], hips_turn[1], hips_turn[2], hips_turn[3]
                bx, by, bz, bw = x, -y, -z, w
                out[k, base + 3] = aw * bx + ax * bw + ay * bz - az * by
                out[k, base + 4] = aw * by - ax * bz + ay * bw + az * bx
                out[k, base + 5] = aw * bz + ax * by - ay * bx + az * bw
                out[k, base + 6] = aw * bw - ax * bx - ay * by - az * bz
            else:
                for r in range(3):
                    for c in range(3):
                        G[j, r, c] = G[par, r, 0] * R[0, c] + G[par, r, 1] * R[1, c] + G[par, r, 2] * R[2, c]
                d0, d1, d2 = p[k, j, 0] - p[k, par, 0], p[k, j, 1] - p[k, par, 1], p[k, j, 2] - p[k, par, 2]
                for c in range(3):  # o = G_parent^T d, then A o with A = diag(-1, 1, 1)
                    o = G[par, 0, c] * d0 + G[par, 1, c] * d1 + G[par, 2, c] * d2
                    out[k, base + c] = -o if c == 0 else o
                out[k, base + 3], out[k, base + 4], out[k, base + 5], out[k, base + 6] = x, -y, -z, w  # A L A
        out[k, 7 + 7 * J] = t_s
    return out


def people_bundle_values(local_rotations: np.ndarray, joints3d: np.ndarray, frame: UnityFrame, t_s: float) -> np.ndarray:
    """P fitted people -> (P, BundleTemplate.num_slots) slot values (pure). local_rotations
    (P, 55, 4) xyzw (joint 0: global_orient, model frame -> world), joints3d (P, 55, 3) posed, world.

    Per bone: rotation A L A (quaternion (x, -y, -z, w)); position A o, o the person's own offset
    from the parent at rest (model frame), solved from the pose as p_j = p_parent + G_parent o
    (the engine's body frames carry no per-track rest skeleton, and the template's would not fit
    the person's shape). Hips: position M p_pelvis, rotation M G A."""
    return _bundle_values(np.ascontiguousarray(local_rotations, dtype=np.float64), np.ascontiguousarray(joints3d, dtype=np.float64),
                          PARENTS, frame.w2u, frame.hips_turn, float(t_s))


class VmcSink:
    """EncodedSink sending each frame's fitted people as VMC bundles (see the module docstring)."""

    def __init__(self, host: str, port: int, world_up=(), max_people: int = 4,
                 release_s: float = 1.0) -> None:
        try:
            family, _, _, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as e:
            raise ValueError(f"--vmc {host}:{port}: cannot resolve {host!r} ({e})") from None
        self.host, self.port, self.max_people = address[0], port, int(max_people)
        if self.max_people < 1 or port + self.max_people - 1 > 65535:
            raise ValueError(f"--vmc {host}:{port}: ports {port}..{port + self.max_people - 1} (max_people "
                             f"{self.max_people}) must lie in 1..65535")
        self._socket = socket.socket(family, socket.SOCK_DGRAM)
        self._socket.setblocking(False)
        self._template = BundleTemplate()
        self._frame = UnityFrame(tuple(world_up) if len(world_up) == 3 else (0.0, 0.0, 1.0))
        self._slots: dict[int, int] = {}  # track id -> slot (port offset)
        self._last_seen_ns: dict[int, int] = {}
        self._release_ns = int(release_s * 1e9)
        self._t0_ns: int | None = None
        self.dropped: Counter = Counter()

    def _slot(self, track_id: int, now_ns: int) -> int | None:
        for t in [t for t, seen in self._last_seen_ns.items() if now_ns - seen > self._release_ns]:
            self._slots.pop(t, None)
            self._last_seen_ns.pop(t)
        self._last_seen_ns[track_id] = now_ns
        if track_id not in self._slots:
            free = sorted(set(range(self.max_people)) - set(self._slots.values()))
            if not free:
                return None
            self._slots[track_id] = free[0]
        return self._slots[track_id]

    def write(self, result, encoded) -> None:
        ts = encoded.timestamp_ns
        self._t0_ns = ts if self._t0_ns is None else self._t0_ns
        sendable = []
        for p in sorted(result.people, key=lambda p: p.track_id):
            if p.local_rotations is None or p.joints3d is None:
                self.dropped["vmc_unfitted"] += 1
            elif not (np.isfinite(p.local_rotations).all() and np.isfinite(p.joints3d).all()):
                self.dropped["vmc_nonfinite"] += 1  # a receiver would pose its avatar with NaN
            elif (slot := self._slot(p.track_id, ts)) is None:
                self.dropped["vmc_no_port"] += 1
            else:
                sendable.append((slot, p))
        if not sendable:
            return
        values = people_bundle_values(np.stack([p.local_rotations for _, p in sendable]), np.stack([p.joints3d for _, p in sendable]),
                                      self._frame, (ts - self._t0_ns) / 1e9)
        for (slot, _), v in zip(sendable, values):
            try:
                self._socket.sendto(self._template.fill(v), (self.host, self.port + slot))
            except BlockingIOError:
                self.dropped["vmc_send_busy"] += 1
            except OSError:
                self.dropped["vmc_send_error"] += 1

    def write_stats(self, stats) -> None:
        pass

    def close(self) -> None:
        self._socket.close()
