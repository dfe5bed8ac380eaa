"""Feature builder: NAVSIM ``AgentInput`` -> the model's history inputs.

Features (one builder, cache file ``wa_jepa_feature.gz``):

- ``cameras``: uint8 ``[C, H_frames, 3, 256, 512]`` (views left, front, right, rear; history
  frames t = -1.5 .. 0 s), or with ``camera_cache: jpeg`` the JPEG payload
  ``cameras_jpeg`` uint8 ``[C, H_frames, max_bytes]`` and ``cameras_jpeg_len`` int64
  ``[C, H_frames]``; the model decodes either form on its device.
- ``ego_state``: float32 ``[8]`` = velocity (2), acceleration (2), driving command (4) of the
  current frame.
- ``history_actions``: float32 ``[H_frames, 3]`` = the history poses (x, y, heading) in the
  current ego frame (the last one is (0, 0, 0)).
- ``wa_jepa_feature_fingerprint``: uint8 ``[2048]``, the settings that shaped these features
  (``cache_fingerprint.py``), so that a cache built with others is refused, not read.

Everything is cast explicitly: NAVSIM's training path (``Scene.get_agent_input``) gives float64
poses and its evaluation path (``AgentInput.from_scene_dict_list``) float32.
"""

from __future__ import annotations

from typing import Dict

import numpy as np
import torch
from torch import Tensor

from ..data.cameras import encode_jpeg_payload, stack_camera_frames
from ..devkit import AbstractFeatureBuilder, AgentInput
from .cache_fingerprint import FEATURE_BUILDER_NAME, encode_fingerprint, feature_settings, fingerprint_key
from .config import WAJEPAAgentConfig


def _finite(name: str, value: np.ndarray) -> np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    if not np.isfinite(value).all():
        raise ValueError(f"non-finite {name} in the agent input: {value.tolist()}")
    return value


def ego_state_vector(ego_status) -> np.ndarray:
    """(velocity 2, acceleration 2, driving command 4) of one ``EgoStatus``."""
    velocity = _finite("ego_status.ego_velocity", ego_status.ego_velocity).reshape(-1)
    accel = _finite("ego_status.ego_acceleration", ego_status.ego_acceleration).reshape(-1)
    command = _finite("ego_status.driving_command", ego_status.driving_command).reshape(-1)
    if velocity.shape != (2,) or accel.shape != (2,) or command.shape != (4,):
        raise ValueError(
            "ego status must have ego_velocity (2,), ego_acceleration (2,) and driving_command (4,), got "
            f"{velocity.shape}, {accel.shape}, {command.shape}"
        )
    return np.concatenate([velocity, accel, command]).astype(np.float32)


def history_poses(agent_input: AgentInput, num_frames: int) -> np.ndarray:
    """The last ``num_frames`` ego poses of the agent input, local to the current frame."""
    statuses = agent_input.ego_statuses
    if len(statuses) < num_frames:
        raise ValueError(f"agent input has {len(statuses)} history frames, the agent needs {num_frames}")
    poses = np.stack([_finite("ego_status.ego_pose", s.ego_pose).reshape(3) for s in statuses[-num_frames:]])
    return poses.astype(np.float32)


class WAJEPAFeatureBuilder(AbstractFeatureBuilder):
    """History cameras, ego state and history actions of one ``AgentInput``."""

    def __init__(self, config: WAJEPAAgentConfig):
        self._config = config
        self._fingerprint = encode_fingerprint(feature_settings(config))

    def get_unique_name(self) -> str:
        return FEATURE_BUILDER_NAME

    def compute_features(self, agent_input: AgentInput) -> Dict[str, Tensor]:
        cfg = self._config
        frames = agent_input.cameras[-cfg.history_frames:]
        if len(frames) < cfg.history_frames:
            raise ValueError(f"agent input has {len(frames)} camera frames, the agent needs {cfg.history_frames}")
        clips = stack_camera_frames(frames, cfg.cameras, cfg.image_size)  # uint8 [C, T, 3, H, W]
        features: Dict[str, Tensor] = camera_features("cameras", clips, cfg)
        features["ego_state"] = torch.from_numpy(ego_state_vector(agent_input.ego_statuses[-1]))
        features["history_actions"] = torch.from_numpy(history_poses(agent_input, cfg.history_frames))
        features[fingerprint_key(FEATURE_BUILDER_NAME)] = self._fingerprint.clone()
        return features


def camera_features(key: str, clips: Tensor, cfg: WAJEPAAgentConfig) -> Dict[str, Tensor]:
    """Store camera clips as uint8 tensors, or as fixed-size JPEG payloads (``camera_cache``)."""
    clips_t = clips.contiguous()
    if cfg.camera_cache == "uint8":
        return {key: clips_t}
    payload, lengths = encode_jpeg_payload(clips_t, quality=cfg.jpeg_quality, max_bytes=cfg.jpeg_max_bytes)
    return {f"{key}_jpeg": payload, f"{key}_jpeg_len": lengths}

