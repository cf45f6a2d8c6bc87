"""The typed pipeline configuration: TOML files, --set and command-line flags go through one model;
unknown keys name the closest valid key, wrong types name the expected type."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch

from conftest import ring_rig
from streamcap.cli import config_for_run, main
from streamcap.engine.config import ConfigError, PipelineConfig, apply_set, load_pipeline, validate
from streamcap.engine.stages import create_fitter, create_tracker
from streamcap.frames import MultiViewFrame

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("assignment, message", [
    ("fit.solvr=paper", r"--set fit.solvr=paper: unknown key 'fit.solvr' in \[fit\]; did you mean 'fit.solver'\?"),
    ("source.nosuchkey=1", r"unknown key 'source.nosuchkey' in \[source\]; valid keys: kind, cameras, path"),
    ("sinks.mcap.pth=/tmp/x.mcap", r"unknown key 'sinks.mcap.pth' in \[sinks.mcap\]; did you mean 'sinks.mcap.path'\?"),
    ("tracking.association.matchng=reference", r"did you mean 'tracking.association.matching'\?"),
    ("sink.mcap.path=x", r"unknown key 'sink' in the top level; did you mean 'sinks'\?"),
    ("fit.solver=papr", r"fit.solver: expected one of 'streaming', 'paper' \(did you mean 'paper'\?\), got 'papr'"),
    ("source.frames=1.5", r"source.frames: expected an integer, got 1.5 \(float\)"),
    ("source.fps=fast", r"source.fps: expected a number, got 'fast' \(str\)"),
    ("fit.enabled=1", r"fit.enabled: expected true or false, got 1 \(int\)"),
    ("fit.priors.betas=[1]", r"fit.priors.betas: expected a number"),
    ("sinks.mcap=x", r"sinks.mcap: expected a table of McapSinkConfig options"),
    ("source.scene.x=1", r"source.scene: expected a string"),
])
def test_set_rejects_unknown_keys_and_wrong_types(assignment, message):
    with pytest.raises(ConfigError, match=message):
        apply_set(PipelineConfig(), assignment)


def test_a_typo_in_a_toml_table_names_the_file_and_the_closest_key(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[fit]\nsolvr = "paper"\n')
    with pytest.raises(ConfigError, match=rf"{toml}: unknown key 'fit.solvr' in \[fit\]; did you mean 'fit.solver'\?"):
        load_pipeline(toml)
    toml.write_text('[tracking]\nmin_views = "3"\n')
    with pytest.raises(ConfigError, match=rf"{toml}: tracking.min_views: expected an integer, got '3'"):
        load_pipeline(toml)


def test_a_mistyped_sink_path_fails_the_command_before_anything_is_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--no-zenoh", "--quiet", "--frames", "2", "--set", "sinks.mcap.pth=/tmp/x.mcap"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did you mean 'sinks.mcap.path'?" in err[0], err
    assert not (tmp_path / "out").exists()


def test_tracker_and_fitter_options_are_part_of_the_model(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[tracking]\nmin_views = 3\n[tracking.association]\nmatching = "reference"\n'
                    '[fit]\nsolver = "paper"\nlbfgs_iterations = 7\n[fit.priors]\nbetas = 0.5\n')
    c = config_for_run([str(toml), "--set", "fit.iterations=1", "--set", "fit.stages=[[[1, 0, 0], 10, 10]]"])
    tracker = create_tracker(ring_rig(3), c.tracking)
    assert tracker.config.min_views == 3 and tracker.config.association.matching == "reference"
    fitter, note = create_fitter(c.fit)
    assert fitter.config.solver == "paper" and fitter.config.lbfgs_iterations == 7 and fitter.config.iterations == 1
    assert fitter.config.priors.betas == 0.5 and fitter.config.priors.hands == PipelineConfig().fit.priors.hands
    assert fitter.config.stages == (((1, 0, 0), 10, 10),) and "paper solver" in note


def test_set_of_one_video_keeps_the_others(tmp_path):
    c = config_for_run([str(REPO / "pipelines" / "openpose.toml"), "--set", "source.videos.cam_02=/x/two.mp4"])
    assert c.source.videos["cam_02"] == "/x/two.mp4" and c.source.videos["cam_01"].endswith("cam01.mp4")
    assert len(c.source.videos) == 4


def test_flags_win_over_the_file_and_set_wins_over_flags(tmp_path):
    c = config_for_run([str(REPO / "pipelines" / "demo.toml"), "--mcap", str(tmp_path / "a.mcap"), "--solver", "paper",
                        "--set", f"sinks.mcap.path={tmp_path / 'b.mcap'}"])
    assert c.sinks.mcap.path == str(tmp_path / "b.mcap") and c.fit.solver == "paper" and c.session.id == "demo"


@pytest.mark.parametrize("toml", sorted((REPO / "pipelines").glob("*.toml")), ids=lambda p: p.stem)
def test_every_pipeline_file_loads_and_round_trips_through_a_dict(toml):
    c = load_pipeline(toml)
    assert validate(c.to_dict(), str(toml)) == c


def test_fit_threads_are_set_where_the_fit_runs_and_checked():
    with pytest.raises(ConfigError, match=r"fit.threads: expected a number >= 0, got -1"):
        validate(apply_set(PipelineConfig(), "fit.threads=-1"))
    fitter, _ = create_fitter(apply_set(PipelineConfig(), "fit.threads=1").fit, rig=ring_rig(3))
    assert fitter.threads == 1

    def fit_in_a_fresh_thread():  # like the pipeline's fit worker, started after the fitter was built
        torch.set_num_threads(2)  # what torch picks on two cores
        fitter.fit([], MultiViewFrame(index=0, timestamp_ns=0, views={}))
        return torch.get_num_threads()

    with ThreadPoolExecutor(max_workers=1) as worker:
        assert worker.submit(fit_in_a_fresh_thread).result() == 1
