"""``WAJEPAAgent``: the NAVSIM agent of WA-JEPA.

NAVSIM's training loop calls ``forward(features)`` and then ``compute_loss(features, targets,
predictions)``; forward never sees targets. So ``forward`` encodes the history
once and returns that encoding (and, in eval mode, a sampled trajectory); ``compute_loss``
noises the targets, runs the joint predictor and returns L_Stage2, reusing the encoding.
"""

from __future__ import annotations

import dataclasses
import logging
from contextlib import nullcontext
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import pytorch_lightning as pl
import torch
from torch import Tensor

from ..data.camera_list import check_checkpoint_cameras
from ..data.cameras import decode_jpeg_payload
from ..devkit import (
    CAMERA_FIELD_NAMES,
    AbstractAgent,
    AgentInput,
    SensorConfig,
    Trajectory,
    TrajectorySampling,
    agent_init_takes_trajectory_sampling,
)
from ..model.checkpoint import CheckpointError, load_lightning_state, load_state_strictly
from ..model.image_encoders import transformers_version
from ..model.wajepa import WAJEPA
from ..train.callbacks import SOFTWARE_KEY, CameraListCallback, EMATargetCallback, LossTermsCallback
from ..train.divergence import check_finite_loss
from ..train.optim import build_optimizer
from .cache_fingerprint import CacheFingerprintCallback
from .config import WAJEPAAgentConfig
from .features import WAJEPAFeatureBuilder
from .normalization import ActionNormalizer, validate_action_stats
from .targets import WAJEPATargetBuilder

logger = logging.getLogger(__name__)

TARGET_ENCODER_PREFIX = "model.target_encoder."
VALIDATION_NOISE_SEED = 0  # the flow times and noise of every validation batch (compute_loss in evaluation mode)


class WAJEPAAgent(AbstractAgent):
    """WA-JEPA as a NAVSIM agent (camera-only; no lidar, no privileged scene at inference)."""

    def __init__(self, trajectory_sampling: Optional[TrajectorySampling] = None,
                 config: Union[WAJEPAAgentConfig, Dict[str, Any], None] = None, checkpoint_path: Optional[str] = None):
        if trajectory_sampling is None:  # a NAVSIM v1.1-style agent yaml has no trajectory_sampling
            trajectory_sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
        if agent_init_takes_trajectory_sampling():  # NAVSIM v2
            super().__init__(trajectory_sampling=trajectory_sampling, requires_scene=False)
        else:  # NAVSIM v1.1: AbstractAgent.__init__(requires_scene) only
            super().__init__(requires_scene=False)
            self._trajectory_sampling = trajectory_sampling
        if config is None:
            config = WAJEPAAgentConfig()
        elif isinstance(config, dict):
            config = WAJEPAAgentConfig(**config)
        if int(round(trajectory_sampling.num_poses)) != config.num_action_steps:
            raise ValueError(f"config.num_action_steps={config.num_action_steps} but trajectory_sampling has "
                             f"{trajectory_sampling.num_poses} poses: set one to the other (the paper: 8 poses at 0.5 s)")
        self._config = config
        self._checkpoint_path = checkpoint_path
        # Scoring passes a checkpoint: the EMA target encoder is a training-only module and is
        # not built then; initialize() drops exactly its keys.
        self.model = WAJEPA(config.model_config(), build_target_encoder=checkpoint_path is None)
        # Persistent buffers: saved with the weights, restored (and compared) by initialize().
        self.normalizer = ActionNormalizer(config.action_mean, config.action_std, num_steps=config.num_action_steps)
        self.last_logs: Dict[str, Tensor] = {}
        if checkpoint_path is None:
            self._initialise_weights()

    # ------------------------------------------------------------------ NAVSIM interface
    @property
    def trajectory_sampling(self) -> TrajectorySampling:
        """The poses the agent plans (NAVSIM keeps them as ``_trajectory_sampling``; v1.1 and v2 alike)."""
        return self._trajectory_sampling

    def name(self) -> str:
        return "wa_jepa_agent"

    def get_sensor_config(self) -> SensorConfig:
        """The configured cameras (``config.cameras``) at the history frames, plus the future frames the target builder
        reads (absolute frame indices in the scene: NAVSIM's convention); no lidar."""
        cfg = self._config
        frames = list(range(cfg.history_frames))
        # Future frames feed only the training targets; an agent built for scoring (with a
        # checkpoint) must not make NAVSIM load them (synthetic stage-two scenes would).
        training = self._checkpoint_path is None
        if training and cfg.future_objective != "none":
            frames += list(range(cfg.history_frames, cfg.history_frames + cfg.future_frames))
        selected = {name: frames for name in cfg.cameras}
        unknown = set(cfg.cameras) - set(CAMERA_FIELD_NAMES)
        if unknown:
            raise ValueError(f"config.cameras has unknown cameras {sorted(unknown)}; expected a subset of {CAMERA_FIELD_NAMES}")
        return SensorConfig(**{name: selected.get(name, False) for name in CAMERA_FIELD_NAMES}, lidar_pc=False)

    def initialize(self) -> None:
        """Load ``checkpoint_path``: a Lightning checkpoint of this agent (keys ``agent.*``).
        The target encoder's keys are dropped by name; everything else must match exactly."""
        if self._checkpoint_path is None:
            raise ValueError("WAJEPAAgent.initialize() needs agent.checkpoint_path (a Lightning .ckpt of this agent)")
        # NAVSIM's AgentLightningModule prefixes the agent's keys with "agent.".
        ckpt, state = load_lightning_state(self._checkpoint_path, "agent.", keep_unprefixed=True)
        # Built only for training: an agent constructed with a checkpoint has no target encoder.
        state = {k: v for k, v in state.items() if not k.startswith(TARGET_ENCODER_PREFIX)}
        check_checkpoint_cameras(ckpt, self._config.cameras, f"checkpoint {self._checkpoint_path}")
        self._check_normalisation(state)
        try:
            load_state_strictly(self, state, f"checkpoint {self._checkpoint_path}")
        except CheckpointError as error:
            saved = (ckpt.get(SOFTWARE_KEY) or {}).get("transformers", "unknown (not recorded)")
            if self._config.encoder_family == "vjepa2" or saved == transformers_version():
                raise
            raise CheckpointError(f"{error}\nThe {self._config.encoder_family} encoder's parameter names follow the "
                                  f"transformers version: this checkpoint was written with transformers {saved}, this "
                                  f"environment has {transformers_version()}; load it with the same major version") from error
        self.eval()

    def _check_normalisation(self, state: Dict[str, Tensor]) -> None:
        """The checkpoint's trajectory statistics win (the model was trained with them); say so
        when the config disagrees rather than scoring with the wrong Norm^-1 in silence."""
        saved_mean, saved_std = state.get("normalizer.mean"), state.get("normalizer.std")
        if saved_mean is not None and saved_std is not None:
            validate_action_stats(saved_mean.double().numpy(), saved_std.double().numpy(),
                                  f"checkpoint {self._checkpoint_path} (normalizer.mean / normalizer.std)")
        for name in ("mean", "std"):
            saved, configured = state.get(f"normalizer.{name}"), getattr(self.normalizer, name)
            if saved is not None and saved.shape == configured.shape and not torch.allclose(saved, configured):
                logger.warning(
                    "checkpoint %s was trained with action_%s=%s; the agent config says %s: using the checkpoint's",
                    self._checkpoint_path, name, saved.tolist(), configured.tolist(),
                )

    def get_feature_builders(self) -> List[WAJEPAFeatureBuilder]:
        return [WAJEPAFeatureBuilder(self._config)]

    def get_target_builders(self) -> List[WAJEPATargetBuilder]:
        return [WAJEPATargetBuilder(self._config)]

    def forward(self, features: Dict[str, Tensor]) -> Dict[str, Tensor]:
        history = self._cameras(features, "cameras")
        z_ctx = self.model.encode_context(history)
        predictions: Dict[str, Tensor] = {"context": z_ctx}
        if not self.training:
            predictions["trajectory"] = self._plan(z_ctx, features, [self._config.seed])[:, 0]
        return predictions

    def compute_loss(self, features: Dict[str, Tensor], targets: Dict[str, Tensor],
                     predictions: Dict[str, Tensor]) -> Tensor:
        """L_Stage2 of the batch. In training, the flow times and noise come from torch's global generator, as
        every draw of a training step does; in evaluation mode (NAVSIM's validation pass) from a generator seeded
        with ``VALIDATION_NOISE_SEED`` at every call, so the validation loss is a function of the weights alone
        (comparable from epoch to epoch) and the pass takes none of the global generator's draws. (The validation
        loader still takes one: torch's DataLoader draws a base seed for every iterator it starts.)"""
        future = self._cameras(targets, "future_cameras") if self.model.cfg.needs_targets else None
        context = predictions["context"]
        generator = None if self.training else torch.Generator(device=context.device).manual_seed(VALIDATION_NOISE_SEED)
        loss, logs = self.model.stage2_loss(
            # Normalise here with the agent's own (checkpointed) statistics rather than trusting a
            # cached trajectory_normalized that another config may have written.
            context, future, self._real(self.normalizer.normalize(targets["trajectory"].float())),
            self._real(features["history_actions"]), self._real(features["ego_state"]), generator,
        )
        self.last_logs = logs
        if self.training:  # NAVSIM's loop would log NaN and checkpoint NaN weights: stop the run instead
            check_finite_loss(loss, "Stage-2 training step (WAJEPAAgent.compute_loss)", logs)
        return loss

    def get_optimizers(self) -> Dict[str, Any]:
        cfg = self._config
        return build_optimizer(self.model, cfg.lr_encoder, cfg.lr_scene_projector, cfg.lr_predictor,
                               cfg.weight_decay, cfg.warmup_steps, cfg.total_steps, cfg.min_lr_ratio)

    def get_training_callbacks(self) -> List[pl.Callback]:
        cfg = self._config
        return [EMATargetCallback(cfg.ema_momentum_start, cfg.ema_momentum_end), LossTermsCallback(),
                CameraListCallback(cfg.cameras), CacheFingerprintCallback(cfg)]

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        """Like NAVSIM's default, but on the model's device, under autocast on CUDA, with the
        configured seed; poses come back to the CPU as numpy."""
        self.eval()
        features: Dict[str, Tensor] = {}
        for builder in self.get_feature_builders():
            features.update(builder.compute_features(agent_input))
        features = {k: v.unsqueeze(0) for k, v in features.items()}
        poses = self.sample_trajectories(features, [self._config.seed])[0, 0]
        return Trajectory(poses.cpu().numpy().astype(np.float32), self._trajectory_sampling)

    # ------------------------------------------------------------------ beyond NAVSIM
    @torch.no_grad()
    def sample_trajectories(self, features: Dict[str, Tensor], seeds: Sequence[int],
                            scene_seeds: Optional[Sequence[int]] = None) -> Tensor:
        """Trajectories ``[B, S, 8, 3]`` in metres / radians, one per seed; the history is
        encoded once and the seeds are a batch axis (seed k alone equals seed k in a batch).
        ``scene_seeds`` (one per scene) gives every scene its own noise (``WAJEPA.sample_actions``)."""
        device = self.device
        features = {k: v.to(device, non_blocking=True) for k, v in features.items()}
        with self._autocast():
            return self._plan(self.model.encode_context(self._cameras(features, "cameras")), features, seeds, scene_seeds)

    def _plan(self, z_ctx: Tensor, features: Dict[str, Tensor], seeds: Sequence[int],
              scene_seeds: Optional[Sequence[int]] = None) -> Tensor:
        """Trajectories ``[B, S, 8, 3]`` in metres / radians sampled from an encoded history."""
        actions = self.model.sample_actions(
            z_ctx, self._real(features["history_actions"]), self._real(features["ego_state"]), seeds,
            scene_seeds=scene_seeds,
        )["actions"]
        return self.normalizer.denormalize(actions.float())

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _real(self, x: Tensor) -> Tensor:
        """Float inputs in the model's parameter dtype (float32 unless the agent was cast)."""
        return x.to(device=self.device, dtype=self.model.param_dtype)

    @property
    def config(self) -> WAJEPAAgentConfig:
        return self._config

    def _autocast(self):
        dtype = self._config.autocast_dtype
        if dtype is None or self.device.type != "cuda":
            return nullcontext()
        return torch.autocast("cuda", dtype=getattr(torch, dtype))

    def _cameras(self, batch: Dict[str, Tensor], key: str) -> Tensor:
        """uint8 camera clips ``[B, C, T, 3, H, W]`` on the model's device, decoding the JPEG
        cache form inside forward when the builders stored it."""
        if key in batch:
            return batch[key].to(self.device, non_blocking=True)
        if f"{key}_jpeg" in batch:
            return decode_jpeg_payload(batch[f"{key}_jpeg"], batch[f"{key}_jpeg_len"], device=self.device)
        raise KeyError(f"batch has neither {key!r} nor {key + '_jpeg'!r} (keys: {sorted(batch)})")

    def _initialise_weights(self) -> None:
        """Construction-time initialisation (NAVSIM never calls initialize() in training):
        a Stage-1 checkpoint, else released V-JEPA 2 encoder weights, else random."""
        cfg = self._config
        if cfg.stage1_checkpoint:
            load_stage1_into(self.model, cfg.stage1_checkpoint, cfg.cameras)
        elif cfg.encoder_checkpoint:
            self.model.load_pretrained_encoder(cfg.encoder_checkpoint, key=cfg.encoder_checkpoint_key)
            logger.info("initialised the encoder from %s [%s]", cfg.encoder_checkpoint, cfg.encoder_checkpoint_key)


def load_stage1_into(model: WAJEPA, path: str, cameras: Optional[Sequence[str]] = None) -> None:
    """Initialise a Stage-2 model from a ``wajepa pretrain`` checkpoint (keys ``model.*``).

    Everything Stage 1 trained must match (encoder, target encoder, mask token, predictor context and
    future streams); only the Stage-2 action stream is new and stays at its initialisation. In the
    cascaded ablation the Stage-1 predictor is the separate future predictor (``cascade_future``) and the
    action predictor is new; without a future objective (action-only cascade) only the encoders are used.
    ``cameras`` (the agent's list; None: not checked) must be the list, in order, Stage 1 was trained with."""
    ckpt, state = load_lightning_state(path, "model.")
    if cameras is not None:
        check_checkpoint_cameras(ckpt, cameras, f"Stage-1 checkpoint {path}")
    if model.target_encoder is None:
        state = {k: v for k, v in state.items() if not k.startswith("target_encoder.")}
    cascaded = model.cfg.stage2_design == "cascaded"
    if cascaded:
        # the Stage-1 future predictor feeds the action predictor's context: it becomes cascade_future
        keep_predictor = model.cascade_future is not None
        state = {("cascade_future." + k[len("predictor."):] if k.startswith("predictor.") else k): v
                 for k, v in state.items() if keep_predictor or not k.startswith(("predictor.", "mask_token"))}
    # The keys Stage 1 does not have (the action stream) are exactly those a Stage-1 model of the same
    # configuration lacks; build one on the meta device to list them.
    stage1_cfg = dataclasses.replace(model.cfg, stage=1, stage2_design="joint",
                                     future_objective="flow" if model.cfg.future_objective == "none" else model.cfg.future_objective)
    with torch.device("meta"):
        stage1_keys = set(WAJEPA(stage1_cfg, build_target_encoder=False).state_dict())
    if cascaded:
        stage1_keys = {"cascade_future." + k[len("predictor."):] if k.startswith("predictor.") else k for k in stage1_keys}
    new_in_stage2 = tuple(k for k in model.state_dict() if k not in stage1_keys and not k.startswith("target_encoder."))
    load_state_strictly(model, state, f"Stage-1 checkpoint {path}", allow_missing=new_in_stage2)
    logger.info("initialised from the Stage-1 checkpoint %s", path)
