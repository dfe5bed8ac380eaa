"""Configuration of the WA-JEPA NAVSIM agent (the paper's recipe by default).

The hydra yaml ``agent_configs/agent/wa_jepa_agent.yaml`` instantiates this dataclass as
``agent.config``; every ablation of the paper is one field here (see the README's config
reference).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

from ..model.masking import MaskingConfig
from ..model.wajepa import WAJEPAConfig

# Paper: "a fixed set of 10 seeds"; the paper does not list them, ours are 0..9.
DEFAULT_SEEDS: Tuple[int, ...] = tuple(range(10))


@dataclass
class WAJEPAAgentConfig:
    # -- model (see WAJEPAConfig for meaning)
    encoder_family: str = "vjepa2"  # vjepa2 | mae | siglip2 | dinov3 (ablation a: set encoder_checkpoint to its HF dir)
    encoder_arch: str = "vit_large"
    encoder_overrides: Dict[str, Any] = field(default_factory=dict)
    activation_checkpointing: bool = True
    blind: bool = False  # study control: constant grey images at training and test (ego state + history only)
    cameras: Tuple[str, ...] = ("cam_l0", "cam_f0", "cam_r0", "cam_b0")
    history_frames: int = 4
    future_frames: int = 8
    image_size: Tuple[int, int] = (256, 512)  # (H, W)
    predictor_width: int = 768
    predictor_depth: int = 12
    predictor_heads: int = 12
    predictor_mlp_ratio: float = 4.0
    causal_context: bool = False  # False: full joint attention (paper); True: causal context with K/V cache (speed variant)
    future_objective: str = "flow"  # flow | regression | none
    stage2_design: str = "joint"  # joint | cascaded
    time_sampling: str = "logit_normal"
    time_mean: float = 0.0
    time_std: float = 1.0
    num_sampling_steps: int = 4
    lambda_future: float = 1.0
    lambda_act: float = 1.0
    action_conditioning: str = "tokens+modulation"  # tokens+modulation | tokens (ego state and history also modulate the action stream)
    ema_momentum: float = 0.99925

    # -- initialisation (applied at construction: NAVSIM never calls initialize() in training)
    encoder_checkpoint: Optional[str] = None  # V-JEPA 2 .pt or HF dir / .safetensors; image families: their HF dir
    encoder_checkpoint_key: str = "encoder"
    stage1_checkpoint: Optional[str] = None  # a `wajepa pretrain` checkpoint (.ckpt)

    # -- action normalisation (run `wajepa action-stats` on your training split and paste here)
    action_mean: List[Any] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    action_std: List[Any] = field(default_factory=lambda: [10.0, 2.0, 0.2])

    # -- camera cache format of the feature/target builders: uint8 | jpeg
    camera_cache: str = "uint8"
    jpeg_quality: int = 90
    jpeg_max_bytes: Optional[int] = None  # bytes per image (default H*W); an image that does not fit is an error

    # -- optimisation (paper: AdamW, lr encoder 1e-5, projector 1e-4, predictor 1.5e-4, wd 0.04)
    lr_encoder: float = 1e-5
    lr_scene_projector: float = 1e-4
    lr_predictor: float = 1.5e-4
    weight_decay: float = 0.04
    warmup_steps: int = 1000
    total_steps: int = 100000  # cosine horizon in optimiser steps
    min_lr_ratio: float = 0.01

    # -- inference
    seed: int = 0  # the seed of compute_trajectory (single-submission rule: seed 0)
    eval_seeds: Tuple[int, ...] = DEFAULT_SEEDS
    autocast_dtype: Optional[str] = "bfloat16"  # on CUDA; None disables autocast

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        from ..devkit import CAMERA_FIELD_NAMES

        unknown = [c for c in self.cameras if c not in CAMERA_FIELD_NAMES]
        if unknown or not self.cameras:
            raise ValueError(f"cameras: {unknown or 'none given'} not among NAVSIM's cameras {list(CAMERA_FIELD_NAMES)}")
        self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
        self.eval_seeds = tuple(int(s) for s in self.eval_seeds)
        if self.camera_cache not in ("uint8", "jpeg"):
            raise ValueError(f"camera_cache must be 'uint8' or 'jpeg', got {self.camera_cache!r}")
        self.model_config()  # validate the model fields early, with the model's own messages
        if self.encoder_family != "vjepa2" and self.stage1_checkpoint:
            raise ValueError(f"stage1_checkpoint is set, but encoder_family={self.encoder_family!r} has no Stage 1 "
                             "(ablation a): set stage1_checkpoint=null and encoder_checkpoint to its HF directory")

    def model_config(self) -> WAJEPAConfig:
        return WAJEPAConfig(
            stage=2,
            encoder_family=self.encoder_family,
            encoder_arch=self.encoder_arch,
            encoder_overrides=dict(self.encoder_overrides),
            # An image encoder's architecture is its checkpoint's config.json (read at construction; the
            # weights themselves are loaded only when training starts from it).
            encoder_config_path=self.encoder_checkpoint if self.encoder_family != "vjepa2" else None,
            activation_checkpointing=self.activation_checkpointing,
            blind=self.blind,
            num_cameras=len(self.cameras),
            history_frames=self.history_frames,
            future_frames=self.future_frames,
            image_size=self.image_size,
            predictor_width=self.predictor_width,
            predictor_depth=self.predictor_depth,
            predictor_heads=self.predictor_heads,
            predictor_mlp_ratio=self.predictor_mlp_ratio,
            causal_context=self.causal_context,
            future_objective=self.future_objective,
            time_sampling=self.time_sampling,
            time_mean=self.time_mean,
            time_std=self.time_std,
            num_sampling_steps=self.num_sampling_steps,
            masking=MaskingConfig(strategy="full"),
            stage2_design=self.stage2_design,
            lambda_future=self.lambda_future,
            lambda_act=self.lambda_act,
            action_conditioning=self.action_conditioning,
            num_action_steps=8,
            ema_momentum_start=self.ema_momentum,
            ema_momentum_end=self.ema_momentum,
        )
