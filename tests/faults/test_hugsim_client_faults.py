"""The HUGSIM client and its simulator: neither waits forever for the other. A client that fails at
start-up answers the first observation with ``None`` (and names the cause); a simulator that died
without ``'Done'`` makes the client exit; the fake simulator times out on a client that never
opens its pipes or has exited."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _processes import process_ended

from navsim_wajepa.closed_loop import fake_hugsim
from navsim_wajepa.closed_loop.hugsim import HugsimPlanner, serve
from navsim_wajepa.closed_loop.pipes import PeerGoneError

CLIENT = [sys.executable, "-m", "navsim_wajepa.closed_loop.hugsim"]
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def _client(episode: Path, checkpoint: str) -> subprocess.Popen:
    return subprocess.Popen([*CLIENT, str(episode), "--checkpoint", checkpoint, "--device", "cpu",
                             "--agent-config", "wa_jepa_agent_tiny"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, env=ENV)


def test_a_client_that_fails_at_start_up_answers_none_and_names_the_cause(tmp_path):
    episode = tmp_path / "scene_easy_00"
    episode.mkdir()
    process = _client(episode, str(tmp_path / "missing.ckpt"))
    try:
        sim = fake_hugsim.FakeHugsim(episode, client=process, timeout=120)
        assert sim.exchange() is None  # the simulator sees the failure: HUGSIM ends the episode
        assert process.wait(timeout=60) == 1
    finally:
        process.kill()
    assert "missing.ckpt" in (episode / "wajepa_client_errors.log").read_text()


def test_the_fake_simulator_times_out_on_a_client_that_never_opens_its_pipes(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        sim = fake_hugsim.FakeHugsim(tmp_path / "ep", client=sleeper, timeout=2)
        start = time.monotonic()
        with pytest.raises(PeerGoneError, match="obs_pipe: no answer in time"):
            sim.exchange()
        assert time.monotonic() - start < 10
    finally:
        sleeper.kill()
        sleeper.wait()


def test_the_fake_simulator_notices_a_client_that_exited(tmp_path):
    quitter = subprocess.Popen([sys.executable, "-c", "pass"])
    quitter.wait()
    sim = fake_hugsim.FakeHugsim(tmp_path / "ep", client=quitter)
    with pytest.raises(PeerGoneError, match="the other side exited"):
        sim.exchange()


def test_a_client_whose_simulator_died_without_done_exits(tmp_path):
    from types import SimpleNamespace

    planner = HugsimPlanner(SimpleNamespace(config=SimpleNamespace(history_frames=4, cameras=["cam_f0"])))
    start = time.monotonic()
    with pytest.raises(PeerGoneError, match="obs_pipe: the other side exited"):
        serve(planner, tmp_path, alive=lambda: False)
    assert time.monotonic() - start < 5


def test_an_orphaned_client_process_exits_when_its_launcher_dies(tmp_path):
    """The launcher starts the client and dies without a word; the client (re-parented) must exit."""
    episode = tmp_path / "ep"
    episode.mkdir()
    launcher = (f"import subprocess, sys; p = subprocess.Popen({CLIENT + [str(episode), '--checkpoint', 'none.ckpt', '--device', 'cpu']!r}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL); "
                # wait until the client runs (it has logged its start-up failure), then die without a word
                f"import os, time; [time.sleep(0.2) for _ in range(300) if not os.path.exists({str(episode / 'wajepa_client_errors.log')!r})]; "
                "print(p.pid, flush=True)")
    pid = int(subprocess.run([sys.executable, "-c", launcher], capture_output=True, text=True, env=ENV,
                             timeout=60).stdout.split()[0])
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if process_ended(pid):
            return
        time.sleep(0.5)
    os.kill(pid, 9)
    pytest.fail("the orphaned client was still waiting 90 s after its launcher died")
