"""Target builder: NAVSIM ``Scene`` -> training targets (cache file ``wa_jepa_target.gz``).

- ``trajectory``: float32 ``[8, 3]`` future poses (x, y, heading) at +0.5 .. +4.0 s in the
  current ego frame (metres / radians), from ``Scene.get_future_trajectory``;
- ``trajectory_normalized``: float32 ``[8, 3]`` = Norm(trajectory) with the agent config's
  statistics (what the action flow is trained on);
- ``future_cameras`` (or its JPEG payload): uint8 ``[C, 8, 3, 256, 512]``, the future frames of
  the same cameras, from which the EMA target encoder builds the latent targets Z*. Only when
  the model has a future objective (``future_objective != none``).
- ``wa_jepa_target_fingerprint``: uint8 ``[2048]``, the settings that shaped these targets
  (``cache_fingerprint.py``).
"""

from __future__ import annotations

from typing import Dict

import numpy as np
import torch
from torch import Tensor

from ..data.cameras import stack_camera_frames
from ..devkit import AbstractTargetBuilder, Scene
from .cache_fingerprint import TARGET_BUILDER_NAME, encode_fingerprint, fingerprint_key, target_settings
from .config import WAJEPAAgentConfig
from .features import camera_features
from .normalization import ActionNormalizer


class WAJEPATargetBuilder(AbstractTargetBuilder):
    def __init__(self, config: WAJEPAAgentConfig):
        self._config = config
        self._normalizer = ActionNormalizer(config.action_mean, config.action_std, num_steps=config.num_action_steps)
        self._num_poses = config.num_action_steps
        self._fingerprint = encode_fingerprint(target_settings(config))

    def get_unique_name(self) -> str:
        return TARGET_BUILDER_NAME

    def compute_targets(self, scene: Scene) -> Dict[str, Tensor]:
        cfg = self._config
        poses = np.asarray(scene.get_future_trajectory(self._num_poses).poses, dtype=np.float64)
        meta = scene.scene_metadata
        where = f"log {getattr(meta, 'log_name', '?')}, scene {meta.initial_token}"
        if poses.shape != (self._num_poses, 3):
            raise ValueError(f"{where}: future trajectory must have shape ({self._num_poses}, 3), got {poses.shape}")
        if not np.isfinite(poses).all():
            bad = int(np.argmin(np.isfinite(poses).all(axis=1)))
            history = int(getattr(meta, "num_history_frames", 4))
            raise ValueError(f"{where}: future pose {bad + 1} of {self._num_poses} (frame {history + bad} of the scene, "
                             f"counting from 0) is not finite: {poses[bad].tolist()}; the log's ego pose there holds "
                             "NaN or inf (wajepa action-stats --logs names the frame in the log)")
        trajectory = torch.from_numpy(poses.astype(np.float32))
        targets: Dict[str, Tensor] = {
            "trajectory": trajectory,
            "trajectory_normalized": self._normalizer.normalize(trajectory),
            fingerprint_key(TARGET_BUILDER_NAME): self._fingerprint.clone(),
        }
        if cfg.future_objective != "none":
            nh = scene.scene_metadata.num_history_frames
            future_frames = scene.frames[nh:nh + cfg.future_frames]
            if len(future_frames) < cfg.future_frames:
                raise ValueError(
                    f"scene {scene.scene_metadata.initial_token} has {len(future_frames)} future frames, the "
                    f"latent targets need {cfg.future_frames} (scene_filter.num_future_frames >= {cfg.future_frames})"
                )
            clips = stack_camera_frames([f.cameras for f in future_frames], cfg.cameras, cfg.image_size)
            targets.update(camera_features("future_cameras", clips, cfg))
        return targets
