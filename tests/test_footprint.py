"""The footprint of a box in a camera at the model's image size: the pinhole area of what the camera sees,
clipped to the image, of a box across the camera's plane only its part in front, nothing for a box behind it
(``navsim_wajepa/study/footprint.py``)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from navsim_wajepa.study.footprint import footprint_px, in_front
from navsim_wajepa.world.render import box_corners

# a front camera at the lidar's origin: camera x (right) = -y, camera y (down) = -z, camera z (forward) = +x
FRONT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
RENDERED = (72, 128)
FOCAL = 100.0


def camera(rotation=FRONT):
    return SimpleNamespace(image=np.zeros(RENDERED + (3,), np.uint8), sensor2lidar_rotation=rotation,
                           sensor2lidar_translation=np.zeros(3),
                           intrinsics=np.array([[FOCAL, 0.0, 64.0], [0.0, FOCAL, 36.0], [0.0, 0.0, 1.0]]))


def test_the_corners_span_the_box():
    corners = box_corners(np.array([[10.0, 2.0, 0.9]]), np.array([[4.0, 2.0, 1.8]]), np.array([np.pi / 2]))[0]
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners.min(axis=0), [9.0, 0.0, 0.0], atol=1e-12)  # turned 90 degrees: width along x
    np.testing.assert_allclose(corners.max(axis=0), [11.0, 4.0, 1.8], atol=1e-12)


def test_a_person_straight_ahead_covers_the_pinhole_area_of_its_near_face_at_the_model_size():
    distance, width, height, depth = 20.0, 0.6, 1.7, 0.01
    box = [distance, 0.0, 0.0, depth, width, height, 0.0]  # centred on the camera's axis
    near = distance - depth / 2
    expected = (FOCAL * width / near * 64 / 128) * (FOCAL * height / near * 32 / 72)
    got = footprint_px(box, camera(), (32, 64), lidar_to_ego=np.zeros(3))
    assert got == pytest.approx(expected, rel=1e-9)
    assert footprint_px(box, camera(), (64, 128), lidar_to_ego=np.zeros(3)) == pytest.approx(4 * expected, rel=1e-9)
    far = [2 * distance, 0.0, 0.0, depth, width, height, 0.0]
    assert footprint_px(far, camera(), (32, 64), lidar_to_ego=np.zeros(3)) == pytest.approx(expected / 4, rel=1e-3)


def test_a_box_behind_the_camera_or_beside_the_image_covers_nothing():
    assert footprint_px([-20.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3)) == 0.0
    assert footprint_px([5.0, 40.0, 0.0, 1.0, 1.0, 1.0, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3)) == 0.0


def test_a_box_across_the_image_edge_is_clipped_to_the_image():
    whole = footprint_px([20.0, 0.0, 0.0, 1e-4, 2.0, 2.0, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3))
    # moved left until its centre projects onto the image's left edge (u = 0): half of it is outside
    edge = 20.0 * 64.0 / FOCAL
    half = footprint_px([20.0, edge, 0.0, 1e-4, 2.0, 2.0, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3))
    assert half == pytest.approx(whole / 2, rel=1e-3)


def test_the_lidar_offset_moves_the_box_into_the_cameras_frame():
    box = [20.0, 0.0, 1.95, 0.01, 0.6, 1.7, 0.0]
    at_lidar_height = footprint_px(box, camera(), (32, 64), lidar_to_ego=np.array([0.0, 0.0, 1.95]))
    assert at_lidar_height == pytest.approx(footprint_px([20.0, 0.0, 0.0, 0.01, 0.6, 1.7, 0.0], camera(), (32, 64),
                                                         lidar_to_ego=np.zeros(3)), rel=1e-9)


def test_a_box_across_the_cameras_plane_covers_what_of_it_lies_in_front():
    # 10 m long beside the ego, from 5 m behind the camera to 5 m ahead: the camera sees its front part, from its
    # near plane to 5 m ahead, exactly as it sees a box cut there
    across = footprint_px([0.0, 3.0, 0.0, 10.0, 1.0, 1.5, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3))
    cut = footprint_px([2.55, 3.0, 0.0, 4.9, 1.0, 1.5, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3))
    assert across > 0.0
    assert across == pytest.approx(cut, rel=1e-9)


def test_the_part_in_front_is_the_corners_in_front_and_where_the_edges_cross_the_near_plane():
    corners = box_corners(np.array([[0.0, 0.0, 0.0]]), np.array([[2.0, 2.0, 2.0]]), np.zeros(1))[0]  # depth -1 or 1
    part = in_front(corners, near=0.5)
    assert len(part) == 4 + 4  # the four corners at depth 1 and the four edges along depth, cut at 0.5
    np.testing.assert_allclose(np.sort(part[:, 2]), [0.5] * 4 + [1.0] * 4)
    assert len(in_front(corners, near=1.5)) == 0
