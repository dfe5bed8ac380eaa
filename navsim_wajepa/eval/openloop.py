"""Open-loop trajectory metrics for the embedded synthetic world. NOT PDMS / EPDMS.

These metrics compare predicted poses with logged poses and with the logged boxes and
drivable area of the same scene, without simulating anything: no LQR tracking, no
reactive agents, no at-fault logic, no time-to-collision, no progress against PDM-Closed.
They are a quick sanity signal for CPU runs on the synthetic world (where NAVSIM's
pseudo-simulator is not available). Paper numbers (PDMS, EPDMS) come only from NAVSIM's
own evaluator; never report these as such.

Coordinates: poses are (x, y, heading) in the current ego frame (origin at the rear axle,
x forward, y left, heading counter-clockwise from x), as NAVSIM's ``Trajectory.poses``.
Boxes are (x, y, z, length, width, height, yaw) as NAVSIM's ``Annotations.boxes``, but
expressed in the *current* ego frame at each future step (NAVSIM stores each frame's boxes
in that frame's ego coordinates; ``boxes_to_current_frame`` converts them). The ego
footprint is a rectangle whose centre is ``rear_axle_to_center`` ahead of the rear axle;
the defaults are nuPlan's Chrysler Pacifica (``get_pacifica_parameters``), the vehicle
NAVSIM scores.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry.base import BaseGeometry

from ..geometry import normalize_angle
from ..vehicle import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH

# nuPlan get_pacifica_parameters(): front_length 4.049, rear_length 1.127, width 2 * 1.1485;
# the synthetic world's ego is the same vehicle.
PACIFICA_LENGTH = EGO_LENGTH
PACIFICA_WIDTH = EGO_WIDTH
PACIFICA_REAR_AXLE_TO_CENTER = EGO_REAR_AXLE_TO_CENTER

BoxesPerStep = Sequence[np.ndarray]  # T arrays [M_t, 7] for one scene


def _poses(name: str, value: Any) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim < 2 or array.shape[-1] != 3:
        raise ValueError(f"{name}: expected poses shaped [..., T, 3] (x, y, heading), got {array.shape}")
    return array


def ade(pred: Any, gt: Any) -> np.ndarray:
    """Average displacement error: mean over the T steps of the xy distance. [..., T, 3] -> [...]."""
    pred, gt = _poses("pred", pred), _poses("gt", gt)
    if pred.shape[-2:] != gt.shape[-2:]:
        raise ValueError(f"ade: pred steps {pred.shape[-2:]} != gt steps {gt.shape[-2:]}")
    return np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1).mean(axis=-1)


def fde(pred: Any, gt: Any) -> np.ndarray:
    """Final displacement error: xy distance at the last step. [..., T, 3] -> [...]."""
    pred, gt = _poses("pred", pred), _poses("gt", gt)
    if pred.shape[-2:] != gt.shape[-2:]:
        raise ValueError(f"fde: pred steps {pred.shape[-2:]} != gt steps {gt.shape[-2:]}")
    return np.linalg.norm(pred[..., -1, :2] - gt[..., -1, :2], axis=-1)


# --------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------


def oriented_boxes(centers_xy: np.ndarray, yaws: np.ndarray, lengths: Any, widths: Any) -> np.ndarray:
    """Shapely rectangles (array [N]) of given centre, yaw, length (along yaw) and width."""
    centers_xy = np.asarray(centers_xy, dtype=np.float64).reshape(-1, 2)
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    half_l = np.broadcast_to(np.asarray(lengths, dtype=np.float64), yaws.shape) / 2.0
    half_w = np.broadcast_to(np.asarray(widths, dtype=np.float64), yaws.shape) / 2.0
    corner_signs = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    local = corner_signs[None] * np.stack([half_l, half_w], axis=-1)[:, None, :]  # [N, 4, 2]
    cos, sin = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    corners = np.stack(
        [cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1]], axis=-1
    ) + centers_xy[:, None, :]
    return shapely.polygons(corners)


def ego_footprints(
    poses: np.ndarray,
    ego_length: float = PACIFICA_LENGTH,
    ego_width: float = PACIFICA_WIDTH,
    rear_axle_to_center: float = PACIFICA_REAR_AXLE_TO_CENTER,
) -> np.ndarray:
    """Ego rectangles at rear-axle poses [T, 3]: centre = rear axle + rear_axle_to_center along heading."""
    poses = _poses("poses", poses).reshape(-1, 3)
    heading = poses[:, 2]
    centers = poses[:, :2] + rear_axle_to_center * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return oriented_boxes(centers, heading, ego_length, ego_width)


def box_polygons(boxes: Any) -> np.ndarray:
    """Shapely footprints of NAVSIM boxes [M, 7] = (x, y, z, l, w, h, yaw)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.size == 0:
        return np.empty(0, dtype=object)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes: expected [M, 7] (x, y, z, l, w, h, yaw), got {boxes.shape}")
    return oriented_boxes(boxes[:, :2], boxes[:, 6], boxes[:, 3], boxes[:, 4])


def world_to_ego_polygon(polygon: BaseGeometry, ego_global_pose: Sequence[float]) -> BaseGeometry:
    """A world-frame geometry expressed in the ego frame of ``ego_global_pose`` = (x, y, heading).

    p_ego = R(-heading) (p_world - t): translate by -t, then rotate by -heading about the origin.
    """
    x, y, heading = (float(v) for v in ego_global_pose)
    moved = affinity.translate(polygon, xoff=-x, yoff=-y)
    return affinity.rotate(moved, -heading, origin=(0.0, 0.0), use_radians=True)


def boxes_to_current_frame(boxes: Any, frame_pose_in_current: Sequence[float]) -> np.ndarray:
    """Boxes [M, 7] given in some frame's ego coordinates, re-expressed in the current ego frame.

    ``frame_pose_in_current`` is that frame's ego pose (x, y, heading) in the current ego frame
    (e.g. a future pose of the logged ego trajectory).
    """
    boxes = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    x, y, heading = (float(v) for v in frame_pose_in_current)
    cos, sin = np.cos(heading), np.sin(heading)
    out = boxes.copy()
    out[:, 0] = x + cos * boxes[:, 0] - sin * boxes[:, 1]
    out[:, 1] = y + sin * boxes[:, 0] + cos * boxes[:, 1]
    out[:, 6] = normalize_angle(boxes[:, 6] + heading)
    return out


# --------------------------------------------------------------------------------------
# Collision and drivable area
# --------------------------------------------------------------------------------------


def _scenes(pred: Any) -> np.ndarray:
    """[T, 3] (one scene) or [N, T, 3] -> [N, T, 3]."""
    pred = _poses("pred_trajectories", pred)
    if pred.ndim == 2:
        return pred[None]
    if pred.ndim != 3:
        raise ValueError(f"pred_trajectories: expected [N, T, 3] or [T, 3], got {pred.shape}")
    return pred


def collision_flags(
    pred_trajectories: Any,
    other_boxes_per_step: Union[BoxesPerStep, Sequence[BoxesPerStep]],
    ego_length: float = PACIFICA_LENGTH,
    ego_width: float = PACIFICA_WIDTH,
    rear_axle_to_center: float = PACIFICA_REAR_AXLE_TO_CENTER,
) -> np.ndarray:
    """Per scene: does the ego box at some predicted step t intersect another vehicle's box at step t?

    ``pred_trajectories`` [N, T, 3] with ``other_boxes_per_step`` a list of N scenes, each a
    list of T arrays [M_t, 7]; or a single scene [T, 3] with a list of T arrays.
    """
    trajectories = _scenes(pred_trajectories)
    scenes = [other_boxes_per_step] if np.asarray(pred_trajectories).ndim == 2 else list(other_boxes_per_step)
    if len(scenes) != len(trajectories):
        raise ValueError(f"other_boxes_per_step: {len(scenes)} scenes for {len(trajectories)} trajectories")
    flags = np.zeros(len(trajectories), dtype=bool)
    for index, (trajectory, boxes_per_step) in enumerate(zip(trajectories, scenes)):
        if len(boxes_per_step) != len(trajectory):
            raise ValueError(
                f"other_boxes_per_step[{index}]: {len(boxes_per_step)} steps for a {len(trajectory)}-step trajectory"
            )
        footprints = ego_footprints(trajectory, ego_length, ego_width, rear_axle_to_center)
        for footprint, boxes in zip(footprints, boxes_per_step):
            others = box_polygons(boxes)
            if others.size and bool(shapely.intersects(footprint, others).any()):
                flags[index] = True
                break
    return flags


def collision_rate(
    pred_trajectories: Any,
    other_boxes_per_step: Union[BoxesPerStep, Sequence[BoxesPerStep]],
    ego_length: float = PACIFICA_LENGTH,
    ego_width: float = PACIFICA_WIDTH,
    rear_axle_to_center: float = PACIFICA_REAR_AXLE_TO_CENTER,
) -> float:
    """Fraction of scenes whose predicted ego box overlaps another box at the same future step."""
    return float(
        collision_flags(pred_trajectories, other_boxes_per_step, ego_length, ego_width, rear_axle_to_center).mean()
    )


def drivable_area_violation_flags(
    pred: Any,
    drivable_polygon: Union[BaseGeometry, Sequence[BaseGeometry]],
    ego_length: float = PACIFICA_LENGTH,
    ego_width: float = PACIFICA_WIDTH,
    rear_axle_to_center: float = PACIFICA_REAR_AXLE_TO_CENTER,
) -> np.ndarray:
    """Per scene: does any part of the ego footprint leave the drivable polygon at some step?

    The polygon must be in the same (current ego) frame as the poses; one polygon for all
    scenes or one per scene. Touching the boundary from inside is not a violation.
    """
    trajectories = _scenes(pred)
    if isinstance(drivable_polygon, BaseGeometry):
        polygons = [drivable_polygon] * len(trajectories)
    else:
        polygons = list(drivable_polygon)
    if len(polygons) != len(trajectories):
        raise ValueError(f"drivable_polygon: {len(polygons)} polygons for {len(trajectories)} trajectories")
    flags = np.zeros(len(trajectories), dtype=bool)
    for index, (trajectory, polygon) in enumerate(zip(trajectories, polygons)):
        if not isinstance(polygon, BaseGeometry):
            raise ValueError(f"drivable_polygon[{index}]: expected a shapely geometry, got {type(polygon).__name__}")
        footprints = ego_footprints(trajectory, ego_length, ego_width, rear_axle_to_center)
        flags[index] = not bool(shapely.covers(polygon, footprints).all())
    return flags


def drivable_area_violation_rate(
    pred: Any,
    drivable_polygon: Union[BaseGeometry, Sequence[BaseGeometry]],
    ego_length: float = PACIFICA_LENGTH,
    ego_width: float = PACIFICA_WIDTH,
    rear_axle_to_center: float = PACIFICA_REAR_AXLE_TO_CENTER,
) -> float:
    """Fraction of scenes whose ego footprint leaves the drivable area at some predicted step."""
    return float(drivable_area_violation_flags(pred, drivable_polygon, ego_length, ego_width, rear_axle_to_center).mean())


# --------------------------------------------------------------------------------------
# Aggregation over scenes and seeds
# --------------------------------------------------------------------------------------


def _one_seed(
    predictions: np.ndarray,
    ground_truth: np.ndarray,
    boxes: Optional[Sequence[BoxesPerStep]],
    polygons: Optional[Union[BaseGeometry, Sequence[BaseGeometry]]],
    footprint: Dict[str, float],
) -> Dict[str, float]:
    metrics = {
        "ade": float(ade(predictions, ground_truth).mean()),
        "fde": float(fde(predictions, ground_truth).mean()),
    }
    if boxes is not None:
        metrics["collision_rate"] = collision_rate(predictions, boxes, **footprint)
    if polygons is not None:
        metrics["drivable_area_violation_rate"] = drivable_area_violation_rate(predictions, polygons, **footprint)
    return metrics


def evaluate_open_loop(
    predictions: Any,
    ground_truth: Any,
    boxes: Optional[Sequence[BoxesPerStep]] = None,
    polygons: Optional[Union[BaseGeometry, Sequence[BaseGeometry]]] = None,
    ego_length: float = PACIFICA_LENGTH,
    ego_width: float = PACIFICA_WIDTH,
    rear_axle_to_center: float = PACIFICA_REAR_AXLE_TO_CENTER,
) -> Dict[str, Any]:
    """Open-loop ADE, FDE, collision rate and drivable-area violation rate, averaged over scenes.

    predictions: [N, T, 3] or [S, N, T, 3] (S seeds); ground_truth: [N, T, 3]; boxes: per
    scene, per step, [M, 7] in the current ego frame (None skips collisions); polygons: one
    drivable polygon for all scenes or one per scene, current ego frame (None skips it).
    With a seed axis the top-level values are the mean over seeds and ``per_seed`` holds
    each seed's values (each seed is itself a mean over scenes).
    """
    predictions = _poses("predictions", predictions)
    ground_truth = _poses("ground_truth", ground_truth)
    if ground_truth.ndim != 3:
        raise ValueError(f"ground_truth: expected [N, T, 3], got {ground_truth.shape}")
    if predictions.ndim == 3:
        seeded = predictions[None]
    elif predictions.ndim == 4:
        seeded = predictions
    else:
        raise ValueError(f"predictions: expected [N, T, 3] or [S, N, T, 3], got {predictions.shape}")
    if seeded.shape[1:] != ground_truth.shape:
        raise ValueError(f"predictions {predictions.shape} do not match ground_truth {ground_truth.shape}")
    footprint = {"ego_length": ego_length, "ego_width": ego_width, "rear_axle_to_center": rear_axle_to_center}
    per_seed: List[Dict[str, float]] = [_one_seed(p, ground_truth, boxes, polygons, footprint) for p in seeded]
    result: Dict[str, Any] = {name: float(np.mean([m[name] for m in per_seed])) for name in per_seed[0]}
    result["num_scenes"] = int(ground_truth.shape[0])
    result["num_seeds"] = int(seeded.shape[0])
    if predictions.ndim == 4:
        result["per_seed"] = {name: [m[name] for m in per_seed] for name in per_seed[0]}
    return result


# --------------------------------------------------------------------------------------
# Scene geometry of synthetic-world scenes
# --------------------------------------------------------------------------------------


def future_boxes(scene: Any, keep: Optional[Callable[[str, str], bool]] = None, steps: int = 8) -> BoxesPerStep:
    """The other objects' boxes at each of the ``steps`` future frames of a NAVSIM ``Scene``, in the current ego
    frame (moved there with the logged ego trajectory); with ``keep``, only the boxes for which
    ``keep(track_token, name)`` holds."""
    nh = scene.scene_metadata.num_history_frames
    poses = np.asarray(scene.get_future_trajectory(steps).poses)  # frames nh .. nh+steps-1 in the current frame
    out = []
    for frame, pose_in_current in zip(scene.frames[nh:nh + steps], poses):
        frame_boxes = np.asarray(frame.annotations.boxes, dtype=np.float64).reshape(-1, 7)
        if keep is not None:
            annotations = frame.annotations
            frame_boxes = frame_boxes[[bool(keep(t, n)) for t, n in zip(annotations.track_tokens, annotations.names)]]
        out.append(boxes_to_current_frame(frame_boxes, pose_in_current))
    return out


def scene_geometry(scenes: Sequence[Any], world_root: Any, split: str) -> Tuple[List[BoxesPerStep], List[BaseGeometry]]:
    """Per scene (NAVSIM ``Scene`` objects of a synthetic world, 8 or more future frames; a reader
    without sensors is enough): the other objects' boxes at each of the 8 future steps in the current
    ego frame, and the drivable area in the current ego frame (from the world record of its log)."""
    from ..world import load_world_geometry

    drivable: Dict[str, Any] = {}
    boxes, polygons = [], []
    for scene in scenes:
        nh = scene.scene_metadata.num_history_frames
        current = scene.frames[nh - 1].ego_status.ego_pose
        boxes.append(future_boxes(scene))
        log_name = scene.scene_metadata.log_name
        if log_name not in drivable:
            drivable[log_name] = load_world_geometry(world_root, split, log_name)["drivable_area"]
        polygons.append(world_to_ego_polygon(drivable[log_name], current))
    return boxes, polygons
