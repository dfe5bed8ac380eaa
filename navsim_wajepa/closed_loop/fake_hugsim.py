"""A stand-in for HUGSIM's simulator side, written from its protocol (not from its code), for tests and
smoke runs of a client without HUGSIM's GPU renderer.

It speaks HUGSIM's named-pipe protocol in an episode folder (``obs_pipe``, ``plan_pipe``; one pickle per
message; ``'Done'`` at the end) with observations and ``info`` of HUGSIM's exact keys, dtypes and shapes:
six 450 x 800 RGB cameras plus ``semantic`` and ``depth`` maps, ``ego_pos``, ``ego_rot``, ``ego_velo``,
``ego_steer``, ``accelerate``, ``steer_rate``, ``timestamp``, ``command``, ``ego_box``, ``obj_boxes`` and
``cam_params`` (fov in radians, 4 x 4 ``v2c`` and ``l2c``), with ``rc`` and ``collision`` after the first step.
The BACK cameras are black in ``waymo`` / ``kitti360`` mode, as HUGSIM renders them.

It closes the loop on the CPU: the first waypoint of each plan sets a speed and a heading change,
applied to a kinematic bicycle (wheelbase 2.7 m) for one 0.25 s step. The images are a simple
procedural road, so a client can be run end to end for tens of steps; nothing here is HUGSIM's renderer,
controller or scorer.
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from .pipes import SimulatorPipes

CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
HEIGHT, WIDTH = 450, 800
DT = 0.25
WHEELBASE = 2.7


def _matrix(yaw_deg: float, forward: float) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    m[2, 3] = forward
    return m


def cam_params() -> Dict[str, Dict[str, Any]]:
    """Round intrinsics (fovx 65 deg, 800 x 450) and camera yaws for the six cameras."""
    yaws = {"CAM_FRONT": 0, "CAM_FRONT_LEFT": -55, "CAM_FRONT_RIGHT": 55, "CAM_BACK": 180, "CAM_BACK_LEFT": -110,
            "CAM_BACK_RIGHT": 110}
    out = {}
    for name in CAMERAS:
        fov = math.radians(90.0) if name == "CAM_BACK" else math.radians(65.0)
        intrinsic = {"H": HEIGHT, "W": WIDTH, "cx": WIDTH / 2, "cy": HEIGHT / 2, "fovx": fov,
                     "fovy": 2 * math.atan(math.tan(fov / 2) * HEIGHT / WIDTH)}
        out[name] = {"intrinsic": intrinsic, "v2c": _matrix(yaws[name], -1.5), "l2c": _matrix(yaws[name], -1.0)}
    return out


class FakeHugsim(SimulatorPipes):
    """One episode of the protocol on the CPU (see the module docstring)."""

    def __init__(self, episode_dir: Path, data_type: str = "nuscenes", command: int = 2, seed: int = 0,
                 client: Optional[subprocess.Popen] = None, timeout: Optional[float] = None):
        super().__init__(episode_dir, client, timeout)
        self.data_type, self.command = data_type, int(command)
        self.rng = np.random.default_rng(seed)
        self.x = self.y = self.yaw = 0.0  # IMU-style world: x forward, y left, yaw counter-clockwise
        self.speed, self.steer, self.accel, self.steer_rate = 5.0, 0.0, 0.0, 0.0
        self.time = 0.0
        self.step_index = 0
        self.params = cam_params()

    def _image(self, camera: str) -> np.ndarray:
        if "BACK" in camera and self.data_type in ("waymo", "kitti360"):
            return np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        image = np.empty((HEIGHT, WIDTH, 3), np.uint8)
        image[: HEIGHT // 2] = (120, 160, 210)  # sky
        image[HEIGHT // 2:] = (90, 90, 90)  # road
        shift = int(40 * math.sin(self.time + CAMERAS.index(camera)))  # deterministic (str hash is salted)
        image[HEIGHT // 2:, WIDTH // 2 - 6 + shift:WIDTH // 2 + 6 + shift] = (240, 240, 240)  # lane marking
        return image

    def observation(self) -> Tuple[Dict[str, Any], Dict[str, Any]]:
        obs = {"rgb": {c: self._image(c) for c in CAMERAS},
               "semantic": {c: np.zeros((HEIGHT, WIDTH), np.uint8) for c in CAMERAS},
               "depth": {c: np.full((HEIGHT, WIDTH), 50.0, np.float32) for c in CAMERAS}}
        info: Dict[str, Any] = {
            # HUGSIM's ego_pos / ego_rot are in an OpenCV world (x right, y down, z forward)
            "ego_pos": np.array([-self.y, 0.0, self.x]), "ego_rot": np.array([0.0, -self.yaw, 0.0]),
            "ego_velo": float(self.speed), "ego_steer": float(self.steer), "accelerate": float(self.accel),
            "steer_rate": float(self.steer_rate), "timestamp": float(self.time), "command": self.command,
            "ego_box": [self.x, self.y, 1.45, 1.6, 3.0, 1.5, self.yaw],
            "obj_boxes": [[self.x + 30.0, self.y + 3.5, 1.45, 1.8, 4.5, 1.6, self.yaw]],
            "cam_params": self.params,
        }
        if self.step_index > 0:
            info["rc"] = min(1.0, self.x / 200.0)
            info["collision"] = False
        return obs, info

    def apply(self, plan: np.ndarray) -> None:
        """Drive towards the plan's first waypoint (right, forward) for one step."""
        right, forward = float(plan[0, 0]), float(plan[0, 1])
        target_speed = math.hypot(right, forward) / 0.5
        self.accel = float(np.clip((target_speed - self.speed) / DT, -4.0, 3.0))
        curvature = 2.0 * (-right) / max(right * right + forward * forward, 1e-3)
        new_steer = float(np.clip(math.atan(curvature * WHEELBASE), -math.radians(15), math.radians(15)))
        self.steer_rate, self.steer = (new_steer - self.steer) / DT, new_steer
        self.speed = max(0.0, self.speed + self.accel * DT)
        self.yaw += self.speed / WHEELBASE * math.tan(self.steer) * DT
        self.x += self.speed * math.cos(self.yaw) * DT
        self.y += self.speed * math.sin(self.yaw) * DT
        self.time += DT

    def exchange(self) -> Optional[np.ndarray]:
        """One step: send (obs, info), read the plan, check it, apply it."""
        self.send(self.observation())
        plan = self.receive_plan()
        self.step_index += 1
        if plan is not None:
            check_plan(plan)
            self.apply(plan)
        return plan


def check_plan(plan: Any) -> None:
    """What HUGSIM needs of a plan: float (N, 2) with N >= 4 (scored and comfort-checked), finite."""
    if not isinstance(plan, np.ndarray) or plan.dtype.kind != "f" or plan.ndim != 2 or plan.shape[1] != 2:
        raise AssertionError(f"a plan must be a float numpy array (N, 2), got {type(plan).__name__} "
                             f"{getattr(plan, 'dtype', None)} {getattr(plan, 'shape', None)}")
    if plan.shape[0] < 4 or not np.isfinite(plan).all():
        raise AssertionError(f"a plan needs N >= 4 finite waypoints, got {plan.shape[0]} (finite: {np.isfinite(plan).all()})")


def run_episode(client_argv: Sequence[str], episode_dir: Path, steps: int, data_type: str = "nuscenes",
                command: int = 2, timeout: float = 100.0) -> Dict[str, Any]:
    """Launch the client as HUGSIM does (``<launcher> <cuda id> <episode dir>``, here any argv with the
    episode folder appended), run ``steps`` exchanges, send ``'Done'`` and wait for the client to exit."""
    Path(episode_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(episode_dir) / "output.txt", "w") as log:
        process = subprocess.Popen([*client_argv, str(episode_dir)], stdout=log, stderr=subprocess.STDOUT)
        sim = FakeHugsim(episode_dir, data_type=data_type, command=command, client=process, timeout=timeout)
        try:
            for _ in range(steps):
                sim.exchange()
            sim.send_done()
            code = process.wait(timeout=timeout)
        finally:
            if process.poll() is None:
                process.kill()
    return {"plans": sim.plans, "returncode": code, "final_pose": (sim.x, sim.y, sim.yaw)}
