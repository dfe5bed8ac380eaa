"""Pose geometry shared by the agent, the data readers, the stand-ins and the open-loop metrics.

Ours, used with the real devkit too; the functions reproduce pyquaternion's
``Quaternion(w, x, y, z).yaw_pitch_roll[0]`` and NAVSIM's ``pdm_geometry_utils`` exactly (tests
compare them against both where the devkit is installed).
"""

from __future__ import annotations

from typing import Any, Dict, Sequence

import numpy as np


def yaw_from_quaternion(quaternion_wxyz: Sequence[float]) -> float:
    """Yaw [rad] of a (w, x, y, z) quaternion, as ``pyquaternion.Quaternion(*q).yaw_pitch_roll[0]``.

    pyquaternion normalises the quaternion, then (z-y'-x'' intrinsic convention)
    yaw = atan2(2 (w z - x y), 1 - 2 (y^2 + z^2)). Note the minus sign in ``w z - x y``: this is
    pyquaternion's formula, which NAVSIM uses for every ego pose; for the pure-yaw quaternions of
    ground vehicles it equals the textbook ``w z + x y`` form.
    """
    q = np.asarray(quaternion_wxyz, dtype=np.float64).reshape(-1)
    if q.shape != (4,):
        raise ValueError(f"ego2global_rotation must be a (w, x, y, z) quaternion of 4 numbers, got shape {q.shape}")
    norm = float(np.linalg.norm(q))
    if norm > 0.0:
        q = q / norm
    w, x, y, z = q
    return float(np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z)))


def normalize_angle(angle: Any) -> Any:
    """Map angle(s) [rad] into [-pi, pi] via atan2(sin, cos), as NAVSIM's ``normalize_angle``."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def convert_absolute_to_relative_se2_array(origin: Sequence[float], state_se2_array: np.ndarray) -> np.ndarray:
    """Global (x, y, heading) poses -> the SE(2) frame of ``origin`` (x, y, heading), float64.

    Same arithmetic as NAVSIM's ``pdm_geometry_utils.convert_absolute_to_relative_se2_array``:
    subtract the origin, rotate (x, y) by -heading_origin, wrap the heading into [-pi, pi].
    ``origin`` is any 3-sequence (NAVSIM passes a nuPlan ``StateSE2``).
    """
    poses = np.asarray(state_se2_array, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[-1] != 3:
        raise ValueError(f"expected poses of shape (N, 3) = (x, y, heading), got {poses.shape}")
    origin_array = np.asarray([origin[0], origin[1], origin[2]], dtype=np.float64)[None, :]
    theta = -origin_array[0, 2]
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    relative = poses - origin_array
    relative[:, :2] = relative[:, :2] @ rotation.T
    relative[:, 2] = normalize_angle(relative[:, 2])
    return relative


def global_pose_from_frame_dict(frame: Dict[str, Any]) -> np.ndarray:
    """(x, y, yaw) float64 of one OpenScene frame dict, as NAVSIM builds it.

    x, y = ``ego2global_translation[:2]``; yaw from the ``ego2global_rotation`` (w, x, y, z) quaternion.
    """
    translation = frame["ego2global_translation"]
    yaw = yaw_from_quaternion(frame["ego2global_rotation"])
    return np.array([translation[0], translation[1], yaw], dtype=np.float64)
