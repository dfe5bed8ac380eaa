"""The simulator side of HUGSIM's named-pipe protocol on the synthetic world, and one episode run.

``WorldServer`` is ``fake_hugsim.FakeHugsim``'s contract (the same pipes, messages, keys, dtypes and
shapes) with the world behind it: ``exchange()`` writes one pickled ``(obs, info)`` to ``obs_pipe``, reads
the plan from ``plan_pipe``, checks it as HUGSIM needs it and drives it; ``send_done()`` ends the episode.

``run_episode`` is what HUGSIM's ``closed_loop.py`` does for one scenario: launch the client as
``<launcher ...> <cuda id> <episode folder>`` (stdout and stderr into ``output.txt``), exchange until the
episode ends, send ``'Done'``, wait for the client to exit, then score. It writes, atomically:

- ``eval.json``: HUGSIM's format (``nc, dac, ttc, c, pdms, rc, hdscore`` and per-frame ``details``), only
  for an episode that was scored; as in HUGSIM, none for a client that crashed, answered ``None``, sent a
  plan HUGSIM would refuse, or died;
- ``episode.json``: how the episode ended (``status`` ``scored`` or ``failed`` with the cause), its steps,
  situation tags, red-light violations and collision, and the frames (ego state, plan, rc) for pictures.

A planner may also run in the simulator's own process (``planner=``: ``expert_planner``, or any
``(obs, info) -> plan``); the messages are then not pickled, everything else is the same.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from ..fileio import atomic_write_text
from .fake_hugsim import check_plan
from .hd_score import score_episode
from .pipes import PeerGoneError, SimulatorPipes
from .world_sim import PLAN_DT, STEP_S, WorldSim

Planner = Callable[[Dict[str, Any], Dict[str, Any]], Optional[np.ndarray]]


class WorldServer(SimulatorPipes):
    """One episode of the protocol with the world behind it (see the module docstring)."""

    def __init__(self, sim: WorldSim, episode_dir: Path, client: Optional[subprocess.Popen] = None,
                 timeout: Optional[float] = None):
        super().__init__(episode_dir, client, timeout)
        self.sim = sim

    def exchange(self) -> Optional[np.ndarray]:
        """One step: send (obs, info), read the plan, check it (AssertionError, as HUGSIM), drive it."""
        self.send(self.sim.observation())
        plan = self.receive_plan()
        if plan is not None:
            check_plan(plan)
        self.sim.apply(plan)
        return plan


def expert_planner(sim: WorldSim) -> Planner:
    """The log's own future at 0.5 ... 4.0 s after the current time, as a plan (right, forward) in the ego's
    current frame, so that the expert drives through the same controller as a client. The controller lags
    and cuts corners, so the ego drifts from the log: waypoint k of 8 is the log's position plus
    ``(1 - k / 8)`` of the ego's current offset from it, and the plan starts where the ego is and rejoins the
    log by 4 s. (Measured on the study's 24 held-out windows while building it: the log's positions
    themselves jump back at once and fail HUGSIM's comfort, HD-Score 0.846; the log's plan relative to its
    own pose lets the drift grow into a collision and an exit from the road, 0.922; faded, 0.985.)"""
    ego = sim.world.ego
    steps = np.arange(len(ego.s))
    keep = 1.0 - np.arange(1, 9) / 8.0

    def plan(obs: Dict[str, Any], info: Dict[str, Any]) -> np.ndarray:
        t = sim.t0 + info["timestamp"]
        index = np.clip((t + PLAN_DT * np.arange(0, 9)) / sim.sim_dt, 0, len(ego.s) - 1)
        x, y = np.interp(index, steps, ego.xy[:, 0]), np.interp(index, steps, ego.xy[:, 1])
        x, y = x[1:] + keep * (sim.state.x - x[0]), y[1:] + keep * (sim.state.y - y[0])
        c, s = np.cos(sim.state.yaw), np.sin(sim.state.yaw)
        dx, dy = x - sim.state.x, y - sim.state.y
        return np.stack([-(-s * dx + c * dy), c * dx + s * dy], axis=1)

    return plan


def run_episode(sim: WorldSim, episode_dir: Path, client_argv: Optional[Sequence[str]] = None,
                planner: Optional[Planner] = None, external: bool = False, timeout: float = 100.0,
                env: Optional[Dict[str, str]] = None, cuda_id: str = "0") -> Dict[str, Any]:
    """Run one episode with a launched client (``client_argv``), an in-process ``planner`` or a client
    started by someone else (``external``); write ``eval.json`` (when scored) and ``episode.json``;
    return the episode record."""
    if sum((client_argv is not None, planner is not None, bool(external))) != 1:
        raise ValueError("run_episode needs exactly one of client_argv (a HUGSIM client to launch), planner "
                         "(in-process) or external=True (a client started by someone else)")
    episode_dir = Path(episode_dir)
    episode_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("eval.json", "episode.json"):  # a rerun of this episode replaces both, never one of them
        (episode_dir / stale).unlink(missing_ok=True)
    started = time.time()
    failure = None
    if planner is not None:
        failure = _drive_in_process(sim, planner)
    else:
        failure = _drive_client(sim, episode_dir, None if external else [*client_argv, cuda_id], timeout, env)
    record = sim.ended_by()
    record["wall_s"] = round(time.time() - started, 2)
    record["frames"] = [{"t": f.time_s, "ego": list(f.ego), "rc": f.rc, "collision": f.collision,
                         "plan": None if f.plan_xy is None else f.plan_xy.round(3).tolist()} for f in sim.frames]
    if failure is None and not any(f.plan_xy is not None for f in sim.frames):
        failure = "no plan was scored"
    if failure is None:
        scores = score_episode(sim.frames, sim.obstacles_at_time, sim.drivable)
        atomic_write_text(episode_dir / "eval.json", json.dumps(scores, indent=1) + "\n")
        record.update(status="scored", hdscore=scores["hdscore"])
    else:
        record.update(status="failed", failure=failure)
    atomic_write_text(episode_dir / "episode.json", json.dumps(record, indent=1) + "\n")
    return record


def _drive_in_process(sim: WorldSim, planner: Planner) -> Optional[str]:
    while not sim.done:
        obs, info = sim.observation()
        try:
            plan = planner(obs, info)
            if plan is not None:
                check_plan(plan)
        except Exception as error:  # noqa: BLE001 - the episode fails, named; the run goes on
            return f"the planner raised {type(error).__name__}: {error}"
        sim.apply(plan)
        if plan is None:
            return "the planner answered None"
    return None


def _drive_client(sim: WorldSim, episode_dir: Path, argv: Optional[List[str]], timeout: float,
                  env: Optional[Dict[str, str]]) -> Optional[str]:
    """The protocol's loop with a client: launched from ``argv`` (its log in ``output.txt``), or, with
    ``argv`` None, one started by someone else on the episode's pipes."""
    failure = None
    log = open(episode_dir / "output.txt", "w") if argv is not None else None
    process = None
    try:
        if argv is not None:
            process = subprocess.Popen([*argv, str(episode_dir)], stdout=log, stderr=subprocess.STDOUT, env=env)
        server = WorldServer(sim, episode_dir, client=process, timeout=timeout)
        try:
            while not sim.done:
                try:
                    plan = server.exchange()
                except AssertionError as error:  # HUGSIM asserts on a plan it cannot use
                    failure = f"the client sent a plan HUGSIM refuses: {error}"
                    break
                if plan is None:
                    failure = "the client answered None (see its wajepa_client_errors.log or output.txt)"
                    break
            try:
                server.send_done()
            except PeerGoneError:
                if failure is None:
                    raise
                # a client that answered None may exit at once (the cause is already recorded)
            if process is not None:
                code = process.wait(timeout=timeout)
                if code != 0 and failure is None:
                    failure = f"the client exited with code {code}"
        except PeerGoneError as error:
            failure = f"the client is gone: {error}"
        except subprocess.TimeoutExpired:
            failure = f"the client did not exit within {timeout} s of 'Done'"
    finally:
        if process is not None and process.poll() is None:
            process.kill()
            process.wait()
        if log is not None:
            log.close()
    return failure


__all__ = ["Planner", "WorldServer", "expert_planner", "run_episode", "STEP_S"]
