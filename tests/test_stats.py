from __future__ import annotations

import io
import itertools
import json
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import pandas as pd
import pytest
from scipy import stats as scipy_stats

from navsim_wajepa.eval.stats import format_table, seed_statistics, t_confidence_interval
from navsim_wajepa.scoring.score_csv import (
    V1_SUB_METRICS,
    V2_SUB_METRICS,
    ScoreCSVError,
    read_score_csv,
    stats_cli,
    summarize_score_csvs,
)

TOKENS = ["4a919f7ea2f65200", "d715fbc6ea0551f8", "0e55c21e09e86d8b"]
SYNTHETIC_TOKENS = ["5421fa2f2e2b4cb13", "5634addd2134d1453"]


# ---------------------------------------------------------------------------------------
# Writers of NAVSIM's exact CSV layouts (column order, summary rows, leading pandas index)
# ---------------------------------------------------------------------------------------


def write_one_stage_csv(path: Path, score: float, tokens: Sequence[str] = TOKENS, seed: int = 0) -> Path:
    """run_pdm_score_one_stage.py: token, valid, 9 metrics, score + 'average_all_frames'."""
    rng = np.random.default_rng(seed)
    rows = []
    for token in tokens:
        row: Dict[str, object] = {"token": token, "valid": True}
        row.update({m: float(rng.choice([0.0, 1.0])) for m in V2_SUB_METRICS})
        row["ego_progress"] = float(rng.uniform())
        row["score"] = score  # the rows average to the value this test wants the file to report, as in NAVSIM
        rows.append(row)
    frame = pd.DataFrame(rows)[["token", "valid", *V2_SUB_METRICS, "score"]]
    average = frame[[*V2_SUB_METRICS, "score"]].mean(skipna=True).astype(object)
    average["token"] = "average_all_frames"
    average["valid"] = bool(frame["valid"].all())
    frame.loc[len(frame)] = average
    frame.to_csv(path)
    return path


def write_two_stage_csv(path: Path, combined: float, stage_one_ep: float = 0.8, tokens: Sequence[str] = TOKENS) -> Path:
    """run_pdm_score.py (two-stage): <m>_stage_one, <m>_stage_two, score + 3 summary rows."""
    stage_one = [f"{m}_stage_one" for m in V2_SUB_METRICS]
    stage_two = [f"{m}_stage_two" for m in V2_SUB_METRICS]
    columns = ["token", "valid", *stage_one, *stage_two, "score"]
    rows = []
    for token in tokens:  # original scenes fill the stage-one columns only
        rows.append({"token": token, "valid": True, **{c: 1.0 for c in stage_one}, "score": 0.9})
    for token in SYNTHETIC_TOKENS:  # synthetic scenes fill the stage-two columns only
        rows.append({"token": token, "valid": True, **{c: 1.0 for c in stage_two}, "score": 0.7})
    frame = pd.DataFrame(rows, columns=columns)
    summary = []
    for name, filled in (
        ("extended_pdm_score_stage_one", stage_one),
        ("extended_pdm_score_stage_two", stage_two),
        ("extended_pdm_score_combined", stage_one + stage_two),
    ):
        row = pd.Series(index=frame.columns, dtype=object)
        row["token"], row["valid"] = name, True
        row["score"] = combined if name.endswith("combined") else 0.5
        for c in filled:
            row[c] = 0.95
        if "ego_progress_stage_one" in filled:
            row["ego_progress_stage_one"] = stage_one_ep
        summary.append(row)
    frame = pd.concat([frame, pd.DataFrame(summary)], ignore_index=True)
    frame.to_csv(path)
    return path


def write_v1_csv(path: Path, score: float) -> Path:
    """NAVSIM v1 run_pdm_score.py: 6 metrics + score, summary token 'average'."""
    rows = [{"token": t, "valid": True, **{m: 1.0 for m in V1_SUB_METRICS}, "score": score} for t in TOKENS]
    frame = pd.DataFrame(rows)
    average = frame.drop(columns=["token", "valid"]).mean(skipna=True).astype(object)
    average["token"], average["valid"] = "average", True
    frame.loc[len(frame)] = average
    frame.to_csv(path)
    return path


def write_sidecar(csv_path: Path, **metadata) -> None:
    Path(str(csv_path) + ".meta.json").write_text(json.dumps(metadata))


def write_hydra_files(run_dir: Path, split: str, human_penalty_filter: Optional[bool]) -> None:
    hydra_dir = run_dir / "code" / "hydra"
    hydra_dir.mkdir(parents=True)
    (hydra_dir / "hydra.yaml").write_text(
        "hydra:\n  runtime:\n    choices:\n      scorer: pdm_scorer\n      train_test_split: " + split + "\n"
    )
    scorer_config = "    progress_weight: 5.0\n"
    if human_penalty_filter is not None:
        scorer_config += f"    human_penalty_filter: {str(human_penalty_filter).lower()}\n"
    (hydra_dir / "config.yaml").write_text(
        "output_dir: ${oc.env:NAVSIM_EXP_ROOT}/x\nscorer:\n  config:\n" + scorer_config
    )


# ---------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [2, 3, 10, 25])
def test_seed_statistics_match_scipy_sem_and_t_interval(n):
    rng = np.random.default_rng(n)
    values = rng.normal(90.0, 0.5, size=n)
    result = seed_statistics(values)
    low, high = scipy_stats.t.interval(0.95, df=n - 1, loc=values.mean(), scale=scipy_stats.sem(values))
    assert result.n == n
    assert result.mean == pytest.approx(values.mean(), abs=1e-12)
    assert result.std == pytest.approx(np.std(values, ddof=1), rel=1e-12)
    assert result.se == pytest.approx(scipy_stats.sem(values), rel=1e-12)
    assert result.se == pytest.approx(result.std / math.sqrt(n), rel=1e-12)
    assert result.ci95 == pytest.approx((low, high), rel=1e-12)
    assert result.median == pytest.approx(np.median(values))
    assert (result.min, result.max) == (values.min(), values.max())


def test_single_seed_has_no_spread_instead_of_zero_and_empty_or_nan_input_is_refused():
    one = seed_statistics([91.7])
    assert one.n == 1 and one.mean == 91.7 and one.median == 91.7
    assert math.isnan(one.std) and math.isnan(one.se) and math.isnan(one.ci95_low)
    with pytest.raises(ValueError, match="at least one"):
        seed_statistics([])
    with pytest.raises(ValueError, match="finite"):
        seed_statistics([1.0, float("nan")])


def test_paper_seed_table_is_self_consistent_to_its_printed_precision():
    # Table tab:seed_variability: n=10, mean 91.7014, std 0.0531, se 0.0168,
    # CI [91.6634, 91.7393]. The printed numbers are rounded to 4 decimals, so the true
    # mean lies in [91.70135, 91.70145] and the true std in [0.05305, 0.05315].
    n = 10

    def rounds_to(value: float, printed: float) -> bool:
        return abs(value - printed) <= 0.5e-4 + 1e-12

    # se = std / sqrt(10) reproduces the printed se for every std the printed std allows.
    for std in np.linspace(0.05305, 0.05315, 11):
        assert rounds_to(std / math.sqrt(n), 0.0168)
    # The interval from mean and se: some (mean, std) inside the rounding box reproduces
    # both printed endpoints. (At exactly mean 91.7014 and std 0.0531 the upper end would
    # print as 91.7394, so the table was computed from unrounded values, as it says.)
    grid = itertools.product(np.linspace(91.70135, 91.70145, 21), np.linspace(0.05305, 0.05315, 21))
    reproducing = [
        (mean, std)
        for mean, std in grid
        if all(
            rounds_to(end, printed)
            for end, printed in zip(t_confidence_interval(mean, std / math.sqrt(n), n), (91.6634, 91.7393))
        )
    ]
    assert reproducing, "no (mean, std) consistent with the printed table reproduces its CI"
    # And t_{0.975, 9} is the multiplier: half-width / se equals scipy's quantile.
    half_width = (91.7393 - 91.6634) / 2
    assert half_width / 0.0168 == pytest.approx(scipy_stats.t.ppf(0.975, 9), abs=0.02)
    # Median and the mean sit inside the printed range.
    assert 91.6294 <= 91.6960 <= 91.8070 and 91.6294 <= 91.7014 <= 91.8070


# ---------------------------------------------------------------------------------------
# Parsing NAVSIM's formats
# ---------------------------------------------------------------------------------------


def test_literal_one_stage_csv_with_leading_index_column_parses(tmp_path):
    header = ",token,valid," + ",".join(V2_SUB_METRICS) + ",score"
    text = "\n".join(
        [
            header,
            "0,4a919f7ea2f65200,True,1.0,1.0,1.0,1.0,0.8,1.0,1.0,1.0,1.0,0.9",
            "1,d715fbc6ea0551f8,False,,,,,,,,,,",
            "2,average_all_frames,False,1.0,1.0,1.0,1.0,0.8,1.0,1.0,1.0,1.0,0.9",
        ]
    )
    path = tmp_path / "2025.01.01.00.00.00.csv"
    path.write_text(text + "\n")
    parsed = read_score_csv(str(path))
    assert parsed.protocol == "one-stage"
    assert parsed.values["score"] == pytest.approx(0.9)
    assert parsed.values["ego_progress"] == pytest.approx(0.8)
    assert parsed.tokens == frozenset({"4a919f7ea2f65200", "d715fbc6ea0551f8"})
    assert parsed.num_failed == 1


def test_ten_one_stage_seeds_give_epdms_and_every_sub_metric_in_percent(tmp_path):
    scores = np.random.default_rng(0).normal(0.917, 0.0005, size=10)
    paths = [str(write_one_stage_csv(tmp_path / f"seed{k}.csv", s, seed=k)) for k, s in enumerate(scores)]
    summary = summarize_score_csvs(paths)
    assert summary.protocol == "one-stage" and summary.score_name == "EPDMS"
    assert list(summary.stats_by_metric) == ["EPDMS", "NC", "DAC", "DDC", "TLC", "EP", "TTC", "LK", "HC", "EC"]
    expected = seed_statistics(100 * scores)
    assert summary.stats_by_metric["EPDMS"].mean == pytest.approx(expected.mean)
    assert summary.stats_by_metric["EPDMS"].ci95 == pytest.approx(expected.ci95)
    ep_means = [100 * read_score_csv(p).values["ego_progress"] for p in paths]
    assert summary.stats_by_metric["EP"].mean == pytest.approx(np.mean(ep_means))
    assert summary.split.startswith("unnamed split (3 tokens")


def test_two_stage_epdms_is_the_combined_rows_score_and_stage_columns_are_separate(tmp_path):
    a = write_two_stage_csv(tmp_path / "a.csv", combined=0.40, stage_one_ep=0.7)
    b = write_two_stage_csv(tmp_path / "b.csv", combined=0.44, stage_one_ep=0.9)
    summary = summarize_score_csvs([str(a), str(b)])
    assert summary.protocol == "two-stage"
    assert summary.values_by_metric["EPDMS"] == pytest.approx([40.0, 44.0])  # not the stage rows' 0.5
    assert summary.values_by_metric["EP (stage 1)"] == pytest.approx([70.0, 90.0])
    assert summary.values_by_metric["EP (stage 2)"] == pytest.approx([95.0, 95.0])
    assert "EC (stage 2)" in summary.stats_by_metric


def test_v1_files_report_pdms(tmp_path):
    paths = [str(write_v1_csv(tmp_path / f"v1_{k}.csv", 0.88 + 0.01 * k)) for k in range(3)]
    summary = summarize_score_csvs(paths)
    assert summary.score_name == "PDMS" and "Comf." in summary.stats_by_metric
    assert summary.stats_by_metric["PDMS"].mean == pytest.approx(89.0)


# ---------------------------------------------------------------------------------------
# Refusals
# ---------------------------------------------------------------------------------------


def test_mixing_one_stage_and_two_stage_files_is_refused_naming_both(tmp_path):
    one = write_one_stage_csv(tmp_path / "one.csv", 0.9)
    two = write_two_stage_csv(tmp_path / "two.csv", 0.4)
    with pytest.raises(ScoreCSVError, match="mixed protocols") as error:
        summarize_score_csvs([str(one), str(two)])
    assert "one.csv" in str(error.value) and "two.csv" in str(error.value)


def test_files_with_different_token_sets_are_refused_as_mixed_splits(tmp_path):
    a = write_one_stage_csv(tmp_path / "a.csv", 0.9)
    b = write_one_stage_csv(tmp_path / "b.csv", 0.9, tokens=TOKENS[:2])
    with pytest.raises(ScoreCSVError, match="mixed splits") as error:
        summarize_score_csvs([str(a), str(b)])
    assert "b.csv" in str(error.value)


def test_split_names_from_hydra_metadata_must_agree(tmp_path):
    paths = []
    for name, split in (("run_a", "navtest"), ("run_b", "navmini")):
        run_dir = tmp_path / name
        run_dir.mkdir()
        write_hydra_files(run_dir, split, human_penalty_filter=True)
        paths.append(str(write_one_stage_csv(run_dir / "2025.csv", 0.9)))
    assert read_score_csv(paths[0]).split == "navtest"
    assert read_score_csv(paths[0]).human_penalty_filter is True
    with pytest.raises(ScoreCSVError, match="mixed splits.*navtest.*navmini"):
        summarize_score_csvs(paths)
    assert summarize_score_csvs(paths[:1]).split == "navtest"


def test_filter_off_runs_are_refused_in_the_main_group_and_reported_separately(tmp_path):
    on = [write_one_stage_csv(tmp_path / f"on{k}.csv", 0.90 + 0.01 * k) for k in range(2)]
    off = [write_one_stage_csv(tmp_path / f"off{k}.csv", 0.80 + 0.01 * k) for k in range(2)]
    for path in on:
        write_sidecar(path, split="navtest", human_penalty_filter=True)
    for path in off:
        write_sidecar(path, split="navtest", human_penalty_filter=False)
    with pytest.raises(ScoreCSVError, match="filter OFF.*--no-human-filter") as error:
        summarize_score_csvs([str(p) for p in on + off])
    assert "off0.csv" in str(error.value)
    with pytest.raises(ScoreCSVError, match="filter was ON"):
        summarize_score_csvs([str(on[0])], no_human_filter_paths=[str(on[1])])
    summary = summarize_score_csvs([str(p) for p in on], no_human_filter_paths=[str(p) for p in off])
    assert summary.values_by_metric["EPDMS"] == pytest.approx([90.0, 91.0])
    assert summary.values_by_metric["EPDMS (filter off)"] == pytest.approx([80.0, 81.0])
    assert "NC (filter off)" in summary.stats_by_metric and summary.split == "navtest"


def test_filter_off_hydra_config_without_the_key_counts_as_off(tmp_path):
    run_dir = tmp_path / "traffic_scorer_run"
    run_dir.mkdir()
    write_hydra_files(run_dir, "navtest", human_penalty_filter=None)
    path = write_one_stage_csv(run_dir / "x.csv", 0.9)
    assert read_score_csv(str(path)).human_penalty_filter is False


def test_epdms_and_epdms_star_files_are_not_mixed(tmp_path):
    a = write_one_stage_csv(tmp_path / "fixed.csv", 0.9)
    b = write_one_stage_csv(tmp_path / "prefix.csv", 0.88)
    write_sidecar(a, epdms_variant="EPDMS")
    write_sidecar(b, epdms_variant="EPDMS*")
    with pytest.raises(ScoreCSVError, match=r"EPDMS\*.*prefix.csv"):
        summarize_score_csvs([str(a), str(b)])
    assert summarize_score_csvs([str(b)]).score_name == "EPDMS*"


def test_csv_without_a_summary_row_fails_naming_the_file(tmp_path):
    path = tmp_path / "no_summary.csv"
    pd.DataFrame({"token": TOKENS, "valid": True, "score": 0.5}).to_csv(path)
    with pytest.raises(ScoreCSVError, match="no_summary.csv: no summary row"):
        read_score_csv(str(path))


def test_csv_missing_a_sub_metric_column_fails_naming_file_and_column(tmp_path):
    path = write_one_stage_csv(tmp_path / "short.csv", 0.9)
    pd.read_csv(path, index_col=0).drop(columns=["lane_keeping"]).to_csv(path)
    with pytest.raises(ScoreCSVError, match=r"short.csv: missing column\(s\) \['lane_keeping'\]"):
        read_score_csv(str(path))


def test_non_numeric_or_nan_summary_value_fails_naming_file_and_column(tmp_path):
    path = write_one_stage_csv(tmp_path / "text.csv", 0.9)
    frame = pd.read_csv(path, index_col=0, dtype={"token": str})
    frame["ego_progress"] = frame["ego_progress"].astype(object)
    frame.loc[frame["token"] == "average_all_frames", "ego_progress"] = "oops"
    frame.to_csv(path)
    with pytest.raises(ScoreCSVError, match="text.csv: column 'ego_progress' .* not numeric"):
        read_score_csv(str(path))
    two = write_two_stage_csv(tmp_path / "nan.csv", combined=float("nan"))
    with pytest.raises(ScoreCSVError, match="nan.csv: column 'score' .*finite"):
        read_score_csv(str(two))


def test_missing_file_and_non_navsim_csv_fail_clearly(tmp_path):
    with pytest.raises(ScoreCSVError, match="nope.csv: no such file"):
        read_score_csv(str(tmp_path / "nope.csv"))
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(ScoreCSVError, match="other.csv: missing column 'token'"):
        read_score_csv(str(other))


# ---------------------------------------------------------------------------------------
# Output and CLI
# ---------------------------------------------------------------------------------------


def _paper_like_stats() -> Dict[str, object]:
    return {"EPDMS": seed_statistics([91.6294, 91.6960, 91.8070]), "NC": seed_statistics([99.0, 99.1, 99.2])}


def test_markdown_table_has_the_papers_rows_and_one_column_per_metric():
    text = format_table(_paper_like_stats(), "md")
    lines = text.strip().splitlines()
    assert lines[0] == "| Statistic | EPDMS | NC |"
    labels = [line.split("|")[1].strip() for line in lines[2:]]
    assert labels == [
        "Number of seeds",
        "Mean",
        "Standard deviation",
        "Standard error",
        "95% t-confidence interval",
        "Median",
        "Range",
    ]
    assert "| Range | [91.6294, 91.8070] | [99.0000, 99.2000] |" in lines


def test_csv_and_json_tables_round_trip_the_numbers():
    stats_by_metric = _paper_like_stats()
    text = format_table(stats_by_metric, "csv", decimals=6)
    assert text.splitlines()[:2] == ["statistic,EPDMS,NC", "n,3,3"]
    frame = pd.read_csv(io.StringIO(text), index_col=0)
    assert list(frame.columns) == ["EPDMS", "NC"]
    assert frame.loc["ci95_high", "EPDMS"] == pytest.approx(stats_by_metric["EPDMS"].ci95_high, abs=1e-6)
    payload = json.loads(format_table(stats_by_metric, "json", meta={"split": "navtest"}))
    assert payload["metrics"]["NC"]["mean"] == pytest.approx(99.1)
    assert payload["meta"] == {"split": "navtest"}
    one_seed = {"EPDMS": seed_statistics([1.0])}
    assert "std," in format_table(one_seed, "csv")  # empty cell, not 'nan'
    single = json.loads(format_table(one_seed, "json"))
    assert single["metrics"]["EPDMS"]["std"] is None  # NaN is not valid JSON
    with pytest.raises(ValueError, match="fmt"):
        format_table(stats_by_metric, "html")


def test_cli_writes_the_table_to_out_and_reports_errors_with_exit_code_2(tmp_path, capsys):
    paths: List[str] = [str(write_one_stage_csv(tmp_path / f"s{k}.csv", 0.9 + 0.001 * k)) for k in range(3)]
    out = tmp_path / "table.json"
    assert stats_cli([*paths, "--format", "json", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert payload["metrics"]["EPDMS"]["n"] == 3
    assert payload["metrics"]["EPDMS"]["mean"] == pytest.approx(90.1)
    assert payload["meta"]["protocol"] == "one-stage"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
    two = str(write_two_stage_csv(tmp_path / "two.csv", 0.4))
    assert stats_cli([paths[0], two]) == 2
    assert "mixed protocols" in capsys.readouterr().err
    assert stats_cli(paths) == 0
    assert "| Mean | 90.1000 |" in capsys.readouterr().out
    off = [str(write_one_stage_csv(tmp_path / f"off{k}.csv", 0.8, seed=10 + k)) for k in range(2)]
    assert stats_cli([*paths, "--no-human-filter", *off, "--format", "csv"]) == 0
    header = capsys.readouterr().out.splitlines()[0].split(",")
    assert header[:2] == ["statistic", "EPDMS"] and "EPDMS (filter off)" in header and "EC (filter off)" in header
