"""The study's Stage-1 cells: ``wajepa pretrain``'s entry point on the study world's training split, with the
held-out Stage-1 curve (``curves.Stage1CurveRecorder``) and resume points (``resume.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from ..devkit import SceneFilter
from ..train.pretrain import compose_config, run_pretrain
from .cells import RESUME
from .curves import LossRecorder, Stage1CurveRecorder
from .protocol import StudySettings, recipe_pins
from .resume import ResumePoint

TRAIN_SPLIT, TEST_SPLIT = "study_train", "study_test"


def study_scene_filter() -> SceneFilter:
    """The study's scene windows: 4 history frames (the current one last) and 8 future frames, every frame."""
    return SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1)


def stage1_resume_every(stage1_steps: int) -> int:
    """Optimiser steps between a Stage-1 cell's resume points: an eighth of its budget (250 at 2000 steps)."""
    return max(1, int(stage1_steps) // 8)


def run_stage1(root: Path, out: Path, settings: StudySettings, overrides: Dict[str, Any], seed: int,
               resume_from: Optional[Path] = None) -> Dict[str, Any]:
    """Stage 1 of one variant and training seed on the training split (``wajepa pretrain``'s entry point),
    with the held-out Stage-1 curve where ``settings.stage1_curve`` asks for one; it writes a resume point
    (``resume.py``) every ``stage1_resume_every`` steps and goes on from ``resume_from`` when given. The
    losses are every step's, those before the resume point included."""
    cfg = stage1_config(root, out, settings, overrides, seed)
    cfg.resume = None if resume_from is None else str(resume_from)
    losses, point = LossRecorder(), ResumePoint(out / RESUME, every_n_steps=stage1_resume_every(settings.stage1_steps))
    callbacks: List[Any] = [losses, point]
    curve = None
    if settings.stage1_curve:
        curve = Stage1CurveRecorder(settings.stage1_curve, heldout_clips(root, cfg, settings.stage1_curve_clips), seed)
        callbacks.insert(0, curve)
    result = run_pretrain(cfg, extra_callbacks=callbacks)
    resumed = {"resumed_from_step": point.resumed_from_step, "wall_before_s": point.wall_before_s} if resume_from else {}
    return {**result, "losses": losses.losses, "curve": curve.points if curve is not None else [], "resumed": resumed}


def stage1_config(root: Path, out: Path, settings: StudySettings, overrides: Dict[str, Any], seed: int):
    """The composed ``wajepa pretrain`` config of one Stage-1 cell."""
    a = settings.agent
    cli = [f"data.root={root}", f"data.split={TRAIN_SPLIT}", f"data.image_size=[{settings.image_size[0]},{settings.image_size[1]}]",
           f"data.batch_size={settings.batch_size}", "data.val_fraction=0", f"output_dir={out}", f"seed={seed}",
           f"trainer.max_steps={settings.stage1_steps}", f"optim.total_steps={settings.stage1_steps}",
           "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false", "trainer.check_val_every_n_epoch=100000",
           f"model.encoder_arch={a['encoder_arch']}", f"model.predictor_width={a['predictor_width']}",
           f"model.predictor_depth={a['predictor_depth']}", f"model.predictor_heads={a['predictor_heads']}",
           f"model.ema_momentum_start={a['ema_momentum_start']}", f"model.ema_momentum_end={a['ema_momentum_end']}"]
    if a.get("encoder_overrides"):  # Stage 1 trains the encoder Stage 2 loads: the same architecture
        cli += [f"+model.encoder_overrides.{k}={json.dumps(v)}" for k, v in a["encoder_overrides"].items()]
    cli += [f"optim.{k}={v}" for k, v in settings.stage1_optim.items()]
    switches = {**recipe_pins(overrides), **overrides}  # the planner's Stage 1, not the preset's
    cli += [f"model.{k}={json.dumps(v) if isinstance(v, bool) else v}" for k, v in switches.items()]
    return compose_config(cli, "pretrain_tiny")


def heldout_clips(root: Path, cfg, limit: int) -> torch.Tensor:
    """At most ``limit`` Stage-1 clips of the held-out split (uint8 ``[N, C, H+K, 3, h, w]``), spread
    evenly over its windows (neighbouring windows share all but one frame), in memory."""
    from omegaconf import OmegaConf

    from ..data.camera_list import resolve_cameras
    from ..train.pretrain import clip_datasets

    d = OmegaConf.to_container(cfg.data, resolve=True)
    clips, _ = clip_datasets(str(root), TEST_SPLIT, list(resolve_cameras(d.get("cameras"), "data.cameras")),
                             d["history_frames"], d["future_frames"], d["image_size"], d.get("frame_interval", 1),
                             val_fraction=0)
    picks = sorted({int(i) for i in np.linspace(0, len(clips) - 1, min(limit, len(clips))).round()})
    return torch.stack([clips[i] for i in picks])


def stage1_name(overrides: Dict[str, Any]) -> str:
    """Folder name of a Stage-1 variant: ``paper`` for the recipe, else its overrides."""
    return "_".join(f"{k}-{v}" for k, v in sorted(overrides.items())) or "paper"


__all__ = ["run_stage1", "stage1_config", "stage1_resume_every", "heldout_clips", "stage1_name",
           "TRAIN_SPLIT", "TEST_SPLIT"]
