"""``wajepa closed-loop run|serve`` on bad input, on an output folder that names an input, on a client that
crashes, and on a run that is killed and run again."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from navsim_wajepa.closed_loop.drive import PlannerSpec, closed_loop_cli, run_closed_loop
from navsim_wajepa.closed_loop.world_sim import split_episodes
from tests._closed_loop_world import PEDESTRIAN, log_name, write_closed_loop_world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_closed_loop_world(tmp_path_factory.mktemp("closed_loop_world"))


@pytest.mark.parametrize("args, message", [
    (["--world", "{tmp}/nowhere", "--split", "cl_a"], "no world split 'cl_a'"),
    (["--world", "{world}", "--split", "nope"], "no world split 'nope'"),
    (["--world", "{world}", "--split", "cl_a", "--planners", "expert,magic"], "unknown planner 'magic'"),
    (["--world", "{world}", "--split", "cl_a", "--planners", ""], "name at least one planner"),
    (["--world", "{world}", "--split", "cl_a", "--episodes", "0"], "--episodes must be positive"),
    (["--world", "{world}", "--split", "cl_a", "--window-s", "0.5"], "window_s must be at least"),
    (["--study", "{tmp}", "--planners", "study"], "no results.json"),
    (["--planners", "expert"], "give --world and --split"),
    (["--world", "{world}", "--split", "cl_a", "--jobs", "0"], "--jobs and --threads must be positive"),
    (["--world", "{world}", "--split", "cl_a", "--out", "{world}"], "is one of this command's inputs"),
])
def test_bad_input_is_refused_naming_the_option(world, tmp_path, capsys, args, message):
    argv = ["run"] + [a.format(world=world, tmp=tmp_path) for a in args]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    assert closed_loop_cli(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "closed_loop.json").exists()


def test_serve_refuses_a_log_of_another_split_and_an_unknown_subcommand(world, tmp_path, capsys):
    assert closed_loop_cli(["serve", str(tmp_path / "ep"), "--world", str(world), "--split", "cl_b",
                            "--log", log_name(PEDESTRIAN)]) == 2
    assert "not a log of split 'cl_b'" in capsys.readouterr().err
    assert closed_loop_cli(["fly"]) == 2 and "usage: wajepa closed-loop" in capsys.readouterr().err


def test_a_client_that_cannot_start_costs_its_episode_which_is_recorded_and_counted_as_zero(world, tmp_path):
    episodes = [e for e in split_episodes(world, "cl_a", 8.0) if e.log_name == log_name(PEDESTRIAN)]
    broken = PlannerSpec("broken", 0, "client", str(tmp_path / "missing.ckpt"))
    summary = run_closed_loop(tmp_path / "out", world, "cl_a", [PlannerSpec("cv", kind="cv"), broken], episodes,
                              progress=False, image_size=(36, 64))
    run = summary["runs"]["broken-seed0"]
    assert run["failed"] == [episodes[0].name] and run["groups"]["all"]["hdscore"] == 0.0
    folder = tmp_path / "out" / "results" / "synthetic_broken-seed0" / episodes[0].name
    record = json.loads((folder / "episode.json").read_text())
    assert record["status"] == "failed" and "None" in record["failure"] and not (folder / "eval.json").exists()
    assert "missing.ckpt" in (folder / "wajepa_client_errors.log").read_text()
    assert "1 without eval.json (counted as 0)" in (tmp_path / "out" / "closed_loop.md").read_text()
    assert summary["runs"]["cv"]["groups"]["all"]["hdscore"] > 0.0


def test_quick_runs_two_episodes_spread_over_the_split(world, tmp_path, capsys):
    out = tmp_path / "quick"
    assert closed_loop_cli(["run", "--world", str(world), "--split", "cl_a", "--planners", "expert,cv", "--quick",
                            "--window-s", "4", "--pictures", "", "--no-progress", "--out", str(out)]) == 0
    summary = json.loads((out / "closed_loop.json").read_text())
    episodes = split_episodes(world, "cl_a", 4.0)
    assert summary["episodes"] == 2 and summary["wall_s"]["episodes_run"] == 4
    names = {p.parent.name for p in out.glob("results/synthetic_cv/*/episode.json")}
    assert names == {episodes[0].name, episodes[-1].name}  # the first and the last window of the split
    assert "2 episodes" in capsys.readouterr().out


def test_quick_keeps_every_planner_and_only_its_first_training_seed():
    from navsim_wajepa.closed_loop.drive import first_seeds

    specs = [PlannerSpec("expert", kind="expert"), PlannerSpec("wajepa", 1), PlannerSpec("wajepa", 0),
             PlannerSpec("blind", 2), PlannerSpec("cv", kind="cv")]
    assert [p.label for p in first_seeds(specs)] == ["expert", "wajepa-seed1", "blind-seed2", "cv"]


def test_a_callers_wajepa_variables_never_reach_the_launched_client(monkeypatch):
    from navsim_wajepa.closed_loop.drive import client_env

    for name, value in (("WAJEPA_SEED", "7"), ("WAJEPA_CHECKPOINT", "/theirs.ckpt"), ("WAJEPA_COMMAND", "straight"),
                        ("WAJEPA_CONFIG_DIR", "/their_configs"), ("UNRELATED", "kept")):
        monkeypatch.setenv(name, value)
    env = client_env(PlannerSpec("cv", agent_config="constant_velocity_agent"), threads=1)
    assert not {"WAJEPA_SEED", "WAJEPA_CHECKPOINT", "WAJEPA_COMMAND", "WAJEPA_CONFIG_DIR"} & set(env)
    assert env["UNRELATED"] == "kept" and env["WAJEPA_AGENT_CONFIG"] == "constant_velocity_agent"
    mine = client_env(PlannerSpec("w", checkpoint="/mine.ckpt", config_dir="/mine"), threads=2)
    assert (mine["WAJEPA_CHECKPOINT"], mine["WAJEPA_CONFIG_DIR"], mine["OMP_NUM_THREADS"]) == ("/mine.ckpt", "/mine", "2")


def test_a_killed_run_resumes_without_redoing_the_episodes_it_finished(world, tmp_path):
    argv = [sys.executable, "-c", "import sys; from navsim_wajepa.closed_loop.drive import closed_loop_cli; "
            "sys.exit(closed_loop_cli())", "run", "--world", str(world), "--split", "cl_a", "--planners", "expert,cv",
            "--window-s", "8", "--no-progress"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    whole = subprocess.run(argv + ["--out", str(tmp_path / "whole")], env=env, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-2000:]
    out = tmp_path / "killed"
    process = subprocess.Popen(argv + ["--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not list(out.glob("results/*/*/episode.json")) and time.time() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()
    finished = {p: p.stat().st_mtime_ns for p in out.glob("results/*/*/episode.json")}
    assert finished and not (out / "closed_loop.json").exists()
    # the rerun in two worker processes: the same tables as one process gave
    again = subprocess.run(argv + ["--out", str(out), "--jobs", "2"], env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert all(p.stat().st_mtime_ns == t for p, t in finished.items())  # not run again
    resumed, reference = (json.loads((d / "closed_loop.json").read_text()) for d in (out, tmp_path / "whole"))
    assert resumed["runs"] == reference["runs"]
    assert resumed["wall_s"]["episodes_run"] == 4 - len(finished)
