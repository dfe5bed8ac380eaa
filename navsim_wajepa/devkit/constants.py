"""Facts of NAVSIM's interface that hold for the real devkit and the stand-ins alike."""

from __future__ import annotations

from typing import Tuple

from ..vehicle import MODEL_CAMERA_ORDER

# Field order of NAVSIM's `Cameras` dataclass (not the order the model uses; see data/cameras.py).
CAMERA_FIELD_NAMES: Tuple[str, ...] = (
    "cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0",
)

# MODEL_CAMERA_ORDER (the cameras the model sees, in order) is defined in vehicle.py, a leaf module
# the model can import without the devkit, and re-exported here.
__all__ = ["CAMERA_FIELD_NAMES", "MODEL_CAMERA_ORDER"]
