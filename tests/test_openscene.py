from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from _openscene_fixture import CAMERA_KEYS, camera_colour, write_log, write_openscene_tree

from navsim_wajepa.data.cameras import CameraImageError
from navsim_wajepa.data.clips import ClipDataset, ClipIndex
from navsim_wajepa.devkit import HAVE_NAVSIM, SceneFilter, SensorConfig
from navsim_wajepa.devkit.scene_loading import OpenSceneError, OpenSceneLogs, default_sensor_config

SPLIT = "mini"


@pytest.fixture()
def tree(tmp_path):
    written = write_openscene_tree(tmp_path, SPLIT, no_route_frame={"log_b": 5})
    return tmp_path, written


def _paths(root):
    return root / "navsim_logs" / SPLIT, root / "sensor_blobs" / SPLIT


def _to_local(origin, poses):
    """Independent global -> ego-frame conversion for the expected values."""
    cos, sin = math.cos(origin[2]), math.sin(origin[2])
    out = []
    for x, y, yaw in poses:
        dx, dy = x - origin[0], y - origin[1]
        heading = math.atan2(math.sin(yaw - origin[2]), math.cos(yaw - origin[2]))
        out.append((cos * dx + sin * dy, -sin * dx + cos * dy, heading))
    return np.array(out)


def test_round_trip_agent_input_has_4_frames_of_4_cameras_and_local_float32_poses(tree):
    root, written = tree
    logs = OpenSceneLogs(*_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    token = written["log_a"].tokens[5]  # window starts at frame 2, current frame 5
    agent_input = logs.get_agent_input_from_token(token)
    assert len(agent_input.ego_statuses) == len(agent_input.cameras) == len(agent_input.lidars) == 4
    expected = _to_local(written["log_a"].global_poses[5], written["log_a"].global_poses[2:6])
    poses = np.stack([status.ego_pose for status in agent_input.ego_statuses])
    assert poses.dtype == np.float32
    np.testing.assert_allclose(poses, expected, atol=1e-5)
    np.testing.assert_array_equal(poses[-1], np.zeros(3, dtype=np.float32))
    for frame, cameras in enumerate(agent_input.cameras):
        for key in CAMERA_KEYS:
            image = getattr(cameras, key.lower()).image
            if key.lower() in ("cam_l0", "cam_f0", "cam_r0", "cam_b0"):
                assert image.shape == (36, 64, 3) and image.dtype == np.uint8
                assert abs(int(image[18, 32, 0]) - camera_colour(key, 2 + frame)[0]) <= 3
            else:
                assert image is None
    current = agent_input.ego_statuses[-1]
    np.testing.assert_array_equal(current.driving_command, written["log_a"].driving_commands[5])
    assert current.driving_command.sum() == 1 and current.driving_command[5 % 4] == 1
    assert current.ego_velocity.dtype == np.float32
    np.testing.assert_allclose(current.ego_velocity, [4.0 + 0.3 * 5, 0.1], atol=1e-6)
    np.testing.assert_allclose(current.ego_acceleration, [0.6, -0.05], atol=1e-6)


def test_scene_future_trajectory_is_written_poses_in_current_ego_frame(tree):
    root, written = tree
    logs = OpenSceneLogs(*_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    token = written["log_a"].tokens[6]  # frames 3..14, current 6
    scene = logs.get_scene_from_token(token)
    assert len(scene.frames) == 12
    assert scene.scene_metadata.initial_token == token
    assert scene.scene_metadata.log_name == "log_a"
    assert scene.scene_metadata.map_name == "us-pa-pittsburgh-hazelwood"
    if not HAVE_NAVSIM:
        assert scene.map_api is None
    trajectory = scene.get_future_trajectory(8)
    poses = written["log_a"].global_poses
    expected = _to_local(poses[6], poses[7:15])
    assert trajectory.poses.dtype == np.float64 and trajectory.poses.shape == (8, 3)
    np.testing.assert_allclose(trajectory.poses, expected, atol=1e-6)
    assert np.any(np.abs(expected[:, 2]) > 0.5)  # the heading really turns (and wraps past pi globally)
    assert trajectory.trajectory_sampling.num_poses == 8
    assert trajectory.trajectory_sampling.interval_length == 0.5
    history = scene.get_agent_input()
    np.testing.assert_allclose(np.stack([s.ego_pose for s in history.ego_statuses]), _to_local(poses[6], poses[3:7]), atol=1e-9)
    assert history.ego_statuses[0].ego_pose.dtype == np.float64
    assert scene.frames[3].ego_status.in_global_frame
    np.testing.assert_allclose(scene.frames[3].ego_status.ego_pose, poses[6], atol=1e-9)
    assert scene.frames[10].cameras.cam_b0.image is not None  # future frames load cameras too


def test_scene_windows_follow_navsim_filter_rules(tree):
    root, written = tree
    logs_path, blobs = _paths(root)
    # Non-overlapping (frame_interval=None -> 14): log_a (16) has 1 window, log_b (14) 1 window.
    logs = OpenSceneLogs(logs_path, blobs, scene_filter=SceneFilter(num_history_frames=4, num_future_frames=10))
    assert logs.tokens == [written["log_a"].tokens[3], written["log_b"].tokens[3]]
    # Overlapping: log_a 16-12+1 = 5 windows; log_b 3 windows minus the one whose current frame (5) has no route.
    logs = OpenSceneLogs(logs_path, blobs, scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    per_log = logs.get_tokens_list_per_log()
    assert per_log["log_a"] == written["log_a"].tokens[3:8]
    assert per_log["log_b"] == [written["log_b"].tokens[3], written["log_b"].tokens[4]]
    assert len(logs) == 7 and logs[0] == written["log_a"].tokens[3]
    no_route_kept = OpenSceneLogs(
        logs_path, blobs, scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1, has_route=False)
    )
    assert written["log_b"].tokens[5] in no_route_kept.tokens
    chosen = [written["log_a"].tokens[4], written["log_b"].tokens[3]]
    by_token = OpenSceneLogs(
        logs_path, blobs, scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1, tokens=chosen)
    )
    assert by_token.tokens == chosen
    by_log = OpenSceneLogs(
        logs_path, blobs,
        scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1, log_names=["log_b"], max_scenes=1),
    )
    assert by_log.tokens == [written["log_b"].tokens[3]]
    single = OpenSceneLogs(logs_path / "log_a.pkl", blobs, scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    assert len(single) == 5
    assert OpenSceneLogs.from_data_root(root, SPLIT).tokens == logs.tokens[:1] + [written["log_b"].tokens[3]]


def test_default_sensor_config_loads_the_four_model_cameras_and_no_lidar():
    config = default_sensor_config()
    assert config.get_sensors_at_iteration(0) == ["cam_f0", "cam_l0", "cam_r0", "cam_b0"]
    with pytest.raises(ValueError, match="cam_x9"):
        default_sensor_config(["cam_x9"])


def test_missing_log_folder_is_an_error_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        OpenSceneLogs(tmp_path / "nowhere", tmp_path)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        ClipIndex(tmp_path / "nowhere", tmp_path)


def test_unreadable_pickle_is_an_error_naming_the_file(tree):
    root, _ = tree
    logs_path, blobs = _paths(root)
    (logs_path / "log_c.pkl").write_bytes(b"this is not a pickle")
    with pytest.raises(OpenSceneError, match="log_c.pkl"):
        OpenSceneLogs(logs_path, blobs)
    (logs_path / "log_c.pkl").write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(OpenSceneError, match="log_c.pkl.*list of frame dicts"):
        ClipIndex(logs_path, blobs)


def _drop_key(root, log_name, frame_index, key, sub_key=None):
    logs_path, _ = _paths(root)
    frames = pickle.loads((logs_path / f"{log_name}.pkl").read_bytes())
    if sub_key is None:
        del frames[frame_index][key]
    else:
        del frames[frame_index][key][sub_key]
    write_log(logs_path / f"{log_name}.pkl", frames)


def test_missing_frame_key_is_an_error_naming_file_token_and_key(tree):
    root, written = tree
    _drop_key(root, "log_a", 4, "ego_dynamic_state")
    logs = OpenSceneLogs(*_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    token = written["log_a"].tokens[4]
    with pytest.raises(OpenSceneError, match=rf"log_a\.pkl.*token {token}.*'ego_dynamic_state'"):
        logs.get_agent_input_from_token(written["log_a"].tokens[5])
    with pytest.raises(OpenSceneError, match=rf"token {token}.*'ego_dynamic_state'"):
        logs.get_scene_from_token(written["log_a"].tokens[7])


def test_missing_annotation_and_camera_keys_are_errors_naming_them(tree):
    root, written = tree
    _drop_key(root, "log_a", 9, "anns", "track_tokens")
    _drop_key(root, "log_b", 2, "cams", "CAM_R2")
    logs = OpenSceneLogs(*_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    with pytest.raises(OpenSceneError, match=rf"token {written['log_a'].tokens[9]}.*'anns'/'track_tokens'"):
        logs.get_scene_from_token(written["log_a"].tokens[3])
    with pytest.raises(OpenSceneError, match=rf"token {written['log_b'].tokens[2]}.*'cams'/'CAM_R2'"):
        logs.get_agent_input_from_token(written["log_b"].tokens[3])


def test_missing_roadblock_ids_in_current_frame_is_an_error_at_indexing(tree):
    root, written = tree
    _drop_key(root, "log_a", 3, "roadblock_ids")
    with pytest.raises(OpenSceneError, match=rf"token {written['log_a'].tokens[3]}.*'roadblock_ids'"):
        OpenSceneLogs(*_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))


def test_missing_image_is_an_error_naming_file_token_and_camera(tree):
    root, written = tree
    _, blobs = _paths(root)
    token = written["log_a"].tokens[4]
    (blobs / "log_a" / "CAM_B0" / f"{token}.jpg").unlink()
    logs = OpenSceneLogs(*_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    with pytest.raises(FileNotFoundError, match=rf"CAM_B0/{token}\.jpg.*cam_b0.*token {token}"):
        logs.get_agent_input_from_token(written["log_a"].tokens[5])
    # A config without cam_b0 does not need the file.
    front_only = SensorConfig.build_no_sensors()
    front_only.cam_f0 = True
    logs = OpenSceneLogs(
        *_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1), sensor_config=front_only
    )
    assert logs.get_agent_input_from_token(written["log_a"].tokens[5]).cameras[2].cam_b0.image is None


def test_scene_needs_a_lidar_path_string(tree):
    root, written = tree
    logs_path, _ = _paths(root)
    frames = pickle.loads((logs_path / "log_a.pkl").read_bytes())
    frames[3]["lidar_path"] = None
    write_log(logs_path / "log_a.pkl", frames)
    logs = OpenSceneLogs(*_paths(root), scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1))
    assert len(logs.get_agent_input_from_token(written["log_a"].tokens[3]).lidars) == 4  # AgentInput allows None
    with pytest.raises(OpenSceneError, match=rf"token {written['log_a'].tokens[3]}.*'lidar_path'"):
        logs.get_scene_from_token(written["log_a"].tokens[3])


# ---------------------------------------------------------------------------------------------
# Clips
# ---------------------------------------------------------------------------------------------


def test_clip_index_lists_every_contiguous_window_per_log(tree):
    root, written = tree
    index = ClipIndex(*_paths(root))  # H=4, K=8
    assert index.windows_per_log == {"log_a": list(range(0, 5)), "log_b": list(range(0, 3))}
    assert len(index) == 8
    window = index[5]
    assert window.log_name == "log_b" and window.start == 0
    assert window.tokens == tuple(written["log_b"].tokens[0:12])
    assert len(window.image_paths) == 4 and all(len(p) == 12 for p in window.image_paths)
    assert window.image_paths[0][0].endswith(f"log_b/CAM_L0/{written['log_b'].tokens[0]}.jpg")
    strided = ClipIndex(*_paths(root), num_history_frames=2, num_future_frames=2, window_stride=3)
    assert strided.windows_per_log == {"log_a": [0, 3, 6, 9, 12], "log_b": [0, 3, 6, 9]}
    assert ClipIndex.from_data_root(root, SPLIT).windows_per_log == index.windows_per_log


def test_clip_index_with_log_names_never_reads_the_other_logs(tree):
    root, _ = tree
    logs_path, _ = _paths(root)
    (logs_path / "log_a.pkl").write_bytes(b"not a pickle")  # would fail if it were read
    index = ClipIndex(*_paths(root), log_names=["log_b"])
    assert index.windows_per_log == {"log_b": list(range(0, 3))}
    with pytest.raises(TypeError, match="sequence of log names"):
        ClipIndex(*_paths(root), log_names="log_b")


def test_clip_index_drops_windows_across_a_timestamp_gap(tree):
    root, _ = tree
    logs_path, _ = _paths(root)
    frames = pickle.loads((logs_path / "log_a.pkl").read_bytes())
    for frame in frames[10:]:
        frame["timestamp"] += 2_000_000  # a 2.5 s step between frames 9 and 10
    write_log(logs_path / "log_a.pkl", frames)
    index = ClipIndex(*_paths(root), num_history_frames=2, num_future_frames=2)
    assert index.windows_per_log["log_a"] == [0, 1, 2, 3, 4, 5, 6, 10, 11, 12]
    assert index.skipped["frame_gap"] == 3


def test_clip_index_skips_windows_with_missing_images_and_dataset_errors_without_skipping(tree):
    root, written = tree
    _, blobs = _paths(root)
    token = written["log_b"].tokens[13]
    (blobs / "log_b" / "CAM_R0" / f"{token}.jpg").unlink()
    index = ClipIndex(*_paths(root))
    assert index.windows_per_log["log_b"] == [0, 1]
    assert index.skipped["missing_image"] == 1
    # Only cameras in the subset matter.
    front = ClipIndex(*_paths(root), camera_names=("cam_f0",))
    assert front.windows_per_log["log_b"] == [0, 1, 2]
    unchecked = ClipIndex(*_paths(root), skip_missing_images=False)
    assert unchecked.windows_per_log["log_b"] == [0, 1, 2]
    dataset = ClipDataset(unchecked, image_size=(16, 32))
    with pytest.raises(FileNotFoundError, match=rf"CAM_R0/{token}\.jpg.*cam_r0.*token {token}"):
        dataset[len(unchecked) - 1]


def test_clip_index_missing_key_is_an_error_naming_file_token_and_key(tree):
    root, written = tree
    _drop_key(root, "log_a", 6, "timestamp")
    with pytest.raises(OpenSceneError, match=rf"log_a\.pkl.*token {written['log_a'].tokens[6]}.*'timestamp'"):
        ClipIndex(*_paths(root))


def test_clip_dataset_gives_uint8_camera_major_clips_in_view_and_frame_order(tree):
    root, _ = tree
    index = ClipIndex(*_paths(root))
    dataset = ClipDataset(index, image_size=(16, 32))
    clip = dataset[1]  # log_a frames 1..12
    assert clip.shape == (4, 12, 3, 16, 32) and clip.dtype == torch.uint8
    for view, key in enumerate(("CAM_L0", "CAM_F0", "CAM_R0", "CAM_B0")):
        for frame in range(12):
            red, green, _ = camera_colour(key, 1 + frame)
            assert abs(int(clip[view, frame, 0, 8, 16]) - red) <= 3
            assert abs(int(clip[view, frame, 1, 8, 16]) - green) <= 3
    subset = ClipDataset(ClipIndex(*_paths(root), camera_names=("cam_b0", "cam_f0"), num_future_frames=2), image_size=(8, 16))
    clip = subset[0]
    assert clip.shape == (2, 6, 3, 8, 16)
    assert abs(int(clip[0, 0, 0, 4, 8]) - camera_colour("CAM_B0", 0)[0]) <= 3
    assert abs(int(clip[1, 0, 0, 4, 8]) - camera_colour("CAM_F0", 0)[0]) <= 3
    loader = torch.utils.data.DataLoader(dataset, batch_size=2)
    assert next(iter(loader)).shape == (2, 4, 12, 3, 16, 32)


def test_clip_dataset_corrupt_image_error_names_file_and_token(tree):
    root, written = tree
    _, blobs = _paths(root)
    token = written["log_a"].tokens[0]
    path = blobs / "log_a" / "CAM_L0" / f"{token}.jpg"
    path.write_bytes(path.read_bytes()[:200])
    dataset = ClipDataset(ClipIndex(*_paths(root)), image_size=(16, 32))
    with pytest.raises(CameraImageError, match=rf"CAM_L0/{token}\.jpg.*token {token}"):
        dataset[0]
