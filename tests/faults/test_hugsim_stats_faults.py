"""``wajepa hugsim-stats``: each row a corrupted results tree and the named error it must give
(exit 2, the file named), never a table with NaN, out-of-range or silently zeroed episodes."""

from __future__ import annotations

import json
import shutil

import pytest
from test_hugsim_stats import _tree

CELLS = {("nuscenes", "easy"): [1.0, 0.5], ("waymo", "hard"): [0.4]}


def _set(results, metric, value):
    path = sorted(results.rglob("eval.json"))[0]
    data = json.loads(path.read_text())
    data[metric] = value
    path.write_text(json.dumps(data))  # json writes float("nan") as NaN, as Python's json.dump in HUGSIM would
    return path


def _nan(results, scenarios):
    return _set(results, "hdscore", float("nan")), "'hdscore' is nan"


def _pdms_seven(results, scenarios):
    return _set(results, "pdms", 7.0), "'pdms' is 7.0"


def _non_numeric(results, scenarios):
    return _set(results, "rc", "abc"), "'rc' is 'abc'"


def _wrong_prefix(results, scenarios):
    folder = results / "waymo_wajepa"
    folder.rename(results / "waymo-wajepa")
    return results, "no results folder waymo_<agent>/"


def _results_without_yamls(results, scenarios):
    shutil.rmtree(scenarios / "scenarios" / "waymo")
    return results / "waymo_wajepa", "has no waymo scenario YAML"


def _hdscore_not_pdms_times_rc(results, scenarios):  # the tree writes pdms = 1: hdscore must equal rc
    path = _set(results, "hdscore", 0.75)
    return path, "'hdscore' is 0.75 but 'pdms' * 'rc'"


def _details_disagree(results, scenarios):
    path = sorted(results.rglob("eval.json"))[0]
    data = json.loads(path.read_text())
    data["details"] = {"0.0": {m: data[m] for m in ("nc", "dac", "ttc", "c", "pdms")},
                       "0.5": {**{m: data[m] for m in ("nc", "dac", "ttc", "c", "pdms")}, "dac": 0.0}}
    path.write_text(json.dumps(data))
    return path, f"'dac' is {data['dac']!r} but the mean of 'details' over its 2 frames is {data['dac'] / 2!r}"


ROWS = {"NaN in eval.json": _nan, "hdscore is not pdms * rc": _hdscore_not_pdms_times_rc,
        "per-frame details whose mean is not the summary": _details_disagree, "a PDMS of 7.0": _pdms_seven, "a non-numeric value": _non_numeric,
        "a results folder with the wrong prefix": _wrong_prefix,
        "a dataset whose scenario YAMLs are missing": _results_without_yamls}


@pytest.mark.parametrize("case", sorted(ROWS))
def test_hugsim_stats_refuses_with_a_named_error(case, tmp_path, run_wajepa):
    results, scenarios = _tree(tmp_path, CELLS)
    named, message = ROWS[case](results, scenarios)
    code, out, err = run_wajepa("hugsim-stats", results, "--scenarios", scenarios, "--missing", "zero")
    assert code == 2 and message in err and str(named) in err and "Traceback" not in err, err
    assert out == ""


def test_an_agent_name_that_matches_nothing_is_an_error(tmp_path, run_wajepa):
    results, scenarios = _tree(tmp_path, CELLS)
    code, out, err = run_wajepa("hugsim-stats", results, "--scenarios", scenarios, "--missing", "zero", "--agent", "ltf")
    assert code == 2 and "--agent ltf" in err and "nusc_ltf" in err and out == ""
