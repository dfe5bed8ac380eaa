"""Resume points of a study cell: a WA-JEPA cell stopped part-way goes on from its last finished epoch.

A Stage-2 cell of the second protocol trains for an hour and a half on two cores, longer than what is
left of many sessions, so a cell that could only start again from its first step might never finish.
``ResumePoint`` writes the cell's whole training state to ``runs/<cell>/resume.ckpt`` after the last
batch of every epoch but the final one (atomically: a kill leaves the previous point or the new one). A
checkpoint written there is restored by Lightning as "this epoch done, the next not begun"; one written in
``on_train_epoch_end`` is restored (Lightning 2.6) as an unfinished epoch and trains an extra batch. It holds
the Lightning checkpoint
(weights, EMA, optimiser, scheduler, loops, and the state of every callback, so the curve points and
training losses measured so far come with it) and the RNG states of torch, numpy and ``random``.

A Stage-1 cell's epoch is longer than its budget (its clip windows overlap), so it writes a point every
``every_n_steps`` steps instead; its sampler and every draw of its steps are placed by the step counter
(``train/pretrain.py``), so it resumes exactly mid-epoch.

The RNG states are what makes a resumed Stage-2 cell train *exactly* as one that ran through: the next epoch's
shuffle is drawn from torch's global generator when the data loader starts it, and the flow times and
noise of every step come from the same generator. ``load_state_dict`` sets them while Lightning
restores the checkpoint, before the loader draws. ``tests/test_study_cells.py`` kills a study inside a
cell after a resume point and checks that ``results.json`` equals that of a study that ran through.

Everything is stored as tensors, lists and numbers, so the checkpoint loads with ``weights_only``.
"""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any, Dict

import numpy as np
import pytorch_lightning as pl
import torch

from ..fileio import atomic_path


def rng_state() -> Dict[str, Any]:
    """The global RNG states of torch, numpy and ``random``, as tensors, lists and numbers."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "gauss": float(gauss)},
            "random": {"version": int(version), "internal": list(internal), "gauss_next": gauss_next}}


def set_rng_state(state: Dict[str, Any]) -> None:
    """Set what ``rng_state`` returned."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    r = state["random"]
    random.setstate((r["version"], tuple(r["internal"]), r["gauss_next"]))


class ResumePoint(pl.Callback):
    """Writes ``path`` (the whole training state and the RNG) after the last batch of every training epoch
    but the final one; restored with ``trainer.fit(..., ckpt_path=path)``. After a restore,
    ``resumed_from_step`` is the step it went on from and ``wall_before_s`` the training time of the earlier
    attempts up to that point. For one-process fits (the study's cells): every process would rename its own
    temporary file onto ``path``."""

    def __init__(self, path: Path, every_n_steps: int = 0):
        """``every_n_steps`` > 0: a point every that many optimiser steps instead, for a fit whose data
        sampler places itself from the step counter (Stage 1's ``EpochShuffleSampler``), whose epochs can
        be longer than its whole budget."""
        self.path, self.every_n_steps = Path(path), int(every_n_steps)
        self.resumed_from_step = 0
        self.wall_before_s, self._started = 0.0, time.time()

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        # After the epoch's last batch, the one moment Lightning restores as "epoch done, next one not begun"
        # (a checkpoint written in on_train_epoch_end is restored as an unfinished epoch and runs an extra batch)
        due = (trainer.global_step % self.every_n_steps == 0) if self.every_n_steps else (batch_idx + 1 == trainer.num_training_batches)
        if not due or trainer.global_step >= trainer.max_steps > 0:
            return  # not yet, or the last step: the cell finishes now, and its final checkpoint is Lightning's own
        with atomic_path(self.path, suffix=".ckpt") as tmp:
            trainer.save_checkpoint(str(tmp), weights_only=False)

    def state_dict(self) -> Dict[str, Any]:
        return {"rng": rng_state(), "wall_s": self.wall_before_s + (time.time() - self._started)}

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        set_rng_state(state_dict["rng"])
        self.wall_before_s, self._started = float(state_dict["wall_s"]), time.time()

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.resumed_from_step = int(trainer.global_step)


__all__ = ["ResumePoint", "rng_state", "set_rng_state"]
