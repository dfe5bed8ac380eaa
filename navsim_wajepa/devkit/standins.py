"""Stand-ins for the NAVSIM and nuPlan classes the agent uses, for environments without the devkit.

Imported by ``navsim_wajepa.devkit`` only when the real devkit does not import (or when
``NAVSIM_WAJEPA_FORCE_STANDINS=1``). Same class names, field names, field order, defaults and
method signatures as NAVSIM commit 359c7f7 / nuplan-devkit v1.2. They are fixtures of the
interface, not a second NAVSIM: no scorer, no maps (``Scene.map_api`` is ``None``), no lidar
decoding, no synthetic-scene pickles.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union, cast

import numpy as np
import torch

from ..geometry import convert_absolute_to_relative_se2_array, global_pose_from_frame_dict
from .constants import CAMERA_FIELD_NAMES

NAVSIM_INTERVAL_LENGTH: float = 0.5  # [s] NAVSIM frames are 2 Hz

_PROXIMITY_ABS_TOL = 1e-10

@dataclass
class TrajectorySampling:
    """Stand-in for nuPlan's ``TrajectorySampling``: any two of the three fields set the third."""

    num_poses: Optional[int] = None  # poses in addition to the initial state
    time_horizon: Optional[float] = None  # [s]
    interval_length: Optional[float] = None  # [s]

    def __post_init__(self) -> None:
        # Truthiness tests (not `is None`) as in nuPlan: 0 counts as "not given".
        if self.num_poses and not isinstance(self.num_poses, int):
            raise ValueError(f"num_poses was defined but it is not int. Instead {type(self.num_poses)}!")
        if self.time_horizon:
            self.time_horizon = float(self.time_horizon)
        if self.interval_length:
            self.interval_length = float(self.interval_length)
        if self.num_poses and self.time_horizon and not self.interval_length:
            self.interval_length = self.time_horizon / self.num_poses
        elif self.num_poses and self.interval_length and not self.time_horizon:
            self.time_horizon = self.num_poses * self.interval_length
        elif self.time_horizon and self.interval_length and not self.num_poses:
            remainder = math.fmod(self.time_horizon, self.interval_length)
            near_zero = math.isclose(remainder, 0, abs_tol=_PROXIMITY_ABS_TOL)
            near_interval = math.isclose(remainder, self.interval_length, abs_tol=_PROXIMITY_ABS_TOL)
            if not near_zero and not near_interval:
                raise ValueError(
                    "The time horizon must be a multiple of interval length! "
                    f"time_horizon = {self.time_horizon}, interval = {self.interval_length} and is {remainder}"
                )
            self.num_poses = int(self.time_horizon / self.interval_length)
        elif self.num_poses and self.time_horizon and self.interval_length:
            if not math.isclose(self.num_poses, self.time_horizon / self.interval_length, abs_tol=_PROXIMITY_ABS_TOL):
                raise ValueError(
                    "Not valid initialization of sampling class! "
                    f"time_horizon = {self.time_horizon}, interval = {self.interval_length}, "
                    f"num_poses = {self.num_poses}"
                )
        else:
            raise ValueError(
                f"Cant initialize class! num_poses = {self.num_poses}, "
                f"interval = {self.interval_length}, time_horizon = {self.time_horizon}"
            )

    @property
    def step_time(self) -> float:
        if not self.interval_length:
            raise RuntimeError("Invalid interval length!")
        return self.interval_length

    def __hash__(self) -> int:
        return hash((self.num_poses, self.time_horizon, self.interval_length))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TrajectorySampling):
            return NotImplemented
        return (
            math.isclose(cast(float, other.time_horizon), cast(float, self.time_horizon))
            and math.isclose(cast(float, other.interval_length), cast(float, self.interval_length))
            and other.num_poses == self.num_poses
        )

@dataclass
class Camera:
    """One camera: ``image`` is uint8 HxWx3 RGB (``np.array(PIL.Image.open(path))``) or None."""

    image: Optional[np.ndarray] = None
    sensor2lidar_rotation: Optional[np.ndarray] = None
    sensor2lidar_translation: Optional[np.ndarray] = None
    intrinsics: Optional[np.ndarray] = None
    distortion: Optional[np.ndarray] = None
    camera_path: Optional[Path] = None

@dataclass
class Cameras:
    cam_f0: Camera
    cam_l0: Camera
    cam_l1: Camera
    cam_l2: Camera
    cam_r0: Camera
    cam_r1: Camera
    cam_r2: Camera
    cam_b0: Camera

    @classmethod
    def from_camera_dict(
        cls,
        sensor_blobs_path: Path,
        camera_dict: Dict[str, Any],
        sensor_names: List[str],
    ) -> Cameras:
        """Load the cameras named in ``sensor_names``; the others are empty ``Camera()``.

        As in NAVSIM: keys of ``camera_dict`` are lowercased (``CAM_F0`` -> ``cam_f0``), the image
        is a full PIL decode, and all 8 cameras must be keys of ``camera_dict`` (KeyError otherwise).
        """
        from PIL import Image

        loaded: Dict[str, Camera] = {}
        for camera_key, entry in camera_dict.items():
            name = camera_key.lower()
            if name in sensor_names:
                image_path = Path(sensor_blobs_path) / entry["data_path"]
                try:  # NAVSIM's own decode, with the file named when it fails
                    image = np.array(Image.open(image_path))
                except FileNotFoundError:
                    raise
                except OSError as error:
                    raise OSError(f"camera {camera_key} image {image_path} is corrupt or truncated: {error}") from error
                loaded[name] = Camera(
                    image=image,
                    sensor2lidar_rotation=entry["sensor2lidar_rotation"],
                    sensor2lidar_translation=entry["sensor2lidar_translation"],
                    intrinsics=entry["cam_intrinsic"],
                    distortion=entry["distortion"],
                    camera_path=entry["data_path"],
                )
            else:
                loaded[name] = Camera()
        return Cameras(**{name: loaded[name] for name in CAMERA_FIELD_NAMES})

@dataclass
class Lidar:
    """Merged point cloud ``(6, N)`` float32. The stand-in cannot decode ``.pcd`` files."""

    lidar_pc: Optional[np.ndarray] = None
    lidar_path: Optional[Path] = None

    @classmethod
    def from_paths(cls, sensor_blobs_path: Path, lidar_path: Path, sensor_names: List[str]) -> Lidar:
        if "lidar_pc" in sensor_names:
            raise NotImplementedError(
                f"the NAVSIM stand-in cannot read lidar point clouds ({Path(sensor_blobs_path) / str(lidar_path)}); "
                "install the NAVSIM and nuPlan devkits or set lidar_pc=False in the SensorConfig"
            )
        return Lidar()

@dataclass
class EgoStatus:
    ego_pose: np.ndarray  # (3,) x, y, heading
    ego_velocity: np.ndarray  # (2,) float32
    ego_acceleration: np.ndarray  # (2,) float32
    driving_command: np.ndarray  # (4,) one-hot: left, forward, right, unknown
    in_global_frame: bool = False  # False for AgentInput

def _local_history_poses(scene_dict_list: List[Dict], num_history_frames: int) -> np.ndarray:
    global_poses = np.stack([global_pose_from_frame_dict(scene_dict_list[i]) for i in range(num_history_frames)])
    return convert_absolute_to_relative_se2_array(global_poses[-1], global_poses)

@dataclass
class AgentInput:
    ego_statuses: List[EgoStatus]
    cameras: List[Cameras]
    lidars: List[Lidar]

    @classmethod
    def from_scene_dict_list(
        cls,
        scene_dict_list: List[Dict],
        sensor_blobs_path: Path,
        num_history_frames: int,
        sensor_config: SensorConfig,
    ) -> AgentInput:
        """The first ``num_history_frames`` dicts, poses local to the last of them, cast to float32."""
        assert len(scene_dict_list) > 0, "Scene list is empty!"
        local_poses = _local_history_poses(scene_dict_list, num_history_frames)
        ego_statuses: List[EgoStatus] = []
        cameras: List[Cameras] = []
        lidars: List[Lidar] = []
        for frame_idx in range(num_history_frames):
            frame = scene_dict_list[frame_idx]
            dynamic_state = frame["ego_dynamic_state"]
            ego_statuses.append(
                EgoStatus(
                    ego_pose=np.array(local_poses[frame_idx], dtype=np.float32),
                    ego_velocity=np.array(dynamic_state[:2], dtype=np.float32),
                    ego_acceleration=np.array(dynamic_state[2:], dtype=np.float32),
                    driving_command=frame["driving_command"],
                )
            )
            sensor_names = sensor_config.get_sensors_at_iteration(frame_idx)
            cameras.append(Cameras.from_camera_dict(sensor_blobs_path, frame["cams"], sensor_names))
            lidar_path = Path(frame["lidar_path"]) if frame["lidar_path"] is not None else None
            lidars.append(Lidar.from_paths(sensor_blobs_path, lidar_path, sensor_names))
        return AgentInput(ego_statuses, cameras, lidars)

@dataclass
class Annotations:
    boxes: np.ndarray  # (N, 7) x, y, z, l, w, h, yaw in the frame's ego coordinates
    names: List[str]
    velocity_3d: np.ndarray  # (N, 3)
    instance_tokens: List[str]
    track_tokens: List[str]

    def __post_init__(self) -> None:
        lengths = {name: len(value) for name, value in vars(self).items()}
        assert len(set(lengths.values())) == 1, (
            f"Annotations expects all attributes to have equal length, but got {lengths}"
        )

@dataclass
class Trajectory:
    poses: np.ndarray  # (T, 3) local x, y, heading
    trajectory_sampling: TrajectorySampling = TrajectorySampling(time_horizon=4, interval_length=0.5)

    def __post_init__(self) -> None:
        assert self.poses.ndim == 2, "Trajectory poses should have two dimensions for samples and poses."
        assert self.poses.shape[0] == self.trajectory_sampling.num_poses, (
            "Trajectory poses and sampling have unequal number of poses."
        )
        assert self.poses.shape[1] == 3, "Trajectory requires (x, y, heading) at last dim."

@dataclass
class SceneMetadata:
    log_name: str
    scene_token: str
    map_name: str
    initial_token: str
    num_history_frames: int
    num_future_frames: int
    corresponding_original_scene: str = None  # synthetic scenes only
    corresponding_original_initial_token: str = None  # synthetic scenes only

@dataclass
class Frame:
    token: str
    timestamp: int  # [us]
    roadblock_ids: List[str]
    traffic_lights: List[Tuple[str, bool]]
    annotations: Annotations
    ego_status: EgoStatus
    lidar: Lidar
    cameras: Cameras

@dataclass
class Scene:
    """Scene with privileged ground truth; the stand-in has no map (``map_api`` is None)."""

    scene_metadata: SceneMetadata
    map_api: Any
    frames: List[Frame]
    extended_traffic_light_data: Optional[List[Any]] = None
    extended_detections_tracks: Optional[List[Any]] = None

    def get_future_trajectory(self, num_trajectory_frames: Optional[int] = None) -> Trajectory:
        """Poses of frames nh .. nh-1+n in the frame of frames[nh-1] (float64)."""
        if num_trajectory_frames is None:
            num_trajectory_frames = self.scene_metadata.num_future_frames
        start = self.scene_metadata.num_history_frames - 1
        global_poses = [self.frames[i].ego_status.ego_pose for i in range(start, start + num_trajectory_frames + 1)]
        local_poses = convert_absolute_to_relative_se2_array(
            global_poses[0], np.array(global_poses[1:], dtype=np.float64).reshape(-1, 3)
        )
        return Trajectory(
            local_poses,
            TrajectorySampling(num_poses=len(local_poses), interval_length=NAVSIM_INTERVAL_LENGTH),
        )

    def get_history_trajectory(self, num_trajectory_frames: Optional[int] = None) -> Trajectory:
        """The first n frames' poses relative to the last of them (float64)."""
        if num_trajectory_frames is None:
            num_trajectory_frames = self.scene_metadata.num_history_frames
        global_poses = [self.frames[i].ego_status.ego_pose for i in range(num_trajectory_frames)]
        local_poses = convert_absolute_to_relative_se2_array(global_poses[-1], np.array(global_poses, dtype=np.float64))
        return Trajectory(
            local_poses,
            TrajectorySampling(num_poses=len(local_poses), interval_length=NAVSIM_INTERVAL_LENGTH),
        )

    def get_agent_input(self) -> AgentInput:
        """History frames with float64 local poses; shares the frames' Cameras and Lidar objects."""
        local_poses = self.get_history_trajectory().poses
        ego_statuses: List[EgoStatus] = []
        cameras: List[Cameras] = []
        lidars: List[Lidar] = []
        for frame_idx in range(self.scene_metadata.num_history_frames):
            status = self.frames[frame_idx].ego_status
            ego_statuses.append(
                EgoStatus(
                    ego_pose=local_poses[frame_idx],
                    ego_velocity=status.ego_velocity,
                    ego_acceleration=status.ego_acceleration,
                    driving_command=status.driving_command,
                )
            )
            cameras.append(self.frames[frame_idx].cameras)
            lidars.append(self.frames[frame_idx].lidar)
        return AgentInput(ego_statuses, cameras, lidars)

    @classmethod
    def _build_map_api(cls, map_name: str) -> Any:
        # The stand-in has no maps: every Scene it builds has map_api=None.
        return None

    @classmethod
    def _build_annotations(cls, scene_frame: Dict) -> Annotations:
        anns = scene_frame["anns"]
        return Annotations(
            boxes=anns["gt_boxes"],
            names=anns["gt_names"],
            velocity_3d=anns["gt_velocity_3d"],
            instance_tokens=anns["instance_tokens"],
            track_tokens=anns["track_tokens"],
        )

    @classmethod
    def _build_ego_status(cls, scene_frame: Dict) -> EgoStatus:
        dynamic_state = scene_frame["ego_dynamic_state"]
        return EgoStatus(
            ego_pose=global_pose_from_frame_dict(scene_frame),
            ego_velocity=np.array(dynamic_state[:2], dtype=np.float32),
            ego_acceleration=np.array(dynamic_state[2:], dtype=np.float32),
            driving_command=scene_frame["driving_command"],
            in_global_frame=True,
        )

    @classmethod
    def from_scene_dict_list(
        cls,
        scene_dict_list: List[Dict],
        sensor_blobs_path: Path,
        num_history_frames: int,
        num_future_frames: int,
        sensor_config: SensorConfig,
    ) -> Scene:
        """Every dict becomes a Frame with global poses; metadata from dict nh-1; no map."""
        current = scene_dict_list[num_history_frames - 1]
        scene_metadata = SceneMetadata(
            log_name=current["log_name"],
            scene_token=current["scene_token"],
            map_name=current["map_location"],
            initial_token=current["token"],
            num_history_frames=num_history_frames,
            num_future_frames=num_future_frames,
        )
        map_api = cls._build_map_api(scene_metadata.map_name)
        frames: List[Frame] = []
        for frame_idx, frame in enumerate(scene_dict_list):
            sensor_names = sensor_config.get_sensors_at_iteration(frame_idx)
            frames.append(
                Frame(
                    token=frame["token"],
                    timestamp=frame["timestamp"],
                    roadblock_ids=frame["roadblock_ids"],
                    traffic_lights=frame["traffic_lights"],
                    annotations=cls._build_annotations(frame),
                    ego_status=cls._build_ego_status(frame),
                    # Like NAVSIM, not None-guarded: Scene needs a lidar_path string.
                    lidar=Lidar.from_paths(sensor_blobs_path, Path(frame["lidar_path"]), sensor_names),
                    cameras=Cameras.from_camera_dict(sensor_blobs_path, frame["cams"], sensor_names),
                )
            )
        return Scene(scene_metadata=scene_metadata, map_api=map_api, frames=frames)

@dataclass
class SceneFilter:
    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: Optional[int] = None  # None: num_frames (non-overlapping windows)
    has_route: bool = True
    max_scenes: Optional[int] = None
    log_names: Optional[List[str]] = None
    tokens: Optional[List[str]] = None
    include_synthetic_scenes: bool = False
    all_mapping: Optional[Dict[Tuple[str, str], List[Tuple[str, str]]]] = None
    synthetic_scene_tokens: Optional[List[str]] = None
    reactive_synthetic_initial_tokens: Optional[List[str]] = None
    non_reactive_synthetic_initial_tokens: Optional[List[str]] = None

    def __post_init__(self) -> None:
        if self.frame_interval is None:
            self.frame_interval = self.num_frames
        assert self.num_history_frames >= 1, "SceneFilter: num_history_frames must greater equal one."
        assert self.num_future_frames >= 0, "SceneFilter: num_future_frames must greater equal zero."
        assert self.frame_interval >= 1, "SceneFilter: frame_interval must greater equal one."

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

@dataclass
class SensorConfig:
    """Per sensor: True (every frame), False (none) or a list of absolute frame indices in the scene."""

    cam_f0: Union[bool, List[int]]
    cam_l0: Union[bool, List[int]]
    cam_l1: Union[bool, List[int]]
    cam_l2: Union[bool, List[int]]
    cam_r0: Union[bool, List[int]]
    cam_r1: Union[bool, List[int]]
    cam_r2: Union[bool, List[int]]
    cam_b0: Union[bool, List[int]]
    lidar_pc: Union[bool, List[int]]

    def get_sensors_at_iteration(self, iteration: int) -> List[str]:
        names: List[str] = []
        for name, include in asdict(self).items():
            if isinstance(include, bool) and include:
                names.append(name)
            elif isinstance(include, list) and iteration in include:
                names.append(name)
        return names

    @classmethod
    def build_all_sensors(cls, include: Union[bool, List[int]] = True) -> SensorConfig:
        return SensorConfig(
            cam_f0=include, cam_l0=include, cam_l1=include, cam_l2=include, cam_r0=include,
            cam_r1=include, cam_r2=include, cam_b0=include, lidar_pc=include,
        )

    @classmethod
    def build_no_sensors(cls) -> SensorConfig:
        return cls.build_all_sensors(include=False)

class AbstractFeatureBuilder:
    """Builds feature tensors from a non-privileged ``AgentInput``.

    Like NAVSIM's, a plain class (no ABCMeta): the abstract markers document, not enforce.
    """

    def __init__(self):
        pass

    @abstractmethod
    def get_unique_name(self) -> str:
        """Unique name of the feature (the cache file stem)."""

    @abstractmethod
    def compute_features(self, agent_input: AgentInput) -> Dict[str, torch.Tensor]:
        """Feature tensors from the agent input (no ground truth)."""

class AbstractTargetBuilder:
    """Builds target tensors from a privileged ``Scene``."""

    def __init__(self):
        pass

    @abstractmethod
    def get_unique_name(self) -> str:
        """Unique name of the target (the cache file stem)."""

    @abstractmethod
    def compute_targets(self, scene: Scene) -> Dict[str, torch.Tensor]:
        """Target tensors from the scene (ground truth allowed)."""

class AbstractAgent(torch.nn.Module, ABC):
    """Stand-in for NAVSIM's agent interface."""

    def __init__(self, trajectory_sampling: TrajectorySampling, requires_scene: bool = False):
        super().__init__()
        self.requires_scene = requires_scene
        self._trajectory_sampling = trajectory_sampling

    @abstractmethod
    def name(self) -> str:
        """Name of the agent."""

    @abstractmethod
    def get_sensor_config(self) -> SensorConfig:
        """Which cameras/lidar to load at which frame indices."""

    @abstractmethod
    def initialize(self) -> None:
        """Called once per scoring worker (load checkpoints here); never in training."""

    def forward(self, features: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        raise NotImplementedError

    def get_feature_builders(self) -> List[AbstractFeatureBuilder]:
        raise NotImplementedError("No feature builders. Agent does not support training.")

    def get_target_builders(self) -> List[AbstractTargetBuilder]:
        raise NotImplementedError("No target builders. Agent does not support training.")

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        """NAVSIM's default: eval(), fresh builders, batch of one, no device move, no_grad."""
        self.eval()
        features: Dict[str, torch.Tensor] = {}
        for builder in self.get_feature_builders():
            features.update(builder.compute_features(agent_input))
        features = {key: value.unsqueeze(0) for key, value in features.items()}
        with torch.no_grad():
            predictions = self.forward(features)
            # No .cpu()/.detach(), exactly like NAVSIM: a CUDA model must override this method.
            poses = predictions["trajectory"].squeeze(0).numpy()
        return Trajectory(poses, self._trajectory_sampling)

    def compute_loss(
        self,
        features: Dict[str, torch.Tensor],
        targets: Dict[str, torch.Tensor],
        predictions: Dict[str, torch.Tensor],
    ) -> torch.Tensor:
        raise NotImplementedError("No loss. Agent does not support training.")

    def get_optimizers(
        self,
    ) -> Union[torch.optim.Optimizer, Dict[str, Union[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]]]:
        raise NotImplementedError("No optimizers. Agent does not support training.")

    def get_training_callbacks(self) -> List[Any]:
        """Lightning callbacks for training (``List[pl.Callback]``); none by default."""
        return []


