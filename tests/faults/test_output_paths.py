"""The generic table: every ``wajepa`` sub-command that writes files, with its output argument
pointed at one of its inputs (or, for a command without input files, at a file it must not
replace). Each must exit with code 2, name the path, print no traceback and change no file.

The commands come from ``cli.COMMANDS``, and their output options from their own ``--help``, so a
new command with an ``--out``-like option fails ``test_every_command_has_a_row`` until it gets a
row here (or is listed, with its reason, as writing no file)."""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Callable, Dict, List, Tuple

import pytest
from fault_helpers import assert_unchanged, snapshot
from test_stats import write_one_stage_csv

from navsim_wajepa.cli import COMMANDS

# command -> why it writes no file (it prints to stdout only)
WRITES_NO_FILE = {
    "hugsim-stats": "prints its tables to stdout (--format md|csv|json)",
    "navsim-searchpath": "prints one override to stdout",
    "check-data": "prints its summary to stdout and reads the tree only",
}
# options and positionals whose value is a path the command writes
OUT_LIKE = re.compile(r"(?<![\w-])(--out|--json|out)(?![\w-])")


def _pickle(path: Path) -> Path:
    path.write_bytes(pickle.dumps([{"token": "a", "ego2global_translation": [0.0, 0.0, 0.0]}]))
    return path


def _checkpoint(path: Path) -> Path:
    import torch

    torch.save({"state_dict": {"model.w": torch.zeros(2)}}, path)
    return path


Row = Callable[[Path], Tuple[List[str], Path]]  # tmp folder -> (argv after the command name, the protected input)


def _stats(tmp: Path):
    a = write_one_stage_csv(tmp / "a.csv", 0.5, seed=1)
    b = write_one_stage_csv(tmp / "b.csv", 0.6, seed=2)
    return [str(a), str(b), "--out", str(a)], a


def _action_stats(tmp: Path):
    log = _pickle(tmp / "log.pkl")
    return ["--logs", str(log), "--out", str(log)], log


def _profile(tmp: Path):  # no input files: --json at a pickle it must not replace
    other = _pickle(tmp / "world.pkl")
    return ["--tiny", "--json", str(other)], other


def _make_world(tmp: Path):  # no input files: OUT at a file
    other = _pickle(tmp / "log.pkl")
    return [str(other), "--logs", "1"], other


def _score(tmp: Path):
    ckpt = _checkpoint(tmp / "agent.ckpt")
    return ["--out", str(ckpt), f"agent.checkpoint_path={ckpt}", "train_test_split=navtest"], ckpt


def _demo(tmp: Path):
    other = _pickle(tmp / "log.pkl")
    return ["--quick", "--out", str(other)], other


def _study(tmp: Path):
    other = _pickle(tmp / "log.pkl")
    return ["--quick", "--out", str(other)], other


def _pretrain(tmp: Path):
    ckpt = _checkpoint(tmp / "last.ckpt")
    return ["--config-name", "pretrain_tiny", "--resume", str(ckpt), "data.root=/nonexistent", f"output_dir={ckpt}"], ckpt


def _doctor(tmp: Path):  # no input files: --json at a pickle it must not replace
    other = _pickle(tmp / "log.pkl")
    return ["--json", str(other)], other


def _closed_loop(tmp: Path):  # the world folder as the results folder
    world = tmp / "world"
    (world / "synthetic_world" / "cl").mkdir(parents=True)
    return ["run", "--world", str(world), "--split", "cl", "--planners", "cv", "--out", str(world)], world


def _footprint(tmp: Path):  # the study's own results.json as the look's JSON
    study = tmp / "study"
    (study / "world").mkdir(parents=True)
    (study / "world" / "study_world.json").write_text("{}\n")
    (study / "results.json").write_text('{"settings": {}}\n')
    return [str(study), "--out", str(study / "results.json")], study / "results.json"


ROWS: Dict[str, Row] = {
    "stats": _stats, "action-stats": _action_stats, "profile": _profile, "make-world": _make_world,
    "score": _score, "demo": _demo, "study": _study, "pretrain": _pretrain, "doctor": _doctor,
    "closed-loop": _closed_loop, "footprint": _footprint,
}


def test_every_command_has_a_row(run_wajepa):
    """Every registered command is in the table or says why it writes no file; every command whose
    --help names an output option is in the table."""
    assert set(ROWS) | set(WRITES_NO_FILE) == set(COMMANDS), "a wajepa command without a row in tests/faults"
    for name in COMMANDS:
        code, out, _ = run_wajepa(name, "--help")
        assert code == 0
        usage = out.split("\n\n", 1)[0]  # argparse's usage block: the options and positionals
        if OUT_LIKE.search(usage) and name not in ROWS:
            pytest.fail(f"wajepa {name} has an output option but no row in ROWS")


@pytest.mark.parametrize("name", sorted(ROWS))
def test_an_output_path_that_names_an_input_is_refused_and_changes_nothing(name, tmp_path, run_wajepa):
    argv, protected = ROWS[name](tmp_path)
    before = snapshot([tmp_path])
    code, out, err = run_wajepa(name, *argv)
    assert code == 2, (out, err)
    assert str(protected) in err, err
    assert "Traceback" not in err
    assert_unchanged(before, [tmp_path])


def test_stats_refuses_to_replace_a_file_of_another_kind_without_force(tmp_path, run_wajepa):
    a = write_one_stage_csv(tmp_path / "a.csv", 0.5, seed=1)
    b = write_one_stage_csv(tmp_path / "b.csv", 0.6, seed=2)
    other = write_one_stage_csv(tmp_path / "seed_3.csv", 0.7, seed=3)  # a score CSV that is not an input
    before = snapshot([tmp_path])
    code, _, err = run_wajepa("stats", a, b, "--out", other)
    assert code == 2 and "score CSV" in err and str(other) in err and "--force" in err
    assert_unchanged(before, [tmp_path])
    assert run_wajepa("stats", a, b, "--out", other, "--force")[0] == 0
    assert other.read_text().startswith("|")


def test_stats_out_naming_a_directory_is_a_named_error(tmp_path, run_wajepa):
    a = write_one_stage_csv(tmp_path / "a.csv", 0.5, seed=1)
    code, _, err = run_wajepa("stats", a, "--out", tmp_path)
    assert code == 2 and "is a directory" in err and str(tmp_path) in err and "Traceback" not in err


def test_stats_replaces_its_own_earlier_table(tmp_path, run_wajepa):
    a = write_one_stage_csv(tmp_path / "a.csv", 0.5, seed=1)
    b = write_one_stage_csv(tmp_path / "b.csv", 0.6, seed=2)
    table = tmp_path / "table.md"
    table.write_text("| old |\n")
    assert run_wajepa("stats", a, b, "--out", table)[0] == 0
    assert "old" not in table.read_text()


def test_a_hard_link_to_an_input_counts_as_that_input(tmp_path, run_wajepa):
    a = write_one_stage_csv(tmp_path / "a.csv", 0.5, seed=1)
    b = write_one_stage_csv(tmp_path / "b.csv", 0.6, seed=2)
    link = tmp_path / "link.md"
    link.hardlink_to(a) if hasattr(link, "hardlink_to") else __import__("os").link(a, link)
    before = snapshot([tmp_path])
    code, _, err = run_wajepa("stats", a, b, "--out", link)
    assert code == 2 and "one of this command's inputs" in err
    assert_unchanged(before, [tmp_path])
