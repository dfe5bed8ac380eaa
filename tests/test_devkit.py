"""The devkit boundary: stand-ins carry the facts of the real NAVSIM interface (NAVSIM 359c7f7).

The same expectations hold for the real devkit where it is installed (``HAVE_NAVSIM``).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from navsim_wajepa import devkit
from navsim_wajepa.devkit import (
    HAVE_NAVSIM,
    NAVSIM_INTERVAL_LENGTH,
    AbstractAgent,
    AbstractFeatureBuilder,
    AbstractTargetBuilder,
    AgentInput,
    Annotations,
    Cameras,
    EgoStatus,
    SceneFilter,
    SensorConfig,
    Trajectory,
    TrajectorySampling,
)
from navsim_wajepa.geometry import convert_absolute_to_relative_se2_array, yaw_from_quaternion

PACKAGE_ROOT = Path(devkit.__file__).resolve().parent.parent  # navsim_wajepa/
BOUNDARY = PACKAGE_ROOT / "devkit" / "__init__.py"
NO_DEFAULT = "<required>"

# Facts of navsim/common/dataclasses.py @ 359c7f7 and nuplan trajectory_sampling.py @ v1.2:
# (field name, default) in declaration order.
EXPECTED_FIELDS = {
    "Camera": [("image", None), ("sensor2lidar_rotation", None), ("sensor2lidar_translation", None),
               ("intrinsics", None), ("distortion", None), ("camera_path", None)],
    "Cameras": [(name, NO_DEFAULT) for name in
                ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")],
    "Lidar": [("lidar_pc", None), ("lidar_path", None)],
    "EgoStatus": [("ego_pose", NO_DEFAULT), ("ego_velocity", NO_DEFAULT), ("ego_acceleration", NO_DEFAULT),
                  ("driving_command", NO_DEFAULT), ("in_global_frame", False)],
    "AgentInput": [("ego_statuses", NO_DEFAULT), ("cameras", NO_DEFAULT), ("lidars", NO_DEFAULT)],
    "Annotations": [("boxes", NO_DEFAULT), ("names", NO_DEFAULT), ("velocity_3d", NO_DEFAULT),
                    ("instance_tokens", NO_DEFAULT), ("track_tokens", NO_DEFAULT)],
    "Trajectory": [("poses", NO_DEFAULT), ("trajectory_sampling", "TrajectorySampling(4, 0.5)")],
    "SceneMetadata": [("log_name", NO_DEFAULT), ("scene_token", NO_DEFAULT), ("map_name", NO_DEFAULT),
                      ("initial_token", NO_DEFAULT), ("num_history_frames", NO_DEFAULT),
                      ("num_future_frames", NO_DEFAULT), ("corresponding_original_scene", None),
                      ("corresponding_original_initial_token", None)],
    "Frame": [("token", NO_DEFAULT), ("timestamp", NO_DEFAULT), ("roadblock_ids", NO_DEFAULT),
              ("traffic_lights", NO_DEFAULT), ("annotations", NO_DEFAULT), ("ego_status", NO_DEFAULT),
              ("lidar", NO_DEFAULT), ("cameras", NO_DEFAULT)],
    "Scene": [("scene_metadata", NO_DEFAULT), ("map_api", NO_DEFAULT), ("frames", NO_DEFAULT),
              ("extended_traffic_light_data", None), ("extended_detections_tracks", None)],
    "SceneFilter": [("num_history_frames", 4), ("num_future_frames", 10), ("frame_interval", None),
                    ("has_route", True), ("max_scenes", None), ("log_names", None), ("tokens", None),
                    ("include_synthetic_scenes", False), ("all_mapping", None), ("synthetic_scene_tokens", None),
                    ("reactive_synthetic_initial_tokens", None), ("non_reactive_synthetic_initial_tokens", None)],
    "SensorConfig": [(name, NO_DEFAULT) for name in
                     ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0", "lidar_pc")],
    "TrajectorySampling": [("num_poses", None), ("time_horizon", None), ("interval_length", None)],
}

# (class, method) -> parameter names (without self/cls) and their defaults.
EXPECTED_SIGNATURES = {
    ("AbstractAgent", "__init__"): [("trajectory_sampling", NO_DEFAULT), ("requires_scene", False)],
    ("AbstractAgent", "name"): [],
    ("AbstractAgent", "get_sensor_config"): [],
    ("AbstractAgent", "initialize"): [],
    ("AbstractAgent", "forward"): [("features", NO_DEFAULT)],
    ("AbstractAgent", "get_feature_builders"): [],
    ("AbstractAgent", "get_target_builders"): [],
    ("AbstractAgent", "compute_trajectory"): [("agent_input", NO_DEFAULT)],
    ("AbstractAgent", "compute_loss"): [("features", NO_DEFAULT), ("targets", NO_DEFAULT), ("predictions", NO_DEFAULT)],
    ("AbstractAgent", "get_optimizers"): [],
    ("AbstractAgent", "get_training_callbacks"): [],
    ("AbstractFeatureBuilder", "get_unique_name"): [],
    ("AbstractFeatureBuilder", "compute_features"): [("agent_input", NO_DEFAULT)],
    ("AbstractTargetBuilder", "get_unique_name"): [],
    ("AbstractTargetBuilder", "compute_targets"): [("scene", NO_DEFAULT)],
    ("Cameras", "from_camera_dict"): [("sensor_blobs_path", NO_DEFAULT), ("camera_dict", NO_DEFAULT),
                                      ("sensor_names", NO_DEFAULT)],
    ("Lidar", "from_paths"): [("sensor_blobs_path", NO_DEFAULT), ("lidar_path", NO_DEFAULT), ("sensor_names", NO_DEFAULT)],
    ("AgentInput", "from_scene_dict_list"): [("scene_dict_list", NO_DEFAULT), ("sensor_blobs_path", NO_DEFAULT),
                                             ("num_history_frames", NO_DEFAULT), ("sensor_config", NO_DEFAULT)],
    ("Scene", "from_scene_dict_list"): [("scene_dict_list", NO_DEFAULT), ("sensor_blobs_path", NO_DEFAULT),
                                        ("num_history_frames", NO_DEFAULT), ("num_future_frames", NO_DEFAULT),
                                        ("sensor_config", NO_DEFAULT)],
    ("Scene", "get_future_trajectory"): [("num_trajectory_frames", None)],
    ("Scene", "get_history_trajectory"): [("num_trajectory_frames", None)],
    ("Scene", "get_agent_input"): [],
    ("SensorConfig", "get_sensors_at_iteration"): [("iteration", NO_DEFAULT)],
    ("SensorConfig", "build_all_sensors"): [("include", True)],
    ("SensorConfig", "build_no_sensors"): [],
}

EXPECTED_MODULES = {
    "AbstractAgent": "navsim.agents.abstract_agent",
    "AbstractFeatureBuilder": "navsim.planning.training.abstract_feature_target_builder",
    "AbstractTargetBuilder": "navsim.planning.training.abstract_feature_target_builder",
    "TrajectorySampling": "nuplan.planning.simulation.trajectory.trajectory_sampling",
    **{name: "navsim.common.dataclasses" for name in (
        "AgentInput", "EgoStatus", "Camera", "Cameras", "Lidar", "Annotations", "Frame", "Scene",
        "SceneMetadata", "SceneFilter", "SensorConfig", "Trajectory")},
}


def _default_of(field):
    if field.default is not dataclasses.MISSING:
        value = field.default
        if isinstance(value, TrajectorySampling):
            # written as TrajectorySampling(time_horizon=4, interval_length=0.5) in NAVSIM
            assert (value.num_poses, value.time_horizon, value.interval_length) == (8, 4.0, 0.5)
            return "TrajectorySampling(4, 0.5)"
        return value
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return NO_DEFAULT


@pytest.mark.parametrize("class_name", sorted(EXPECTED_FIELDS))
def test_dataclass_fields_order_and_defaults_equal_navsim(class_name):
    cls = getattr(devkit, class_name)
    assert dataclasses.is_dataclass(cls)
    assert [(f.name, _default_of(f)) for f in dataclasses.fields(cls)] == EXPECTED_FIELDS[class_name]


@pytest.mark.parametrize("class_name, method", sorted(EXPECTED_SIGNATURES))
def test_method_signatures_equal_navsim(class_name, method):
    parameters = inspect.signature(getattr(getattr(devkit, class_name), method)).parameters.values()
    got = [(p.name, NO_DEFAULT if p.default is inspect.Parameter.empty else p.default)
           for p in parameters if p.name not in ("self", "cls")]
    assert got == EXPECTED_SIGNATURES[(class_name, method)]


@pytest.mark.parametrize("class_name", sorted(EXPECTED_MODULES))
def test_classes_come_from_the_real_module_paths_or_from_the_stand_in(class_name):
    module = getattr(devkit, class_name).__module__
    assert module == (EXPECTED_MODULES[class_name] if HAVE_NAVSIM else "navsim_wajepa.devkit.standins")


def test_interval_length_and_agent_base_classes():
    assert NAVSIM_INTERVAL_LENGTH == 0.5 and devkit.NAVSIM_INTERVAL_LENGTH == 0.5
    assert issubclass(AbstractAgent, torch.nn.Module)
    assert AbstractAgent.__abstractmethods__ == frozenset({"name", "get_sensor_config", "initialize"})
    # NAVSIM's builders are plain classes: abstractmethod markers are not enforced.
    assert AbstractFeatureBuilder().compute_features(None) is None
    assert AbstractTargetBuilder().get_unique_name() is None


class _ConstantBuilder(AbstractFeatureBuilder):
    made = 0

    def __init__(self):
        super().__init__()
        _ConstantBuilder.made += 1
        self.last_output = None

    def get_unique_name(self):
        return "constant"

    def compute_features(self, agent_input):
        self.last_output = {"status": torch.tensor([1.0, 2.0, 3.0]), "pose": torch.tensor(agent_input.ego_statuses[-1].ego_pose)}
        _ConstantBuilder.last = self
        return self.last_output


class _TinyAgent(AbstractAgent):
    def __init__(self):
        super().__init__(TrajectorySampling(time_horizon=4, interval_length=0.5))
        self.layer = torch.nn.Linear(3, 24)
        self.seen = {}

    def name(self):
        return "tiny"

    def get_sensor_config(self):
        return SensorConfig.build_no_sensors()

    def initialize(self):
        pass

    def get_feature_builders(self):
        return [_ConstantBuilder()]

    def forward(self, features):
        self.seen = {
            "training": self.training,
            "grad_enabled": torch.is_grad_enabled(),
            "status_shape": tuple(features["status"].shape),
            "status_ptr": features["status"].data_ptr(),
            "device": features["status"].device,
        }
        return {"trajectory": self.layer(features["status"]).reshape(-1, 8, 3)}


def _agent_input():
    status = EgoStatus(np.zeros(3, np.float32), np.zeros(2, np.float32), np.zeros(2, np.float32), np.array([0, 1, 0, 0]))
    return AgentInput([status] * 4, [None] * 4, [None] * 4)


def test_compute_trajectory_behaves_like_navsims_default():
    agent = _TinyAgent()
    agent.train()
    _ConstantBuilder.made = 0
    trajectory = agent.compute_trajectory(_agent_input())
    trajectory_again = agent.compute_trajectory(_agent_input())
    assert _ConstantBuilder.made == 2  # builders are made again on every call
    assert agent.seen["training"] is False and agent.training is False  # eval() first
    assert agent.seen["grad_enabled"] is False  # no_grad
    assert agent.seen["status_shape"] == (1, 3)  # unsqueeze(0)
    # no copy / device move: the forward input is a view of the builder's tensor
    assert agent.seen["status_ptr"] == _ConstantBuilder.last.last_output["status"].data_ptr()
    assert isinstance(trajectory, Trajectory) and isinstance(trajectory.poses, np.ndarray)
    assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32
    assert trajectory.trajectory_sampling is agent._trajectory_sampling
    expected = agent.layer(torch.tensor([1.0, 2.0, 3.0])).detach().reshape(8, 3).numpy()
    np.testing.assert_allclose(trajectory.poses, expected, rtol=1e-6)
    np.testing.assert_array_equal(trajectory.poses, trajectory_again.poses)


def test_abstract_agent_defaults_raise_not_implemented_and_callbacks_are_empty():
    class Bare(AbstractAgent):
        def name(self):
            return "bare"

        def get_sensor_config(self):
            return SensorConfig.build_no_sensors()

        def initialize(self):
            pass

    agent = Bare(TrajectorySampling(num_poses=8, interval_length=0.5), requires_scene=True)
    assert agent.requires_scene is True and agent._trajectory_sampling.time_horizon == 4.0
    assert agent.get_training_callbacks() == []
    for call in (lambda: agent.forward({}), agent.get_feature_builders, agent.get_target_builders,
                 lambda: agent.compute_loss({}, {}, {}), agent.get_optimizers):
        with pytest.raises(NotImplementedError):
            call()
    with pytest.raises(TypeError):
        AbstractAgent(TrajectorySampling(num_poses=8, interval_length=0.5))


def test_trajectory_sampling_any_two_fields_determine_the_third():
    assert TrajectorySampling(time_horizon=4, interval_length=0.5).num_poses == 8
    assert TrajectorySampling(num_poses=8, interval_length=0.5).time_horizon == 4.0
    assert TrajectorySampling(num_poses=8, time_horizon=4).interval_length == 0.5
    assert TrajectorySampling(num_poses=8, time_horizon=4, interval_length=0.5).num_poses == 8
    assert isinstance(TrajectorySampling(time_horizon=4, interval_length=0.5).time_horizon, float)


@pytest.mark.parametrize("kwargs", [
    dict(num_poses=8, time_horizon=3, interval_length=0.5),  # inconsistent
    dict(time_horizon=4, interval_length=0.3),  # horizon not a multiple of the interval
    dict(num_poses=8),  # only one given
    dict(num_poses=8.0, interval_length=0.5),  # num_poses not an int
])
def test_trajectory_sampling_raises_on_inconsistency(kwargs):
    with pytest.raises(ValueError):
        TrajectorySampling(**kwargs)


def test_trajectory_sampling_equality_is_isclose_and_hashable():
    a = TrajectorySampling(time_horizon=4, interval_length=0.5)
    b = TrajectorySampling(num_poses=8, time_horizon=4.0 + 1e-12, interval_length=0.5)
    assert a == b
    assert a != TrajectorySampling(num_poses=10, interval_length=0.5)
    assert hash(a) == hash(TrajectorySampling(num_poses=8, interval_length=0.5))
    assert len({a, TrajectorySampling(num_poses=8, interval_length=0.5)}) == 1


def test_trajectory_checks_its_pose_shape():
    assert Trajectory(np.zeros((8, 3))).trajectory_sampling.num_poses == 8
    for poses in (np.zeros((7, 3)), np.zeros((8, 2)), np.zeros(24)):
        with pytest.raises(AssertionError):
            Trajectory(poses)


def test_sensor_config_indices_are_absolute_frame_indices():
    config = SensorConfig.build_no_sensors()
    config.cam_f0 = [3]
    config.cam_b0 = True
    assert config.get_sensors_at_iteration(3) == ["cam_f0", "cam_b0"]
    assert config.get_sensors_at_iteration(0) == ["cam_b0"]
    everything = SensorConfig.build_all_sensors()
    assert len(everything.get_sensors_at_iteration(7)) == 9
    assert SensorConfig.build_all_sensors([1, 2]).get_sensors_at_iteration(2)[-1] == "lidar_pc"
    assert SensorConfig.build_no_sensors().get_sensors_at_iteration(0) == []


def test_scene_filter_defaults_to_non_overlapping_windows_and_checks_values():
    scene_filter = SceneFilter()
    assert scene_filter.num_frames == 14 and scene_filter.frame_interval == 14
    assert SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1).frame_interval == 1
    for kwargs in (dict(num_history_frames=0), dict(num_future_frames=-1), dict(frame_interval=0)):
        with pytest.raises(AssertionError):
            SceneFilter(**kwargs)


def test_annotations_require_equal_lengths():
    Annotations(np.zeros((2, 7)), ["vehicle"] * 2, np.zeros((2, 3)), ["a", "b"], ["c", "d"])
    with pytest.raises(AssertionError):
        Annotations(np.zeros((2, 7)), ["vehicle"], np.zeros((2, 3)), ["a", "b"], ["c", "d"])


def test_cameras_from_camera_dict_lowercases_and_loads_only_named_cameras(tmp_path):
    keys = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
    camera_dict = {}
    for key in keys:
        Image.new("RGB", (8, 4), (10, 20, 30)).save(tmp_path / f"{key}.png")
        camera_dict[key] = {"data_path": f"{key}.png", "sensor2lidar_rotation": np.eye(3),
                            "sensor2lidar_translation": np.ones(3), "cam_intrinsic": np.eye(3), "distortion": np.zeros(5)}
    cameras = Cameras.from_camera_dict(tmp_path, camera_dict, ["cam_f0", "cam_b0"])
    assert cameras.cam_f0.image.shape == (4, 8, 3) and cameras.cam_f0.image.dtype == np.uint8
    assert cameras.cam_b0.camera_path == "CAM_B0.png"
    np.testing.assert_array_equal(cameras.cam_b0.sensor2lidar_translation, np.ones(3))
    assert cameras.cam_l0.image is None and cameras.cam_l0.camera_path is None
    del camera_dict["CAM_R2"]
    with pytest.raises(KeyError):
        Cameras.from_camera_dict(tmp_path, camera_dict, ["cam_f0"])


# Values of pyquaternion 0.9.9 ``Quaternion(*q).yaw_pitch_roll[0]`` (what NAVSIM calls), recorded once.
PYQUATERNION_YAW = [
    ((0.9, 0.1, -0.2, 0.3), 0.6989996140390012),
    ((0.2, 0.5, 0.4, -0.7), -2.0576955586061656),
    ((1.0, 0.0, 0.0, 0.0), 0.0),
    ((0.0, 0.0, 0.0, 1.0), 3.141592653589793),
    ((2.0, 0.3, 0.1, 1.5), 1.2719425336196384),  # not unit: normalised first
]


@pytest.mark.parametrize("quaternion, yaw", PYQUATERNION_YAW)
def test_yaw_from_quaternion_equals_pyquaternion(quaternion, yaw):
    assert yaw_from_quaternion(quaternion) == pytest.approx(yaw, abs=1e-12)


def test_global_to_local_se2_rotates_translates_and_wraps_heading():
    origin = (10.0, 5.0, 3.0)
    poses = np.array([[10.0, 5.0, 3.0], [10.0 + math.cos(3.0), 5.0 + math.sin(3.0), -3.0], [10.0, 6.0, 3.0]])
    local = convert_absolute_to_relative_se2_array(origin, poses)
    np.testing.assert_allclose(local[0], [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(local[1], [1.0, 0.0, 2 * math.pi - 6.0], atol=1e-12)  # wrapped into [-pi, pi]
    np.testing.assert_allclose(local[2, :2], [math.sin(3.0), math.cos(3.0)], atol=1e-12)
    assert local.dtype == np.float64 and np.all(np.abs(local[:, 2]) <= math.pi)


@pytest.mark.skipif(HAVE_NAVSIM, reason="stand-in behaviour")
def test_stand_in_cannot_read_lidar_and_builds_no_map():
    with pytest.raises(NotImplementedError, match="lidar"):
        devkit.Lidar.from_paths(Path("/blobs"), Path("log/MergedPointCloud/x.pcd"), ["lidar_pc"])
    assert devkit.Scene._build_map_api("us-ma-boston") is None


def test_forcing_stand_ins_by_environment_variable():
    env = dict(os.environ, NAVSIM_WAJEPA_FORCE_STANDINS="1")
    code = "import navsim_wajepa.devkit as d; print(d.HAVE_NAVSIM, d.Scene.__module__)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "navsim_wajepa.devkit.standins"]


def test_stand_ins_are_imported_only_without_the_devkit():
    code = "import sys, navsim_wajepa.devkit as d; print(d.HAVE_NAVSIM, 'navsim_wajepa.devkit.standins' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    have_navsim, standins_loaded = out.split()
    assert have_navsim == str(HAVE_NAVSIM)
    assert standins_loaded == str(not HAVE_NAVSIM)


def _imported_top_level_modules(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def test_only_the_devkit_package_init_imports_navsim_or_nuplan():
    offenders = []
    files = sorted(PACKAGE_ROOT.rglob("*.py"))
    assert BOUNDARY in files and len(files) > 3
    for path in files:
        if path == BOUNDARY:
            continue
        found = {name for name in _imported_top_level_modules(path) if name in ("navsim", "nuplan")}
        if found:
            offenders.append(f"{path.relative_to(PACKAGE_ROOT)} imports {sorted(found)}")
    assert offenders == []
    assert {"navsim", "nuplan"} <= set(_imported_top_level_modules(BOUNDARY))
