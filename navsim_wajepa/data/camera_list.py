"""The model's camera list: its one default, its validation, and the check that a checkpoint was
trained with the same cameras in the same order.

The camera embedding has one row per camera, in the order of the list, so a checkpoint trained
with ``[cam_l0, cam_f0, cam_r0, cam_b0]`` and loaded with the list reordered would load without a
shape error and silently give each camera another camera's embedding. Stage-1 checkpoints
(``wajepa pretrain``) and Stage-2 checkpoints (NAVSIM's, through the agent's callbacks) therefore
record their camera list, in order, under ``CAMERAS_KEY``; loading one whose list differs from the
config's is an error naming both.

Checkpoints written before the list was recorded carry none. They are accepted with a warning that
names the assumption: that they were trained with the configured list in the configured order (a
camera *count* that differs still fails on the camera embedding's shape, but an order cannot be
checked).
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, Optional, Sequence, Tuple

from ..devkit.constants import CAMERA_FIELD_NAMES, MODEL_CAMERA_ORDER
from ..model.checkpoint import CheckpointError

logger = logging.getLogger(__name__)

CAMERAS_KEY = "wajepa_cameras"  # a checkpoint's camera list, in the order the model saw them


def resolve_cameras(value: Optional[Sequence[str]], field: str = "cameras") -> Tuple[str, ...]:
    """The camera list ``value`` as a tuple, or ``MODEL_CAMERA_ORDER`` (the one default) when it is
    None; an unknown, repeated or empty list is an error naming ``field``."""
    if value is None:
        return MODEL_CAMERA_ORDER
    if isinstance(value, str):
        raise ValueError(f"{field}: expected a list of camera names such as {list(MODEL_CAMERA_ORDER)}, got the string {value!r}")
    cameras = tuple(str(name) for name in value)
    unknown = [name for name in cameras if name not in CAMERA_FIELD_NAMES]
    if unknown or not cameras:
        raise ValueError(f"{field}: {unknown or 'none given'} not among NAVSIM's cameras {list(CAMERA_FIELD_NAMES)}")
    repeated = sorted({name for name in cameras if cameras.count(name) > 1})
    if repeated:
        raise ValueError(f"{field}: cameras {repeated} are listed more than once in {list(cameras)}")
    return cameras


def record_cameras(checkpoint: dict, cameras: Sequence[str]) -> None:
    """Write the camera list into a checkpoint dict (plain strings: ``weights_only`` loads them)."""
    checkpoint[CAMERAS_KEY] = [str(name) for name in cameras]


def check_checkpoint_cameras(checkpoint: Mapping[str, Any], cameras: Sequence[str], source: str) -> None:
    """Refuse a checkpoint trained with another camera list or order than ``cameras``; accept one
    that records none with a warning naming the assumption (see the module docstring)."""
    recorded = checkpoint.get(CAMERAS_KEY) if isinstance(checkpoint, Mapping) else None
    configured = [str(name) for name in cameras]
    if recorded is None:
        logger.warning("%s records no camera list (written before checkpoints recorded one): assuming it was "
                       "trained with the configured cameras %s in this order; if it was not, its camera embeddings "
                       "belong to other cameras", source, configured)
        return
    recorded = [str(name) for name in recorded]
    if recorded != configured:
        same_set = sorted(recorded) == sorted(configured)
        why = "the same cameras in another order (the camera embeddings would be swapped)" if same_set else "other cameras"
        raise CheckpointError(f"{source} was trained with cameras {recorded}, the config has {configured}: {why}. "
                         f"Set cameras to {recorded} (agent.config.cameras / data.cameras), or train from another checkpoint")
