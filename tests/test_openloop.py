from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Point, box

from navsim_wajepa.eval.openloop import (
    ade,
    boxes_to_current_frame,
    collision_flags,
    collision_rate,
    drivable_area_violation_rate,
    ego_footprints,
    evaluate_open_loop,
    fde,
    world_to_ego_polygon,
)

T = 4
EGO = {"ego_length": 4.0, "ego_width": 2.0, "rear_axle_to_center": 1.0}


def straight(speed: float = 2.0, y: float = 0.0) -> np.ndarray:
    """T poses along +x at `speed` m per step, lateral offset y, heading 0."""
    return np.array([[speed * (t + 1), y, 0.0] for t in range(T)])


def vehicle_at(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    """One 4 m x 2 m box (x, y, z, l, w, h, yaw)."""
    return np.array([[x, y, 0.0, 4.0, 2.0, 1.5, yaw]])


def test_ade_and_fde_by_hand():
    pred = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    gt = np.array([[1.0, 0.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    # distances: 0, 1, sqrt(3^2 + 4^2) = 5 -> ADE (0 + 1 + 5) / 3 = 2, FDE 5; heading ignored
    assert ade(pred, gt) == pytest.approx(2.0)
    assert fde(pred, gt) == pytest.approx(5.0)
    batch = np.stack([pred, gt])
    assert ade(batch, np.stack([gt, gt])).tolist() == pytest.approx([2.0, 0.0])
    with pytest.raises(ValueError, match="steps"):
        ade(pred, gt[:2])


def test_ego_footprint_centre_is_ahead_of_the_rear_axle():
    (footprint,) = ego_footprints(np.array([[0.0, 0.0, math.pi / 2]]), **EGO)
    # heading +90 deg: centre 1 m to the left (+y); length 4 along y, width 2 along x
    minx, miny, maxx, maxy = footprint.bounds
    assert (minx, miny, maxx, maxy) == pytest.approx((-1.0, -1.0, 1.0, 3.0))


def test_trajectory_through_a_box_collides_and_one_beside_it_does_not():
    # at step 2 the ego's rear axle is at x = 6, its box spans x in [5, 9]; the other car spans [5.5, 9.5]
    boxes_per_step = [np.zeros((0, 7)), np.zeros((0, 7)), vehicle_at(7.5, 0.0), np.zeros((0, 7))]
    assert collision_flags(straight(), boxes_per_step, **EGO).tolist() == [True]
    # 4 m to the left: the ego spans y in [3, 5], the box y in [-1, 1]
    assert collision_flags(straight(y=4.0), boxes_per_step, **EGO).tolist() == [False]
    # the car at the same place but only at step 0 (the ego then spans x in [1, 5]) is not a collision
    early = [vehicle_at(7.5, 0.0), np.zeros((0, 7)), np.zeros((0, 7)), np.zeros((0, 7))]
    assert collision_flags(straight(), early, **EGO).tolist() == [False]
    scenes = [boxes_per_step, boxes_per_step]
    assert collision_rate(np.stack([straight(), straight(y=4.0)]), scenes, **EGO) == pytest.approx(0.5)


def test_rotated_box_reaching_into_the_lane_collides():
    # box centred 3.5 m to the left: axis-aligned it spans y in [2.5, 4.5] (clear of the ego's
    # [-1, 1]); rotated by 90 deg it spans y in [1.5, 5.5] (still clear); placed at y=2.5 and
    # rotated it spans [0.5, 4.5] and overlaps.
    steps = [vehicle_at(3.0, 3.5, 0.0)] * T
    assert not collision_flags(straight(), steps, **EGO)[0]
    steps = [vehicle_at(3.0, 2.5, math.pi / 2)] * T
    assert collision_flags(straight(), steps, **EGO)[0]


def test_leaving_the_drivable_polygon_violates_and_staying_inside_does_not():
    road = box(-5.0, -2.0, 50.0, 2.0)  # a 4 m wide straight road along x
    assert drivable_area_violation_rate(straight(), road, **EGO) == 0.0
    veering = straight().copy()
    veering[-1, 1] = 1.5  # last pose 1.5 m left: ego spans y in [0.5, 2.5], beyond the edge at 2
    assert drivable_area_violation_rate(veering, road, **EGO) == 1.0
    short_road = box(-5.0, -2.0, 8.0, 2.0)  # the footprint's nose passes x = 8 at the last step
    assert drivable_area_violation_rate(straight(), short_road, **EGO) == 1.0
    assert drivable_area_violation_rate(np.stack([straight(), veering]), [road, road], **EGO) == 0.5


def test_world_polygon_and_future_boxes_are_brought_into_the_current_ego_frame():
    # ego at world (10, 5) heading +90 deg (facing world +y): the world point (10, 8) is 3 m ahead
    ego_pose = (10.0, 5.0, math.pi / 2)
    local = world_to_ego_polygon(Point(10.0, 8.0).buffer(0.1), ego_pose)
    assert (local.centroid.x, local.centroid.y) == pytest.approx((3.0, 0.0), abs=1e-9)
    # a world point to the ego's right (world +x) is at negative y in the ego frame
    right = world_to_ego_polygon(Point(12.0, 5.0).buffer(0.1), ego_pose)
    assert (right.centroid.x, right.centroid.y) == pytest.approx((0.0, -2.0), abs=1e-9)
    # a box 2 m ahead of a future frame that is 5 m ahead and turned +90 deg is at (5, 2) now
    moved = boxes_to_current_frame(vehicle_at(2.0, 0.0, 0.1), (5.0, 0.0, math.pi / 2))
    assert moved[0, :2] == pytest.approx([5.0, 2.0])
    assert moved[0, 6] == pytest.approx(math.pi / 2 + 0.1)
    assert moved[0, 3:6] == pytest.approx([4.0, 2.0, 1.5])


def test_evaluate_open_loop_averages_over_scenes_and_reports_each_seed():
    gt = np.stack([straight(), straight()])
    boxes_per_scene = [[vehicle_at(6.5, 0.0)] + [np.zeros((0, 7))] * (T - 1), [np.zeros((0, 7))] * T]
    road = box(-5.0, -6.0, 50.0, 2.0)
    seed0 = gt.copy()  # exact poses
    seed1 = gt.copy()
    seed1[:, :, 1] -= 3.0  # 3 m to the right everywhere: ADE = FDE = 3, still on the road
    result = evaluate_open_loop(np.stack([seed0, seed1]), gt, boxes_per_scene, road, **EGO)
    assert result["num_seeds"] == 2 and result["num_scenes"] == 2
    assert result["per_seed"]["ade"] == pytest.approx([0.0, 3.0])
    assert result["per_seed"]["fde"] == pytest.approx([0.0, 3.0])
    # box spans x in [4.5, 8.5] at step 0, the ego at step 0 spans x in [1, 5]: scene 0 collides in seed 0,
    # but not in seed 1, where the ego is 3 m to the right (y in [-4, -2] vs the box's [-1, 1])
    assert result["per_seed"]["collision_rate"] == pytest.approx([0.5, 0.0])
    assert result["per_seed"]["drivable_area_violation_rate"] == pytest.approx([0.0, 0.0])
    assert result["ade"] == pytest.approx(1.5)
    assert result["collision_rate"] == pytest.approx(0.25)
    single = evaluate_open_loop(seed1, gt)
    assert single == {"ade": pytest.approx(3.0), "fde": pytest.approx(3.0), "num_scenes": 2, "num_seeds": 1}


def test_bad_shapes_are_refused_with_the_field_name():
    with pytest.raises(ValueError, match="predictions"):
        evaluate_open_loop(np.zeros((2, T, 2)), np.zeros((2, T, 3)))
    with pytest.raises(ValueError, match="do not match"):
        evaluate_open_loop(np.zeros((3, T, 3)), np.zeros((2, T, 3)))
    with pytest.raises(ValueError, match="other_boxes_per_step"):
        collision_flags(np.zeros((2, T, 3)), [[np.zeros((0, 7))] * T])
    with pytest.raises(ValueError, match=r"boxes: expected \[M, 7\]"):
        collision_flags(straight(), [np.zeros((1, 5))] * T)
