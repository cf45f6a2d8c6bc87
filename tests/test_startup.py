"""Start-up: the kernel-compilation note appears only when numba really compiles (a cold cache)."""

from __future__ import annotations

import importlib
import subprocess
import sys
import textwrap
from pathlib import Path

import numba

from streamcap.session import announce_compilation

REPO = Path(__file__).resolve().parents[1]


def test_the_note_comes_once_and_only_for_a_compilation():
    said: list[str] = []
    add = numba.njit(lambda x: x + 1)
    with announce_compilation(said.append):
        assert add(1) == 2 and add(2.5) == 3.5  # two compilations, one note
    assert len(said) == 1 and "compiling" in said[0]
    said.clear()
    with announce_compilation(said.append):
        assert add(3) == 4  # compiled already
    assert said == []


def test_a_warm_disk_cache_says_nothing(tmp_path, monkeypatch):
    (tmp_path / "kernels_for_test.py").write_text(textwrap.dedent("""
        import numba

        @numba.njit(cache=True)
        def twice(x):
            return 2 * x
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    kernels = importlib.import_module("kernels_for_test")
    said: list[str] = []
    with announce_compilation(said.append):
        assert kernels.twice(21) == 42  # a cold cache (a fresh folder): compiled, saved
    assert len(said) == 1
    kernels = importlib.reload(kernels)  # a new dispatcher, as in the next process
    with announce_compilation(said.append):
        assert kernels.twice(21) == 42  # loaded from the disk cache
    assert len(said) == 1 and list((tmp_path / "__pycache__").glob("kernels_for_test.twice-*.nbi"))


def test_the_skeleton_from_the_fitters_model_is_the_one_loaded_anew():
    from streamcap.body import load_model
    from streamcap.session import skeleton_template

    fitters_model = load_model("default", num_betas=10, num_expression=10)
    reused, _ = skeleton_template("default", 10, 10, model=fitters_model)
    loaded, _ = skeleton_template("default", 10, 10)
    assert reused.SerializeToString() == loaded.SerializeToString() and len(reused.rest_offsets) > 0


def test_the_command_ends_at_once_with_its_recordings_complete(tmp_path):
    from streamcap.io.recording import RecordingReader

    mcap, jsonl = tmp_path / "d.mcap", tmp_path / "d.jsonl"
    res = subprocess.run([sys.executable, "-m", "streamcap.cli", "demo", "--frames", "3", "--views", "3", "--no-fit", "--no-zenoh",
                          "--quiet", "--mcap", str(mcap), "--jsonl", str(jsonl)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("session demo: 3 frames") and f"MCAP recording: {mcap}" in res.stdout  # flushed before the exit
    with RecordingReader(mcap) as reader:
        assert not reader.summary().truncated
    assert len(jsonl.read_text().splitlines()) == 3


def test_garbage_collection_pauses_for_start_up_only():
    import gc

    from streamcap.console import pause_gc, resume_gc

    assert gc.isenabled()
    resume_gc()  # not paused: nothing to do
    assert gc.isenabled() and gc.get_freeze_count() == 0
    pause_gc()
    try:
        assert not gc.isenabled()
    finally:
        resume_gc()
    try:
        assert gc.isenabled() and gc.get_freeze_count() > 0  # what start-up built is out of the collector's way
    finally:
        gc.unfreeze()


def test_the_session_runs_with_garbage_collection_on(tmp_path):
    # the command itself (argv from sys.argv) pauses collection for its start-up; the session's
    # frames run with it on again, the start-up's objects frozen
    probe = textwrap.dedent("""
        import atexit, gc, sys
        from streamcap.engine.pipeline import Pipeline
        seen = {}
        run = Pipeline.run
        async def probed(self):
            seen.update(enabled=gc.isenabled(), frozen=gc.get_freeze_count())
            return await run(self)
        Pipeline.run = probed
        atexit.register(lambda: print("PROBE", seen["enabled"], seen["frozen"] > 10000))
        sys.argv = ["streamcap", "demo", "--frames", "2", "--views", "3", "--no-fit", "--no-zenoh", "--quiet",
                    "--mcap", sys.argv[1]]
        import streamcap.cli
        streamcap.cli.main()
    """)
    res = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "d.mcap")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "PROBE True True" in res.stdout, res.stdout
