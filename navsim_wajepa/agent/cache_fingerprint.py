"""A feature cache that knows what it holds.

NAVSIM caches what a builder's ``compute_features`` / ``compute_targets`` returns as
``<cache>/<log>/<token>/<builder unique name>.gz`` and, with ``force_cache_computation=false``,
reuses any token whose files exist. The file names do not change with the settings, so without a
record a cache built for four cameras would be read for three (and fail much later, on a shape),
and one built with other image statistics or history frames could train without failing at all.

So each of our builders adds one more tensor to what it returns, ``<unique name>_fingerprint``:
uint8 ``[FINGERPRINT_BYTES]``, the JSON of every setting that shapes its output (cameras in order,
image size, history or future frames, the action normalisation statistics, the camera cache
format and the builder's version), zero-padded. It travels through NAVSIM's cache and collate like
any feature. ``CacheFingerprintCallback`` (one of the agent's training callbacks, so NAVSIM's
``run_training.py`` and our stand-in loop both run it) compares every training and validation
batch with the settings the agent relies on and stops with the differences named, and the way to
rebuild. Recorded but not compared: the action statistics (the agent normalises the cached raw
trajectory with its own), and the future frames for an agent without a future objective.

A batch without a fingerprint is an error too: it comes from a cache written before builders
recorded one (rebuild it), or from features not made by the builders.
"""

from __future__ import annotations

import json
from typing import Any, Dict, List, Mapping, Optional, Tuple

import pytorch_lightning as pl
import torch
from torch import Tensor

from .config import WAJEPAAgentConfig

FINGERPRINT_BYTES = 2048
# Raise a builder's version whenever its output changes for the same settings (a new key, another
# layout or dtype): caches of the old version are then refused instead of read.
FEATURE_BUILDER_VERSION = 1
TARGET_BUILDER_VERSION = 1
FEATURE_BUILDER_NAME = "wa_jepa_feature"
TARGET_BUILDER_NAME = "wa_jepa_target"
REBUILD = ("rebuild the cache: run NAVSIM's run_dataset_caching.py (or run_training.py) with "
           "force_cache_computation=true, or point cache_path at a new folder (docs/training.md)")


class CacheFingerprintError(ValueError):
    """A cached batch built with other settings than the agent's (or with no fingerprint at all)."""


def fingerprint_key(builder_name: str) -> str:
    return f"{builder_name}_fingerprint"


def _camera_format(cfg: WAJEPAAgentConfig) -> Dict[str, Any]:
    if cfg.camera_cache == "jpeg":
        return {"camera_cache": "jpeg", "jpeg_quality": int(cfg.jpeg_quality), "jpeg_max_bytes": cfg.jpeg_max_bytes}
    return {"camera_cache": cfg.camera_cache}


def feature_settings(cfg: WAJEPAAgentConfig) -> Dict[str, Any]:
    """Everything that shapes ``WAJEPAFeatureBuilder``'s output."""
    return {"builder": FEATURE_BUILDER_NAME, "builder_version": FEATURE_BUILDER_VERSION,
            "cameras": list(cfg.cameras), "image_size": [int(v) for v in cfg.image_size],
            "history_frames": int(cfg.history_frames), **_camera_format(cfg)}


def target_settings(cfg: WAJEPAAgentConfig) -> Dict[str, Any]:
    """Everything that shapes ``WAJEPATargetBuilder``'s output."""
    future = cfg.future_objective != "none"
    settings = {"builder": TARGET_BUILDER_NAME, "builder_version": TARGET_BUILDER_VERSION,
                "num_action_steps": int(cfg.num_action_steps),
                "action_mean": _plain(cfg.action_mean), "action_std": _plain(cfg.action_std),
                "future_cameras": future}
    if future:
        settings.update({"cameras": list(cfg.cameras), "image_size": [int(v) for v in cfg.image_size],
                         "future_frames": int(cfg.future_frames), **_camera_format(cfg)})
    return settings


def _plain(value: Any) -> Any:
    """Nested lists of floats (numpy, tensors and tuples made plain) for a stable JSON."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return float(value)


def encode_fingerprint(settings: Mapping[str, Any]) -> Tensor:
    """``settings`` as a zero-padded uint8 ``[FINGERPRINT_BYTES]`` tensor of its sorted JSON."""
    data = json.dumps(settings, sort_keys=True, separators=(",", ":")).encode("utf-8")
    if len(data) > FINGERPRINT_BYTES:
        raise ValueError(f"cache fingerprint of {settings.get('builder')}: {len(data)} bytes of settings, "
                         f"more than FINGERPRINT_BYTES={FINGERPRINT_BYTES}")
    out = torch.zeros(FINGERPRINT_BYTES, dtype=torch.uint8)
    out[:len(data)] = torch.frombuffer(bytearray(data), dtype=torch.uint8)
    return out


def decode_fingerprint(row: Tensor) -> Optional[Dict[str, Any]]:
    """The settings of one fingerprint row (None when it is not one)."""
    data = bytes(row.detach().cpu().to(torch.uint8).tolist()).rstrip(b"\0")
    try:
        settings = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    return settings if isinstance(settings, dict) else None


def required_settings(settings: Mapping[str, Any], cfg: WAJEPAAgentConfig) -> Dict[str, Any]:
    """The part of a builder's ``settings`` that an agent with ``cfg`` relies on when it reads the cache.

    Not compared: the action statistics (``compute_loss`` normalises the cached raw ``trajectory`` with
    the agent's own, checkpointed statistics, so a cache written with others is not stale for it; they
    are recorded for the reader) and, for an agent without a future objective, the future frames it
    never reads."""
    required = {k: v for k, v in settings.items() if k not in INFORMATIONAL}
    if settings["builder"] == TARGET_BUILDER_NAME and cfg.future_objective == "none":
        required = {k: required[k] for k in ("builder", "builder_version", "num_action_steps")}
    return required


INFORMATIONAL = ("action_mean", "action_std")


def differences(cached: Mapping[str, Any], required: Mapping[str, Any]) -> List[str]:
    """``name: cache X, this config Y`` for every required setting the cache does not match."""
    return [f"{name}: cache {cached.get(name, '(not recorded)')}, this config {value}"
            for name, value in sorted(required.items()) if cached.get(name) != value]


class FingerprintCheck:
    """Compares batches with one builder's fingerprint as an agent with ``cfg`` needs it. A row equal
    to the fingerprint the agent's own builder writes passes at once (one comparison on the batch's
    device); another is decoded, compared setting by setting, and remembered when it is acceptable."""

    def __init__(self, settings: Dict[str, Any], cfg: WAJEPAAgentConfig):
        self.settings = settings
        self.required = required_settings(settings, cfg)
        self.key = fingerprint_key(settings["builder"])
        self._accepted: List[Tensor] = [encode_fingerprint(settings)]
        self._on_device: Dict[torch.device, Tensor] = {}

    def _accepted_on(self, device: torch.device) -> Tensor:
        if device not in self._on_device:
            self._on_device[device] = torch.stack(self._accepted).to(device)
        return self._on_device[device]

    def _matches(self, rows: Tensor) -> bool:
        accepted = self._accepted_on(rows.device)  # [A, FINGERPRINT_BYTES]
        return bool((rows[:, None, :] == accepted[None]).all(dim=-1).any(dim=1).all())

    def check(self, batch: Mapping[str, Any], where: str) -> None:
        """Raise CacheFingerprintError unless every row of ``batch[key]`` is acceptable."""
        builder = self.settings["builder"]
        if self.key not in batch:
            raise CacheFingerprintError(
                f"{where}: the {builder} batch has no {self.key!r}: its cache was written before the builders "
                f"recorded their settings (or the batch was not made by {builder}); {REBUILD}")
        rows = batch[self.key]
        if not isinstance(rows, Tensor) or rows.dim() == 0 or rows.shape[-1] != FINGERPRINT_BYTES:
            raise CacheFingerprintError(f"{where}: {self.key!r} is not a [..., {FINGERPRINT_BYTES}] fingerprint; {REBUILD}")
        rows = rows.reshape(-1, FINGERPRINT_BYTES)
        if self._matches(rows):
            return
        found: List[str] = []
        for row in torch.unique(rows.cpu(), dim=0):
            cached = decode_fingerprint(row)
            wrong = differences(cached, self.required) if cached is not None else ["an unreadable fingerprint"]
            if wrong:
                found.append("; ".join(wrong))
            elif not any(torch.equal(row, seen) for seen in self._accepted):
                self._accepted.append(row.clone())
                self._on_device.clear()
        if found:
            raise CacheFingerprintError(f"{where}: the {builder} cache was built with other settings than this agent's: "
                                        + " | ".join(found) + f". {REBUILD}")


def agent_checks(cfg: WAJEPAAgentConfig) -> Tuple[FingerprintCheck, FingerprintCheck]:
    return FingerprintCheck(feature_settings(cfg), cfg), FingerprintCheck(target_settings(cfg), cfg)


class CacheFingerprintCallback(pl.Callback):
    """Checks the fingerprint of every training and validation batch ``(features, targets)``."""

    def __init__(self, cfg: WAJEPAAgentConfig):
        self.features, self.targets = agent_checks(cfg)

    def _check(self, batch: Any, where: str) -> None:
        features, targets = batch
        self.features.check(features, where)
        self.targets.check(targets, where)

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int) -> None:
        self._check(batch, f"training batch {batch_idx}")

    def on_validation_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int,
                                  dataloader_idx: int = 0) -> None:
        self._check(batch, f"validation batch {batch_idx}")
