"""Facts of NAVSIM's interface that hold for the real devkit and the stand-ins alike."""

from __future__ import annotations

from typing import Tuple

# Field order of NAVSIM's `Cameras` dataclass (not the order the model uses; see data/cameras.py).
CAMERA_FIELD_NAMES: Tuple[str, ...] = (
    "cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0",
)

# The four cameras the paper uses, in the order the model sees them: left, front, right, rear.
MODEL_CAMERA_ORDER: Tuple[str, ...] = ("cam_l0", "cam_f0", "cam_r0", "cam_b0")
