"""VMC out: a fitted studio session sends OSC bundles to real UDP receivers on loopback, decoded
with python-osc; the received bones, put back through forward kinematics on the Unity side,
reproduce the engine's fitted joints; a receiver started late or restarted gets the next frames."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
import torch
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation

from conftest import wait_until

from streamcap.body import load_model
from streamcap.body.skeleton import PARENTS
from streamcap.engine.config import ConfigError, validate
from streamcap.session import run_session
from streamcap.frames import MultiViewFrame
from streamcap.io.sinks import EncodedFrame
from streamcap.io.vmc import MODEL_TO_UNITY, UNITY_BONES, VmcSink, world_to_unity
from streamcap.results import FitStatus, FrameTiming, PersonFit, ProcessedFrame

FPS = 30.0
FRAMES = 36


def _udp_port_pair() -> int:
    """A base port whose next port is free too (person k goes to base + k)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a:
            a.bind(("127.0.0.1", 0))
            base = a.getsockname()[1]
            try:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
                    b.bind(("127.0.0.1", base + 1))
                    return base
            except OSError:
                continue
    raise RuntimeError("no two consecutive free UDP ports")


class Receiver:
    """A VMC receiver: one UDP socket, every datagram decoded as an OSC bundle by python-osc."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # room for a burst of bundles while this thread waits for the GIL on a busy machine
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.bundles: list[list] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, socket.timeout):
                continue
            self.bundles.append([(m.address, m.params) for m in OscBundle(data)])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self.sock.close()


@pytest.fixture(scope="module")
def vmc_session():
    base = _udp_port_pair()
    receivers = {1: Receiver(base + 1)}  # person slot 1 listens from the start
    results = {}
    late = {}  # slot 0: started after frame 8, stopped after frame 18, restarted after frame 24

    def on_frame(result, metrics):
        i = result.frame.index
        results[i] = [(p.track_id, np.array(p.local_rotations), np.array(p.joints3d), {k: p.params[k] for k in ("betas", "expression")}) for p in result.people
                      if p.local_rotations is not None]
        if i == 8:
            late["first"] = Receiver(base)
        elif i == 18:
            late["first"].close()
        elif i == 24:
            late["second"] = Receiver(base)

    config = ({
        "session": {"id": "vmctest"},
        "source": {"kind": "studio", "scene": "hug", "views": 4, "people": 2, "frames": FRAMES, "fps": FPS},
        "engine": {"stats_every": 10},
        "sinks": {"vmc": {"target": f"127.0.0.1:{base}", "max_people": 2}},
    })
    outcome = run_session(config, on_frame=on_frame, handle_signals=False)
    # everything was sent before run_session returned; let the receiver threads drain their sockets
    for r in (receivers[1], late["second"]):
        r._stop.set()
    for r in (receivers[1], late["second"]):
        r._thread.join(10)
        while True:
            r.sock.settimeout(0.5)
            try:
                data = r.sock.recv(65536)
            except (TimeoutError, socket.timeout):
                break
            r.bundles.append([(m.address, m.params) for m in OscBundle(data)])
        r.sock.close()
    return outcome, results, {"slot1": receivers[1].bundles, "first": late["first"].bundles, "second": late["second"].bundles}


def _frame_of(bundle) -> int:
    (t,) = [p for a, p in bundle if a == "/VMC/Ext/T"]
    return int(round(t[0] * FPS))


def test_one_bundle_per_person_per_frame_with_the_vmc_messages(vmc_session):
    outcome, results, got = vmc_session
    fitted_frames = sorted(i for i, people in results.items() if len(people) == 2)
    assert len(fitted_frames) >= FRAMES // 2, f"the studio scene should fit two people on most frames, got {fitted_frames}"
    bundle = got["slot1"][-1]
    addresses = [a for a, _ in bundle]
    assert addresses[0] == "/VMC/Ext/Root/Pos" and bundle[0][1][0] == "root"
    assert [p[0] for a, p in bundle if a == "/VMC/Ext/Bone/Pos"] == list(UNITY_BONES)
    assert addresses[-2:] == ["/VMC/Ext/OK", "/VMC/Ext/T"] and bundle[-2][1] == [1]
    assert {"Hips", "LeftUpperArm", "RightLowerLeg", "LeftThumbDistal", "RightLittleProximal", "Jaw"} <= set(UNITY_BONES)
    # slot 1 listened all along: one bundle for every frame with a second fitted person
    frames = [_frame_of(b) for b in got["slot1"]]
    assert len(frames) == len(set(frames)), "more than one bundle for a person in a frame"
    assert set(frames) == set(fitted_frames)
    assert outcome.stats is not None and not {r.reason for r in outcome.stats.dropped_by_reason} & {"vmc_send_busy", "vmc_send_error"}


def _unity_fk(bundle) -> np.ndarray:
    """Unity's Transform rule (world = parent * local) over the received local positions and
    rotations -> (55, 3) bone positions in Unity's frame."""
    bones = {p[0]: np.asarray(p[1:], dtype=np.float64) for a, p in bundle if a == "/VMC/Ext/Bone/Pos"}
    local = np.stack([bones[name] for name in UNITY_BONES])
    R = np.zeros((len(local), 3, 3))
    pos = np.zeros((len(local), 3))
    for j, parent in enumerate(PARENTS):
        rot = Rotation.from_quat(local[j, 3:]).as_matrix()
        if parent < 0:
            R[j], pos[j] = rot, local[j, :3]  # the root transform is the origin with no rotation
        else:
            R[j], pos[j] = R[parent] @ rot, pos[parent] + R[parent] @ local[j, :3]
    return pos, local


def test_received_bones_reproduce_the_fitted_pose(vmc_session):
    global MODEL
    MODEL = load_model("default")
    _, results, got = vmc_session
    w2u = world_to_unity()
    checked = 0
    for bundle in got["slot1"] + got["first"] + got["second"]:
        pos, local = _unity_fk(bundle)
        people = results[_frame_of(bundle)]
        world = pos @ np.linalg.inv(w2u).T
        # which person is this: the one whose fitted joints the bundle reproduces
        errors = [np.abs(world - joints).max() for _, _, joints, _ in people]
        k = int(np.argmin(errors))
        _, rotations, joints, shape = people[k]
        assert errors[k] < 1e-3, f"received skeleton is {errors[k] * 1e3:.2f} mm from the fitted joints"
        # the local rotations themselves: Unity's are A L A of the fitted ones (same rotation up to sign)
        back = Rotation.from_quat(local[1:, 3:]).as_matrix()
        expected = MODEL_TO_UNITY @ Rotation.from_quat(rotations[1:]).as_matrix() @ MODEL_TO_UNITY
        assert np.abs(back - expected).max() < 1e-5
        hips = Rotation.from_quat(local[0, 3:]).as_matrix()
        assert np.abs(hips - w2u @ Rotation.from_quat(rotations[0]).as_matrix() @ MODEL_TO_UNITY).max() < 1e-5
        # the bones sent are the person's own: the body model's rest skeleton for the fitted shape and expression
        if checked % 10 == 0:
            with torch.no_grad():
                rest = MODEL.forward(**{k: torch.as_tensor(v[None], dtype=torch.float32) for k, v in shape.items()},
                                     keypoints_only=True).joints[0].numpy()
            offsets = rest[1:] - rest[PARENTS[1:]]
            assert np.abs(local[1:, :3] @ MODEL_TO_UNITY - offsets).max() < 1e-3
        checked += 1
    assert checked >= FRAMES // 2


def test_receiver_started_late_or_restarted_gets_the_next_frames(vmc_session):
    _, results, got = vmc_session
    # slot 0 belongs to the lowest track id of the first frame with fitted people
    track0 = min(t for t, *_ in results[min(i for i in results if results[i])])

    def slot0(lo, hi):
        return {i for i in range(lo, hi) if any(t == track0 for t, *_ in results.get(i, []))}

    first = {_frame_of(b) for b in got["first"]}
    second = {_frame_of(b) for b in got["second"]}
    # bound after frame 8 was sent, closed after frame 18: frames 9..18 arrive, nothing earlier
    assert first == slot0(9, 19), (sorted(first), sorted(slot0(9, 19)))
    # restarted after frame 24: every later frame arrives
    assert second == slot0(25, FRAMES), (sorted(second), sorted(slot0(25, FRAMES)))


def test_unfitted_people_are_counted_not_sent():
    base = _udp_port_pair()
    receiver = Receiver(base)
    config = ({
        "source": {"kind": "studio", "scene": "hug", "views": 4, "people": 2, "frames": 12},
        "fit": {"enabled": False},
        "engine": {"stats_every": 4},
        "sinks": {"vmc": {"target": f"127.0.0.1:{base}"}},
    })
    outcome = run_session(config, handle_signals=False)
    receiver.close()
    dropped = {r.reason: r.count for r in outcome.stats.dropped_by_reason}
    assert dropped.get("vmc_unfitted", 0) > 0 and receiver.bundles == []


@pytest.mark.parametrize("target", ["nohost:", "127.0.0.1:0", "127.0.0.1:70000", "127.0.0.1:abc"])
def test_a_bad_vmc_target_is_a_config_error(target):
    with pytest.raises(ConfigError, match="sinks.vmc.target"):
        validate(({"sinks": {"vmc": {"target": target}}}))


def _fitted(track_id: int, seed: int) -> PersonFit:
    rng = np.random.default_rng(seed)
    return PersonFit(track_id=track_id, keypoints3d=np.zeros((135, 4)), status=FitStatus.FITTED,
                     local_rotations=Rotation.random(55, random_state=seed).as_quat(), joints3d=rng.normal(size=(55, 3)))


def test_slots_overflow_release_and_nonfinite_fits_are_counted():
    base = _udp_port_pair()
    receivers = [Receiver(base), Receiver(base + 1)]
    sink = VmcSink("127.0.0.1", base, max_people=2, release_s=1.0)
    bad = _fitted(9, 9)
    bad.local_rotations[3] = np.nan

    expected = 0

    def frame(i, people, bundles):
        """Send frame i and wait until its `bundles` arrived (UDP: a burst could overflow a receiver
        that a busy machine keeps from reading; the test is about ports, not throughput)."""
        nonlocal expected
        ts = int(i * 1e9 / FPS)
        result = ProcessedFrame(frame=MultiViewFrame(index=i, timestamp_ns=ts, views={}), timing=FrameTiming(received_ns=0),
                                people=people)
        sink.write(result, EncodedFrame(result, [], [], []))
        expected += bundles
        wait_until(lambda: sum(map(len, (r.bundles for r in receivers))) >= expected, f"frame {i}'s VMC bundles",
                   poll_s=0.005)

    for i in range(3):
        frame(i, [_fitted(1, i), _fitted(2, i), _fitted(3, i), bad], 2)  # three people, two ports
    assert sink.dropped == {"vmc_no_port": 3, "vmc_nonfinite": 3}
    for i in range(3, 3 + int(1.5 * FPS)):
        frame(i, [_fitted(2, i)], 1)  # track 1 gone for more than release_s: its port is freed
    frame(60, [_fitted(2, 60), _fitted(3, 60)], 2)
    sink.close()
    assert sink.dropped["vmc_no_port"] == 3
    for r in receivers:
        r.close()
    frames0 = [_frame_of(b) for b in receivers[0].bundles]
    frames1 = [_frame_of(b) for b in receivers[1].bundles]
    assert frames0 == [0, 1, 2, 60]  # track 1 on PORT, then track 3 takes the freed slot
    assert frames1 == list(range(0, 3 + 45)) + [60]  # track 2 kept PORT + 1 throughout
