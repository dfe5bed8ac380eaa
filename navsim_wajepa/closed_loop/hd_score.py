"""HUGSIM's per-frame metrics and HD-Score (``sim/utils/score_calculator.py`` at ead17f2), on the
synthetic world's recorded episode.

Every recorded step with a plan is a scored frame. Its planned trajectory is the ego's pose followed by
the plan's waypoints but the last (HUGSIM's ``traj_transform_to_global``: N - 1 poses, each with the yaw of
its outgoing segment; a plan that moves less than 1 m keeps the ego's yaw throughout), pose k at 0.5 k s.
One adaptation: a segment shorter than 5 cm (standing at a light) keeps the yaw before it, where HUGSIM
would give it ``atan2(0, 0) = 0`` and so fail the comfort check of every plan that waits.

- **NC**: 0 if the ego's box at any planned pose overlaps an agent's box at that pose's time (taken from
  the later recorded frames, as HUGSIM takes privileged future actor states) or a static object.
  HUGSIM's background collision counts scene Gaussians inside the box; the world has static boxes.
- **DAC**: the footprint at each pose is split into 2 x 2 cells; a cell is drivable when its centre lies
  in the drivable area (HUGSIM: when it holds a ground point). Any pose below 0.3 of its cells gives 0,
  below 0.5 gives 0.5, else 1.
- **TTC**: the poses, shifted by their finite-difference velocity times 0.5 s and 1.0 s, are checked as
  for NC; any overlap gives 0.
- **COM**: finite differences at 0.5 s against HUGSIM's bounds (longitudinal acceleration in
  [-4.05, 2.40], |yaw rate| <= 0.95, |yaw acceleration| <= 1.93, |longitudinal jerk| <= 8.37); HUGSIM's
  lateral acceleration is always 0, so it is not checked; fewer than 4 poses are comfortable.
- **PDMS** of a frame: ``NC * DAC * (5 TTC + 2 COM) / 7``; **HD-Score**: the mean PDMS over the frames
  times ``rc = min(max rc, 1)``.

One difference in the bookkeeping: HUGSIM scores a frame's plan against the pose after the step (its
``ego_box`` is the post-step one); here a plan is scored from the pose it was made at.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, Sequence

import numpy as np

from ..vehicle import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH

PLAN_DT = 0.5
STANDING_SEGMENT_M = 0.05  # a shorter segment (0.1 m/s) has no direction of its own
TTC_HORIZONS_S = (0.5, 1.0)
COMFORT_BOUNDS = {"min_lon_accel": -4.05, "max_lon_accel": 2.40, "max_abs_yaw_rate": 0.95,
                  "max_abs_yaw_accel": 1.93, "max_abs_lon_jerk": 8.37}
PDMS_WEIGHTS = {"ttc": 5.0, "c": 2.0}
METRIC_KEYS = ("nc", "dac", "ttc", "c", "pdms")


def planned_poses(ego_pose: Sequence[float], plan_xy: np.ndarray) -> np.ndarray:
    """HUGSIM's scored trajectory ``[K, 3]``: the ego pose, then the plan's waypoints but the last, each
    with the yaw of its outgoing segment (a standing segment keeps the yaw before it); every yaw is the
    ego's if the plan moves less than 1 m."""
    ex, ey, eyaw = (float(v) for v in ego_pose[:3])
    points = np.asarray(plan_xy, dtype=float)
    segments = np.diff(points, axis=0)
    yaws = np.arctan2(segments[:, 1], segments[:, 0])
    previous = eyaw
    for k, length in enumerate(np.hypot(segments[:, 0], segments[:, 1])):  # standing: keep the yaw before
        yaws[k] = previous = yaws[k] if length >= STANDING_SEGMENT_M else previous
    poses = np.concatenate([[[ex, ey, eyaw]], np.column_stack([points[:-1], yaws])])
    if np.hypot(points[-1, 0] - ex, points[-1, 1] - ey) < 1.0:
        poses[:, 2] = eyaw
    return poses


def footprint(pose: Sequence[float]):
    """The ego's box at a rear-axle pose (x, y, yaw)."""
    from .world_sim import ego_polygon

    return ego_polygon(float(pose[0]), float(pose[1]), float(pose[2]))


def no_collision(poses: np.ndarray, obstacles_at: Callable[[int], List[Any]]) -> float:
    """NC: 0 if the box at any pose ``k`` overlaps an obstacle of ``obstacles_at(k)``, else 1."""
    from .world_sim import hits

    return 0.0 if any(hits(footprint(p), obstacles_at(k)) for k, p in enumerate(poses)) else 1.0


def drivable_area_compliance(poses: np.ndarray, drivable) -> float:
    """DAC: the smallest share of the footprint's 2 x 2 cells whose centre is drivable: < 0.3 -> 0,
    < 0.5 -> 0.5, else 1."""
    from shapely.geometry import Point

    worst = 1.0
    for x, y, yaw in poses:
        c, s = math.cos(yaw), math.sin(yaw)
        cx, cy = x + EGO_REAR_AXLE_TO_CENTER * c, y + EGO_REAR_AXLE_TO_CENTER * s
        inside = 0
        for u in (-EGO_LENGTH / 4, EGO_LENGTH / 4):
            for v in (-EGO_WIDTH / 4, EGO_WIDTH / 4):
                inside += drivable.contains(Point(cx + c * u - s * v, cy + s * u + c * v))
        worst = min(worst, inside / 4)
    return 0.0 if worst < 0.3 else 0.5 if worst < 0.5 else 1.0


def time_to_collision(poses: np.ndarray, obstacles_at: Callable[[int], List[Any]]) -> float:
    """TTC: the poses moved on by their finite-difference velocity for 0.5 s and 1.0 s; 0 if any of
    them overlaps an obstacle of its pose's time, else 1."""
    velocity = np.zeros((len(poses), 2))
    if len(poses) > 1:
        velocity[:-1] = np.diff(poses[:, :2], axis=0) / PLAN_DT
        velocity[-1] = velocity[-2]
    for horizon in TTC_HORIZONS_S:
        shifted = poses.copy()
        shifted[:, :2] += velocity * horizon
        if no_collision(shifted, obstacles_at) == 0.0:
            return 0.0
    return 1.0


def comfort(poses: np.ndarray) -> float:
    """COM: 1 if the finite differences at 0.5 s stay within HUGSIM's bounds (checked from 4 poses on)."""
    if len(poses) < 4:
        return 1.0
    speed = np.hypot(*np.diff(poses[:, :2], axis=0).T) / PLAN_DT
    lon_accel = np.diff(speed) / PLAN_DT
    jerk = np.diff(lon_accel) / PLAN_DT
    yaw_rate = np.array([math.remainder(d, 2 * math.pi) for d in np.diff(poses[:, 2])]) / PLAN_DT
    yaw_accel = np.diff(yaw_rate) / PLAN_DT
    b = COMFORT_BOUNDS
    ok = (np.all(lon_accel >= b["min_lon_accel"]) and np.all(lon_accel <= b["max_lon_accel"])
          and np.all(np.abs(yaw_rate) <= b["max_abs_yaw_rate"]) and np.all(np.abs(yaw_accel) <= b["max_abs_yaw_accel"])
          and np.all(np.abs(jerk) <= b["max_abs_lon_jerk"]))
    return 1.0 if ok else 0.0


def frame_pdms(nc: float, dac: float, ttc: float, c: float) -> float:
    """A frame's PDMS, HUGSIM's ``NC * DAC * (5 TTC + 2 COM) / 7``."""
    w = PDMS_WEIGHTS
    return nc * dac * (w["ttc"] * ttc + w["c"] * c) / (w["ttc"] + w["c"])


def hd_score(details: Dict[str, Dict[str, float]], max_rc: float) -> Dict[str, Any]:
    """HUGSIM's ``eval.json``: the means of the per-frame metrics, ``rc = min(max rc, 1)`` and
    ``hdscore = mean PDMS * rc``, with the frames under ``details`` (keyed by their time stamp)."""
    if not details:
        raise ValueError("no scored frame: an episode without a plan has no HD-Score (HUGSIM writes no eval.json)")
    means = {k: float(np.mean([d[k] for d in details.values()])) for k in METRIC_KEYS}
    rc = float(min(max(max_rc, 0.0), 1.0))
    return {**means, "rc": rc, "hdscore": means["pdms"] * rc, "details": details}


def score_episode(frames: Sequence[Any], obstacles_at_time: Callable[[float], List[Any]], drivable) -> Dict[str, Any]:
    """``eval.json`` of recorded ``frames`` (``world_sim.Frame``), the frames keyed by their time stamp;
    ``obstacles_at_time(t)`` gives the obstacle polygons at episode time ``t``."""
    details = {}
    for frame in frames:
        if frame.plan_xy is None:
            continue
        poses = planned_poses(frame.ego, frame.plan_xy)

        def obstacles_at(k: int, t0: float = frame.time_s) -> List[Any]:
            return obstacles_at_time(t0 + PLAN_DT * k)

        nc = no_collision(poses, obstacles_at)
        dac = drivable_area_compliance(poses, drivable)
        ttc = time_to_collision(poses, obstacles_at)
        c = comfort(poses)
        details[repr(float(frame.time_s))] = {"nc": nc, "dac": dac, "ttc": ttc, "c": c, "pdms": frame_pdms(nc, dac, ttc, c)}
    return hd_score(details, max((f.rc for f in frames), default=0.0))


__all__ = ["COMFORT_BOUNDS", "comfort", "drivable_area_compliance", "frame_pdms", "hd_score", "no_collision",
           "planned_poses", "score_episode", "time_to_collision"]
