"""Fault-injection table: a malicious pickle at every load site of the package.

Each row puts a pickle whose ``__reduce__`` runs ``touch <marker>`` where one reader of the
package reads, then runs that reader. Every row must refuse it with an error that names the file
(or pipe) and the function the pickle named, and the marker must never be created."""

from __future__ import annotations

import gzip
import os
import pickle
import threading
from pathlib import Path
from typing import Callable, Tuple

import numpy as np
import pytest
from _malicious_pickle import REFUSED, RunsACommand
from _openscene_fixture import write_openscene_tree  # tests/ is on the path through tests/conftest.py

from navsim_wajepa.fileio import UnsafePickleError


def _evil(marker: Path, wrapped=None) -> bytes:
    payload = RunsACommand(marker)
    return pickle.dumps(payload if wrapped is None else wrapped(payload), protocol=pickle.HIGHEST_PROTOCOL)


# Each site: (tmp_path, marker) -> (path named in the error, a call that reads it)


def _openscene_log(tmp, marker):
    from navsim_wajepa.devkit.scene_loading import load_log

    path = tmp / "navsim_logs" / "mini" / "log_evil.pkl"
    path.parent.mkdir(parents=True)
    path.write_bytes(_evil(marker, lambda p: [{"token": "0" * 16, "cams": p}]))
    return path, lambda: load_log(path)


def _scene_loader(tmp, marker):
    from navsim_wajepa.devkit import SceneFilter
    from navsim_wajepa.devkit.scene_loading import OpenSceneLogs

    write_openscene_tree(tmp, num_frames={"log_a": 14}, image_size=(8, 16))
    path = tmp / "navsim_logs" / "mini" / "log_b.pkl"
    path.write_bytes(_evil(marker, lambda p: [p]))
    return path, lambda: OpenSceneLogs(tmp / "navsim_logs" / "mini", tmp / "sensor_blobs" / "mini", SceneFilter())


def _stage1_clips(tmp, marker):
    from navsim_wajepa.data.clips import ClipIndex

    path = tmp / "navsim_logs" / "mini" / "log_evil.pkl"
    path.parent.mkdir(parents=True)
    path.write_bytes(_evil(marker, lambda p: [p]))
    return path, lambda: ClipIndex(tmp / "navsim_logs" / "mini", tmp / "sensor_blobs" / "mini")


def _action_stats_cli(tmp, marker):
    # the reproduction: `wajepa action-stats --logs DIR` ran the payload, then failed
    from navsim_wajepa.cli import main

    path = tmp / "logs" / "log_evil.pkl"
    path.parent.mkdir()
    path.write_bytes(_evil(marker, lambda p: [p]))

    def run():
        assert main(["action-stats", "--logs", str(path.parent)]) == 1
        raise RuntimeError("reported on stderr")  # the CLI reports the refusal (checked below) and exits 1

    return path, run


def _feature_cache(tmp, marker):
    from navsim_wajepa.devkit.training import load_feature_target_from_pickle

    path = tmp / "cache" / "log" / "token" / "wa_jepa_feature.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wb") as f:
        f.write(_evil(marker, lambda p: {"camera": p}))
    return path, lambda: load_feature_target_from_pickle(path)


def _world_record(tmp, marker):
    from navsim_wajepa.world.logs import load_world_geometry

    path = tmp / "synthetic_world" / "mini" / "log_evil.pkl"
    path.parent.mkdir(parents=True)
    path.write_bytes(_evil(marker, lambda p: {"drivable_area_wkb": p}))
    return path, lambda: load_world_geometry(tmp, "mini", "log_evil")


def _world_other_split_record(tmp, marker):
    pytest.importorskip("geopandas")  # the other splits' records are read to rebuild the maps
    from navsim_wajepa.world.write import write_world

    path = tmp / "synthetic_world" / "other" / "log_evil.pkl"
    path.parent.mkdir(parents=True)
    path.write_bytes(_evil(marker, lambda p: {"network": p}))
    return path, lambda: write_world(tmp, split="mini", num_logs=1, num_frames=14, image_size=(32, 18), maps=True,
                                     write_lidar=False)


def _partial_sampling(tmp, marker):
    from navsim_wajepa.scoring.sampling import load_partial

    path = tmp / "partial.pkl"
    path.write_bytes(_evil(marker, lambda p: {"seeds": [0], "poses": p}))
    return path, lambda: load_partial(path, [0], ["a" * 16])


def _submission(tmp, marker):
    from navsim_wajepa.scoring.submission import read_submission

    path = tmp / "submission.pkl"
    path.write_bytes(_evil(marker, lambda p: {"team_name": p}))
    return path, lambda: read_submission(path)


def _fake_hugsim_plan(tmp, marker):
    from navsim_wajepa.closed_loop.fake_hugsim import FakeHugsim

    episode = tmp / "episode"
    sim = FakeHugsim(episode)

    def client():  # reads one observation, answers a malicious plan
        with open(episode / "obs_pipe", "rb") as handle:
            handle.read()
        with open(episode / "plan_pipe", "wb") as handle:
            handle.write(_evil(marker))

    def run():
        thread = threading.Thread(target=client, daemon=True)
        thread.start()
        try:
            sim.exchange()
        finally:
            thread.join(timeout=30)

    return episode / "plan_pipe", run


SITES: Tuple[Tuple[str, Callable], ...] = (
    ("devkit.scene_loading.load_log", _openscene_log),
    ("devkit.scene_loading.OpenSceneLogs (the stand-in SceneLoader, the study)", _scene_loader),
    ("data.clips.ClipIndex (Stage 1)", _stage1_clips),
    ("wajepa action-stats --logs", _action_stats_cli),
    ("devkit.training feature cache", _feature_cache),
    ("world.logs.load_world_geometry", _world_record),
    ("world.write: the other splits' records", _world_other_split_record),
    ("scoring.sampling.load_partial", _partial_sampling),
    ("scoring.submission.read_submission", _submission),
    ("closed_loop.fake_hugsim: the client's plan", _fake_hugsim_plan),
)


@pytest.mark.parametrize("make_site", [site for _, site in SITES], ids=[name for name, _ in SITES])
def test_a_malicious_pickle_is_refused_naming_the_file_and_the_marker_is_never_created(tmp_path, make_site, capsys):
    marker = tmp_path / "marker"
    (tmp_path / "data").mkdir()
    path, read = make_site(tmp_path / "data", marker)
    with pytest.raises(Exception) as caught:
        read()
    assert not marker.exists(), "the pickle's command ran"
    message = str(caught.value) + capsys.readouterr().err
    assert str(path) in message and REFUSED in message, message
    chain = [caught.value, caught.value.__cause__]
    assert any(isinstance(error, UnsafePickleError) for error in chain) or "refused to unpickle" in message


def test_the_hugsim_client_answers_a_malicious_observation_with_none_logs_it_and_keeps_serving(tmp_path):
    from navsim_wajepa.closed_loop.hugsim import serve

    class Planner:
        seed = 0

        def reset(self):
            pass

        def step(self, obs, info):
            return np.zeros((8, 2)) + info["step"]

    marker = tmp_path / "marker"
    episode = tmp_path / "episode"
    episode.mkdir()
    for name in ("obs_pipe", "plan_pipe"):
        os.mkfifo(episode / name)
    served = []
    thread = threading.Thread(target=lambda: served.append(serve(Planner(), episode)), daemon=True)
    thread.start()

    def exchange(message: bytes):
        with open(episode / "obs_pipe", "wb") as handle:
            handle.write(message)
        with open(episode / "plan_pipe", "rb") as handle:
            return pickle.loads(handle.read())  # the test plays the simulator; its own message

    assert exchange(_evil(marker, lambda p: ({"rgb": p}, {}))) is None
    plan = exchange(pickle.dumps(({"rgb": {}}, {"step": 1.0})))
    with open(episode / "obs_pipe", "wb") as handle:
        handle.write(pickle.dumps("Done"))
    thread.join(timeout=30)
    assert not marker.exists()
    assert plan.shape == (8, 2) and (plan == 1.0).all()
    assert served == [2]
    log = (episode / "wajepa_client_errors.log").read_text()
    assert "could not unpickle the observation" in log and REFUSED in log and "obs_pipe (message 0)" in log


# A truncated file and a file of the wrong kind at each file-reading site: an error naming the file.
# Each row: (name, file name, a well-formed payload of the site's kind, a payload of another kind, reader)


def _read_log(path):
    from navsim_wajepa.devkit.scene_loading import load_log

    return load_log(path)


def _read_cache(path):
    from navsim_wajepa.devkit.training import load_feature_target_from_pickle

    return load_feature_target_from_pickle(path)


def _read_world_record(path):
    from navsim_wajepa.world.logs import load_world_geometry

    return load_world_geometry(path.parents[2], path.parent.name, path.stem)


def _read_partial(path):
    from navsim_wajepa.scoring.sampling import load_partial

    return load_partial(path, [0], ["a" * 16])


def _read_submission(path):
    from navsim_wajepa.scoring.submission import read_submission

    return read_submission(path)


BAD_FILES = (
    ("OpenScene log", "navsim_logs/mini/log.pkl", [{"token": "a" * 16, "x": np.zeros(40)}], {"a": 1}, _read_log),
    ("feature cache", "cache/log/tok/feature.gz", {"x": np.zeros(40)}, [1, 2], _read_cache),
    ("world record", "synthetic_world/mini/log.pkl", {"drivable_area_wkb": b"x" * 40}, [1], _read_world_record),
    ("partial sampling", "partial.pkl", {"seeds": [0], "poses": {"a" * 16: np.zeros((1, 8, 3))}}, [0], _read_partial),
    ("submission", "submission.pkl", {"team_name": "t", "first_stage_predictions": [{"a": np.zeros(40)}]}, [0],
     _read_submission),
)


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gz":
        with gzip.open(path, "wb") as f:
            f.write(data)
    else:
        path.write_bytes(data)


@pytest.mark.parametrize("name, relative, good, wrong, read", BAD_FILES, ids=[row[0] for row in BAD_FILES])
def test_a_truncated_file_and_a_file_of_the_wrong_kind_are_each_named(tmp_path, name, relative, good, wrong, read):
    path = tmp_path / relative
    whole = pickle.dumps(good)
    _write(path, whole[: len(whole) // 2])
    with pytest.raises(Exception) as truncated:
        read(path)
    assert str(path) in str(truncated.value), truncated.value
    _write(path, pickle.dumps(wrong))
    with pytest.raises(Exception) as wrong_kind:
        read(path)
    assert str(path) in str(wrong_kind.value), wrong_kind.value
    assert not isinstance(wrong_kind.value, (KeyError, AttributeError, TypeError))  # a named error, not a crash


PARTIAL_ROWS = {  # (seeds, poses by token, what the error names); the file is read for exactly these seeds
    "poses for fewer seeds than 'seeds' lists": ([0, 1], {"a" * 16: np.zeros((1, 8, 3))},
                                                  "has shape (1, 8, 3), but 'seeds' lists 2"),
    "poses without a seed axis": ([0], {"a" * 16: np.zeros((8, 3))}, "has shape (8, 3), but 'seeds' lists 1"),
    "two tokens of different horizons": ([0], {"a" * 16: np.zeros((1, 8, 3)), "b" * 16: np.zeros((1, 6, 3))},
                                         f"of token {'a' * 16!r} has shape (1, 8, 3) but of token {'b' * 16!r} (1, 6, 3)"),
}


@pytest.mark.parametrize("case", sorted(PARTIAL_ROWS))
def test_a_partial_sampling_file_whose_poses_contradict_its_seeds_is_named(case, tmp_path):
    from navsim_wajepa.scoring.errors import ScoringError
    from navsim_wajepa.scoring.sampling import load_partial

    seeds, poses, message = PARTIAL_ROWS[case]
    path = tmp_path / "partial.pkl"
    path.write_bytes(pickle.dumps({"seeds": seeds, "poses": poses}))
    with pytest.raises(ScoringError) as error:
        load_partial(path, seeds, list(poses))
    assert message in str(error.value) and str(path) in str(error.value)
    path.write_bytes(pickle.dumps({"seeds": seeds, "poses": {t: np.zeros((len(seeds), 8, 3)) for t in poses}}))
    assert set(load_partial(path, seeds, list(poses))) == set(poses)  # the same file, agreeing, is read


def _trajectory(num_poses: int, rows: int):
    from navsim_wajepa.devkit import Trajectory, TrajectorySampling

    trajectory = Trajectory(np.zeros((num_poses, 3), dtype=np.float32), TrajectorySampling(num_poses=num_poses,
                                                                                            interval_length=0.5))
    trajectory.poses = np.zeros((rows, 3), dtype=np.float32)  # as a pickle restores it: no __post_init__
    return trajectory


SUBMISSION_ROWS = {  # (first stage, second stage, what the error names)
    "poses that contradict their trajectory_sampling": ({"a" * 16: _trajectory(8, 6)}, {},
                                                        "has 6 poses but its trajectory_sampling says num_poses=8"),
    "a token in both stages": ({"a" * 16: _trajectory(8, 8)}, {"a" * 16: _trajectory(8, 8)},
                               "are in both 'first_stage_predictions' and 'second_stage_predictions'"),
}


@pytest.mark.parametrize("case", sorted(SUBMISSION_ROWS))
def test_a_submission_that_contradicts_itself_is_named(case, tmp_path):
    from navsim_wajepa.scoring.errors import ScoringError
    from navsim_wajepa.scoring.submission import build_submission, read_submission

    first, second, message = SUBMISSION_ROWS[case]
    path = tmp_path / "submission.pkl"
    path.write_bytes(pickle.dumps(build_submission(first, second)))
    with pytest.raises(ScoringError) as error:
        read_submission(path)
    assert message in str(error.value) and str(path) in str(error.value)
