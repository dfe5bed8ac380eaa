"""Multi-seed scoring plumbing (navsim_wajepa/scoring/) without the NAVSIM devkit.

NAVSIM's own scoring is exercised end to end only where the devkit is installed (docs/scoring.md);
here: the submission pickles, batching over seeds, resumability, overrides and the no-devkit error.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from types import SimpleNamespace
from typing import Dict, List, Sequence

import numpy as np
import pytest
import torch

from navsim_wajepa import devkit
from navsim_wajepa.devkit import Trajectory, TrajectorySampling
from navsim_wajepa.scoring.cli import (
    parse_score_args,
    parse_seeds,
    score_cli,
)
from navsim_wajepa.scoring.errors import (
    ScoringError,
)
from navsim_wajepa.scoring.identity import (
    check_identity,
    check_scored_tokens,
    run_identity,
    split_token_count,
)
from navsim_wajepa.scoring.navsim_runner import (
    append_failed_rows,
    check_metric_cache,
    die_with_parent,
    metric_cache_tokens,
    scoring_overrides,
    without_failed_tokens_overrides,
)
from navsim_wajepa.scoring.plan import (
    SPLIT_TOKENS_FILE,
    SUBMISSION_FILE,
    execute_plan,
    find_seed_csv,
    plan_seeds,
    seed_dir,
    write_seed_metadata,
    write_summary,
)
from navsim_wajepa.scoring.replay import (
    PrecomputedTrajectoryAgent,
)
from navsim_wajepa.scoring.sampling import (
    SplitFeatureDataset,
    load_partial,
    sample_seed_trajectories,
    save_partial,
    seed_submissions,
)
from navsim_wajepa.scoring.submission import (
    SUBMISSION_KEYS,
    build_submission,
    read_submission,
    write_submission,
)

SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)


class FakeInputLoader:
    """Duck-typed stand-in for NAVSIM's SceneLoader: an 'agent input' per token."""

    def __init__(self, tokens: Sequence[str], broken: Sequence[str] = ()):
        self.inputs = {t: float(i + 1) for i, t in enumerate(tokens)}
        self.broken = set(broken)

    def get_agent_input_from_token(self, token: str) -> float:
        if token in self.broken:
            raise FileNotFoundError(f"missing camera image of {token}")
        return self.inputs[token]


class FakeBuilder:
    def compute_features(self, agent_input: float) -> Dict[str, torch.Tensor]:
        return {"x": torch.full((4,), agent_input), "ego_state": torch.arange(8.0) * agent_input}


class FakeSeededAgent:
    """Exposes sample_trajectories like WAJEPAAgent: a generator per (scene, seed) seeded by the
    seed alone, so a seed's sample must not depend on the batch it is in; records call sizes."""

    def __init__(self):
        self.trajectory_sampling = SAMPLING  # the public attribute WAJEPAAgent has
        self.calls: List[tuple] = []

    def get_feature_builders(self):
        return [FakeBuilder()]

    def sample_trajectories(self, features: Dict[str, torch.Tensor], seeds: Sequence[int]) -> torch.Tensor:
        b = features["x"].shape[0]
        self.calls.append((b, tuple(seeds)))
        out = torch.empty(b, len(seeds), 8, 3)
        for i in range(b):
            for j, seed in enumerate(seeds):
                generator = torch.Generator().manual_seed(int(seed))
                noise = torch.randn(8, 3, generator=generator)
                out[i, j] = noise + features["x"][i, 0] * torch.linspace(0.5, 4.0, 8)[:, None]
        return out


def _tokens(n: int) -> List[str]:
    return [f"{i:016x}" for i in range(n)]


def _poses(seed: int, scale: float = 1.0) -> np.ndarray:
    return (np.random.default_rng(seed).normal(size=(8, 3)) * scale).astype(np.float32)


# ------------------------------------------------------------------------------- submissions


def test_per_seed_submission_pickles_have_navsim_submission_structure(tmp_path):
    tokens = _tokens(5)
    first, second = tokens[:3], ["a" * 17, "b" * 17]
    agent = FakeSeededAgent()
    dataset = SplitFeatureDataset(first + second, FakeInputLoader(first + second), agent.get_feature_builders())
    poses, failures = sample_seed_trajectories(agent, dataset, [0, 3, 7], batch_size=2, progress=False)
    assert failures == {}
    submissions = seed_submissions(poses, [0, 3, 7], first, second, SAMPLING)
    assert sorted(submissions) == [0, 3, 7]
    for seed, submission in submissions.items():
        path = seed_dir(tmp_path, seed) / SUBMISSION_FILE
        write_submission(path, submission)
        with open(path, "rb") as stream:
            loaded = pickle.load(stream)
        assert list(loaded) == list(SUBMISSION_KEYS)
        for key, tokens_of_stage in (("first_stage_predictions", first), ("second_stage_predictions", second)):
            assert isinstance(loaded[key], list) and len(loaded[key]) == 1
            stage = loaded[key][0]
            assert isinstance(stage, dict) and sorted(stage) == sorted(tokens_of_stage)
            for trajectory in stage.values():
                assert isinstance(trajectory, Trajectory)
                assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32
                assert trajectory.trajectory_sampling == SAMPLING
        assert read_submission(path)["team_name"] == "navsim-wajepa"
    # the three seeds really are different samples of the same scene
    a = submissions[0]["first_stage_predictions"][0][first[0]].poses
    b = submissions[3]["first_stage_predictions"][0][first[0]].poses
    assert not np.allclose(a, b)
    assert not list(tmp_path.rglob(".tmp-*"))  # atomic writes leave no temporary file


def test_read_submission_rejects_a_stage_that_is_not_a_one_element_list(tmp_path):
    bad = build_submission({"0" * 16: Trajectory(_poses(0), SAMPLING)}, {})
    bad["second_stage_predictions"] = {}
    path = tmp_path / SUBMISSION_FILE
    path.write_bytes(pickle.dumps(bad))
    with pytest.raises(ScoringError, match="second_stage_predictions.*one-element list"):
        read_submission(path)
    with pytest.raises(ScoringError, match="lacks key"):
        write_submission(path, {"team_name": "x"})


def test_precomputed_agent_serves_the_trajectory_of_the_scenes_initial_token(tmp_path):
    original, synthetic = "0123456789abcdef", "0123456789abcdef1"
    path = tmp_path / SUBMISSION_FILE
    write_submission(path, build_submission({original: Trajectory(_poses(1), SAMPLING)},
                                            {synthetic: Trajectory(_poses(2), SAMPLING)}))
    agent = PrecomputedTrajectoryAgent(SAMPLING, str(path))
    assert agent.requires_scene is True
    assert agent.get_sensor_config() == devkit.SensorConfig.build_no_sensors()
    agent.initialize()
    scene = lambda token: SimpleNamespace(scene_metadata=SimpleNamespace(initial_token=token))  # noqa: E731
    np.testing.assert_array_equal(agent.compute_trajectory(None, scene(original)).poses, _poses(1))
    np.testing.assert_array_equal(agent.compute_trajectory(None, scene(synthetic)).poses, _poses(2))
    with pytest.raises(KeyError, match="fedcba9876543210"):
        agent.compute_trajectory(None, scene("fedcba9876543210"))
    with pytest.raises(ValueError, match="requires_scene"):
        agent.compute_trajectory(None)


# ------------------------------------------------------------------------------- batching


def test_batched_seeds_give_the_same_trajectories_as_seed_by_seed_and_scene_by_scene():
    tokens = _tokens(7)
    seeds = [0, 1, 2, 5, 9]
    agent = FakeSeededAgent()
    dataset = SplitFeatureDataset(tokens, FakeInputLoader(tokens), agent.get_feature_builders())
    batched, _ = sample_seed_trajectories(agent, dataset, seeds, batch_size=3, progress=False)
    # all seeds in one call per batch of scenes: ceil(7 / 3) = 3 calls of sizes 3, 3, 1
    assert agent.calls == [(3, tuple(seeds)), (3, tuple(seeds)), (1, tuple(seeds))]
    for j, seed in enumerate(seeds):
        alone, _ = sample_seed_trajectories(FakeSeededAgent(), dataset, [seed], batch_size=1, progress=False)
        for token in tokens:
            assert batched[token].shape == (len(seeds), 8, 3)
            np.testing.assert_array_equal(batched[token][j], alone[token][0])
    # each token got its own scene's poses (no shuffling across the batch)
    assert not np.allclose(batched[tokens[0]], batched[tokens[1]])


def test_failing_token_is_left_out_and_reported_and_done_tokens_are_not_recomputed():
    tokens = _tokens(5)
    agent = FakeSeededAgent()
    dataset = SplitFeatureDataset(tokens, FakeInputLoader(tokens, broken=[tokens[2]]), agent.get_feature_builders())
    done = {tokens[0]: np.zeros((2, 8, 3), np.float32)}
    poses, failures = sample_seed_trajectories(agent, dataset, [4, 6], batch_size=2, progress=False, done=done)
    assert sorted(poses) == sorted(set(tokens) - {tokens[2]})
    assert list(failures) == [tokens[2]] and "missing camera image" in failures[tokens[2]]
    np.testing.assert_array_equal(poses[tokens[0]], 0.0)  # kept from `done`, not resampled
    assert sum(b for b, _ in agent.calls) == 3  # tokens 1, 3, 4 only
    with pytest.raises(ScoringError, match="cannot build"):
        sample_seed_trajectories(FakeSeededAgent(), dataset, [4], batch_size=2, progress=False, fail_fast=True)


def test_wrong_output_shape_of_the_agent_is_an_error_naming_the_expected_shape():
    class BadAgent(FakeSeededAgent):
        def sample_trajectories(self, features, seeds):
            return torch.zeros(features["x"].shape[0], 8, 3)

    tokens = _tokens(2)
    dataset = SplitFeatureDataset(tokens, FakeInputLoader(tokens), [FakeBuilder()])
    with pytest.raises(ScoringError, match=r"\[B, S, num_poses, 3\] = \(2, 1, 8, 3\)"):
        sample_seed_trajectories(BadAgent(), dataset, [0], batch_size=2, progress=False)


def test_partial_trajectories_resume_only_for_the_same_seeds(tmp_path):
    path = tmp_path / "trajectories.partial.pkl"
    tokens = _tokens(3)
    save_partial(path, [0, 1], {tokens[0]: np.ones((2, 8, 3), np.float32)})
    assert sorted(load_partial(path, [0, 1], tokens)) == [tokens[0]]
    assert load_partial(path, [0, 2], tokens) == {}
    assert load_partial(path, [0, 1], tokens[1:]) == {}


# ------------------------------------------------------------------------------- resumability


ONE_STAGE_COLUMNS = [
    "no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
    "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
    "history_comfort", "two_frame_extended_comfort",
]


def _write_one_stage_csv(path: Path, tokens: Sequence[str], score: float) -> Path:
    """A CSV in the format of NAVSIM's run_pdm_score_one_stage.py (leading index column)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ",token,valid," + ",".join(ONE_STAGE_COLUMNS) + ",score"
    rows = [f"{i},{t},True," + ",".join(["1.0"] * 9) + f",{score}" for i, t in enumerate(tokens)]
    rows.append(f"{len(tokens)},average_all_frames,True," + ",".join(["1.0"] * 9) + f",{score}")
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def test_a_seed_with_a_csv_is_not_scored_again_and_one_with_a_pickle_is_not_resampled(tmp_path):
    tokens = _tokens(3)
    _write_one_stage_csv(seed_dir(tmp_path, 0) / "2025.01.01.00.00.00.csv", tokens, 0.8)
    write_submission(seed_dir(tmp_path, 1) / SUBMISSION_FILE, build_submission({}, {}))
    plan = plan_seeds(tmp_path, [0, 1, 2])
    assert plan.need_trajectories == [2]
    assert plan.need_scoring == [1, 2]

    sampled: List[List[int]] = []
    scored: List[int] = []

    def compute(seeds: List[int]) -> None:
        sampled.append(seeds)
        for seed in seeds:
            write_submission(seed_dir(tmp_path, seed) / SUBMISSION_FILE, build_submission({}, {}))

    def score(seed: int, output_dir: Path, filter_off: bool) -> Path:
        scored.append(seed)
        assert (seed_dir(tmp_path, seed) / SUBMISSION_FILE).is_file()
        csv = _write_one_stage_csv(output_dir / "2025.01.02.00.00.00.csv", tokens, 0.7 + 0.01 * seed)
        write_seed_metadata(csv, {"split": "navtest", "human_penalty_filter": True, "epdms_variant": "EPDMS", "seed": seed})
        return csv

    main_csvs, off_csvs = execute_plan(tmp_path, plan, compute, score)
    assert sampled == [[2]] and scored == [1, 2] and off_csvs == []
    assert [p.parent.name for p in main_csvs] == ["seed_0", "seed_1", "seed_2"]
    # a second run finds everything done and does nothing
    again = plan_seeds(tmp_path, [0, 1, 2])
    assert again.need_trajectories == [] and again.need_scoring == []
    markdown = write_summary(tmp_path, main_csvs)
    assert "Mean" in markdown and "Number of seeds | 3" in markdown
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["metrics"]["EPDMS"]["n"] == 3
    assert summary["metrics"]["EPDMS"]["mean"] == pytest.approx(100 * (0.8 + 0.71 + 0.72) / 3)


def test_a_csv_cut_short_does_not_count_as_scored_and_is_scored_again(tmp_path):
    tokens = _tokens(4)
    csv = _write_one_stage_csv(seed_dir(tmp_path, 0) / "2025.01.01.00.00.00.csv", tokens, 0.8)
    write_submission(seed_dir(tmp_path, 0) / SUBMISSION_FILE, build_submission({}, {}))
    text = csv.read_text()
    csv.write_text(text[: len(text) // 2])  # NAVSIM killed while writing: no summary row
    plan = plan_seeds(tmp_path, [0])
    assert plan.need_scoring == [0] and plan.need_trajectories == []
    assert not csv.exists() and csv.with_name(csv.name + ".incomplete").is_file()


def test_the_same_seed_twice_is_an_error_naming_both_files(tmp_path):
    from navsim_wajepa.scoring.score_csv import ScoreCSVError, summarize_score_csvs

    tokens = _tokens(3)
    a = _write_one_stage_csv(tmp_path / "seed_1" / "a.csv", tokens, 0.8)
    b = _write_one_stage_csv(tmp_path / "seed_1" / "b.csv", tokens, 0.7)
    c = _write_one_stage_csv(tmp_path / "seed_2" / "c.csv", tokens, 0.75)
    with pytest.raises(ScoreCSVError, match="the same score CSV is given twice"):
        summarize_score_csvs([str(a), str(a)])
    for path, seed in ((a, 1), (b, 1), (c, 2)):
        write_seed_metadata(path, {"seed": seed})
    with pytest.raises(ScoreCSVError, match=r"seed 1 is given twice: .*a\.csv and .*b\.csv"):
        summarize_score_csvs([str(a), str(b), str(c)])
    assert summarize_score_csvs([str(a), str(c)]).stats_by_metric["EPDMS"].n == 2


def _identity(tmp_path, checkpoint_bytes: bytes, **agent):
    from omegaconf import OmegaConf

    checkpoint = tmp_path / "agent.ckpt"
    checkpoint.write_bytes(checkpoint_bytes)
    cfg = OmegaConf.create({"agent": {"checkpoint_path": str(checkpoint), "config": dict(agent)}})
    return run_identity(cfg, ["train_test_split=navtest"], "navtest", "one-stage", None, "359c7f7")


def test_results_of_another_checkpoint_are_an_error_naming_what_changed_unless_overwrite_or_resume(tmp_path):
    out = tmp_path / "score"
    out.mkdir()
    first = _identity(tmp_path, b"weights v1", num_sampling_steps=4)
    assert check_identity(out, first, overwrite=False, resume=False) == []
    _write_one_stage_csv(seed_dir(out, 0) / "2025.01.01.00.00.00.csv", _tokens(2), 0.8)
    assert check_identity(out, first, overwrite=False, resume=False) == []  # same run: resumes
    retrained = _identity(tmp_path, b"weights v2", num_sampling_steps=4)  # same path, new content
    with pytest.raises(ScoringError, match="checkpoint:.*--overwrite.*--resume"):
        check_identity(out, retrained, overwrite=False, resume=False)
    other_config = _identity(tmp_path, b"weights v1", num_sampling_steps=8)
    with pytest.raises(ScoringError, match="agent:"):
        check_identity(out, other_config, overwrite=False, resume=False)
    kept = check_identity(out, retrained, overwrite=False, resume=True)
    assert kept and kept[0].startswith("checkpoint") and seed_dir(out, 0).is_dir()
    assert check_identity(out, first, overwrite=True, resume=False) == [] and not seed_dir(out, 0).exists()


def test_a_metric_cache_missing_tokens_is_an_error_and_the_summary_counts_the_scored_tokens(tmp_path):
    tokens = _tokens(11)
    (tmp_path / SPLIT_TOKENS_FILE).write_text(json.dumps({"split": "navtest", "stage_one": tokens, "stage_two": []}))
    csv = _write_one_stage_csv(seed_dir(tmp_path, 0) / "2025.01.01.00.00.00.csv", tokens[:6], 0.5)
    with pytest.raises(ScoringError, match="scored 6 of the split's 11 tokens.*--allow-missing-tokens"):
        check_scored_tokens(tmp_path, [csv], allow_missing=False)
    assert check_scored_tokens(tmp_path, [csv], allow_missing=True) == 11
    write_seed_metadata(csv, {"seed": 0, "split_tokens": split_token_count(tmp_path)})
    assert "6 scored tokens of the split's 11" in write_summary(tmp_path, [csv])


def test_tokens_that_failed_to_load_are_left_out_of_navsims_run_and_recorded_as_invalid(tmp_path):
    from omegaconf import OmegaConf

    from navsim_wajepa.scoring.score_csv import read_score_csv

    tokens = _tokens(5)
    (tmp_path / SPLIT_TOKENS_FILE).write_text(json.dumps({"split": "navtest", "stage_one": tokens, "stage_two": []}))
    cfg = OmegaConf.create({"train_test_split": {"data_split": "test", "scene_filter": {
        "_target_": "navsim.common.dataclasses.SceneFilter", "tokens": None, "log_names": ["log_a"]}}})
    user = ["train_test_split=navtest", "hydra.searchpath=[pkg://navsim.planning.script.config.common,file:///my/configs]",
            "metric_cache_path=/cache"]
    overrides = without_failed_tokens_overrides(cfg, user, tmp_path, failed=[tokens[1]])
    assert "metric_cache_path=/cache" in overrides and "train_test_split=wajepa_scored_navtest" in overrides
    searchpath = next(o for o in overrides if o.startswith("hydra.searchpath="))
    assert "file:///my/configs" in searchpath and f"file://{(tmp_path / 'navsim_config').resolve()}" in searchpath
    written = OmegaConf.load(tmp_path / "navsim_config" / "train_test_split" / "wajepa_scored_navtest.yaml")
    assert list(written.scene_filter.tokens) == [t for t in tokens if t != tokens[1]]
    assert written.scene_filter.log_names == ["log_a"] and written.data_split == "test"
    # NAVSIM scored the other four; the failed one is added back as an invalid row
    csv = _write_one_stage_csv(seed_dir(tmp_path, 0) / "2025.01.01.00.00.00.csv", [t for t in tokens if t != tokens[1]], 0.8)
    assert append_failed_rows(csv, [tokens[1]]) == 1
    scored = read_score_csv(str(csv))
    assert scored.tokens == set(tokens) and scored.num_failed == 1 and scored.values["score"] == pytest.approx(0.8)
    assert append_failed_rows(csv, [tokens[1]]) == 0  # idempotent


def test_a_metric_cache_of_another_split_is_named_as_such(tmp_path):
    cache = tmp_path / "cache"
    (cache / "metadata").mkdir(parents=True)
    (cache / "metadata" / "cache.csv").write_text("file_name\n" + "".join(
        f"{cache}/log_x/unknown/{t}/metric_cache.pkl\n" for t in _tokens(3)))
    for t in _tokens(3):
        (cache / "log_x" / "unknown" / t).mkdir(parents=True)
        (cache / "log_x" / "unknown" / t / "metric_cache.pkl").write_bytes(b"scene")
    assert metric_cache_tokens(str(cache)) == set(_tokens(3))
    with pytest.raises(ScoringError, match="none of them among split navtest's 2: it was built for another split"):
        check_metric_cache(str(cache), "navtest", ["ffffffffffffffff", "eeeeeeeeeeeeeeee"])
    check_metric_cache(str(cache), "navtest", _tokens(2))  # overlapping: fine


def test_a_metric_cache_listing_files_relative_to_another_folder_is_named_before_navsim_scores(tmp_path, monkeypatch):
    """NAVSIM opens each scene's metric file by the path its metadata CSV lists: a cache built with a relative path
    from another folder would fail every scene, so ``wajepa score`` names the cache and the first file instead."""
    (tmp_path / "exp" / "cache" / "metadata").mkdir(parents=True)
    scene = tmp_path / "exp" / "cache" / "log_x" / "unknown" / _tokens(1)[0]
    scene.mkdir(parents=True)
    (scene / "metric_cache.pkl").write_bytes(b"scene")
    (tmp_path / "exp" / "cache" / "metadata" / "cache.csv").write_text(
        f"file_name\ncache/log_x/unknown/{_tokens(1)[0]}/metric_cache.pkl\n")  # built from exp/ with a relative path
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ScoringError, match=r"1 of the 1 scene files .* cannot be opened from .*the first: 'cache/log_x"):
        check_metric_cache(str(tmp_path / "exp" / "cache"))
    monkeypatch.chdir(tmp_path / "exp")  # from the folder it was built from it opens
    check_metric_cache(str(tmp_path / "exp" / "cache"))


def test_seed_ranges_written_high_to_low_are_named_empty():
    import argparse

    with pytest.raises(argparse.ArgumentTypeError, match="the range '3-1' is empty"):
        parse_seeds("3-1")
    assert parse_seeds("0-2,5") == [0, 1, 2, 5]


def test_navsim_child_is_asked_to_die_with_its_parent(tmp_path):
    import subprocess
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux-only")
    # a child that prints its parent-death signal (prctl PR_GET_PDEATHSIG = 2)
    probe = ("import ctypes,signal;v=ctypes.c_int();ctypes.CDLL(None).prctl(2,ctypes.byref(v),0,0,0);"
             "print(v.value)")
    out = subprocess.run([sys.executable, "-c", probe], preexec_fn=die_with_parent,
                         capture_output=True, text=True, check=True).stdout
    import signal

    assert int(out) == int(signal.SIGTERM)


def test_filter_off_runs_are_planned_separately_and_reuse_the_pickle(tmp_path):
    tokens = _tokens(2)
    _write_one_stage_csv(seed_dir(tmp_path, 0) / "2025.01.01.00.00.00.csv", tokens, 0.8)
    write_submission(seed_dir(tmp_path, 0) / SUBMISSION_FILE, build_submission({}, {}))
    plan = plan_seeds(tmp_path, [0], with_filter_off=True)
    assert plan.need_trajectories == [] and plan.need_scoring == [] and plan.need_scoring_filter_off == [0]


def test_find_seed_csv_ignores_nested_folders_and_picks_the_newest(tmp_path):
    directory = seed_dir(tmp_path, 3)
    assert find_seed_csv(directory) is None
    _write_one_stage_csv(directory / "filter_off" / "2025.01.01.00.00.00.csv", _tokens(1), 0.5)
    assert find_seed_csv(directory) is None
    old = _write_one_stage_csv(directory / "2025.01.01.00.00.00.csv", _tokens(1), 0.5)
    new = _write_one_stage_csv(directory / "2025.01.01.00.00.09.csv", _tokens(1), 0.5)
    import os

    os.utime(old, (1, 1))
    assert find_seed_csv(directory) == new


# ------------------------------------------------------------------------------- overrides / CLI


def test_scoring_overrides_drop_the_users_agent_and_serve_the_seeds_pickle(tmp_path):
    user = [
        "train_test_split=navhard_two_stage", "agent=wa_jepa_agent", "agent.checkpoint_path=/ckpt/a.ckpt",
        "+agent.config.seed=3", "worker=single_machine_thread_pool", "metric_cache_path=/cache",
        "synthetic_scenes_path=/data/navhard_two_stage/synthetic_scene_pickles",
    ]
    overrides = scoring_overrides(user, tmp_path / "seed_4" / SUBMISSION_FILE, tmp_path / "seed_4")
    assert not any("wa_jepa_agent" in o or "checkpoint_path" in o or "config.seed" in o for o in overrides)
    for kept in ("train_test_split=navhard_two_stage", "worker=single_machine_thread_pool", "metric_cache_path=/cache"):
        assert kept in overrides
    assert "agent._target_=navsim_wajepa.scoring.replay.PrecomputedTrajectoryAgent" in overrides
    assert f"+agent.submission_path='{(tmp_path / 'seed_4' / SUBMISSION_FILE).resolve()}'" in overrides
    assert f"output_dir='{(tmp_path / 'seed_4').resolve()}'" in overrides
    assert "experiment_name=wajepa_multiseed" in overrides
    off = scoring_overrides(user + ["experiment_name=mine", "output_dir=/elsewhere", "scorer.config.human_penalty_filter=true"],
                            tmp_path / "p.pkl", tmp_path, filter_off=True)
    assert "scorer.config.human_penalty_filter=false" in off and "experiment_name=wajepa_multiseed" not in off
    assert "output_dir=/elsewhere" not in off and "scorer.config.human_penalty_filter=true" not in off


def test_without_the_devkit_score_fails_with_install_instructions(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(devkit, "HAVE_NAVSIM", False)
    code = score_cli(["--out", str(tmp_path / "out"), "train_test_split=navtest", "agent=wa_jepa_agent"])
    err = capsys.readouterr().err
    assert code == 2
    assert "NAVSIM devkit" in err and "autonomousvision/navsim" in err and "nuplan-devkit" in err
    assert "README" in err and "not" in err and "PyPI" in err
    assert not (tmp_path / "out").exists()  # nothing was started


def test_an_unquoted_lightning_checkpoint_name_is_refused_with_the_quoted_override_to_write(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_score_args(["--out", str(tmp_path), "agent.checkpoint_path=/runs/epoch=3-step=40.ckpt"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "agent.checkpoint_path='/runs/epoch=3-step=40.ckpt'" in err
    _, overrides = parse_score_args(["--out", str(tmp_path), "agent.checkpoint_path='/runs/epoch=3-step=40.ckpt'"])
    assert overrides == ["agent.checkpoint_path='/runs/epoch=3-step=40.ckpt'"]


def test_cli_rejects_arguments_that_are_neither_options_nor_overrides(tmp_path):
    with pytest.raises(SystemExit):
        parse_score_args(["--out", str(tmp_path), "navtest"])
    args, overrides = parse_score_args(["--out", str(tmp_path), "--seeds", "0-2,7", "train_test_split=navtest"])
    assert args.seeds == [0, 1, 2, 7] and overrides == ["train_test_split=navtest"]
    with pytest.raises(SystemExit):
        parse_score_args(["--out", str(tmp_path), "--seeds", "1,1"])


def test_cli_options_become_typed_options_for_the_library(tmp_path):
    from navsim_wajepa.scoring.cli import ScoreOptions

    args, _ = parse_score_args(["--out", str(tmp_path), "--seeds", "3,4", "--batch-size", "2", "--device", "cpu",
                                "--loader-workers", "0", "--no-progress", "--team-name", "t", "--resume",
                                "train_test_split=navtest"])
    options = ScoreOptions.from_args(args)
    assert options.out == tmp_path and options.seeds == [3, 4] and options.resume and not options.overwrite
    sampling = options.sampling
    assert (sampling.batch_size, sampling.device, sampling.loader_workers, sampling.progress) == (2, "cpu", 0, False)
    assert sampling.team.team_name == "t" and sampling.save_every == 25


def test_real_tiny_agent_batched_seeds_match_seed_by_seed_through_the_sampling_pass():
    from navsim_wajepa.agent.agent import WAJEPAAgent
    from navsim_wajepa.agent.config import tiny_agent_config

    config = tiny_agent_config()
    torch.manual_seed(0)
    agent = WAJEPAAgent(SAMPLING, config).eval()
    with torch.no_grad():  # untrained zero-initialised outputs would make every seed identical
        for parameter in agent.model.predictor.parameters():
            parameter.normal_(0.0, 0.05)

    class RandomSceneBuilder:
        def compute_features(self, agent_input: float) -> Dict[str, torch.Tensor]:
            generator = torch.Generator().manual_seed(int(agent_input))
            return {
                "cameras": torch.randint(0, 255, (4, 4, 3, *config.image_size), dtype=torch.uint8, generator=generator),
                "ego_state": torch.randn(8, generator=generator),
                "history_actions": torch.randn(4, 3, generator=generator),
            }

    tokens = _tokens(3)
    dataset = SplitFeatureDataset(tokens, FakeInputLoader(tokens), [RandomSceneBuilder()])
    seeds = [0, 4, 9]
    batched, _ = sample_seed_trajectories(agent, dataset, seeds, batch_size=2, progress=False)
    for j, seed in enumerate(seeds):
        alone, _ = sample_seed_trajectories(agent, dataset, [seed], batch_size=1, progress=False)
        for token in tokens:
            np.testing.assert_allclose(batched[token][j], alone[token][0], atol=1e-4)
    assert np.abs(batched[tokens[0]][0] - batched[tokens[0]][1]).max() > 1e-2  # seeds differ
