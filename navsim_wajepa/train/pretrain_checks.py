"""What ``wajepa pretrain`` checks before it trains: the composed config's values (a negative
learning rate, ``trainer.max_steps=abc`` or ``data.image_size=[64]`` are named errors, not a
trained model or a bare ``TypeError``), the output folder (a used one is refused, so that
``last.ckpt`` is always the current run's), and the checkpoint of ``--resume`` (readable, finite,
and of the same model config unless ``--allow-config-change``)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any, Dict, List, Optional

from ..data.camera_list import resolve_cameras
from ..fileio import UsageError


class PretrainConfigError(UsageError):
    """A pretrain config value, output folder or resume checkpoint that cannot be used."""


def _number(cfg: Dict[str, Any], section: str, key: str, integer: bool, low: float, low_open: bool = False,
            high: Optional[float] = None) -> None:
    value = cfg.get(section, {}).get(key)
    kind = "an integer" if integer else "a number"
    ok = isinstance(value, int if integer else (int, float)) and not isinstance(value, bool)
    if ok and not integer:
        ok = math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and (high is None or value <= high)
    if not ok:
        bound = f"{'>' if low_open else '>='} {low:g}" + (f" and <= {high:g}" if high is not None else "")
        raise PretrainConfigError(f"{section}.{key}={value!r}: expected {kind} {bound}")


def validate_pretrain_config(cfg: Dict[str, Any]) -> None:
    """Refuse (``PretrainConfigError`` naming the key, the value and what was expected) a config value
    that would train something other than asked, or fail later without naming the key."""
    for key in ("lr_encoder", "lr_scene_projector", "lr_predictor"):
        _number(cfg, "optim", key, integer=False, low=0.0)
    _number(cfg, "optim", "weight_decay", integer=False, low=0.0)
    _number(cfg, "optim", "min_lr_ratio", integer=False, low=0.0, high=1.0)
    _number(cfg, "optim", "warmup_steps", integer=True, low=0)
    _number(cfg, "optim", "total_steps", integer=True, low=1)
    for key in ("max_steps", "max_epochs"):
        _number(cfg, "trainer", key, integer=True, low=-1)
    for key in ("log_every_n_steps", "accumulate_grad_batches"):
        _number(cfg, "trainer", key, integer=True, low=1)
    for key in ("history_frames", "future_frames", "batch_size", "frame_interval"):
        _number(cfg, "data", key, integer=True, low=1)
    _number(cfg, "data", "num_workers", integer=True, low=0)
    _number(cfg, "data", "val_fraction", integer=False, low=0.0, high=0.99)
    _number(cfg, "data", "max_skipped_fraction", integer=False, low=0.0, high=1.0)
    size = cfg.get("data", {}).get("image_size")
    if not (isinstance(size, (list, tuple)) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise PretrainConfigError(f"data.image_size={size!r}: expected two positive integers [height, width], "
                                  "e.g. data.image_size=[256,512]")
    cameras = cfg.get("data", {}).get("cameras")
    try:  # null is the one default camera list (vehicle.MODEL_CAMERA_ORDER)
        resolve_cameras(cameras, "data.cameras")
    except (TypeError, ValueError) as error:
        raise PretrainConfigError(f"data.cameras={cameras!r}: {error}") from None


def check_output_dir_unused(out_dir: Path, resume: bool, overwrite: bool) -> List[str]:
    """A fresh run into a folder that holds another run's checkpoints would leave that run's
    ``last.ckpt`` beside its own ``last-v1.ckpt`` (and the README's Stage-2 command would pick the old
    one): refused unless ``resume`` (the run continues) or ``overwrite`` (the old run's checkpoints are
    deleted, and listed in the returned lines). A folder with a ``config.yaml`` but no checkpoint (a
    run that failed before its first one) is not a run to protect."""
    folder = out_dir / "checkpoints"
    found = sorted(p.name for p in folder.glob("*.ckpt")) if folder.is_dir() else []
    if not found or resume:
        return []
    if not overwrite:
        raise PretrainConfigError(f"output_dir {out_dir} holds an earlier run ({', '.join(found)} in {folder}); pass "
                                  "--resume CHECKPOINT to continue it, --overwrite to delete its checkpoints and start "
                                  "again, or choose another output_dir=")
    shutil.rmtree(folder)
    return [f"deleted the earlier run's checkpoints in {folder} ({', '.join(found)}; --overwrite)"]


def check_resume_checkpoint(path: Path, model_config: Dict[str, Any], allow_config_change: bool) -> List[str]:
    """The checkpoint of ``--resume``: readable (an empty or truncated file is named), with finite
    weights (a diverged run's NaN weights are named), and written with ``model_config``: every
    differing field is named, and the resume refused unless ``allow_config_change``. Returns the
    differences (to print)."""
    from ..model.checkpoint import CheckpointError, check_finite_state, load_checkpoint_file

    try:
        ckpt = load_checkpoint_file(str(path))
    except CheckpointError as error:
        raise PretrainConfigError(f"--resume: {error}") from None
    state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise PretrainConfigError(f"--resume {path}: not a Lightning checkpoint (no 'state_dict')")
    try:
        check_finite_state(state, f"--resume checkpoint {path}")
    except CheckpointError as error:
        raise PretrainConfigError(str(error)) from None
    saved = ckpt.get("wajepa_model_config")
    if not isinstance(saved, dict):
        raise PretrainConfigError(f"--resume {path}: not a `wajepa pretrain` checkpoint (no 'wajepa_model_config')")
    differences = [f"{key}: checkpoint {saved.get(key)!r}, this run {model_config.get(key)!r}"
                   for key in sorted(set(saved) | set(model_config)) if saved.get(key) != model_config.get(key)]
    if differences and not allow_config_change:
        raise PretrainConfigError(f"--resume {path} was trained with another model config: " + "; ".join(differences)
                                  + ". Resume with the same overrides, or pass --allow-config-change to continue with "
                                  "the new one (recorded in config.yaml)")
    return differences


__all__ = ["PretrainConfigError", "validate_pretrain_config", "check_output_dir_unused", "check_resume_checkpoint"]
