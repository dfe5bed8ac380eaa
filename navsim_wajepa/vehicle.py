"""The ego vehicle: nuPlan's Chrysler Pacifica (``get_pacifica_parameters``), the vehicle NAVSIM
scores and the ego of the synthetic world. Rear-axle reference (nuPlan / OpenScene ego frame);
front length 4.049 m, rear length 1.127 m, width 2 x 1.1485 m, height 1.777 m.

A leaf module (imports nothing of the package), so the world and the evaluation share the
numbers without importing each other.
"""

from __future__ import annotations

# ego vehicle = nuPlan's Chrysler Pacifica parameters (rear-axle reference)
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 5.176, 2.297, 1.777
EGO_REAR_AXLE_TO_CENTER = 1.461
EGO_FRONT_OVERHANG = EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2.0  # rear axle -> front bumper
EGO_REAR_OVERHANG = EGO_LENGTH / 2.0 - EGO_REAR_AXLE_TO_CENTER
