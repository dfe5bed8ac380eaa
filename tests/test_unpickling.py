"""The restricted unpickler of ``navsim_wajepa.fileio``: data is never code.

A malicious pickle is refused before anything it names is imported or called; every real kind of
file we read (numpy 1 and 2 spellings, portable pickles, torch tensors, trajectories, shapely
geometries) still loads; and no module of the package unpickles any other way."""

from __future__ import annotations

import ast
import gzip
import io
import os
import pickle
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from _malicious_pickle import RunsACommand

from navsim_wajepa.fileio import (
    DATA_CLASSES,
    FEATURE_CACHE_CLASSES,
    SUBMISSION_CLASSES,
    WORLD_RECORD_CLASSES,
    AllowedClassMissingError,
    UnreadablePickleError,
    UnsafePickleError,
    dump_portable_pickle,
    load_pickle,
    load_pickle_recording,
    loads_pickle,
)

PACKAGE = Path(__file__).resolve().parents[1] / "navsim_wajepa"


def malicious_bytes(marker: Path, protocol: int = pickle.HIGHEST_PROTOCOL) -> bytes:
    return pickle.dumps([{"token": "a" * 16, "payload": RunsACommand(marker)}], protocol=protocol)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_a_pickle_that_runs_a_command_is_refused_naming_the_file_and_the_function(tmp_path, protocol):
    marker = tmp_path / "marker"
    path = tmp_path / "log.pkl"
    path.write_bytes(malicious_bytes(marker, protocol))
    with pytest.raises(UnsafePickleError) as caught:
        load_pickle(path)
    assert not marker.exists()
    assert caught.value.source == str(path)
    assert caught.value.name == f"{os.system.__module__}.system"  # posix.system on Linux
    assert str(path) in str(caught.value) and f"{os.system.__module__}.system" in str(caught.value)
    assert isinstance(caught.value, ValueError)  # commands report it as bad input


def test_a_refused_module_is_never_imported(tmp_path):
    # a name outside the allow-list is refused before the import, so not even module code runs
    data = b"cnavsim_wajepa_no_such_module\nrun\n(tR."
    with pytest.raises(UnsafePickleError, match=r"navsim_wajepa_no_such_module\.run"):
        loads_pickle(data, source="message 3")


def test_each_allow_list_admits_only_its_own_kind(tmp_path):
    tensor_file = pickle.dumps({"x": torch.zeros(2)})
    with pytest.raises(UnsafePickleError, match=r"torch\._utils\._rebuild_tensor_v2"):
        loads_pickle(tensor_file, DATA_CLASSES)
    assert torch.equal(loads_pickle(tensor_file, FEATURE_CACHE_CLASSES)["x"], torch.zeros(2))


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_numpy_arrays_scalars_and_builtins_load_under_every_protocol(protocol):
    data = {
        "f64": np.arange(6.0).reshape(2, 3),
        "empty": np.zeros((0, 7), dtype=np.float32),
        "names": np.array(["vehicle", "pedestrian"]),
        "objects": np.array(["a", None], dtype=object),
        "ints": np.array([0, 1, 0, 0], dtype=np.int64),
        "w": np.float64(0.25),
        "i": np.int64(-3),
        "flag": np.bool_(True),
        "set": {1, 2},
        "frozen": frozenset({"x"}),
        "bytes": b"\x00\xff",
        "complex": 1 + 2j,
        "lights": [(2001, False)],
        "none": None,
    }
    loaded, found = load_pickle_recording(io.BytesIO(pickle.dumps(data, protocol=protocol)), DATA_CLASSES, "mem")
    assert loaded.keys() == data.keys()
    for key, value in data.items():
        if isinstance(value, np.ndarray):
            assert loaded[key].dtype == value.dtype and loaded[key].shape == value.shape
            assert (loaded[key] == value).all()
        else:
            assert loaded[key] == value and type(loaded[key]) is type(value)
    assert found <= DATA_CLASSES and found


def openscene_generator_frame(index: int) -> dict:
    """One frame dict with the value types OpenScene's ``create_openscene_metadata.py`` writes: numpy
    float64 quaternion components (pyquaternion's ``.w``, ``.x``, ...), the CAN-bus array and views of
    it, plain floats, (int, bool) traffic-light tuples, an int one-hot, str arrays, None links."""
    can_bus = np.arange(18, dtype=np.float64)
    rotation = np.array([1.0, 0.0, 0.0, 0.0])
    cams = {name: {"data_path": f"log/{name}/{index:016x}.jpg", "sensor2lidar_rotation": np.eye(3),
                   "sensor2lidar_translation": np.zeros(3), "cam_intrinsic": np.eye(3), "distortion": np.zeros(5)}
            for name in ("CAM_F0", "CAM_L0", "CAM_R0", "CAM_L1", "CAM_R1", "CAM_L2", "CAM_R2", "CAM_B0")}
    return {
        "token": f"{index:016x}", "frame_idx": index, "timestamp": 1_600_000_000_000_000 + index,
        "log_name": "log", "log_token": "t", "scene_name": "log-0001-scene", "scene_token": "s", "map_location": "sg-one-north",
        "roadblock_ids": ["1", "2"], "vehicle_name": "v", "can_bus": can_bus, "lidar_path": f"log/MergedPointCloud/{index}.pcd",
        "lidar2ego_translation": np.array([1.5, 0.0, 1.8]), "lidar2ego_rotation": [rotation[0], rotation[1], rotation[2], rotation[3]],
        "ego2global_translation": can_bus[:3], "ego2global_rotation": can_bus[3:7],
        "ego_dynamic_state": [4.0, 0.1, 0.5, 0.0], "traffic_lights": [(2001, False), (2002, True)],
        "driving_command": np.array([0, 1, 0, 0]), "cams": cams, "sample_prev": None, "sample_next": None,
        "ego2global": np.eye(4), "lidar2ego": np.eye(4), "lidar2global": np.eye(4),
        "anns": {"gt_boxes": np.zeros((2, 7)), "gt_names": np.array(["vehicle", "pedestrian"]),
                 "gt_velocity_3d": np.zeros((2, 3)), "instance_tokens": ["i0", "i1"], "track_tokens": ["t0", "t1"]},
    }


def test_an_openscene_log_as_the_openscene_generator_writes_it_loads_through_the_log_reader(tmp_path):
    from navsim_wajepa.devkit.scene_loading import load_log

    frames = [openscene_generator_frame(i) for i in range(3)]
    assert type(frames[0]["lidar2ego_rotation"][0]) is np.float64
    path = tmp_path / "log.pkl"
    path.write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))  # as the generator dumps
    loaded = load_log(path)
    assert [f["token"] for f in loaded] == [f["token"] for f in frames]
    assert type(loaded[1]["lidar2ego_rotation"][0]) is np.float64 and loaded[1]["traffic_lights"] == [(2001, False), (2002, True)]
    assert (loaded[2]["ego2global_rotation"] == frames[2]["ego2global_rotation"]).all()
    assert loaded[0]["anns"]["gt_names"].tolist() == ["vehicle", "pedestrian"]


def test_a_numpy_1_pickle_loads_under_numpy_2_and_the_reverse_spelling_too():
    # protocol 2 names globals as text lines, so the other major's module spelling can be written in
    payload = {"a": np.arange(3.0), "s": np.float64(1.5)}
    data = pickle.dumps(payload, protocol=2)
    ours = b"numpy._core" if b"numpy._core" in data else b"numpy.core"
    other = b"numpy.core" if ours == b"numpy._core" else b"numpy._core"
    assert ours in data
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy 2 warns on numpy.core.*; we resolve the installed spelling
        loaded = loads_pickle(data.replace(ours, other))
    assert (loaded["a"] == payload["a"]).all() and loaded["s"] == payload["s"]


def test_portable_pickles_load():
    data = {"a": np.arange(4, dtype=np.uint8).reshape(2, 2), "s": np.float32(2.5), "d": np.dtype("<f4")}
    loaded = loads_pickle(dump_portable_pickle(data))
    assert (loaded["a"] == data["a"]).all() and loaded["a"].dtype == np.uint8
    assert loaded["s"] == data["s"] and type(loaded["s"]) is np.float32 and loaded["d"] == data["d"]


def test_a_feature_cache_of_tensors_loads_with_its_storages_read_weights_only(tmp_path):
    data = {"camera": torch.arange(12, dtype=torch.uint8).reshape(3, 4)[:, 1:], "pose": torch.zeros(8, 3),
            "half": torch.ones(2, dtype=torch.bfloat16), "grad": torch.ones(2, requires_grad=True)}
    path = tmp_path / "wa_jepa_feature.gz"
    with gzip.open(path, "wb", compresslevel=1) as f:
        pickle.dump(data, f)
    with gzip.open(path, "rb") as f:
        loaded = load_pickle(f, FEATURE_CACHE_CLASSES, source=str(path))
    for key, value in data.items():
        assert torch.equal(loaded[key].detach(), value.detach()) and loaded[key].dtype == value.dtype
    assert loaded["grad"].requires_grad


def test_a_tensor_storage_that_hides_a_command_is_refused(tmp_path):
    # torch's own _load_from_bytes would torch.load these bytes with weights_only=False
    marker = tmp_path / "marker"

    class Storage:
        def __reduce__(self):
            return torch.storage._load_from_bytes, (malicious_bytes(marker, protocol=2),)

    with pytest.raises(pickle.UnpicklingError):
        loads_pickle(pickle.dumps({"x": Storage()}), FEATURE_CACHE_CLASSES)
    assert not marker.exists()


def test_an_allowed_class_that_does_not_import_here_is_named_as_such():
    data = b"\x80\x04cnavsim_wajepa.devkit.standins\nNoSuchTrajectory\n)\x81."
    allowed = SUBMISSION_CLASSES | {"navsim_wajepa.devkit.standins.NoSuchTrajectory"}
    with pytest.raises(AllowedClassMissingError, match=r"submission\.pkl: .*NoSuchTrajectory is allowed but cannot be imported"):
        loads_pickle(data, allowed, source="submission.pkl")


def test_submissions_with_devkit_trajectories_load():
    from navsim_wajepa.devkit import Trajectory, TrajectorySampling

    trajectory = Trajectory(np.zeros((8, 3), dtype=np.float32), TrajectorySampling(time_horizon=4, interval_length=0.5))
    submission = {"team_name": "t", "first_stage_predictions": [{"a" * 16: trajectory}], "second_stage_predictions": [{}]}
    loaded = loads_pickle(pickle.dumps(submission), SUBMISSION_CLASSES)
    poses = loaded["first_stage_predictions"][0]["a" * 16].poses
    assert poses.shape == (8, 3) and poses.dtype == np.float32
    with pytest.raises(UnsafePickleError, match="Trajectory"):
        loads_pickle(pickle.dumps(submission), DATA_CLASSES)


def test_world_records_with_shapely_polygons_load():
    from shapely.geometry import Polygon

    record = {"network": {"lanes": {1: {"polygon": Polygon([(0, 0), (1, 0), (1, 1)])}}}}
    loaded = loads_pickle(dump_portable_pickle(record), WORLD_RECORD_CLASSES)
    assert loaded["network"]["lanes"][1]["polygon"].equals(record["network"]["lanes"][1]["polygon"])


def test_truncated_and_non_pickle_files_are_errors_that_name_the_file(tmp_path):
    path = tmp_path / "half.pkl"
    whole = pickle.dumps([{"a": np.arange(100.0)}])
    path.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(UnreadablePickleError, match=re.escape(str(path))) as caught:
        load_pickle(path)
    assert "truncated" in str(caught.value.__cause__) or isinstance(caught.value.__cause__, EOFError)
    path.write_bytes(b"\xff\xd8\xff\xe0 a JPEG, not a pickle")
    with pytest.raises(UnreadablePickleError, match=re.escape(str(path))):
        load_pickle(path)
    with pytest.raises(UnreadablePickleError, match="obs_pipe"):
        loads_pickle(b"", source="obs_pipe")


def unpickling_calls(source: str, filename: str = "<snippet>") -> list:
    """(line, what) of every way ``source`` could unpickle: ``pickle.load``/``loads``/``Unpickler``,
    ``from pickle import ...``, and the modules ``_pickle``, ``dill``, ``cloudpickle``."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in ("pickle", "_pickle") \
                and node.attr in ("load", "loads", "Unpickler"):
            found.append((node.lineno, f"{node.value.id}.{node.attr}"))
        elif isinstance(node, ast.ImportFrom) and node.module in ("pickle", "_pickle", "dill", "cloudpickle"):
            found.append((node.lineno, f"from {node.module} import"))
        elif isinstance(node, ast.Import) and any(a.name in ("_pickle", "dill", "cloudpickle") for a in node.names):
            found.append((node.lineno, "import " + ", ".join(a.name for a in node.names)))
    return found


def test_no_module_of_the_package_unpickles_outside_the_restricted_unpickler():
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for line, what in unpickling_calls(path.read_text(), str(path)):
            offenders.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {what}")
    # the one allowed use: the restricted unpickler's base class
    assert offenders == [f"navsim_wajepa/fileio.py:{_restricted_unpickler_line()}: pickle.Unpickler"]


def _restricted_unpickler_line() -> int:
    lines = (PACKAGE / "fileio.py").read_text().splitlines()
    return next(i for i, line in enumerate(lines, 1) if line.startswith("class RestrictedUnpickler(pickle.Unpickler)"))


def test_the_search_for_unpickling_catches_each_way_to_unpickle():
    # the check above is not vacuous: it flags what it is meant to flag, and not dumps
    snippet = "import pickle\nimport dill\nfrom pickle import loads\na = pickle.load(f)\nb = pickle.loads(d)\nc = pickle.dumps(x)\n"
    assert [what for _, what in unpickling_calls(snippet)] == [
        "import dill", "from pickle import", "pickle.load", "pickle.loads"]
    assert unpickling_calls('"""pickle.load in a docstring"""\n# pickle.load(f) in a comment\n') == []
