"""``wajepa study``: the protocol runs end to end, and its aggregation and goal verdicts are right."""

from __future__ import annotations

import json

import numpy as np
import pytest

from navsim_wajepa.study.metrics import (
    goal_checks,
    group_masks,
    group_values,
    intervals_separate,
    over_training_seeds,
)
from navsim_wajepa.study.protocol import PLANNER_KEYS, StudySettings, planner


def test_group_values_average_scenes_of_a_group_then_sampling_seeds():
    tags = ["free", "red_light", "red_light", "turn"]
    masks = group_masks(tags)
    assert masks["vision"].tolist() == [False, True, True, False]
    ade = np.array([[1.0, 2.0, 4.0, 8.0], [3.0, 4.0, 6.0, 8.0]])  # 2 sampling seeds x 4 scenes
    values = group_values({"ade": ade}, masks)
    assert values["red_light"]["ade"] == pytest.approx(4.0)  # (3 + 5) / 2
    assert values["all"]["ade"] == pytest.approx((3.75 + 5.25) / 2)
    assert values["pedestrian"]["ade"] is None  # no scene of that tag


def test_statistics_over_training_seeds_and_the_interval_test():
    runs = [{"vision": {"ade": v}} for v in (1.0, 1.2, 1.1)]
    stats = over_training_seeds(runs)["vision"]["ade"]
    assert stats["n"] == 3 and stats["mean"] == pytest.approx(1.1)
    assert stats["ci95_low"] < 1.1 < stats["ci95_high"]
    far = over_training_seeds([{"vision": {"ade": v}} for v in (2.0, 2.1, 2.2)])["vision"]["ade"]
    assert intervals_separate(stats, far) and not intervals_separate(far, stats)
    near = over_training_seeds([{"vision": {"ade": v}} for v in (1.15, 1.25, 1.2)])["vision"]["ade"]
    assert not intervals_separate(stats, near)  # lower mean, overlapping intervals: not separated
    single = over_training_seeds([{"vision": {"ade": 3.0}}])["vision"]["ade"]  # a deterministic planner
    assert single["n"] == 1 and intervals_separate(stats, single)


def test_goal_checks_name_what_they_compare_and_say_so_when_a_goal_is_missed():
    def s(mean, spread=0.01, n=3):
        return {"mean": mean, "ci95_low": mean - spread, "ci95_high": mean + spread, "n": n}

    summary = {
        "wajepa": {"vision": {"ade": s(1.0), "collision_rate": s(0.10)}, "free": {"ade": s(0.9)}, "all": {"ade": s(1.0)}},
        "blind": {"vision": {"ade": s(1.5), "collision_rate": s(0.05)}, "all": {"ade": s(1.2)}},
        "ego_mlp": {"vision": {"ade": s(1.4), "collision_rate": s(0.2)}, "free": {"ade": s(0.7)}},
        "regression": {"all": {"ade": s(0.95)}},
    }
    checks = {c["goal"]: c["met"] for c in goal_checks(summary)}
    assert checks["vision scenes: WA-JEPA ade below blind's, 95% intervals apart"] is True
    assert checks["vision scenes: WA-JEPA collision_rate below blind's, 95% intervals apart"] is False
    assert checks["free-driving scenes: WA-JEPA ADE within 10% of the ego-status MLP's"] is False  # 0.9 > 0.77
    assert checks["paper's claim flow > regression (ADE, all held-out scenes)"] is False
    assert not any("cascaded" in goal for goal in checks)  # a planner that did not run is not judged
    assert not any("regression_blind" in goal for goal in checks)
    summary["regression"]["vision"] = {"ade": s(1.1), "collision_rate": s(0.08)}
    summary["regression_blind"] = {"vision": {"ade": s(1.3), "collision_rate": s(0.085)}}
    twin = {c["goal"]: c for c in goal_checks(summary)}
    assert twin["vision scenes: regression ade below regression_blind's, 95% intervals apart"]["met"] is True
    assert twin["vision scenes: regression collision_rate below regression_blind's, 95% intervals apart"]["met"] is False
    assert twin["vision scenes: regression ade below regression_blind's, 95% intervals apart"]["numbers"] == {
        "regression": 1.1, "regression_blind": 1.3}
    summary["wajepa"]["vision"]["ade"] = {"mean": 1.0, "ci95_low": None, "ci95_high": None, "n": 1}
    one_seed = {c["goal"]: c["met"] for c in goal_checks(summary)}
    assert one_seed["vision scenes: WA-JEPA ade below blind's, 95% intervals apart"] is None  # no interval: n/a


def test_every_planner_is_one_switch_of_the_paper_recipe():
    recipe = planner("wajepa")
    assert recipe.agent == {} and recipe.stage1 == {}
    for key in ("blind", "regression", "cascaded", "causal"):
        assert len(planner(key).agent) == 1, key
    assert planner("no_stage1").stage1 is None
    twin = planner("regression_blind")  # regression's blind twin: regression's switch and blind's, nothing else
    assert twin.agent == {**planner("regression").agent, **planner("blind").agent}
    assert twin.stage1 == {**planner("regression").stage1, **planner("blind").stage1}
    with pytest.raises(ValueError, match="unknown planner"):
        planner("wa-jepa")


def test_the_studys_planners_are_the_papers_recipe_and_its_switches_where_the_tiny_preset_departs(tmp_path):
    """The tiny presets regress the future latents (the toy scale's evidence); the study's ``wajepa`` stays the
    paper's flow, in Stage 2 and in Stage 1, and each variant is its own switch."""
    from navsim_wajepa.agent.config import agent_preset_overrides
    from navsim_wajepa.study.protocol import PRESET_NOT_RECIPE
    from navsim_wajepa.study.run import agent_config
    from navsim_wajepa.study.stage1 import stage1_config

    assert agent_preset_overrides("wa_jepa_agent_tiny")["future_objective"] == "regression"
    settings = StudySettings.quick()
    assert not set(settings.agent) & set(PRESET_NOT_RECIPE)
    stats = {"action_mean": [0.0, 0.0, 0.0], "action_std": [1.0, 1.0, 1.0]}
    expected = {"wajepa": "flow", "blind": "flow", "cascaded": "flow", "regression": "regression",
                "regression_blind": "regression"}
    for key, objective in expected.items():
        p = planner(key)
        assert agent_config(settings, p, stats, None).future_objective == objective, key
        cfg = stage1_config(tmp_path, tmp_path / key, settings, p.stage1, seed=0)
        assert cfg.model.future_objective == objective, key


@pytest.fixture(scope="module")
def quick_study(tmp_path_factory, quick_world):
    import shutil

    from navsim_wajepa.study.main import study_cli

    out = tmp_path_factory.mktemp("study")
    shutil.copytree(quick_world, out / "world")  # the quick world, written once per session
    assert study_cli(["--quick", "--out", str(out), "--no-progress"]) == 0
    return out


def test_study_quick_runs_end_to_end_and_writes_its_table_json_and_plots(quick_study):
    out = quick_study
    results = json.loads((out / "results.json").read_text())
    quick = StudySettings.quick()
    assert set(results["planners"]) == set(PLANNER_KEYS)
    for key, entry in results["planners"].items():
        expected_runs = 1 if key == "cv" else len(quick.training_seeds)
        assert len(entry["runs"]) == expected_runs, key
        stats = entry["summary"]["all"]["ade"]
        assert stats["n"] == expected_runs and np.isfinite(stats["mean"]) and stats["mean"] > 0
    counts = results["world"]["test_scenes_per_group"]
    assert counts["all"] == results["world"]["test_scenes"] > 0 and counts["vision"] > 0
    from navsim_wajepa.world.splits import split_digest

    digests = results["world"]["digests"]  # the written world's fingerprint, to check it on another machine
    assert set(digests) == {"study_train", "study_test"} and all(d["files"] > 0 for d in digests.values())
    assert digests["study_test"] == split_digest(out / "world", "study_test") != digests["study_train"]
    table = (out / "results.md").read_text()
    for text in ("ADE [m] per situation", "Collision rate per situation", "WA-JEPA blind", "Goals"):
        assert text in table
    assert any(g["goal"].startswith("vision scenes") for g in results["goals"])
    probe = results["probe"]
    assert set(probe["sources"]) == {"stage1", "random_init", "blind"}
    for source, scores in probe["sources"].items():
        assert scores["balanced_accuracy"]["n"] == len(quick.training_seeds), source
        assert 0.0 <= scores["balanced_accuracy"]["mean"] <= 1.0
    assert "Frozen-feature probe" in table
    assert any(g["goal"].startswith("probe:") for g in results["goals"])
    for name in ("situation_ade.png", "situation_collisions.png", "bev_vision_scenes.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_study_world_holds_out_logs_of_another_world_seed(quick_study):
    world = quick_study / "world"
    train = {p.stem for p in (world / "navsim_logs" / "study_train").glob("*.pkl")}
    test = {p.stem for p in (world / "navsim_logs" / "study_test").glob("*.pkl")}
    assert train and test and not train & test
    assert all("_s0_" in name for name in train) and all("_s1_" in name for name in test)
    situations = json.loads((world / "synthetic_world" / "study_test" / "situations.json").read_text())
    assert situations["scenario_mix"] == "vision"


def test_pdms_scores_the_agents_own_noise_when_the_open_loop_measure_drew_noise_per_scene(quick_study):
    """NAVSIM's agent gives every scene of sampling seed k the same noise (EC compares consecutive scenes' plans),
    so a study whose open-loop measure drew per-scene noise hands NAVSIM its final checkpoint's shared-noise
    samples: here they must equal what the quick study (shared noise) sampled from the same weights."""
    from navsim_wajepa.study.cells import StudyStateError
    from navsim_wajepa.study.run import StudyRunner, sample_test

    runner = StudyRunner(quick_study, StudySettings.quick().with_overrides(open_loop_noise="per_scene"), progress=False,
                         resume=True)
    runner.prepare()
    cell = runner.store.arrays("blind/seed_0")["predictions"]  # sampled with the agent's shared noise
    again = runner.agent_predictions("blind", 0)
    np.testing.assert_allclose(again, cell, rtol=1e-5, atol=1e-5)
    per_scene = sample_test(runner.final_agent("blind", 0), runner.data, runner.settings.sampling_seeds, "per_scene")
    assert not np.allclose(per_scene, cell, atol=1e-3)  # what the open-loop measure would have handed NAVSIM
    runner.predictions = {"ego_mlp": {0: runner.store.arrays("ego_mlp/seed_0")["predictions"]}}
    assert runner.agent_predictions("ego_mlp", 0) is runner.predictions["ego_mlp"][0]  # deterministic: unchanged
    runner.settings = runner.settings.with_overrides(stage2_steps=61)
    with pytest.raises(StudyStateError, match="step=61"):
        runner.agent_predictions("blind", 0)



def test_the_footprint_look_reads_each_planners_collision_rate_back_from_its_cells(quick_study):
    """``wajepa footprint`` recomputes nothing the study measured differently: on the scenes of one tag its
    collision rate per planner is the study's own (results.json)."""
    from navsim_wajepa.study.footprint import pedestrian_look

    results = json.loads((quick_study / "results.json").read_text())
    counts = results["world"]["test_scenes_per_group"]
    tag = next(t for t in ("pedestrian", "red_light", "lead_vehicle", "turn", "free") if counts.get(t))
    look = pedestrian_look(quick_study, ("regression", "regression_blind"), tag=tag)
    assert len(look["scenes"]) == counts[tag] and look["image_size"] == list(StudySettings.quick().image_size)
    for key in ("regression", "regression_blind"):
        study_rate = results["planners"][key]["summary"][tag]["collision_rate"]["mean"]
        assert look["summary"]["all"][key]["collision_rate"] == pytest.approx(study_rate, abs=1e-12), key
    for scene in look["scenes"]:
        for key in ("regression", "regression_blind"):
            rates = scene["planners"][key]
            # a sample that hits one person hits a pedestrian, and a pedestrian is something
            assert max([h["hit_rate"][key] for h in scene["hits"]], default=0.0) <= rates["pedestrian_collision_rate"]
            assert rates["pedestrian_collision_rate"] <= rates["collision_rate"]


def test_the_footprint_look_refuses_cells_of_another_world_naming_both_counts(quick_study, tmp_path):
    from navsim_wajepa.fileio import UsageError
    from navsim_wajepa.study.footprint import pedestrian_look

    other = tmp_path / "study"
    other.mkdir()
    (other / "world").symlink_to(quick_study / "world")
    (other / "results.json").write_text((quick_study / "results.json").read_text())
    for key in ("regression", "regression_blind"):
        for seed in StudySettings.quick().training_seeds:
            cell = other / "runs" / key / f"seed_{seed}"
            cell.mkdir(parents=True)
            (cell / "cell.json").write_text((quick_study / "runs" / key / f"seed_{seed}" / "cell.json").read_text())
            with np.load(quick_study / "runs" / key / f"seed_{seed}" / "cell.npz") as data:
                np.savez(cell / "cell.npz", predictions=data["predictions"][:, :-1])  # one scene short
    counts = json.loads((quick_study / "results.json").read_text())["world"]["test_scenes_per_group"]
    tag = next(t for t in ("pedestrian", "red_light", "lead_vehicle", "turn", "free") if counts.get(t))
    with pytest.raises(UsageError, match=rf"predictions of {counts['all'] - 1} scenes; world/ has {counts['all']}"):
        pedestrian_look(other, ("regression", "regression_blind"), tag=tag)
