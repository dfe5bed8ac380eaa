"""``wajepa footprint``: each bad input exits with code 2, names the input and what was expected, before any log
is read; its ``--out`` never replaces a file of the study; an interrupted run leaves an earlier ``--out`` as it
was (the JSON is written once, atomically, at the end)."""

from __future__ import annotations

import json

import pytest
from fault_helpers import assert_unchanged, snapshot

from navsim_wajepa.study import footprint


@pytest.fixture
def study(tmp_path):
    """A study folder with its marker and settings, and no done cell."""
    out = tmp_path / "study"
    (out / "world").mkdir(parents=True)
    (out / "world" / "study_world.json").write_text("{}\n")
    (out / "results.json").write_text(json.dumps({"settings": {"image_size": [32, 64], "training_seeds": [0, 1]}}) + "\n")
    return out


ROWS = [
    # (argv after the study folder, what the error must name)
    (["--tag", "jaywalker"], "--tag 'jaywalker': expected one of"),
    (["--near-path", "0"], "--near-path: expected a positive number"),
    (["--planners", ","], "--planners: expected at least one"),
    (["--planners", "regression"], "the cell regression/seed_0 is not done"),
    (["--planners", "regresion"], "--planners: unknown planner 'regresion'"),
]


@pytest.mark.parametrize("argv, named", ROWS, ids=[r[1][:30] for r in ROWS])
def test_a_bad_input_is_named_with_exit_code_2_and_changes_nothing(study, argv, named, run_wajepa):
    before = snapshot([study])
    code, _, err = run_wajepa("footprint", study, *argv)
    assert code == 2 and named in err and "Traceback" not in err, err
    assert_unchanged(before, [study])


def test_a_folder_that_is_not_a_study_is_named(tmp_path, run_wajepa):
    code, _, err = run_wajepa("footprint", tmp_path)
    assert code == 2 and str(tmp_path) in err and "not a study folder" in err and "Traceback" not in err


@pytest.mark.parametrize("results, named", [
    ("{not json", "expected the JSON object"),
    ('{"settings": {"image_size": [32, 64]}}', "settings.training_seeds: expected a list of integers"),
    ('{"settings": {"training_seeds": [0], "image_size": [32]}}', "settings.image_size: expected [height, width]"),
])
def test_a_results_file_without_the_settings_the_look_reads_is_named(study, results, named, run_wajepa):
    (study / "results.json").write_text(results)
    code, _, err = run_wajepa("footprint", study)
    assert code == 2 and named in err and "results.json" in err and "Traceback" not in err, err


def test_out_naming_a_file_of_the_study_is_refused(study, run_wajepa):
    before = snapshot([study])
    code, _, err = run_wajepa("footprint", study, "--out", study / "results.json")
    assert code == 2 and "one of this command's inputs" in err and str(study) in err
    assert_unchanged(before, [study])


def test_an_interrupted_look_leaves_an_earlier_out_as_it_was(study, tmp_path, monkeypatch):
    earlier = tmp_path / "look.json"
    earlier.write_text('{"an": "earlier look"}\n')
    look = {"planners": ["regression"], "scenes": [], "summary": {}}
    monkeypatch.setattr(footprint, "pedestrian_look", lambda *args, **kwargs: look)

    def interrupted(*args, **kwargs):  # the new JSON is written in full beside --out; stopped before it replaces it
        raise KeyboardInterrupt

    monkeypatch.setattr("navsim_wajepa.fileio.os.chmod", interrupted)
    with pytest.raises(KeyboardInterrupt):
        footprint.footprint_cli([str(study), "--out", str(earlier)])
    assert earlier.read_text() == '{"an": "earlier look"}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["look.json", "study"]  # no half-written file left beside it
