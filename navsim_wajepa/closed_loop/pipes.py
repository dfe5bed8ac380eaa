"""HUGSIM's named pipes, opened so that neither side waits forever for a peer that is gone: a
FIFO is opened non-blocking and polled once a second, and between polls ``alive()`` says whether
the other side still exists (the client checks that its simulator, the process that launched it,
is still its parent; the fake simulator checks that the client process runs) and ``deadline``
bounds the wait. Either failure is a ``PeerGoneError`` naming the pipe."""

from __future__ import annotations

import errno
import os
import pickle
import select
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, List, Optional

from ..fileio import DATA_CLASSES, loads_pickle

POLL_S = 1.0


class PeerGoneError(RuntimeError):
    """The process on the other end of a pipe exited, or did not answer in time."""


def _check(path: Path, alive: Callable[[], bool], deadline: Optional[float], what: str) -> None:
    if not alive():
        raise PeerGoneError(f"{path}: the other side exited while this side waited to {what}")
    if deadline is not None and time.monotonic() > deadline:
        raise PeerGoneError(f"{path}: no answer in time while waiting to {what}")


def read_message(path: Path, alive: Callable[[], bool] = lambda: True, timeout: Optional[float] = None) -> bytes:
    """One message: wait for a writer (checking ``alive`` and the timeout), then read to EOF."""
    deadline = None if timeout is None else time.monotonic() + timeout
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        poller = select.poll()
        poller.register(fd, select.POLLIN | select.POLLHUP)
        while not poller.poll(int(POLL_S * 1000)):  # Linux: no POLLHUP before a writer has connected
            _check(path, alive, deadline, "read")
        os.set_blocking(fd, True)
        chunks = []
        while True:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                return b"".join(chunks)
            chunks.append(chunk)
    finally:
        os.close(fd)


def write_message(path: Path, data: bytes, alive: Callable[[], bool] = lambda: True,
                  timeout: Optional[float] = None) -> None:
    """One message: wait for a reader (checking ``alive`` and the timeout), then write and close."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            break
        except OSError as error:
            if error.errno != errno.ENXIO:  # ENXIO: no reader yet
                raise
        _check(path, alive, deadline, "write")
        time.sleep(min(POLL_S, 0.05))
    try:
        os.set_blocking(fd, True)
        with os.fdopen(fd, "wb", closefd=True) as handle:
            fd = -1
            handle.write(data)
    finally:
        if fd != -1:
            os.close(fd)


def parent_alive(parent_pid: int) -> Callable[[], bool]:
    """``alive`` for a client launched by its simulator: the parent is still the one that launched it
    (an orphan is re-parented to init or a subreaper)."""
    return lambda: os.getppid() == parent_pid


def make_fifos(episode_dir: Path) -> None:
    """HUGSIM's two pipes in an episode folder; either side makes them, whichever starts first."""
    for name in ("obs_pipe", "plan_pipe"):
        try:
            os.mkfifo(Path(episode_dir) / name)
        except FileExistsError:  # made by the other side (or an earlier episode)
            pass


class SimulatorPipes:
    """The simulator's side of one episode: send ``(obs, info)`` on ``obs_pipe``, read the plan (data, never
    code) from ``plan_pipe``, send ``'Done'``. A client that exited (or never opened its pipes) is a
    ``PeerGoneError``, not a wait forever."""

    def __init__(self, episode_dir: Path, client: Optional[subprocess.Popen] = None, timeout: Optional[float] = None):
        self.dir = Path(episode_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.plans: List[Any] = []
        self.alive = (lambda: client.poll() is None) if client is not None else (lambda: True)
        self.timeout = timeout
        make_fifos(self.dir)

    def send(self, message: Any) -> None:
        write_message(self.dir / "obs_pipe", pickle.dumps(message), self.alive, self.timeout)

    def receive_plan(self) -> Any:
        plan = loads_pickle(read_message(self.dir / "plan_pipe", self.alive, self.timeout), DATA_CLASSES,
                            source=str(self.dir / "plan_pipe"))
        self.plans.append(plan)
        return plan

    def send_done(self) -> None:
        self.send("Done")


__all__ = ["PeerGoneError", "SimulatorPipes", "make_fifos", "read_message", "write_message", "parent_alive"]
