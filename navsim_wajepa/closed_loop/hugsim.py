"""Zero-shot HUGSIM closed loop: HUGSIM's ``(obs, info)`` -> a NAVSIM ``AgentInput`` -> WA-JEPA -> a plan.

``HugsimPlanner.step(obs, info)`` is the transport-free core:

- cameras: HUGSIM's ``CAM_FRONT_LEFT, CAM_FRONT, CAM_FRONT_RIGHT, CAM_BACK`` (450 x 800 RGB) become
  NAVSIM's ``cam_l0, cam_f0, cam_r0, cam_b0`` and go through the agent's own feature builder, which crops
  and resizes them as it does NAVSIM's 1920 x 1080 images (both are 16:9). On Waymo and KITTI-360
  scenarios HUGSIM renders the ``BACK`` cameras black;
- history: HUGSIM asks for a plan every 0.25 s (4 Hz); WA-JEPA's 4 history frames are 0.5 s apart (2 Hz),
  so the planner keeps every step and uses steps k, k-2, k-4, k-6, repeating the first step at the start
  of an episode;
- ego poses: from ``info['ego_box']`` (x forward, y left, yaw counter-clockwise: NAVSIM's convention),
  each relative to the current pose. The origin is HUGSIM's front camera, not NAVSIM's rear axle; like
  the other NAVSIM clients we do not correct for the offset;
- ego status: velocity ``[ego_velo, 0]``, acceleration ``[accelerate, 0]``;
- command: HUGSIM's ground-truth ``info['command']`` (0 right, 1 left, 2 forward) mapped to NAVSIM's
  one-hot ``[left, straight, right, unknown]`` (the paper's protocol), or ``command="straight"``, the fixed
  straight command of the LTF and DrivoR clients;
- plan: the 8 poses at 0.5 s become a float ``(8, 2)`` array in HUGSIM's ``(right, forward)`` frame.

``serve`` speaks HUGSIM's named-pipe protocol (``closed_loop.py`` at ead17f2): per step, one pickle
``(obs, info)`` read from ``obs_pipe`` to EOF, one pickled plan written to ``plan_pipe``; the string
``'Done'`` ends the episode. An internal error is answered with ``None`` (HUGSIM then ends the episode)
and its traceback is written to ``wajepa_client_errors.log`` in the episode folder, so the simulator is
never left waiting.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import traceback
import warnings
from collections import deque
from pathlib import Path
from typing import Any, Callable, Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..fileio import DATA_CLASSES, loads_pickle
from .pipes import PeerGoneError, make_fifos, parent_alive, read_message, write_message

HUGSIM_TO_NAVSIM_CAMERAS: Dict[str, str] = {
    "CAM_FRONT_LEFT": "cam_l0", "CAM_FRONT": "cam_f0", "CAM_FRONT_RIGHT": "cam_r0", "CAM_BACK": "cam_b0",
}
# HUGSIM's command (0 right, 1 left, 2 forward) -> index of NAVSIM's one-hot [left, straight, right, unknown]
HUGSIM_COMMAND_TO_NAVSIM = {0: 2, 1: 0, 2: 1}
STRAIGHT = 1
STEPS_PER_HISTORY_FRAME = 2  # 0.5 s history spacing / 0.25 s HUGSIM step
COMMANDS = ("ground_truth", "straight")
HUGSIM_IMAGE_SIZE = (450, 800)  # (height, width) of HUGSIM's cameras
_WARNED_SIZES: set = set()


class HugsimInputError(ValueError):
    """An observation or info that does not have HUGSIM's keys, shapes or dtypes."""


def navsim_command(hugsim_command: Any, mode: str = "ground_truth") -> np.ndarray:
    """NAVSIM's driving-command one-hot for HUGSIM's ``info['command']``."""
    if mode not in COMMANDS:
        raise ValueError(f"command mode must be one of {COMMANDS}, got {mode!r}")
    one_hot = np.zeros(4, dtype=np.float32)
    if mode == "straight":
        one_hot[STRAIGHT] = 1.0
        return one_hot
    if int(hugsim_command) not in HUGSIM_COMMAND_TO_NAVSIM:
        raise HugsimInputError(f"info['command'] must be 0 (right), 1 (left) or 2 (forward), got {hugsim_command!r}")
    one_hot[HUGSIM_COMMAND_TO_NAVSIM[int(hugsim_command)]] = 1.0
    return one_hot


def to_hugsim_plan(poses: np.ndarray) -> np.ndarray:
    """NAVSIM poses ``[K, 3]`` (x forward, y left, heading) -> HUGSIM's ``[K, 2]`` (right, forward)."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.stack([-poses[:, 1], poses[:, 0]], axis=1)


def _camera_image(obs: Dict[str, Any], name: str) -> np.ndarray:
    rgb = obs.get("rgb")
    if not isinstance(rgb, dict) or name not in rgb:
        have = sorted(rgb) if isinstance(rgb, dict) else type(rgb).__name__
        raise HugsimInputError(f"obs['rgb'] has no camera {name!r} (has {have})")
    image = np.asarray(rgb[name])
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise HugsimInputError(f"obs['rgb'][{name!r}] must be uint8 (H, W, 3), got {image.dtype} {image.shape}")
    if image.shape[:2] != HUGSIM_IMAGE_SIZE and (name, image.shape) not in _WARNED_SIZES:
        _WARNED_SIZES.add((name, image.shape))
        warnings.warn(f"HUGSIM camera {name} is {image.shape[1]}x{image.shape[0]}, not HUGSIM's "
                      f"{HUGSIM_IMAGE_SIZE[1]}x{HUGSIM_IMAGE_SIZE[0]}; it is cropped to the model's aspect and resized",
                      stacklevel=2)
    return image


def sensor_cameras(agent) -> Tuple[str, ...]:
    """The NAVSIM cameras a NAVSIM agent asks for (``get_sensor_config()``: a camera that is ``True`` or
    lists frames); none for an agent without a sensor config. An agent that needs the lidar cannot be
    driven by HUGSIM, which renders cameras only: a ``ValueError`` that says so."""
    get = getattr(agent, "get_sensor_config", None)
    if get is None:
        return ()
    sensors = get()
    if getattr(sensors, "lidar_pc", False):
        raise ValueError(f"{type(agent).__name__} asks for the lidar (its sensor config's lidar_pc), which HUGSIM "
                         "does not render; only camera and ego-status agents can be HUGSIM clients")
    return tuple(name for name in ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
                 if getattr(sensors, name, False))


class HugsimPlanner:
    """Planning for one HUGSIM episode at a time (``reset`` between episodes): WA-JEPA (its batched
    sampling, one seed per step), or any NAVSIM agent through its ``compute_trajectory``, given 4 history
    frames and the cameras its sensor config asks for (``sensor_cameras``)."""

    def __init__(self, agent, command: str = "ground_truth", seed: int = 0):
        if command not in COMMANDS:
            raise ValueError(f"command must be one of {COMMANDS}, got {command!r}")
        self.agent, self.command, self.seed = agent, command, int(seed)
        config = getattr(agent, "config", None)
        self.history_frames = int(getattr(config, "history_frames", 4))
        self.cameras = tuple(getattr(config, "cameras", ()) or ()) if config is not None else sensor_cameras(agent)
        missing = [c for c in self.cameras if c not in HUGSIM_TO_NAVSIM_CAMERAS.values()]
        if missing:
            raise ValueError(f"the agent uses cameras {missing}, which HUGSIM's rig does not map to")
        self._steps: Deque[Tuple[Dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]] = deque(
            maxlen=STEPS_PER_HISTORY_FRAME * (self.history_frames - 1) + 1)
        self.step_count = 0

    def reset(self) -> None:
        self._steps.clear()
        self.step_count = 0

    def _record(self, obs: Dict[str, Any], info: Dict[str, Any]) -> None:
        for key in ("ego_box", "ego_velo", "accelerate", "command"):
            if key not in info:
                raise HugsimInputError(f"info has no {key!r} (HUGSIM's info keys: ego_box, ego_velo, accelerate, command, ...)")
        box = np.asarray(info["ego_box"], dtype=np.float64).reshape(-1)
        if box.shape != (7,) or not np.isfinite(box).all():
            raise HugsimInputError(f"info['ego_box'] must be 7 finite numbers [x, y, z, w, l, h, yaw], got {info['ego_box']!r}")
        speed, accel = float(info["ego_velo"]), float(info["accelerate"])
        if not (np.isfinite(speed) and np.isfinite(accel)):
            raise HugsimInputError(f"info['ego_velo'] and info['accelerate'] must be finite, got {speed}, {accel}")
        images = {HUGSIM_TO_NAVSIM_CAMERAS[h]: _camera_image(obs, h) for h in HUGSIM_TO_NAVSIM_CAMERAS
                  if HUGSIM_TO_NAVSIM_CAMERAS[h] in self.cameras}
        pose = np.array([box[0], box[1], box[6]])
        self._steps.append((images, pose, np.array([speed, 0.0], dtype=np.float32),
                            np.array([accel, 0.0], dtype=np.float32)))

    def history_indices(self) -> List[int]:
        """Indices into the kept steps of the history frames, oldest first (the first step repeated)."""
        last = len(self._steps) - 1
        return [max(0, last - STEPS_PER_HISTORY_FRAME * k) for k in range(self.history_frames - 1, -1, -1)]

    def agent_input(self, command: np.ndarray):
        """The NAVSIM ``AgentInput`` of the kept history (poses relative to the current one)."""
        from ..devkit import (
            CAMERA_FIELD_NAMES,
            AgentInput,
            Camera,
            Cameras,
            EgoStatus,
            Lidar,
        )
        from ..geometry import convert_absolute_to_relative_se2_array

        steps = [self._steps[i] for i in self.history_indices()]
        local_poses = convert_absolute_to_relative_se2_array(steps[-1][1], np.stack([step[1] for step in steps]))
        statuses, cameras, lidars = [], [], []
        for (images, _, velocity, acceleration), pose in zip(steps, local_poses):
            statuses.append(EgoStatus(ego_pose=pose.astype(np.float32), ego_velocity=velocity,
                                      ego_acceleration=acceleration, driving_command=command))
            views = {name: Camera() for name in CAMERA_FIELD_NAMES}
            for name, image in images.items():
                views[name] = Camera(image=image)
            cameras.append(Cameras(**views))
            lidars.append(Lidar())
        return AgentInput(ego_statuses=statuses, cameras=cameras, lidars=lidars)

    @torch.no_grad()
    def step(self, obs: Dict[str, Any], info: Dict[str, Any]) -> np.ndarray:
        """One HUGSIM step -> the plan, float64 ``(8, 2)`` (right, forward) at 0.5 s."""
        self._record(obs, info)
        command = navsim_command(info["command"], self.command)
        agent_input = self.agent_input(command)
        if hasattr(self.agent, "sample_trajectories"):
            features = {}
            for builder in self.agent.get_feature_builders():
                features.update(builder.compute_features(agent_input))
            batch = {k: v.unsqueeze(0) for k, v in features.items()}
            poses = self.agent.sample_trajectories(batch, [self.seed + self.step_count])[0, 0].float().cpu().numpy()
        else:  # any NAVSIM agent
            poses = np.asarray(self.agent.compute_trajectory(agent_input).poses, dtype=np.float64)
        self.step_count += 1
        plan = to_hugsim_plan(poses)
        if plan.shape != (8, 2) or not np.isfinite(plan).all():
            raise RuntimeError(f"the agent returned a plan of shape {plan.shape} with non-finite values")
        return plan


# ------------------------------------------------------------------------------------- transport


def serve(planner: HugsimPlanner, episode_dir: Path, max_steps: Optional[int] = None,
          alive: Callable[[], bool] = lambda: True) -> int:
    """Answer HUGSIM over ``obs_pipe`` / ``plan_pipe`` in ``episode_dir`` until ``'Done'``; returns the
    number of plans sent. The per-step seed is ``planner.seed + step``. ``alive()`` (checked each second
    while waiting) says whether the simulator still runs: a simulator that died without ``'Done'`` is
    a ``PeerGoneError``, so the client exits instead of waiting forever as an orphan."""
    episode_dir = Path(episode_dir)
    obs_pipe, plan_pipe = episode_dir / "obs_pipe", episode_dir / "plan_pipe"
    make_fifos(episode_dir)
    planner.reset()
    sent = 0
    while max_steps is None or sent < max_steps:
        message = read_message(obs_pipe, alive)
        try:
            payload = loads_pickle(message, DATA_CLASSES, source=f"{obs_pipe} (message {sent})")
        except Exception:  # a refused class (data is never code), a numpy-2 pickle read by numpy 1, ...:
            payload = None  # answer None rather than go silent
            _log_error(episode_dir, "could not unpickle the observation")
        if isinstance(payload, str) and payload == "Done":
            return sent
        plan = None
        if payload is not None:
            try:
                obs, info = payload
                plan = planner.step(obs, info)
            except Exception:
                _log_error(episode_dir, f"step {sent}")
        write_message(plan_pipe, pickle.dumps(plan), alive)
        sent += 1
    return sent


def answer_startup_failure(episode_dir: Path, alive: Callable[[], bool], timeout: float = 600.0) -> None:
    """A client that cannot start (a missing checkpoint, a bad config) still answers the simulator's
    first observation, with ``None`` (HUGSIM then ends the episode), so that the simulator is not left
    waiting on a pipe nobody opens; the cause is in ``wajepa_client_errors.log``."""
    episode_dir = Path(episode_dir)
    make_fifos(episode_dir)
    read_message(episode_dir / "obs_pipe", alive, timeout)
    write_message(episode_dir / "plan_pipe", pickle.dumps(None), alive, timeout)


def _log_error(episode_dir: Path, what: str) -> None:
    with open(Path(episode_dir) / "wajepa_client_errors.log", "a") as log:
        log.write(f"--- {what}\n{traceback.format_exc()}\n")
    print(f"wajepa hugsim client: {what} failed; answered None (see wajepa_client_errors.log)", file=sys.stderr)


def _agent_override(override: str) -> str:
    """``config.x=1`` -> ``agent.config.x=1`` (``+config.x=1`` -> ``+agent.config.x=1``); ``agent.*`` as given."""
    plus, body = ("+", override[1:]) if override.startswith("+") else ("", override)
    return plus + (body if body.startswith("agent.") else f"agent.{body}")


def _compose_agent_config(agent_config: str, overrides: Sequence[str], config_dir: Optional[Path]):
    """``agent/<agent_config>.yaml`` of ``config_dir``, else of this package, else of NAVSIM's devkit."""
    from hydra import compose, initialize_config_dir, initialize_config_module

    from ..devkit import navsim_agent_config_dir

    composed = [_agent_override(o) for o in overrides]
    if config_dir is not None:
        config_dir = Path(config_dir).resolve()
        if not (config_dir / "agent" / f"{agent_config}.yaml").is_file():
            raise FileNotFoundError(f"--config-dir {config_dir}: no agent/{agent_config}.yaml (expected a hydra config "
                                    "folder with an agent/ group, e.g. NAVSIM's navsim/planning/script/config/common)")
        with initialize_config_dir(config_dir=str(config_dir), version_base=None):
            return compose(config_name=f"agent/{agent_config}", overrides=composed).agent
    import importlib

    ours = Path(list(importlib.import_module("navsim_wajepa.agent_configs.agent").__path__)[0])
    navsim_dir = navsim_agent_config_dir()
    if not (ours / f"{agent_config}.yaml").is_file() and navsim_dir is not None \
            and (navsim_dir / "agent" / f"{agent_config}.yaml").is_file():
        with initialize_config_dir(config_dir=str(navsim_dir), version_base=None):
            return compose(config_name=f"agent/{agent_config}", overrides=composed).agent
    if not (ours / f"{agent_config}.yaml").is_file():
        names = sorted(p.stem for p in ours.glob("*.yaml"))
        if navsim_dir is not None:
            names += sorted(p.stem for p in (navsim_dir / "agent").glob("*.yaml"))
        raise FileNotFoundError(f"--agent-config {agent_config!r}: no such agent config; choose from {', '.join(names)}"
                                f"{'' if navsim_dir is not None else ' (NAVSIM devkit not installed: its agents are not listed)'}"
                                ", or give --config-dir")
    with initialize_config_module("navsim_wajepa.agent_configs", version_base=None):
        return compose(config_name=f"agent/{agent_config}", overrides=composed).agent


def load_agent(checkpoint: Optional[str], overrides: Sequence[str] = (), agent_config: str = "wa_jepa_agent",
               device: str = "cuda", config_dir: Optional[Path] = None):
    """The agent of a NAVSIM agent config plus ``key=value`` overrides (``config.<field>`` for ours), with
    ``checkpoint`` loaded, on ``device``, in eval mode. The config is ``agent/<agent_config>.yaml`` of
    ``config_dir``, else this package's (``agent_configs/agent/``), else NAVSIM's (its constant-velocity,
    ego-status MLP, ... agents). An agent whose config has a ``checkpoint_path`` needs ``checkpoint``."""
    from hydra.utils import instantiate
    from omegaconf import open_dict

    cfg = _compose_agent_config(agent_config, overrides, config_dir)
    if checkpoint is not None:
        if "checkpoint_path" not in cfg:
            raise ValueError(f"agent config {agent_config!r} has no checkpoint_path, so it takes no checkpoint "
                             f"(got {checkpoint}); leave WAJEPA_CHECKPOINT / --checkpoint unset")
        cfg.checkpoint_path = str(checkpoint)
    elif "checkpoint_path" in cfg and cfg.checkpoint_path is None:
        raise ValueError(f"agent config {agent_config!r} needs a checkpoint: set WAJEPA_CHECKPOINT (--checkpoint)")
    if "trajectory_sampling" in cfg:  # the devkit's TrajectorySampling (nuPlan's when installed, else the stand-in)
        with open_dict(cfg):
            cfg.trajectory_sampling._target_ = "navsim_wajepa.devkit.TrajectorySampling"
    agent = instantiate(cfg)
    agent.initialize()
    if device.startswith("cuda") and not torch.cuda.is_available():
        device = "cpu"
    return agent.to(device).eval()


def client_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m navsim_wajepa.closed_loop.hugsim",
                                     description="WA-JEPA client of HUGSIM's closed loop (named pipes in EPISODE_DIR)")
    parser.add_argument("episode_dir", type=Path)
    parser.add_argument("--checkpoint", default=None,
                        help="the agent's checkpoint (a Stage-2 checkpoint for WA-JEPA); none for an agent without one")
    parser.add_argument("--agent-config", default="wa_jepa_agent",
                        help="agent config name: agent/<name>.yaml of --config-dir, of agent_configs/ in this package, "
                             "or of NAVSIM's devkit (constant_velocity_agent, ego_status_mlp_agent, ...)")
    parser.add_argument("--config-dir", type=Path, default=None,
                        help="a hydra config folder with an agent/ group, searched first (e.g. your own agents')")
    parser.add_argument("--command", choices=COMMANDS, default="ground_truth",
                        help="ground_truth: HUGSIM's command (the paper); straight: fixed, as the LTF/DrivoR clients")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed of step 0; step k uses seed + k")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("overrides", nargs="*", help="agent config overrides, e.g. config.num_sampling_steps=4")
    args = parser.parse_intermixed_args(argv)  # the overrides may follow the options
    if not args.episode_dir.is_dir():
        parser.error(f"no episode folder {args.episode_dir}")
    alive = parent_alive(os.getppid())  # HUGSIM launches the client (scripts/hugsim_client.sh execs it)
    try:  # an agent that asks for the lidar fails in HugsimPlanner
        planner = HugsimPlanner(load_agent(args.checkpoint, args.overrides, args.agent_config, args.device,
                                           args.config_dir), command=args.command, seed=args.seed)
    except Exception as error:  # noqa: BLE001 - any start-up failure is answered, logged and named
        _log_error(args.episode_dir, f"start-up ({type(error).__name__}: {error})")
        try:
            answer_startup_failure(args.episode_dir, alive)
        except PeerGoneError as gone:
            print(f"wajepa hugsim client: {gone}", file=sys.stderr)
        return 1
    try:
        sent = serve(planner, args.episode_dir, alive=alive)
    except PeerGoneError as error:
        print(f"wajepa hugsim client: error: the simulator is gone without 'Done': {error}", file=sys.stderr)
        return 1
    print(f"wajepa hugsim client: {sent} plans sent, episode done")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(client_cli())
