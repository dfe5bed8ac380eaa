"""Lightning callbacks shared by Stage 1 (``wajepa pretrain``) and Stage 2 (returned by
``WAJEPAAgent.get_training_callbacks()``).

NAVSIM's ``AgentLightningModule`` stores the agent as ``pl_module.agent`` and logs only the
total loss, so the EMA update of the target encoder and the per-term losses live here.
"""

from __future__ import annotations

import math
from typing import Any

import pytorch_lightning as pl
import torch

from ..data.camera_list import check_checkpoint_cameras, record_cameras
from ..model.image_encoders import transformers_version
from ..model.wajepa import ema_momentum

SOFTWARE_KEY = "wajepa_software"  # versions a NAVSIM checkpoint of this agent was written with


def _holder(pl_module: pl.LightningModule):
    """What holds the WAJEPA model: the agent of NAVSIM's AgentLightningModule (``.agent``) or our
    own Stage-1 module itself."""
    return getattr(pl_module, "agent", pl_module)


class EMATargetCallback(pl.Callback):
    """EMA update theta_bar <- mu theta_bar + (1 - mu) theta after each optimiser step.

    With gradient accumulation, Lightning calls ``on_train_batch_end`` for every micro-batch;
    the update runs only when the global (optimiser) step has advanced.
    """

    def __init__(self, momentum_start: float = 0.99925, momentum_end: float = 0.99925, total_steps: int = 0):
        self.momentum_start = momentum_start
        self.momentum_end = momentum_end
        self.total_steps = total_steps
        self._last_step = -1
        self._horizon = total_steps
        self.last_momentum = momentum_start

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # The schedule's horizon is fixed for a fit: read it once, and only when the momentum moves.
        self._horizon = self.total_steps
        if not self._horizon and self.momentum_start != self.momentum_end:
            estimated = float(getattr(trainer, "estimated_stepping_batches", 0) or 0)
            self._horizon = int(estimated) if math.isfinite(estimated) else 0

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        step = trainer.global_step
        if step == self._last_step:
            return
        self._last_step = step
        self.last_momentum = ema_momentum(step, self._horizon, self.momentum_start, self.momentum_end)
        _holder(pl_module).model.update_target_encoder(self.last_momentum)
        pl_module.log("train/ema_momentum", self.last_momentum, on_step=True, on_epoch=False)

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict) -> None:
        # Image-encoder parameter names follow the transformers version (4.x and 5.x differ): record it so
        # that loading under another version can say why keys do not match.
        checkpoint[SOFTWARE_KEY] = {"transformers": transformers_version(), "torch": str(torch.__version__)}  # plain str: weights_only loads

    def state_dict(self) -> dict:
        return {"last_step": self._last_step}

    def load_state_dict(self, state_dict: dict) -> None:
        self._last_step = int(state_dict.get("last_step", -1))


class LossTermsCallback(pl.Callback):
    """Logs the agent's last per-term losses (future, action) next to NAVSIM's total loss."""

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        for name, value in getattr(_holder(pl_module), "last_logs", {}).items():
            pl_module.log(f"train/{name}", value, on_step=True, on_epoch=True)


class CameraListCallback(pl.Callback):
    """Records the agent's camera list, in order, in every Stage-2 checkpoint NAVSIM writes, and
    refuses to resume a fit from one trained with another list or order (``data.camera_list``)."""

    def __init__(self, cameras):
        self.cameras = tuple(cameras)

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict) -> None:
        record_cameras(checkpoint, self.cameras)

    def on_load_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict) -> None:
        check_checkpoint_cameras(checkpoint, self.cameras, "the Stage-2 checkpoint to resume")
