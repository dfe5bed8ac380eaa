"""``make-world``, ``demo`` and ``study``'s world writer: data they did not write is refused, never
deleted; two runs into one folder at once are refused naming the other process."""

from __future__ import annotations

import errno
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from navsim_wajepa.fileio import FolderInUseError, OutputPathError
from navsim_wajepa.study.protocol import StudySettings
from navsim_wajepa.study.run import write_study_world
from navsim_wajepa.world.write import LOCK_NAME, write_world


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
def other_process(tmp_path):
    """Another make-world's process, holding the lock of ``tmp_path/world`` until the test ends."""
    code = ("import sys, time\nfrom pathlib import Path\nfrom navsim_wajepa.world.write import world_lock\n"
            f"with world_lock(Path({str(tmp_path / 'world')!r})):\n    print('held', flush=True)\n    time.sleep(600)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    yield proc.pid
    proc.kill()
    proc.wait()


def test_a_second_make_world_into_a_locked_folder_names_the_other_process(tmp_path, other_process, run_wajepa):
    out = tmp_path / "world"
    with pytest.raises(FolderInUseError, match=rf"another make-world is writing this folder \(pid {other_process} on "):
        write_world(out, num_logs=1, num_frames=14, image_size=(32, 18), maps=False, write_lidar=False)
    code, _, err = run_wajepa("make-world", out, "--logs", "1", "--frames", "14", "--no-maps")
    assert code == 2 and f"pid {other_process}" in err and "Traceback" not in err
    assert not out.exists()


def test_a_lock_left_by_a_killed_make_world_is_taken_over(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lock = tmp_path / LOCK_NAME.format(name="world")
    lock.write_text(f"pid {dead.stdout.strip()} on this host\n")  # a file with no process holding it
    info = write_world(tmp_path / "world", num_logs=1, num_frames=14, image_size=(32, 18), maps=False, write_lidar=False)
    assert info.log_names and not lock.exists()


def _writable_by_a_user(folder) -> bool:
    """What the kernel answers a user who is not root: the owner's write and search bits."""
    mode = os.stat(folder).st_mode
    return bool(mode & stat.S_IWUSR) and bool(mode & stat.S_IXUSR)


@pytest.fixture
def as_a_user(monkeypatch):
    """Permissions as a user who is not root sees them, also when the suite runs as root (who writes
    into read-only folders): ``os.access`` in the output-path check, and make-world's writes into its
    folder (the commit's journal and renames), answer from the mode bits, raising PermissionError."""
    from navsim_wajepa import fileio
    from navsim_wajepa.world import write as world_write

    real_access, real_write, real_move = os.access, world_write.atomic_write_text, world_write._move

    def access(path, mode, *args, **kwargs):
        if mode & os.W_OK and os.path.isdir(path) and not _writable_by_a_user(path):
            return False
        return real_access(path, mode, *args, **kwargs)

    def refused(path):
        folder = Path(path).parent
        if not _writable_by_a_user(folder):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    def atomic_write_text(path, text):
        refused(path)
        real_write(path, text)

    def move(src, dst):
        refused(src)
        refused(dst)
        real_move(src, dst)

    monkeypatch.setattr(fileio.os, "access", access)
    monkeypatch.setattr(world_write, "atomic_write_text", atomic_write_text)
    monkeypatch.setattr(world_write, "_move", move)


def test_a_read_only_output_folder_is_named_before_anything_is_built(tmp_path, as_a_user, run_wajepa):
    tmp_path.chmod(0o555)
    try:
        code, _, err = run_wajepa("make-world", tmp_path / "world", "--logs", "1", "--frames", "14", "--no-maps")
    finally:
        tmp_path.chmod(0o755)
    assert code == 2 and f"the folder {tmp_path} is not writable" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []  # no staging folder, no lock


def test_an_output_folder_made_read_only_during_the_build_is_named_at_the_commit(tmp_path, as_a_user, run_wajepa,
                                                                                   monkeypatch):
    """The folder was writable when make-world checked it and became read-only while the world was built
    (or the check's answer was wrong, as on some network file systems): the commit's PermissionError is
    a message naming the file in the folder, exit code 2, and the staged world is removed."""
    from navsim_wajepa.world import write as world_write

    out = tmp_path / "world"
    out.mkdir()
    real_split_yaml = world_write.split_yaml

    def split_yaml(*args, **kwargs):  # the last step before the commit: every log is built and staged
        out.chmod(0o555)
        return real_split_yaml(*args, **kwargs)

    monkeypatch.setattr(world_write, "split_yaml", split_yaml)
    try:
        code, _, err = run_wajepa("make-world", out, "--logs", "1", "--frames", "14", "--no-maps", "--no-lidar")
    finally:
        out.chmod(0o755)
    assert code == 2 and f"cannot write {out}" in err and "Traceback" not in err, err
    assert list(out.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["world"]


@pytest.fixture(scope="module")
def situations_file(tmp_path_factory):
    """A small world's situations.json and the (log, token) pairs of its logs."""
    from navsim_wajepa.devkit.scene_loading import OpenSceneLogs
    from navsim_wajepa.devkit.training import scene_entries

    root = tmp_path_factory.mktemp("situations") / "world"
    write_world(root, num_logs=2, num_frames=20, image_size=(32, 18), maps=False, write_lidar=False)
    entries = [(log, token) for log, token, _ in scene_entries(OpenSceneLogs.from_data_root(root, "mini"))]
    return root / "synthetic_world" / "mini" / "situations.json", entries


def _num_scenes_off(data, entries):
    data["num_scenes"] += 1
    return "'num_scenes' is"


def _share_off(data, entries):
    tag = next(iter(data["scenes"].values()))["tag"]
    data["shares"][tag] += 0.25
    return f"'shares' says {tag}="


def _tag_not_in_tags(data, entries):
    entry = next(iter(data["scenes"].values()))
    entry["tags"] = [t for t in entry["tags"] if t != entry["tag"]] or ["something_else"]
    return "which is not one of its 'tags'"


def _scene_under_another_log(data, entries):
    log, token = entries[0]
    data["scenes"][token]["log"] = "another_log"
    return f"scene {token!r} is listed under log 'another_log', but it is a scene of log {log!r}"


def _scene_missing(data, entries):
    del data["scenes"][entries[-1][1]]
    data["num_scenes"] -= 1
    data["shares"] = {}  # no shares to disagree: only the missing scene is named
    return f"scene {entries[-1][1]!r} of log {entries[-1][0]!r} has no situation tag"


SITUATIONS_ROWS = {"num_scenes is not the number of scenes": _num_scenes_off,
                   "a share that is not the scenes' share": _share_off, "a tag that is not one of its tags": _tag_not_in_tags,
                   "a scene listed under another log": _scene_under_another_log, "a scene of the logs not listed": _scene_missing}


@pytest.mark.parametrize("case", sorted(SITUATIONS_ROWS))
def test_a_situations_json_that_contradicts_itself_or_its_logs_is_named(case, situations_file, tmp_path):
    from navsim_wajepa.world.situations import read_situations

    original, entries = situations_file
    assert read_situations(original, entries)  # the world's own file agrees with itself and its logs
    data = json.loads(original.read_text())
    message = SITUATIONS_ROWS[case](data, entries)
    edited = tmp_path / "situations.json"
    edited.write_text(json.dumps(data))
    with pytest.raises(ValueError) as error:
        read_situations(edited, entries)
    assert message in str(error.value) and str(edited) in str(error.value)
