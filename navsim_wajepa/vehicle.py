"""The ego vehicle: nuPlan's Chrysler Pacifica (``get_pacifica_parameters``), the vehicle NAVSIM
scores and the ego of the synthetic world. Rear-axle reference (nuPlan / OpenScene ego frame);
front length 4.049 m, rear length 1.127 m, width 2 x 1.1485 m, height 1.777 m.

Also the cameras the model sees, ``MODEL_CAMERA_ORDER``: the one default of every camera list
(the agent's ``cameras``, Stage 1's ``data.cameras``, the readers of ``data``) and of the model's
camera count, re-exported by ``devkit.constants``.

A leaf module (imports nothing of the package), so the world, the model and the evaluation share
the numbers without importing each other (or the devkit).
"""

from __future__ import annotations

from typing import Tuple

# ego vehicle = nuPlan's Chrysler Pacifica parameters (rear-axle reference)
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 5.176, 2.297, 1.777
EGO_REAR_AXLE_TO_CENTER = 1.461
EGO_FRONT_OVERHANG = EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2.0  # rear axle -> front bumper
EGO_REAR_OVERHANG = EGO_LENGTH / 2.0 - EGO_REAR_AXLE_TO_CENTER

# The cameras the model sees, in the order it sees them (one camera-embedding row each): the
# paper's four, left, front, right, rear. Names are NAVSIM's ``Cameras`` fields.
MODEL_CAMERA_ORDER: Tuple[str, ...] = ("cam_l0", "cam_f0", "cam_r0", "cam_b0")
