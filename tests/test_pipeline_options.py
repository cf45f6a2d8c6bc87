"""Pipeline options: snapshot mode (engine.independent_frames / --independent-frames) reaches the
tracker and the fitter; camera subsets (source.cameras / --cameras) restrict the rig and the frames
of every source kind."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ring_rig, shared_path
from engine_scene import cached_recording, write_openpose_dataset
from streamcap.association import AssociationConfig
from streamcap.cli import config_for_run
from streamcap.engine.config import ConfigError, FitConfig, PipelineConfig, load_pipeline, validate
from streamcap.session import build_source, run_session_async
from streamcap.engine.stages import create_fitter, create_tracker
from streamcap.io.openpose import match_camera_folders
from streamcap.io.sources import SourceError, select_cameras
from streamcap.tracking import TrackerConfig

REPO = Path(__file__).resolve().parents[1]


def run_and_capture(argv: list[str]) -> tuple[object, list]:
    """`streamcap run ARGV` in-process -> (the session's pipeline, every ProcessedFrame)."""
    config = config_for_run([*argv, "--quiet"])
    seen: dict = {"results": []}

    def on_start(outcome, pipeline):
        seen["pipeline"] = pipeline

    def on_frame(result, metrics):
        seen["results"].append(result)

    asyncio.run(run_session_async(config, on_start=on_start, on_frame=on_frame, handle_signals=False))
    return seen["pipeline"], seen["results"]


# --- configuration -------------------------------------------------------------------------------

def test_defaults_and_validation_of_the_new_keys():
    defaults = PipelineConfig()
    assert defaults.engine.independent_frames is False and defaults.source.cameras == []
    ok = validate({"engine": {"independent_frames": True}, "source": {"cameras": "cam1, cam3"}})
    assert ok.engine.independent_frames is True and ok.source.cameras == ["cam1", "cam3"]
    for bad in (1, "yes"):
        with pytest.raises(ConfigError, match="engine.independent_frames: expected true or false"):
            validate({"engine": {"independent_frames": bad}})
    for table in ("tracking", "fit"):
        with pytest.raises(ConfigError, match=f"{table}.independent_frames: set engine.independent_frames instead"):
            validate({table: {"independent_frames": True}})
    for bad, reason in ((42, r"source.cameras: expected a list of str"), (["a", ""], "source.cameras: expected a list of camera names"),
                        ([1], r"source.cameras\[0\]: expected a string"),
                        (["a", "b", "a"], r"source.cameras: camera\(s\) \['a'\] named more than once")):
        with pytest.raises(ConfigError, match=reason):
            validate({"source": {"cameras": bad}})


def test_pipeline_toml_keys_and_command_line_flags(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[source]\nkind = "studio"\ncameras = ["cam01", "cam03"]\n[engine]\nindependent_frames = true\n')
    c = load_pipeline(toml)
    assert c.engine.independent_frames is True and c.source.cameras == ["cam01", "cam03"]
    toml.write_text('[engine]\nindependent_frames = "true"\n')
    with pytest.raises(ConfigError, match=f"{toml}: engine.independent_frames"):
        load_pipeline(toml)
    c = config_for_run(["--source", "studio", "--independent-frames", "--cameras", "cam02,cam00"])
    assert c.engine.independent_frames is True and c.source.cameras == ["cam02", "cam00"]
    assert config_for_run(["--source", "studio"]).engine.independent_frames is False
    c = config_for_run([str(REPO / "pipelines" / "panoptic.toml"), "--cameras", "00_06,00_12"])
    assert c.engine.independent_frames is True and c.source.cameras == ["00_06", "00_12"]
    for bad in ("", "a,,b"):
        with pytest.raises(ConfigError, match="--cameras"):
            config_for_run(["--source", "studio", "--cameras", bad])


def test_unknown_camera_fails_with_one_line_naming_it_and_the_cameras():
    res = subprocess.run([sys.executable, "-m", "streamcap.cli", "run", "--source", "studio", "--no-fit", "--quiet",
                          "--set", "source.views=3", "--set", "source.frames=2", "--cameras", "cam01,cam9"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    err = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode != 0 and len(err) == 1, res.stderr
    assert "unknown camera 'cam9'" in err[0] and "['cam00', 'cam01', 'cam02']" in err[0]


# --- independent frames --------------------------------------------------------------------------

def test_create_tracker_and_fitter_take_independent_frames():
    rig = ring_rig(3)
    assert create_tracker(rig, None).config.independent_frames is False
    t = create_tracker(rig, TrackerConfig(min_views=3, association=AssociationConfig(matching="reference")), independent_frames=True)
    assert t.config.independent_frames is True and t.config.min_views == 3
    assert t.config.association.matching == "reference"
    fitter, note = create_fitter(FitConfig(), rig=None, independent_frames=True)
    assert fitter.config.independent_frames is True and fitter.config.solver == "streaming" and "independent" in note
    fitter, _ = create_fitter(FitConfig(solver="paper", iterations=3), rig=None)
    assert fitter.config.independent_frames is False and fitter.config.solver == "paper" and fitter.config.iterations == 3


def test_independent_frames_reaches_the_sessions_tracker_and_fitter():
    pipeline, results = run_and_capture(["--source", "studio", "--set", "source.views=3", "--set", "source.frames=2",
                                         "--independent-frames"])
    assert pipeline.tracker.config.independent_frames is True
    assert pipeline.fitter.config.independent_frames is True  # the EngineFitter the session built
    assert pipeline.fitter._get().config.independent_frames is True  # and the MultiPersonFitter inside it
    assert len(results) == 2
    pipeline, _ = run_and_capture(["--source", "studio", "--set", "source.views=3", "--set", "source.frames=1", "--no-fit"])
    assert pipeline.tracker.config.independent_frames is False


# --- camera subsets ------------------------------------------------------------------------------

def test_select_cameras_keeps_calibration_order_and_names_unknown_cameras():
    rig = ring_rig(4)
    assert select_cameras(rig, None) is rig and select_cameras(rig, []) is rig
    assert select_cameras(rig, ["cam3", "cam1"]).names == ["cam1", "cam3"]
    with pytest.raises(SourceError, match=r"unknown cameras 'x', 'y'; the calibration has \['cam0', 'cam1', 'cam2', 'cam3'\]"):
        select_cameras(rig, ["cam0", "x", "y"])


def test_openpose_folders_outnumbering_the_cameras_match_by_name():
    folders = ["cam01_json", "cam02_json", "cam03_json", "cam04_json"]
    assert match_camera_folders(folders, ["cam_04", "cam_02"]) == {"cam_04": "cam04_json", "cam_02": "cam02_json"}
    with pytest.raises(ValueError, match=r"outnumber the cameras .*'cam_07' matches no folder"):
        match_camera_folders(folders, ["cam_02", "cam_07"])
    with pytest.raises(ValueError, match=r"'c1' matches \['c01', 'c1'\]"):
        match_camera_folders(["c1", "c01", "c2"], ["c1"])


def test_openpose_run_with_a_camera_subset_has_only_those_views(tmp_path):
    pose, calib = write_openpose_dataset(tmp_path, num_frames=4, num_views=6)
    pipeline, results = run_and_capture(["--source", f"openpose:{pose}", "--calibration", str(calib), "--no-fit",
                                         "--cameras", "cam4,cam1,cam2"])
    assert pipeline.source.rig.names == ["cam1", "cam2", "cam4"]  # calibration order
    assert len(results) == 4
    for r in results:
        assert sorted(r.frame.views) == ["cam1", "cam2", "cam4"] and all(len(d) == 2 for d in r.frame.views.values())
    assert pipeline.tracker.rig.names == ["cam1", "cam2", "cam4"]


def test_studio_and_recording_sources_drop_the_other_views():
    pipeline, results = run_and_capture(["--source", "studio", "--set", "source.views=4", "--set", "source.frames=2",
                                         "--no-fit", "--cameras", "cam03,cam00"])
    assert pipeline.source.rig.names == ["cam00", "cam03"]
    assert all(sorted(r.frame.views) == ["cam00", "cam03"] for r in results) and len(results) == 2
    config = validate({"source": {"kind": "mcap", "path": str(cached_recording(45)), "cameras": ["cam5", "cam0"]}})
    src = build_source(config)
    assert src.rig.names == ["cam0", "cam5"]
    frame = next(iter(src._frames))
    assert sorted(frame.views) == ["cam0", "cam5"]


def test_fourdassoc_camera_subset(shelf_dir):
    from streamcap.io.fourdassoc import load_fourdassoc_dataset

    rig, frames = load_fourdassoc_dataset(shelf_dir, cameras=["3", "1"])
    assert rig.names == ["1", "3"] and sorted(frames[0].views) == ["1", "3"] and len(frames) == 301
    with pytest.raises(SourceError, match=r"unknown camera '7'; the calibration has \['0', '1', '2', '3', '4'\]"):
        load_fourdassoc_dataset(shelf_dir, cameras=["7"])


def test_pizza_tree_of_five_folders_runs_with_the_three_view_subset():
    root = shared_path("panoptic-pizza1-dev")
    pipeline, results = run_and_capture(["--source", f"openpose:{root / 'openpose'}", "--calibration",
                                         str(root / "calibration" / "Calib.toml"), "--no-fit", "--max-frames", "2",
                                         "--cameras", "00_23,00_06,00_12"])
    assert pipeline.source.rig.names == ["00_06", "00_12", "00_23"]
    assert all(sorted(r.frame.views) == ["00_06", "00_12", "00_23"] for r in results) and len(results) == 2
