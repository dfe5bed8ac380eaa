"""Configuration of the joint predictor (``predictor.py``): widths, token grids, streams, attention."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

from ..vehicle import MODEL_CAMERA_ORDER

ACTION_CONDITIONINGS = ("tokens+modulation", "tokens")


@dataclass
class PredictorConfig:
    """Joint predictor hyper-parameters. The paper does not state the predictor size; the default
    is ViT-B sized (width 768, 12 blocks, 12 heads). Grids are per camera (T', H', W')."""

    width: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    scene_dim: int = 1024  # encoder width D of Z_ctx / Z_cond (scene projector input)
    target_dim: int = 1024  # width of the latent targets Z* (= D)
    num_cameras: int = len(MODEL_CAMERA_ORDER)
    context_grid: Tuple[int, int, int] = (2, 16, 32)  # (T'h, H', W')
    future_grid: Tuple[int, int, int] = (4, 16, 32)  # (T'f, H', W')
    causal_context: bool = False  # False: full joint attention (paper); True: causal context with K/V cache
    action_stream: bool = False
    future_stream: bool = True  # False: action-only ablation, no future scene tokens at all
    noisy_future_input: bool = True  # False: regression ablation, no z_t input layer is built
    num_action_steps: int = 8  # K
    action_dim: int = 3  # (x, y, heading), normalised
    history_steps: int = 4  # H past poses (0: no history token)
    history_dim: int = 3
    ego_state_dim: int = 8  # velocity 2, acceleration 2, driving command 4 (0: no ego token)
    qk_norm: bool = False  # per-head RMSNorm of q and k (SD3.5)
    # How the ego state and history reach the action stream: "tokens+modulation" (their tokens, and an MLP
    # of them added to the action stream's adaLN vector, as SD3 adds its pooled condition to the timestep
    # embedding) or "tokens" (the tokens alone; docs/study.md says why the default adds both).
    action_conditioning: str = "tokens+modulation"
    time_frequency_dim: int = 256  # DiT TimestepEmbedder
    activation_checkpointing: bool = False  # recompute each block in backward (training only): memory for time
    time_scale: float = 1000.0  # t in [0, 1] is embedded as t * 1000 (DiT / SD3 timestep range)

    def __post_init__(self) -> None:
        self.context_grid = tuple(int(v) for v in self.context_grid)  # type: ignore[assignment]
        self.future_grid = tuple(int(v) for v in self.future_grid)  # type: ignore[assignment]
        for name in ("context_grid", "future_grid"):
            grid = getattr(self, name)
            if len(grid) != 3 or min(grid) < 1:
                raise ValueError(f"PredictorConfig.{name} must be three positive ints (T', H', W'), got {grid}")
        if self.context_grid[1:] != self.future_grid[1:]:
            raise ValueError(
                f"PredictorConfig: context_grid {self.context_grid} and future_grid {self.future_grid} must share (H', W')"
            )
        if self.width % self.num_heads:
            raise ValueError(f"PredictorConfig.width {self.width} must be divisible by num_heads {self.num_heads}")
        if self.depth < 1:
            raise ValueError(f"PredictorConfig.depth must be >= 1, got {self.depth}")
        if not (self.future_stream or self.action_stream):
            raise ValueError("PredictorConfig: at least one of future_stream / action_stream must be on")
        if self.action_stream and self.num_action_steps < 1:
            raise ValueError(f"PredictorConfig.num_action_steps must be >= 1, got {self.num_action_steps}")
        if self.action_conditioning not in ACTION_CONDITIONINGS:
            raise ValueError(f"PredictorConfig.action_conditioning must be one of {ACTION_CONDITIONINGS}, "
                             f"got {self.action_conditioning!r}")

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    @property
    def num_context_tokens(self) -> int:
        return self.num_cameras * math.prod(self.context_grid)

    @property
    def num_future_tokens(self) -> int:
        return self.num_cameras * math.prod(self.future_grid)

    @property
    def num_action_tokens(self) -> int:
        return self.num_action_steps + int(self.history_steps > 0) + int(self.ego_state_dim > 0)
