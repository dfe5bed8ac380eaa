"""Fault-injection table of ``wajepa check-data``: bad arguments, an output path naming an input
(it writes none: the tree is left byte for byte as it was), and an interruption."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Tuple

import pytest
from _openscene_fixture import write_openscene_tree  # tests/ is on the path through tests/conftest.py

from navsim_wajepa.data import check
from navsim_wajepa.data.check import check_data_cli


@pytest.fixture
def tree(tmp_path, monkeypatch):
    monkeypatch.delenv("NUPLAN_MAPS_ROOT", raising=False)
    root = tmp_path / "openscene"
    write_openscene_tree(root, num_frames={"log_a": 14, "log_b": 14}, image_size=(8, 16))
    return root


def snapshot(root: Path) -> Dict[str, Tuple[int, int, bytes]]:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_mode, p.read_bytes())
            for p in sorted(root.rglob("*")) if p.is_file()}


# (row name, argv after ROOT (ROOT given as "{root}" or replaced), expected text on stderr)
USAGE_ERRORS = (
    ("a ROOT that does not exist", ["{root}/no-such-folder"], "no-such-folder is not a folder"),
    ("a ROOT that is a file", ["{root}/navsim_logs/mini/log_a.pkl"], "log_a.pkl is not a folder"),
    ("a split that is not in the tree", ["{root}", "--split", "trainval"], "--split trainval: neither"),
    ("a split that is a path", ["{root}", "--split", "../mini"], "--split must be a folder name"),
    ("an empty split", ["{root}", "--split", ""], "--split must be a folder name"),
    ("zero jobs", ["{root}", "--jobs", "0"], "--jobs: must be a positive integer, got '0'"),
    ("jobs that are not a number", ["{root}", "--jobs", "many"], "--jobs: must be a positive integer, got 'many'"),
)


@pytest.mark.parametrize("argv, expected", [row[1:] for row in USAGE_ERRORS], ids=[row[0] for row in USAGE_ERRORS])
def test_a_bad_argument_is_a_usage_error_that_names_it(tree, capsys, argv, expected):
    before = snapshot(tree)
    with pytest.raises(SystemExit) as caught:
        check_data_cli([a.replace("{root}", str(tree)) for a in argv] + ["--no-progress"])
    assert caught.value.code == 2
    assert expected in capsys.readouterr().err
    assert snapshot(tree) == before


def test_a_maps_folder_that_does_not_exist_is_a_named_problem(tree, capsys):
    rc = check_data_cli([str(tree), "--maps", str(tree / "nowhere"), "--no-progress", "--jobs", "1"])
    out = capsys.readouterr().out
    assert rc == 1 and f"{tree / 'nowhere' / 'nuplan-maps-v1.0.json'}: unreadable map version file" in out


def test_an_empty_tree_is_a_problem_not_a_pass(tmp_path, capsys):
    rc = check_data_cli([str(tmp_path), "--no-progress", "--jobs", "1"])
    out = capsys.readouterr().out
    assert rc == 1 and "no log or scene file found" in out and "PROBLEMS FOUND" in out


def test_check_data_writes_nothing_so_no_output_can_name_an_input(tree, capsys):
    # the row "an output path naming an input" of the other commands: check-data has no output
    # path, and a full run (pool, --decode) leaves every file of the tree as it was
    before = snapshot(tree)
    entries = sorted(os.listdir(tree))
    check_data_cli([str(tree), "--decode", "--jobs", "2", "--no-progress"])
    assert snapshot(tree) == before and sorted(os.listdir(tree)) == entries
    assert "logs:             2 files, 28 frames" in capsys.readouterr().out


def test_an_interrupted_check_exits_130_and_leaves_the_tree_untouched(tree, capsys, monkeypatch):
    before = snapshot(tree)
    real, calls = check.check_file, []

    def interrupted_on_the_second_file(task):
        calls.append(task.path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(check, "check_file", interrupted_on_the_second_file)
    assert check_data_cli([str(tree), "--jobs", "1", "--no-progress"]) == 130
    captured = capsys.readouterr()
    assert "interrupted; nothing was written" in captured.err and "result:" not in captured.out
    assert len(calls) == 2 and snapshot(tree) == before


def _a_worker_that_dies(task):
    os._exit(3)  # as the kernel's out-of-memory killer would end it


def test_a_worker_that_dies_is_an_error_not_a_summary(tree, capsys, monkeypatch):
    monkeypatch.setattr(check, "check_file", _a_worker_that_dies)
    assert check_data_cli([str(tree), "--jobs", "2", "--no-progress"]) == 1
    captured = capsys.readouterr()
    assert "a worker process died" in captured.err and "result:" not in captured.out
