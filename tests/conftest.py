"""Shared test fixtures: the public evaluation data beside the project (never inside it)."""

from __future__ import annotations

import importlib.util
import os
import socket
import sys
from pathlib import Path

import numpy as np
import pytest

from streamcap.cameras.camera import Camera, Rig

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("STREAMCAP_SHARED_DATA", REPO.parent / "shared" / "data"))


def load_tool(name: str):
    """Import tools/<name>.py as a module (tools/ is scripts, not a package)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def wait_until(condition, what: str, timeout_s: float = 120.0, poll_s: float = 0.001) -> None:
    """Poll `condition` every poll_s until it holds, failing with `what` after a generous deadline
    (for state that no event signals: a pipeline's queue depth, another process's output)."""
    from streamcap.io.zenoh_transport import wait_until as poll  # lazy: the engine's polling loop, imported by the tests that wait

    assert poll(condition, timeout_s, poll_s), f"timed out after {timeout_s} s waiting for {what}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free just now (for explicit Zenoh endpoints)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ring_rig(num_views: int, radius: float = 4.5, height: float = 2.0, focal: float = 900.0,
             image_size: tuple[int, int] = (1280, 960)) -> Rig:
    """Pinhole cameras on a circle around the origin at `height`, looking at (0, 0, 1), principal
    point at the image centre."""
    w, h = image_size
    cams = []
    for i in range(num_views):
        a = 2 * np.pi * i / num_views
        centre = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = np.array([0.0, 0.0, 1.0]) - centre
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]])
        cams.append(Camera(f"cam{i}", K, np.zeros(5), R, -R @ centre, (w, h)))
    return Rig(tuple(cams))


def shared_path(*parts: str) -> Path:
    """Path inside ../shared/data, or skip the test with the reason when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"evaluation data not found at {p} (../shared/data is beside the repo in CI only)")
    return p


@pytest.fixture
def node_modules() -> Path:
    """node_modules with @mcap/core, fzstd and protobufjs (installed by `make test`), or skip."""
    import shutil

    modules = os.environ.get("STREAMCAP_NODE_MODULES")
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the TypeScript @mcap/core cross-reader check needs it")
    if not modules or not all((Path(modules) / p).is_dir() for p in ("@mcap/core", "fzstd", "protobufjs")):
        pytest.skip("@mcap/core, fzstd and protobufjs not installed (make test installs them into .cache/node)")
    return Path(modules)


@pytest.fixture
def shelf_dir() -> Path:
    return shared_path("shelf-4dassoc")


@pytest.fixture
def pose2sim_dir() -> Path:
    return shared_path("pose2sim-demo")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
