"""``wajepa stats``: each row a bad set of score CSVs and the named error it must give (exit 2)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
from test_stats import write_one_stage_csv


def _edit_row(path: Path, column: str, value, row: int = 0) -> Path:
    frame = pd.read_csv(path, index_col=0, dtype={"token": str})
    frame[column] = frame[column].astype(object)
    frame.loc[row, column] = value
    frame.to_csv(path)
    return path


def _copy_under_another_name(tmp: Path):
    a = write_one_stage_csv(tmp / "a.csv", 0.5, seed=1)
    b = write_one_stage_csv(tmp / "b.csv", 0.6, seed=2)
    shutil.copy(a, tmp / "a_copy.csv")
    return [a, b, tmp / "a_copy.csv"], "same content"


def _two_csvs_in_one_seed_folder(tmp: Path):
    (tmp / "seed_0").mkdir()
    a = write_one_stage_csv(tmp / "seed_0" / "2025-01.csv", 0.5, seed=1)
    b = write_one_stage_csv(tmp / "seed_0" / "2025-02.csv", 0.6, seed=2)
    return [a, b], "seed 0"


def _valid_row_with_nan_score(tmp: Path):
    a = _edit_row(write_one_stage_csv(tmp / "a.csv", 0.5, seed=1), "score", float("nan"))
    return [a, write_one_stage_csv(tmp / "b.csv", 0.6, seed=2)], "valid=True but its 'score' is NaN"


def _duplicated_token(tmp: Path):
    a = write_one_stage_csv(tmp / "a.csv", 0.5, seed=1, tokens=["t1", "t2", "t1"])
    return [a], "more than once: t1"


def _ego_progress_out_of_range(tmp: Path):
    a = _edit_row(write_one_stage_csv(tmp / "a.csv", 0.5, seed=1), "ego_progress", 7.5)
    return [a], "'ego_progress'"


def _non_numeric_sub_metric(tmp: Path):
    a = _edit_row(write_one_stage_csv(tmp / "a.csv", 0.5, seed=1), "lane_keeping", "abc")
    return [a], "not numeric"


def _same_csv_in_both_groups(tmp: Path):
    a = write_one_stage_csv(tmp / "a.csv", 0.5, seed=1)
    b = write_one_stage_csv(tmp / "b.csv", 0.6, seed=2)
    return [a, b, "--no-human-filter", a], "same content"


def _summary_contradicting_rows(tmp: Path):
    a = write_one_stage_csv(tmp / "a.csv", 0.5, seed=1)
    frame = pd.read_csv(a, index_col=0, dtype={"token": str})
    frame.loc[frame["token"] == "average_all_frames", "score"] = 0.9  # the rows still average 0.5
    frame.to_csv(a)
    return [a, write_one_stage_csv(tmp / "b.csv", 0.6, seed=2)], "says score=0.9, but the mean of its 3 scenario rows is 0.5"


def _invalid_row_with_a_score(tmp: Path):
    a = _edit_row(write_one_stage_csv(tmp / "a.csv", 0.5, seed=1), "valid", False)  # its score 0.5 stays
    frame = pd.read_csv(a, index_col=0, dtype={"token": str})
    frame.loc[frame["token"] == "average_all_frames", "valid"] = False  # the summary agrees: only the row contradicts
    frame.to_csv(a)
    return [a, write_one_stage_csv(tmp / "b.csv", 0.6, seed=2)], "says valid=False but its 'score' is 0.5"


def _summary_valid_with_a_failed_row(tmp: Path):
    a = write_one_stage_csv(tmp / "a.csv", 0.5, seed=1)
    frame = pd.read_csv(a, index_col=0, dtype={"token": str})
    frame["valid"] = frame["valid"].astype(object)
    frame.loc[0, "valid"] = False
    frame.loc[0, [c for c in frame.columns if c not in ("token", "valid")]] = float("nan")  # failed: metrics empty
    scored = frame[frame["token"] != "average_all_frames"]
    for column in [c for c in frame.columns if c not in ("token", "valid")]:  # the means still agree
        frame.loc[frame["token"] == "average_all_frames", column] = scored[column].mean(skipna=True)
    frame.to_csv(a)  # the summary row keeps valid=True
    return [a, write_one_stage_csv(tmp / "b.csv", 0.6, seed=2)], "row says valid=True, but 1 of its 3 scenario rows"


ROWS = {
    "a valid=False row that has a score": _invalid_row_with_a_score,
    "a summary row valid=True over a failed row": _summary_valid_with_a_failed_row,
    "a summary row that contradicts its scenario rows": _summary_contradicting_rows,
    "a byte-identical copy under another name is a second seed": _copy_under_another_name,
    "two CSVs in one seed_k folder are two seeds": _two_csvs_in_one_seed_folder,
    "a valid row with a NaN score": _valid_row_with_nan_score,
    "a duplicated token": _duplicated_token,
    "ego_progress 7.5 (outside [0, 1])": _ego_progress_out_of_range,
    "a non-numeric sub-metric": _non_numeric_sub_metric,
    "the same CSV in the main and the --no-human-filter group": _same_csv_in_both_groups,
}


@pytest.mark.parametrize("case", sorted(ROWS))
def test_stats_refuses_with_a_named_error(case, tmp_path, run_wajepa):
    argv, message = ROWS[case](tmp_path)
    code, out, err = run_wajepa("stats", *argv)
    assert code == 2, (out, err)
    assert message in err, err
    assert str(argv[0]) in err or str(argv[-1]) in err  # the message names a file
    assert "Traceback" not in err and out == ""


def test_stats_refuses_negative_decimals(tmp_path, run_wajepa):
    a = write_one_stage_csv(tmp_path / "a.csv", 0.5, seed=1)
    code, _, err = run_wajepa("stats", a, "--decimals", "-2")
    assert code == 2 and "--decimals must be >= 0" in err
