"""``make-world``, ``demo`` and ``study``'s world writer: data they did not write is refused, never
deleted; two runs into one folder at once are refused naming the other process."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from navsim_wajepa.fileio import OutputPathError
from navsim_wajepa.study.protocol import StudySettings
from navsim_wajepa.study.run import write_study_world
from navsim_wajepa.world.write import LOCK_NAME, WorldLockedError, write_world


def test_the_study_world_writer_refuses_maps_it_did_not_write(tmp_path):
    root = tmp_path / "world"
    (root / "maps").mkdir(parents=True)
    mine = root / "maps" / "my_city.gpkg"
    mine.write_bytes(b"the user's own map")
    with pytest.raises(OutputPathError, match=r"maps.*did not write.*study_world\.json"):
        write_study_world(root, StudySettings.quick(), progress=False)
    assert mine.read_bytes() == b"the user's own map"
    assert not (root / "study_world.json").exists()


def test_demo_with_a_folder_holding_foreign_logs_exits_2_and_keeps_them(tmp_path, run_wajepa):
    logs = tmp_path / "out" / "world" / "navsim_logs" / "study_train"
    logs.mkdir(parents=True)
    (logs / "mine.pkl").write_bytes(b"\x80\x04N.")
    code, _, err = run_wajepa("demo", "--quick", "--no-progress", "--out", tmp_path / "out")
    assert code == 2 and "navsim_logs/study_train" in err and "Traceback" not in err
    assert (logs / "mine.pkl").read_bytes() == b"\x80\x04N."


@pytest.fixture
def other_process():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield proc.pid
    proc.kill()
    proc.wait()


def test_a_second_make_world_into_a_locked_folder_names_the_other_process(tmp_path, other_process, run_wajepa):
    out = tmp_path / "world"
    (tmp_path / LOCK_NAME.format(name="world")).write_text(f"{other_process}\n")
    with pytest.raises(WorldLockedError, match=rf"another make-world \(process {other_process}"):
        write_world(out, num_logs=1, num_frames=14, image_size=(32, 18), maps=False, write_lidar=False)
    code, _, err = run_wajepa("make-world", out, "--logs", "1", "--frames", "14", "--no-maps")
    assert code == 2 and str(other_process) in err
    assert not out.exists()


def test_a_lock_left_by_a_killed_make_world_is_taken_over(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lock = tmp_path / LOCK_NAME.format(name="world")
    lock.write_text(dead.stdout)
    info = write_world(tmp_path / "world", num_logs=1, num_frames=14, image_size=(32, 18), maps=False, write_lidar=False)
    assert info.log_names and not lock.exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_output_folder_is_named_before_anything_is_built(tmp_path, run_wajepa):
    tmp_path.chmod(0o555)
    try:
        code, _, err = run_wajepa("make-world", tmp_path / "world", "--logs", "1")
    finally:
        tmp_path.chmod(0o755)
    assert code == 2 and "not writable" in err
