"""The NAVSIM agent that serves one seed's precomputed trajectories to NAVSIM's scoring mains."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional

from .. import devkit
from ..devkit import AbstractAgent, SensorConfig, Trajectory
from .submission import read_submission, submission_trajectories


class PrecomputedTrajectoryAgent(AbstractAgent):
    """Serves one seed's stored trajectories to NAVSIM's scoring mains.

    ``requires_scene=True`` makes NAVSIM call ``compute_trajectory(agent_input, scene)``; the
    trajectory is looked up by ``scene.scene_metadata.initial_token`` (NAVSIM's token of the
    scene: the current frame of an original scene, the initial token of a synthetic one). A token
    without a stored trajectory raises, which NAVSIM records as a failed (``valid=False``) row,
    as it does for an agent that fails. No sensors are loaded.
    """

    def __init__(self, trajectory_sampling: Any = None, submission_path: Optional[str] = None):
        if not submission_path:
            raise ValueError("PrecomputedTrajectoryAgent needs submission_path (a seed's submission.pkl)")
        if trajectory_sampling is None:  # NAVSIM v1.1's constant_velocity_agent yaml has none
            from ..devkit import TrajectorySampling

            trajectory_sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
        if devkit.agent_init_takes_trajectory_sampling():
            super().__init__(trajectory_sampling=trajectory_sampling, requires_scene=True)
        else:  # NAVSIM v1.1
            super().__init__(requires_scene=True)
            self._trajectory_sampling = trajectory_sampling
        self._submission_path = str(submission_path)
        self._trajectories: Optional[Dict[str, Trajectory]] = None

    def name(self) -> str:
        return "wajepa_precomputed_trajectories"

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    def initialize(self) -> None:
        self._trajectories = submission_trajectories(read_submission(Path(self._submission_path)))

    def compute_trajectory(self, agent_input: Any, scene: Any = None) -> Trajectory:
        if self._trajectories is None:
            self.initialize()
        if scene is None:
            raise ValueError("PrecomputedTrajectoryAgent needs the scene (requires_scene=True) to find its token")
        token = scene.scene_metadata.initial_token
        trajectory = self._trajectories.get(token)
        if trajectory is None:
            raise KeyError(f"token {token!r} has no precomputed trajectory in {self._submission_path}")
        return trajectory
