import os
import stat

import pytest

from navsim_wajepa.fileio import (
    FolderInUseError,
    atomic_path,
    atomic_write_bytes,
    atomic_write_text,
    file_sha256,
    folder_lock,
)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_written_files_have_the_content_and_the_mode_of_a_new_file(tmp_path):
    expected = 0o666 & ~_umask()
    atomic_write_text(tmp_path / "a" / "results.json", '{"x": 1}\n')
    atomic_write_bytes(tmp_path / "b.pkl", b"\x80\x04N.")
    with atomic_path(tmp_path / "c.txt") as tmp:
        tmp.write_text("via atomic_path")
    assert (tmp_path / "a" / "results.json").read_text() == '{"x": 1}\n'
    assert (tmp_path / "b.pkl").read_bytes() == b"\x80\x04N."
    assert (tmp_path / "c.txt").read_text() == "via atomic_path"
    for path in (tmp_path / "a" / "results.json", tmp_path / "b.pkl", tmp_path / "c.txt"):
        assert _mode(path) == expected, oct(_mode(path))
    plain = tmp_path / "plain.txt"
    plain.write_text("")
    assert _mode(plain) == expected  # what open() gives a new file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b.pkl", "c.txt", "plain.txt"]


def test_overwriting_replaces_the_content_and_leaves_no_temporary_file(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "old")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_an_error_inside_the_block_leaves_no_file_and_no_temporary_file(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_an_error_keeps_the_previous_file_untouched(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "previous")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "previous"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_suffix_names_the_temporary_file_and_a_recreated_temporary_file_is_renamed(tmp_path):
    target = tmp_path / "map.gpkg"
    with atomic_path(target, suffix=".gpkg") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".gpkg") and tmp.name != target.name
        tmp.unlink()  # a writer that insists on creating the file itself
        tmp.write_bytes(b"data")
    assert target.read_bytes() == b"data"
    assert _mode(target) == 0o666 & ~_umask()
    assert [p.name for p in tmp_path.iterdir()] == ["map.gpkg"]


def test_file_sha256_is_what_sha256sum_prints_across_block_boundaries(tmp_path):
    import hashlib

    for size in (0, 1, (1 << 20) - 1, 1 << 20, (1 << 20) + 1, 3 << 20):
        data = bytes(range(256)) * (size // 256) + bytes(size % 256)
        path = tmp_path / f"f{size}"
        path.write_bytes(data)
        assert file_sha256(path) == hashlib.sha256(data).hexdigest(), size


def test_a_folder_lock_refuses_a_second_holder_and_is_removed_and_free_again_after_the_block(tmp_path):
    with folder_lock(tmp_path / "out", "wajepa study") as path:
        assert path == tmp_path / "out" / ".lock" and f"pid {os.getpid()} on " in path.read_text()
        with pytest.raises(FolderInUseError, match=r"out: another wajepa study is writing this folder \(pid \d+"):
            with folder_lock(tmp_path / "out", "wajepa study"):
                pass
        assert path.exists()  # the refused run left the holder's lock alone
    assert not path.exists()
    with folder_lock(tmp_path / "out", "wajepa study", tmp_path / "beside.lock") as path:  # released: a later run takes it
        assert path == tmp_path / "beside.lock"


def test_the_lock_of_a_killed_holder_is_released_by_the_kernel(tmp_path):
    import signal
    import subprocess
    import sys

    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom navsim_wajepa.fileio import folder_lock\n"
         f"with folder_lock({str(tmp_path)!r}, 'wajepa study'):\n    print('held', flush=True)\n    time.sleep(600)\n"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderInUseError, match=f"pid {holder.pid} on "):
            with folder_lock(tmp_path, "wajepa study"):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    assert (tmp_path / ".lock").exists()  # a killed holder cannot remove its file, and needs not: no process holds it
    with folder_lock(tmp_path, "wajepa study") as path:  # no stale lock to delete by hand
        assert f"pid {os.getpid()} on " in path.read_text()


def test_a_run_that_opened_a_lock_file_its_holder_then_removed_locks_the_file_now_there(tmp_path, monkeypatch):
    import fcntl

    from navsim_wajepa import fileio

    lock, real_flock = tmp_path / ".lock", fcntl.flock
    flocks = []

    def flock(fd, operation):  # the holder ends between our open() and our flock(): its file goes, a new run's comes
        if not flocks:
            lock.unlink()
            lock.write_text("pid 1 on elsewhere\n")
        flocks.append(fd)
        return real_flock(fd, operation)

    monkeypatch.setattr(fcntl, "flock", flock)
    with fileio.folder_lock(tmp_path, "wajepa study") as path:
        assert len(flocks) == 2 and f"pid {os.getpid()} on " in path.read_text()
