"""The footprint of a box in a camera at the model's image size: the pinhole area of what the camera sees,
clipped to the image, of a box across the camera's plane only its part in front, nothing for a box behind it
(``navsim_wajepa/study/footprint.py``)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from navsim_wajepa.study.footprint import _EDGES, distance_to_path, footprint_px, in_front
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


def test_the_box_edges_join_corners_one_side_length_apart():
    corners = box_corners(np.array([[1.0, 2.0, 3.0]]), np.array([[4.0, 2.0, 1.5]]), np.array([0.7]))[0]
    lengths = sorted(float(np.linalg.norm(corners[i] - corners[j])) for i, j in _EDGES)
    np.testing.assert_allclose(lengths, [1.5] * 4 + [2.0] * 4 + [4.0] * 4, atol=1e-12)


def test_a_person_between_two_path_points_is_on_the_path():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    np.testing.assert_allclose(distance_to_path(np.array([[5.0, 1.0], [12.0, 5.0], [-3.0, 4.0]]), path), [1.0, 2.0, 5.0])


def test_a_person_straight_ahead_covers_the_pinhole_area_of_its_near_face_at_the_model_size():
    distance, width, height, depth = 20.0, 0.6, 1.7, 0.01
    box = [distance, 0.0, 0.0, depth, width, height, 0.0]  # centred on the camera's axis
    near = distance - depth / 2
    # the model's 32 x 64 is the 128 x 64 centre of the 128 x 72 image, halved: 0.5 pixels per image pixel
    expected = (FOCAL * width / near * 64 / 128) * (FOCAL * height / near * 32 / 64)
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


def test_rows_the_models_aspect_crop_drops_are_not_seen():
    # at 20 m, heights 6.6 to 7.0 m project to rows 1 to 3 of the 72-row image: above the 64-row centre crop
    assert footprint_px([20.0, 0.0, 6.8, 0.01, 1.0, 0.4, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3)) == 0.0
    # lowered to 6.2 to 6.6 m (rows 3 to 5), it counts from the crop's first row (4) down
    low = footprint_px([20.0, 0.0, 6.4, 0.01, 1.0, 0.4, 0.0], camera(), (32, 64), lidar_to_ego=np.zeros(3))
    width_px = 2 * FOCAL * 0.5 / 19.995 * 0.5  # the near face's width, halved
    bottom_row = 36.0 - FOCAL * 6.2 / 20.005  # the far face's lower edge is the lowest point
    assert low == pytest.approx(width_px * (bottom_row - 4.0) * 0.5, rel=1e-9)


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
