"""``wajepa hugsim-stats``: the paper's three aggregation rules, and HUGSIM's result trees."""

from __future__ import annotations

import json

import pytest
import yaml

from navsim_wajepa.closed_loop.hugsim_stats import (
    METRICS,
    HugsimStatsError,
    aggregate,
    dataset_uniform,
    hugsim_stats_cli,
    primary,
    read_episodes,
    scenario_uniform,
)

LEVEL_COUNTS = {"easy": 80, "medium": 157, "hard": 96, "extreme": 103}  # tab:hugsim_main
DATASET_COUNTS = {"nuscenes": 88, "kitti360": 113, "waymo": 108, "pandaset": 127}  # tab:hugsim-dataset
PAPER = {  # per-level HD-Scores (tab:hugsim_main), per-dataset (tab:hugsim-dataset), the three rules (tab:hugsim-aggregation)
    "WA-JEPA": ({"easy": 0.7977, "medium": 0.5563, "hard": 0.3060, "extreme": 0.1362},
                {"nuscenes": 0.4725, "kitti360": 0.2963, "waymo": 0.5542, "pandaset": 0.4702}, (0.4462, 0.4483, 0.4464)),
    "LTF": ({"easy": 0.6608, "medium": 0.1547, "hard": 0.1204, "extreme": 0.1167},
            {"nuscenes": 0.3334, "kitti360": 0.0969, "waymo": 0.2478, "pandaset": 0.2419}, (0.2310, 0.2300, 0.2243)),
}


@pytest.mark.parametrize("method", sorted(PAPER))
def test_the_three_rules_reproduce_the_papers_overall_hd_scores_from_its_own_tables(method):
    levels, datasets, (want_primary, want_dataset, want_scenario) = PAPER[method]
    assert primary(levels, LEVEL_COUNTS) == pytest.approx(want_primary, abs=6e-5)
    assert dataset_uniform(datasets) == pytest.approx(want_dataset, abs=6e-5)
    assert scenario_uniform(datasets, DATASET_COUNTS) == pytest.approx(want_scenario, abs=6e-5)


def _tree(tmp_path, cells, missing=()):
    """cells: {(dataset, level): [hdscore, ...]}; every metric of an episode = its hdscore, but pdms = 1
    (HUGSIM's hdscore is pdms * rc)."""
    prefixes = {"nuscenes": "nusc_", "waymo": "waymo_", "kitti360": "kitti360_", "pandaset": "pandaset_"}
    scenarios, results = tmp_path / "scenarios", tmp_path / "out"
    for (dataset, level), values in cells.items():
        for i, v in enumerate(values):
            scene = f"scene-{dataset}-{i}"
            mode = f"{level}_00"
            (scenarios / "scenarios" / dataset).mkdir(parents=True, exist_ok=True)
            (scenarios / "scenarios" / dataset / f"{scene}-{level}-00.yaml").write_text(
                yaml.safe_dump({"scene_name": scene, "mode": mode, "plan_list": []}))
            if (dataset, level, i) in missing:
                continue
            episode = results / f"{prefixes[dataset]}wajepa" / f"{scene}_{mode}"
            episode.mkdir(parents=True)
            (episode / "eval.json").write_text(json.dumps({**{m: v for m in METRICS}, "pdms": 1.0, "details": {}}))
    return results, scenarios


def test_a_results_tree_is_aggregated_per_dataset_per_level_and_overall(tmp_path):
    cells = {("nuscenes", "easy"): [1.0, 0.8], ("nuscenes", "hard"): [0.2], ("waymo", "easy"): [0.6], ("waymo", "hard"): [0.0, 0.1, 0.2]}
    results, scenarios = _tree(tmp_path, cells)
    out = aggregate(read_episodes(results, scenarios), missing="exclude")
    assert out["dataset_counts"] == {"nuscenes": 3, "waymo": 4} and out["level_counts"] == {"easy": 3, "hard": 4}
    easy, hard = (0.9 + 0.6) / 2, (0.2 + 0.1) / 2  # dataset-balanced inside each level
    assert out["by_level"]["easy"]["hdscore"] == pytest.approx(easy) and out["by_level"]["hard"]["hdscore"] == pytest.approx(hard)
    assert out["overall"]["primary"]["hdscore"] == pytest.approx((3 * easy + 4 * hard) / 7)
    nusc, waymo = 2.0 / 3, 0.9 / 4
    assert out["overall"]["dataset_uniform"]["nc"] == pytest.approx((nusc + waymo) / 2)
    assert out["overall"]["scenario_uniform"]["rc"] == pytest.approx(2.9 / 7)
    assert out["warnings"] == []


def test_missing_episodes_count_as_zero_or_are_left_out_and_are_reported(tmp_path, capsys):
    cells = {("nuscenes", "easy"): [1.0, 0.5], ("kitti360", "medium"): [0.4]}
    results, scenarios = _tree(tmp_path, cells, missing={("nuscenes", "easy", 1)})
    zero = aggregate(read_episodes(results, scenarios), missing="zero")
    excluded = aggregate(read_episodes(results, scenarios), missing="exclude")
    assert zero["missing"] == excluded["missing"] == 1 and zero["missing_episodes"] == ["nuscenes/scene-nuscenes-1_easy_00"]
    assert zero["by_dataset"]["nuscenes"]["hdscore"] == pytest.approx(0.5)
    assert excluded["by_dataset"]["nuscenes"]["hdscore"] == pytest.approx(1.0)
    assert zero["overall"]["scenario_uniform"]["hdscore"] == pytest.approx(1.4 / 3)
    assert excluded["overall"]["scenario_uniform"]["hdscore"] == pytest.approx(1.4 / 2)
    assert zero["warnings"] == ["level easy: no scenario of kitti360", "level medium: no scenario of nuscenes"]
    assert hugsim_stats_cli([str(results), "--scenarios", str(scenarios), "--missing", "zero"]) == 0
    printed = capsys.readouterr().out
    assert "| overall | primary |" in printed and "1 without eval.json (counted as 0)" in printed
    assert hugsim_stats_cli([str(results), "--scenarios", str(scenarios), "--missing", "exclude", "--format", "csv"]) == 0
    assert capsys.readouterr().out.startswith("group,name,nc,dac,ttc,c,pdms,rc,hdscore\n")
    with pytest.raises(SystemExit):  # the rule for missing episodes must be chosen
        hugsim_stats_cli([str(results), "--scenarios", str(scenarios)])


def test_two_agents_in_one_results_folder_need_agent_and_bad_files_are_named(tmp_path):
    results, scenarios = _tree(tmp_path, {("waymo", "easy"): [0.5]})
    (results / "waymo_ltf").mkdir()
    with pytest.raises(HugsimStatsError, match="--agent"):
        read_episodes(results, scenarios)
    assert read_episodes(results, scenarios, agent="wajepa")[0].scores["hdscore"] == 0.5
    bad = next(results.rglob("eval.json"))
    bad.write_text(json.dumps({"nc": 1.0}))
    with pytest.raises(HugsimStatsError, match="eval.json lacks"):
        read_episodes(results, scenarios, agent="wajepa")
    (scenarios / "scenarios" / "argoverse").mkdir()
    (scenarios / "scenarios" / "argoverse" / "x-easy-00.yaml").write_text("scene_name: x\nmode: easy_00\n")
    with pytest.raises(HugsimStatsError, match="argoverse"):
        read_episodes(results, scenarios, agent="wajepa")
