"""``wajepa action-stats``: its ``--out`` never replaces a log, a file under the ``--logs`` folder, a
directory or (without ``--force``) a file that is not JSON; each refused before any log is read."""

from __future__ import annotations

import pickle

import pytest
from fault_helpers import assert_unchanged, snapshot


@pytest.fixture
def logs(tmp_path):
    folder = tmp_path / "navsim_logs"
    folder.mkdir()
    (folder / "log_a.pkl").write_bytes(pickle.dumps([{"token": "a"}]))
    return folder


def test_out_naming_a_log_inside_the_logs_folder_is_refused(logs, run_wajepa):
    before = snapshot([logs])
    code, _, err = run_wajepa("action-stats", "--logs", logs, "--out", logs / "log_a.pkl")
    assert code == 2 and "one of this command's inputs" in err and str(logs) in err
    assert_unchanged(before, [logs])


def test_out_naming_a_directory_is_refused(logs, tmp_path, run_wajepa):
    code, _, err = run_wajepa("action-stats", "--logs", logs, "--out", tmp_path)
    assert code == 2 and "is a directory" in err and "Traceback" not in err


def test_out_naming_a_pickle_elsewhere_needs_force(logs, tmp_path, run_wajepa):
    other = tmp_path / "other.pkl"
    other.write_bytes(pickle.dumps({"not": "json"}))
    code, _, err = run_wajepa("action-stats", "--logs", logs, "--out", other)
    assert code == 2 and "holds a pickle file" in err and "--force" in err
    assert pickle.loads(other.read_bytes()) == {"not": "json"}
