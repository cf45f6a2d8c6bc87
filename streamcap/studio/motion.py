"""Scripted, smooth human motion as SMPL-X parameters (world z up, metres, seconds).

A preset turns (num_people, duration, seed) into one `PersonScript` per person: where the pelvis is
on the floor, which way the person faces, whether they are in the capture area, and optional arm
reaches (IK targets that may follow another person's body). `synthesize_poses` turns a script into
per-frame SMPL-X parameters: a procedural gait driven by the distance walked, idle sway, looking
around, finger curls, speech-like jaw motion and expressions, then the arm reaches by two-bone IK.
Joint angles stay within human ranges (hip flexion <= 25 deg in gait, knee 5..45 deg, elbows
15..100 deg, arms hanging about 70 deg below horizontal).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from streamcap.studio.kinematics import (
    J,
    RestSkeleton,
    arm_rotations,
    axis_angle_to_matrix,
    forward_kinematics,
    matrix_to_axis_angle,
    normalize,
    rotation_about,
    slerp_matrices,
    two_bone_ik,
)

PRESETS = ("walk", "idle", "crossing", "handshake", "hug", "push", "occlusion", "reentry")
PAIR_PRESETS = ("handshake", "hug", "push", "occlusion")  # person 0 acts with/against person 1
MAX_PEOPLE = 8
AREA_RADIUS = 3.4  # beyond this distance from the centre a person has left the capture area (m)
WALK_SPEED = 1.1  # m/s
FINGERS = ("index", "middle", "pinky", "ring", "thumb")


def smoothstep(x: np.ndarray) -> np.ndarray:
    """(...) -> (...) C1 ease 0..1 of x clipped to [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def ramp(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """(F,) times -> (F,) 0 before t0, 1 after t1, smooth in between."""
    return smoothstep((t - t0) / max(t1 - t0, 1e-6))


def smooth_noise(rng: np.random.Generator, t: np.ndarray, dims: int, base_hz: float = 0.25,
                 octaves: int = 3) -> np.ndarray:
    """(F,) times -> (F, dims) smooth zero-mean signal in about [-1, 1] (sum of random sinusoids)."""
    out = np.zeros((t.size, dims))
    for k in range(octaves):
        f = base_hz * (2.0 ** k) * rng.uniform(0.7, 1.3, dims)
        ph = rng.uniform(0, 2 * np.pi, dims)
        out += np.sin(2 * np.pi * f * t[:, None] + ph) / (2.0 ** k)
    return out / 1.75


@dataclass
class ArmReach:
    """Drive one arm toward a world target: target(fk) -> (F, 3) wrist positions, given every
    person's FK (list of `BodyFK`, index = person); weight (F,) blends from the free arm (0) to the
    reach (1); pole (3,) elbow direction in the person's own anatomical frame (left, up, forward)."""

    side: str
    target: Callable[[list["BodyFK"]], np.ndarray]
    weight: np.ndarray
    pole: np.ndarray
    grip: float = 0.0  # extra finger curl (rad) at full weight


@dataclass
class PersonScript:
    """root (F, 2) pelvis position on the floor; heading (F,) facing direction (rad, 0 = +x);
    present (F,) in the capture area; lean (F,) forward torso lean (rad, negative = backward);
    head_yaw (F,) extra head turn (rad, positive = to the left); reaches: arm IK drives."""

    root: np.ndarray
    heading: np.ndarray
    present: np.ndarray
    lean: np.ndarray
    head_yaw: np.ndarray
    reaches: list[ArmReach] = field(default_factory=list)


@dataclass
class BodyFK:
    """One person's body FK: rest skeleton, world rotations G (F, 22, 3, 3), positions X (F, 22, 3)."""

    rest: RestSkeleton
    G: np.ndarray
    X: np.ndarray

    def point(self, joint: str, offset_anat) -> np.ndarray:
        """(F, 3) world point at `joint` + offset (3,) in that joint's anatomical frame (left, up, fwd)."""
        j = J[joint]
        axes = self.G[:, j] @ self.rest.basis  # columns: world left, up, forward of the joint
        return self.X[:, j] + axes @ np.asarray(offset_anat, dtype=np.float64)

    def axes(self, joint: str) -> np.ndarray:
        """(F, 3, 3) world directions (columns left, up, forward) of a joint's anatomical frame."""
        return self.G[:, J[joint]] @ self.rest.basis


# ----------------------------------------------------------------------------- paths


def velocity(path: np.ndarray, fps: float) -> np.ndarray:
    """(F, 2) positions -> (F, 2) velocity (m/s); zero for a single frame."""
    return np.gradient(path, axis=0) * fps if len(path) > 1 else np.zeros_like(path)


def _heading_from_path(root: np.ndarray, fps: float, initial: float, max_turn: float = 3.0) -> np.ndarray:
    """(F, 2) path -> (F,) facing direction that turns toward the direction of travel (while moving
    faster than 0.2 m/s) at most `max_turn` rad/s; starts at `initial` and holds while still."""
    v = velocity(root, fps)
    moving = np.linalg.norm(v, axis=1) > 0.2
    travel = np.arctan2(v[:, 1], v[:, 0])
    step = max_turn / fps
    out = np.empty(len(root))
    h = float(initial)
    for i in range(len(root)):
        if moving[i]:
            h += float(np.clip(np.angle(np.exp(1j * (travel[i] - h))), -step, step))
        out[i] = h
    return out


def _script(root, heading, t, lean=None, head_yaw=None, present=None) -> PersonScript:
    F = t.size
    return PersonScript(
        root=np.asarray(root, dtype=np.float64),
        heading=np.unwrap(np.asarray(heading, dtype=np.float64)),
        present=np.ones(F, bool) if present is None else present,
        lean=np.zeros(F) if lean is None else lean,
        head_yaw=np.zeros(F) if head_yaw is None else head_yaw,
    )


def _circle_walkers(n: int, t: np.ndarray, fps: float, rng: np.random.Generator, radii: tuple[float, ...],
                    omega: float) -> list[PersonScript]:
    """n people walking around the centre on concentric lanes, evenly spaced, at one angular speed."""
    direction = rng.choice([-1.0, 1.0])
    theta0 = rng.uniform(0, 2 * np.pi)
    out = []
    for i in range(n):
        r = radii[i % len(radii)] + 0.06 * np.sin(2 * np.pi * 0.1 * t + rng.uniform(0, 2 * np.pi))
        th = theta0 + 2 * np.pi * i / n + direction * omega * t
        root = np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
        heading = th + direction * np.pi / 2
        out.append(_script(root, heading, t))
    return out


def _stand_positions(n: int, rng: np.random.Generator, radius: float = 1.3) -> np.ndarray:
    """(n, 2) standing spots spread on a ring (one person: the centre)."""
    if n == 1:
        return np.zeros((1, 2)) + rng.normal(0, 0.1, (1, 2))
    th = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(th), np.sin(th)], axis=1) + rng.normal(0, 0.08, (n, 2))


def _face_each_other(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 2) roots -> headings (F,) of a toward b and of b toward a."""
    d = b - a
    ha = np.arctan2(d[:, 1], d[:, 0])
    return ha, ha + np.pi


def _approach(t: np.ndarray, start: np.ndarray, stop: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """(F, 2) smooth walk from start (2,) to stop (2,) between t0 and t1."""
    return start + (stop - start) * ramp(t, t0, t1)[:, None]


# ----------------------------------------------------------------------------- presets


def _pair_layout(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Unit axis (2,) along which an interacting pair meets, and its centre (2,)."""
    a = rng.uniform(0, 2 * np.pi)
    return np.array([np.cos(a), np.sin(a)]), rng.normal(0, 0.15, 2)


def _handshake(t, fps, rng, rests: list[RestSkeleton]) -> list[PersonScript]:
    """A and B walk up to each other, shake right hands (wrists a palm's length from the meeting
    point, hands pumping +-3.5 cm at 2.2 Hz, fingers gripping), let go."""
    T = t[-1] if t.size > 1 else 1.0
    axis, c = _pair_layout(rng)
    reach = [0.85 * (r.length("right_shoulder", "right_elbow") + r.length("right_elbow", "right_wrist"))
             for r in rests[:2]]
    shoulder_drop = np.mean([r.joints[J["right_shoulder"]] @ r.basis[:, 1] - r.joints[J["pelvis"]] @ r.basis[:, 1]
                             for r in rests[:2]])
    # stand so that the shoulder-to-hand distance is ~85 % of the arm (hands meet 0.12 m above the pelvis)
    dz = shoulder_drop - 0.12
    half = np.sqrt(max(min(reach) ** 2 - dz ** 2 - 0.16 ** 2, 0.05)) + 0.05
    start = 1.4
    a = _approach(t, c - axis * start, c - axis * half, 0.0, 0.3 * T)
    b = _approach(t, c + axis * start, c + axis * half, 0.0, 0.3 * T)
    ha, hb = _face_each_other(a, b)
    sa, sb = _script(a, ha, t), _script(b, hb, t)
    w = ramp(t, 0.28 * T, 0.4 * T) * (1 - ramp(t, 0.72 * T, 0.84 * T))
    shake = 0.035 * np.sin(2 * np.pi * 2.2 * t) * ramp(t, 0.42 * T, 0.48 * T) * (1 - ramp(t, 0.64 * T, 0.7 * T))

    def target_for(me: int, other: int):
        def target(fk: list[BodyFK]) -> np.ndarray:
            pa, pb = fk[me].X[:, J["pelvis"]], fk[other].X[:, J["pelvis"]]
            meet = 0.5 * (pa + pb)
            meet[:, 2] += 0.12 + shake
            fwd = normalize(pb - pa)
            fwd[:, 2] = 0.0
            fwd = normalize(fwd)
            right = np.stack([fwd[:, 1], -fwd[:, 0], np.zeros_like(fwd[:, 0])], axis=1)
            # wrists sit a palm's length behind the meeting point, palms side by side
            return meet - 0.07 * fwd + 0.015 * right
        return target

    pole = np.array([-0.5, -1.0, -0.2])  # elbow down, slightly out to the right and back
    sa.reaches.append(ArmReach("right", target_for(0, 1), w, pole, grip=0.45))
    sb.reaches.append(ArmReach("right", target_for(1, 0), w, pole, grip=0.45))
    return [sa, sb]


def _hug(t, fps, rng, rests: list[RestSkeleton]) -> list[PersonScript]:
    """A and B walk up to each other and hug: chests nearly touching, heads turned aside, A's arms
    around B's upper back, B's arms under them around A's lower back; then they let go."""
    T = t[-1] if t.size > 1 else 1.0
    axis, c = _pair_layout(rng)
    side = np.array([-axis[1], axis[0]])
    half = 0.16  # pelvis 0.32 m apart: chests nearly touching
    lateral = 0.05  # each shifts to their own left so heads pass beside each other
    a = _approach(t, c - axis * 1.4, c - axis * half + side * lateral, 0.0, 0.32 * T)
    b = _approach(t, c + axis * 1.4, c + axis * half - side * lateral, 0.0, 0.32 * T)
    ha = np.full(t.size, np.arctan2(axis[1], axis[0]))  # facing along the pair axis despite the lateral shift
    hb = ha + np.pi
    w = ramp(t, 0.25 * T, 0.4 * T) * (1 - ramp(t, 0.75 * T, 0.88 * T))
    lean = 0.08 * w
    sa = _script(a, ha, t, lean=lean, head_yaw=0.45 * w)
    sb = _script(b, hb, t, lean=lean, head_yaw=0.45 * w)
    # A's arms go over B's shoulders-blade level, B's arms under, around A's lower back
    for me, other, script, anchor, up in ((0, 1, sa, "spine3", 0.10), (1, 0, sb, "spine1", 0.06)):
        for arm, lat in (("left", -1.0), ("right", 1.0)):
            def target(fk, other=other, anchor=anchor, up=up, lat=lat):
                # on the partner's back, 9 cm either side of the spine (partner's left/right mirrored)
                return fk[other].point(anchor, (0.09 * lat, up, -0.12))
            pole = np.array([1.0 if arm == "left" else -1.0, -0.2, 0.0])  # elbows out round the partner
            script.reaches.append(ArmReach(arm, target, w, pole, grip=0.3))
    return [sa, sb]


def _push(t, fps, rng, rests: list[RestSkeleton]) -> list[PersonScript]:
    """A walks up to a standing B, puts both hands on B's chest and shoves: B is driven 0.55 m
    back, leaning backward, while A follows through a step and withdraws the arms."""
    T = t[-1] if t.size > 1 else 1.0
    axis, c = _pair_layout(rng)
    b_stand = c + axis * 0.5
    b_pushed = b_stand + axis * 0.55
    push_t0, push_t1 = 0.5 * T, 0.62 * T
    b = b_stand + (b_pushed - b_stand) * ramp(t, push_t0, push_t1)[:, None]
    a = _approach(t, c - axis * 1.5, c - axis * 0.1, 0.0, 0.4 * T)
    a = a + axis * 0.3 * ramp(t, push_t0, push_t1 + 0.05 * T)[:, None]
    ha, hb = _face_each_other(a, b)
    w = ramp(t, 0.38 * T, 0.48 * T) * (1 - ramp(t, push_t1, push_t1 + 0.1 * T))
    stumble = np.exp(-((t - push_t1) / (0.06 * T + 1e-6)) ** 2)
    sa = _script(a, ha, t, lean=0.12 * w)
    sb = _script(b, hb, t, lean=-0.18 * stumble)
    for arm, lat in (("left", 1.0), ("right", -1.0)):
        def target(fk, lat=lat):
            # flat hands on B's chest, one either side (B's right is A's left)
            return fk[1].point("spine3", (-0.11 * lat, 0.06, 0.13))
        pole = np.array([1.0 if arm == "left" else -1.0, -1.0, 0.0])
        sa.reaches.append(ArmReach(arm, target, w, pole, grip=-0.1))
    return [sa, sb]


def _crossing(n: int, t, fps, rng) -> list[PersonScript]:
    """Everyone walks straight across the centre on paths at different angles, a little staggered
    in time so that they pass within ~0.7 m of each other without colliding."""
    T = t[-1] if t.size > 1 else 1.0
    base = rng.uniform(0, np.pi)
    half_len = 2.4
    speed = min(1.5, max(WALK_SPEED, 2 * half_len / max(T - 0.8 * n, 1.0)))
    stagger = 0.7 / speed * np.sqrt(2)
    out = []
    for i in range(n):
        ang = base + np.pi * i / n + rng.normal(0, 0.05)
        d = np.array([np.cos(ang), np.sin(ang)])
        tc = T / 2 + (i - (n - 1) / 2) * stagger
        s = speed * (t - tc)
        # soft clamp: people wait at the edges, ease in and out of walking
        s = half_len * np.tanh(s / half_len)
        root = s[:, None] * d
        out.append(_script(root, _heading_from_path(root, fps, ang), t))
    return out


def _occlusion(t, fps, rng) -> list[PersonScript]:
    """A stands at the centre facing B's line; B walks back and forth along it 0.9 m in front of A,
    so cameras on B's side see B pass over A."""
    T = t[-1] if t.size > 1 else 1.0
    ang = rng.uniform(0, 2 * np.pi)
    along = np.array([np.cos(ang), np.sin(ang)])
    across = np.array([-along[1], along[0]])
    a = np.zeros((t.size, 2)) + rng.normal(0, 0.05, 2)
    amplitude = min(1.7, 1.3 * T / (2 * np.pi))  # one full back-and-forth cycle, at most 1.3 m/s
    x = amplitude * np.sin(2 * np.pi * t / max(T, 1e-6) - np.pi / 2)
    b = across * 0.9 + x[:, None] * along
    sa = _script(a, np.full(t.size, ang + np.pi / 2), t, head_yaw=0.3 * np.sin(0.7 * t))  # A faces B's line
    sb = _script(b, _heading_from_path(b, fps, ang), t)
    return [sa, sb]


def _reentry(t, fps, rng, others: list[PersonScript]) -> PersonScript:
    """One person walks out of the capture area (through an exit: beyond AREA_RADIUS nobody is
    rendered), stays out for about a fifth of the time and walks back in."""
    T = t[-1] if t.size > 1 else 1.0
    best, best_sep = None, -1.0
    for ang in rng.uniform(0, 2 * np.pi) + np.linspace(0, 2 * np.pi, 24, endpoint=False):
        d = np.array([np.cos(ang), np.sin(ang)])
        out_phase = ramp(t, 0.05 * T, 0.45 * T) * (1 - ramp(t, 0.55 * T, 0.95 * T))
        r = 2.0 + (AREA_RADIUS + 0.4 - 2.0) * out_phase
        root = r[:, None] * d
        sep = min((np.linalg.norm(root - o.root, axis=1).min() for o in others), default=np.inf)
        if sep > best_sep:
            best, best_sep = root, sep
    root = best
    heading = _heading_from_path(root, fps, float(np.arctan2(root[0, 1], root[0, 0])))
    present = np.linalg.norm(root, axis=1) <= AREA_RADIUS
    return _script(root, heading, t, present=present)


def build_scripts(preset: str, num_people: int, num_frames: int, fps: float, rng: np.random.Generator,
                  rests: list[RestSkeleton]) -> list[PersonScript]:
    """The preset's scripts for `num_people` people (PAIR_PRESETS: people 0 and 1 interact, the
    others walk around them on an outer lane)."""
    if preset not in PRESETS:
        raise ValueError(f"render_scene: unknown preset {preset!r}; expected one of {PRESETS}")
    if not 1 <= num_people <= MAX_PEOPLE:
        raise ValueError(f"render_scene: num_people must be 1..{MAX_PEOPLE}, got {num_people}")
    pair_presets = {"handshake": _handshake, "hug": _hug, "push": _push}
    if preset in PAIR_PRESETS and num_people < 2:
        raise ValueError(f"build_scripts: preset {preset!r} scripts at least 2 people, got {num_people}")
    t = np.arange(num_frames) / fps
    if preset == "walk":
        return _circle_walkers(num_people, t, fps, rng, radii=(1.3, 2.1), omega=0.55)
    if preset == "idle":
        spots = _stand_positions(num_people, rng)
        return [_script(np.repeat(p[None], t.size, 0), np.full(t.size, np.arctan2(-p[1], -p[0]) + rng.normal(0, 0.3)),
                        t, head_yaw=0.4 * smooth_noise(rng, t, 1, 0.15)[:, 0]) for p in spots]
    if preset == "crossing":
        return _crossing(num_people, t, fps, rng)
    if preset in pair_presets:
        actors = pair_presets[preset](t, fps, rng, rests)
    elif preset == "occlusion":
        actors = _occlusion(t, fps, rng)
    else:  # reentry: person 0 leaves and comes back; the rest idle/walk inside
        inside = (_circle_walkers(num_people - 1, t, fps, rng, radii=(1.5,), omega=0.4) if num_people > 2
                  else [_script(np.zeros((t.size, 2)), np.zeros(t.size), t)] * (num_people - 1))
        return [_reentry(t, fps, rng, inside)] + inside
    extra = num_people - len(actors)
    return actors + (_circle_walkers(extra, t, fps, rng, radii=(2.7,), omega=0.4) if extra > 0 else [])


# ----------------------------------------------------------------------------- poses


@dataclass
class Styles:
    """Per-person random style (seeded): gait and idle amplitudes, finger phases, expression."""

    arm_swing: float
    hip_amp: float
    arm_down: float
    noise: np.ndarray  # (F, 16) smooth idle signals
    finger_phase: np.ndarray  # (2, 5)
    speech: np.ndarray  # (F,) jaw opening 0..1
    expression: np.ndarray  # (F, E)


def _styles(rng: np.random.Generator, t: np.ndarray, num_expression: int) -> Styles:
    speech_env = 0.3 + 0.7 * smoothstep(smooth_noise(rng, t, 1, 0.12)[:, 0] * 2)
    syllables = 0.5 + 0.5 * np.sin(2 * np.pi * 4.0 * t + rng.uniform(0, 6.3))
    amp = 0.6 / (1.0 + np.arange(num_expression) / 3.0)
    return Styles(
        arm_swing=rng.uniform(0.25, 0.4), hip_amp=rng.uniform(0.34, 0.42), arm_down=rng.uniform(1.15, 1.3),
        noise=smooth_noise(rng, t, 16, 0.2), finger_phase=rng.uniform(0, 2 * np.pi, (2, 5)),
        speech=speech_env * syllables, expression=smooth_noise(rng, t, num_expression, 0.15) * amp,
    )


def _gait_state(script: PersonScript, fps: float, rest: RestSkeleton) -> tuple[np.ndarray, np.ndarray]:
    """(phase (F,) rad, amplitude (F,) 0..1) from the distance walked along the facing direction."""
    v = velocity(script.root, fps)
    fwd = np.stack([np.cos(script.heading), np.sin(script.heading)], axis=1)
    signed = np.sum(v * fwd, axis=1)  # walking backward runs the gait backward
    speed = np.linalg.norm(v, axis=1)
    amp = np.clip(speed / 1.2, 0.0, 1.0)
    leg = rest.floor_to_pelvis
    stride = 4 * leg * np.sin(0.38 * np.maximum(amp, 0.15))
    phase = np.concatenate([[0.0], np.cumsum(2 * np.pi * signed[1:] / fps / stride[1:])])
    return phase, amp


def synthesize_poses(script: PersonScript, rest: RestSkeleton, fps: float, rng: np.random.Generator,
                     num_expression: int) -> dict[str, np.ndarray]:
    """Free-moving SMPL-X parameters (no arm reaches yet, transl with the pelvis at rest height):
    global_orient (F, 3), local rotations (F, 55, 3, 3) in the model frame, transl (F, 3), jaw/eyes/
    expression. Angles are written in the anatomical frame and mapped to the model frame."""
    F = script.root.shape[0]
    t = np.arange(F) / fps
    st = _styles(rng, t, num_expression)
    n = st.noise
    phase, amp = _gait_state(script, fps, rest)
    idle = 1.0 - amp
    B = rest.basis
    local = np.tile(np.eye(3), (F, 55, 1, 1))

    def put(joint: str, R_anat: np.ndarray) -> None:
        local[:, J[joint]] = B @ R_anat @ B.T

    def aa(x=0.0, y=0.0, z=0.0) -> np.ndarray:
        return axis_angle_to_matrix(np.stack(np.broadcast_arrays(x, y, z, np.zeros(F))[:3], axis=-1))

    for side, sgn, ph in (("left", 1.0, phase), ("right", -1.0, phase + np.pi)):
        hip = -amp * st.hip_amp * np.sin(ph) - 0.03 * amp
        weight_shift = 0.04 * idle * n[:, 0] * sgn
        put(f"{side}_hip", aa(x=hip, z=sgn * (0.03 + weight_shift)))
        knee = 0.06 + 0.08 * idle * (0.5 + 0.5 * n[:, 1]) + amp * (0.1 + 0.6 * np.maximum(0, np.cos(ph)) ** 2)
        put(f"{side}_knee", aa(x=knee))
        put(f"{side}_ankle", aa(x=amp * 0.15 * np.sin(ph - 1.0) - 0.5 * (knee - 0.06) * idle))
        # arms: lowered from the rest pose to ~70 deg below horizontal, swinging against the legs
        droop = np.arcsin(np.clip(-(rest.direction(f"{side}_shoulder", f"{side}_elbow") @ B[:, 1]), -1, 1))
        lower = (st.arm_down - droop) * sgn
        swing = st.arm_swing * amp * np.sin(ph) + 0.12 * idle * n[:, 2 + (sgn > 0)]
        put(f"{side}_shoulder", aa(x=swing) @ aa(z=-lower))
        flex = 0.3 + 0.25 * amp * (1 + np.sin(ph)) + 0.45 * idle * (0.5 + 0.5 * n[:, 4 + (sgn > 0)])
        put(f"{side}_elbow", aa(y=-sgn * flex))
        put(f"{side}_wrist", aa(x=0.15 * n[:, 6 + (sgn > 0)], y=0.1 * n[:, 8]))
        put(f"{side}_collar", aa(z=sgn * 0.05 * n[:, 9]))
    twist = 0.05 * amp * np.sin(phase)
    lean = script.lean
    for joint in ("spine1", "spine2", "spine3"):
        put(joint, aa(x=lean / 3 + 0.02 * amp + 0.03 * idle * n[:, 10], y=-twist, z=0.03 * idle * n[:, 11]))
    head_yaw = script.head_yaw + 0.35 * idle * n[:, 12]
    put("neck", aa(x=-lean / 3 + 0.08 * n[:, 13], y=0.4 * head_yaw))
    put("head", aa(x=0.1 * n[:, 14], y=0.6 * head_yaw, z=0.05 * n[:, 15]))
    put("jaw", aa(x=0.05 + 0.25 * st.speech))
    eyes = aa(x=0.1 * n[:, 14], y=0.2 * n[:, 12])
    put("left_eye", eyes)
    put("right_eye", eyes)
    _fingers(local, rest, t, st, grip=np.zeros((2, F)))

    yaw = script.heading
    world_axes = np.stack([  # columns: world left, up, forward for the facing direction
        np.stack([-np.sin(yaw), np.cos(yaw), np.zeros(F)], axis=-1),
        np.broadcast_to([0.0, 0.0, 1.0], (F, 3)),
        np.stack([np.cos(yaw), np.sin(yaw), np.zeros(F)], axis=-1),
    ], axis=-1)
    sway = aa(y=twist * 0.8, z=0.02 * idle * n[:, 0])
    global_rot = world_axes @ sway @ B.T
    transl = np.concatenate([script.root, np.full((F, 1), rest.floor_to_pelvis + 0.08)], axis=1) - rest.joints[0]
    return {"global_rot": global_rot, "local": local, "transl": transl, "styles": st, "t": t}


def _fingers(local: np.ndarray, rest: RestSkeleton, t: np.ndarray, st: Styles, grip: np.ndarray) -> None:
    """Curl each finger about the axis across its bone (flexion toward the palm), in place.
    grip (2, F): extra curl per hand (left, right). The rest palm faces down (T-pose), as in SMPL-X."""
    palm_normal = -rest.basis[:, 1]
    for h, side in enumerate(("left", "right")):
        for k, finger in enumerate(FINGERS):
            relax = 0.25 + 0.3 * (0.5 + 0.5 * np.sin(2 * np.pi * 0.3 * t + st.finger_phase[h, k]))
            curl = np.clip(relax + grip[h], -0.2, 1.3)
            scale = (0.4, 0.35, 0.3) if finger == "thumb" else (1.0, 1.1, 0.8)
            for seg in range(3):
                name = f"{side}_{finger}{seg + 1}"
                nxt = f"{side}_{finger}{seg + 2}" if seg < 2 else name
                prev = f"{side}_{finger}{seg}" if seg > 0 else f"{side}_wrist"
                d = rest.direction(name, nxt) if seg < 2 else rest.direction(prev, name)
                axis = normalize(np.cross(d, palm_normal))
                local[:, J[name]] = rotation_about(np.broadcast_to(axis, (t.size, 3)), scale[seg] * curl)


def apply_reaches(scripts: list[PersonScript], rests: list[RestSkeleton], poses: list[dict]) -> None:
    """Blend every arm reach into the poses in place (shoulder and elbow by slerp toward the IK
    solution); targets are evaluated on everyone's FK of the free poses (spines do not depend on arms)."""
    fk = [BodyFK(r, *forward_kinematics(r, p["global_rot"], p["transl"], p["local"])) for r, p in zip(rests, poses)]
    for i, (script, rest, pose) in enumerate(zip(scripts, rests, poses)):
        grip = np.zeros((2, script.root.shape[0]))
        for reach in script.reaches:
            me = fk[i]
            side = reach.side
            shoulder = me.X[:, J[f"{side}_shoulder"]]
            pole = me.axes("spine3") @ reach.pole
            l1 = rest.length(f"{side}_shoulder", f"{side}_elbow")
            l2 = rest.length(f"{side}_elbow", f"{side}_wrist")
            elbow, wrist = two_bone_ik(shoulder, reach.target(fk), pole, l1, l2)
            R_s, R_e = arm_rotations(rest, side, me.G[:, J[f"{side}_collar"]], shoulder, elbow, wrist)
            js, je = J[f"{side}_shoulder"], J[f"{side}_elbow"]
            pose["local"][:, js] = slerp_matrices(pose["local"][:, js], R_s, reach.weight)
            pose["local"][:, je] = slerp_matrices(pose["local"][:, je], R_e, reach.weight)
            pose["local"][:, J[f"{side}_wrist"]] = slerp_matrices(
                pose["local"][:, J[f"{side}_wrist"]], np.tile(np.eye(3), (len(wrist), 1, 1)), reach.weight)
            grip[0 if side == "left" else 1] += reach.grip * reach.weight
        if script.reaches:
            _fingers(pose["local"], rest, pose["t"], pose["styles"], grip)


def to_smplx_params(pose: dict, betas: np.ndarray) -> dict[str, np.ndarray]:
    """Pose dict -> SMPL-X-named float32 arrays with a leading frame axis (axis-angle)."""
    aa = matrix_to_axis_angle(pose["local"])  # (F, 55, 3)
    F = aa.shape[0]
    return {
        "betas": np.broadcast_to(betas, (F, betas.size)).astype(np.float32),
        "global_orient": matrix_to_axis_angle(pose["global_rot"]).astype(np.float32),
        "body_pose": aa[:, 1:22].reshape(F, 63).astype(np.float32),
        "jaw_pose": aa[:, 22].astype(np.float32),
        "leye_pose": aa[:, 23].astype(np.float32),
        "reye_pose": aa[:, 24].astype(np.float32),
        "left_hand_pose": aa[:, 25:40].reshape(F, 45).astype(np.float32),
        "right_hand_pose": aa[:, 40:55].reshape(F, 45).astype(np.float32),
        "expression": pose["styles"].expression.astype(np.float32),
        "transl": pose["transl"].astype(np.float32),
    }
