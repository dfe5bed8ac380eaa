"""Two small NAVSIM agents, for launching "any NAVSIM agent config" as a HUGSIM client in the tests (the
devkit's agents are not installed in CI): one that plans constant velocity but insists on seeing the
front camera it asked for and no other, and one that asks for the lidar, which HUGSIM does not render."""

from __future__ import annotations

import numpy as np

from navsim_wajepa.devkit import AbstractAgent, SensorConfig, Trajectory, agent_init_takes_trajectory_sampling


class FrontCameraConstantVelocityAgent(AbstractAgent):
    def __init__(self, trajectory_sampling):
        if agent_init_takes_trajectory_sampling():  # NAVSIM v2 and the stand-ins
            super().__init__(trajectory_sampling)
        else:  # NAVSIM v1.1
            super().__init__()
            self._trajectory_sampling = trajectory_sampling

    def name(self) -> str:
        return type(self).__name__

    def initialize(self) -> None:
        pass

    def get_sensor_config(self) -> SensorConfig:
        none = {name: False for name in ("cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0", "lidar_pc")}
        return SensorConfig(cam_f0=True, **none)

    def compute_trajectory(self, agent_input) -> Trajectory:
        cameras = agent_input.cameras[-1]
        if cameras.cam_f0.image is None or cameras.cam_f0.image.ndim != 3:
            raise AssertionError("no front camera image, though the sensor config asks for it")
        if cameras.cam_b0.image is not None:
            raise AssertionError("a back camera image, though the sensor config does not ask for it")
        speed = float(np.linalg.norm(agent_input.ego_statuses[-1].ego_velocity))
        n, dt = self._trajectory_sampling.num_poses, self._trajectory_sampling.interval_length
        forward = speed * dt * np.arange(1, n + 1)
        return Trajectory(np.stack([forward, np.zeros(n), np.zeros(n)], axis=1), self._trajectory_sampling)


class LidarAgent(FrontCameraConstantVelocityAgent):
    def get_sensor_config(self) -> SensorConfig:
        cameras = {name: False for name in ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")}
        return SensorConfig(lidar_pc=True, **cameras)


def write_agent_configs(folder) -> None:
    """``agent/front_camera_cv.yaml`` and ``agent/lidar_agent.yaml`` in NAVSIM's agent-config layout."""
    (folder / "agent").mkdir(parents=True, exist_ok=True)
    sampling = ("trajectory_sampling:\n  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling."
                "TrajectorySampling\n  _convert_: 'all'\n  time_horizon: 4\n  interval_length: 0.5\n")
    for name, cls in (("front_camera_cv", "FrontCameraConstantVelocityAgent"), ("lidar_agent", "LidarAgent")):
        (folder / "agent" / f"{name}.yaml").write_text(f"_target_: tests._hugsim_agents.{cls}\n_convert_: 'all'\n\n{sampling}")
