"""Every reader against Hypothesis-generated corruptions of a valid file: truncation, NaN, values out
of range, wrong types and duplicated rows or keys. The claim, for each reader: it either returns
a value that passes its own checks, or raises its named error (a ``ValueError``) whose message
names the file; never another exception, never a NaN or out-of-range value passed on."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hypothesis import given
from hypothesis import strategies as st
from test_stats import write_one_stage_csv

from navsim_wajepa.closed_loop.hugsim_stats import METRICS, HugsimStatsError, read_episodes
from navsim_wajepa.data.cameras import load_camera_image
from navsim_wajepa.devkit.scene_loading import OpenSceneError, load_log
from navsim_wajepa.fileio import (
    AllowedClassMissingError,
    CameraImageError,
    UnreadablePickleError,
    UnsafePickleError,
    encode_jpeg,
    write_portable_pickle,
)
from navsim_wajepa.model.checkpoint import CheckpointError, load_lightning_state
from navsim_wajepa.scoring.score_csv import ScoreCSVError, read_score_csv

BAD_VALUES = st.one_of(st.just(float("nan")), st.just(float("inf")), st.floats(-10, 10), st.text(max_size=4),
                       st.none(), st.booleans(), st.lists(st.integers(), max_size=2))


def _truncate(data: bytes, fraction: float) -> bytes:
    return data[: int(len(data) * fraction)]


# ------------------------------------------------------------------------------ score CSVs


def _valid_csv() -> str:
    with tempfile.TemporaryDirectory() as folder:
        return write_one_stage_csv(Path(folder) / "s.csv", 0.5, seed=3).read_text()


VALID_CSV = _valid_csv()
CSV_CORRUPTIONS = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 0.99)),
    st.tuples(st.just("cell"), st.integers(0, 40), st.sampled_from(["nan", "7.5", "-1", "abc", "", "inf"])),
    st.tuples(st.just("duplicate-row"), st.integers(1, 3)),
)


def _corrupt_csv(text: str, corruption) -> str:
    lines = text.splitlines(keepends=True)
    if corruption[0] == "truncate":
        return text[: int(len(text) * corruption[1])]
    if corruption[0] == "duplicate-row":
        return "".join(lines[: corruption[1] + 1] + [lines[corruption[1]]] + lines[corruption[1] + 1:])
    _, position, value = corruption
    cells = [line.rstrip("\n").split(",") for line in lines]
    row = 1 + position % (len(cells) - 1)
    column = 3 + position % (len(cells[row]) - 3)  # a metric column (after index, token, valid)
    cells[row][column] = value
    return "".join(",".join(c) + "\n" for c in cells)


@given(CSV_CORRUPTIONS)
def test_a_corrupted_score_csv_is_read_correctly_or_named(tmp_path, corruption):
    path = tmp_path / "seed.csv"
    path.write_text(_corrupt_csv(VALID_CSV, corruption))
    try:
        parsed = read_score_csv(str(path))
    except ScoreCSVError as error:
        assert str(path) in str(error)
        return
    # a value outside [0, 1] or not a number in any metric cell, or a scenario row given twice, is refused
    assert not (corruption[0] == "cell" and corruption[2] in ("7.5", "-1", "abc", "inf")), corruption
    assert not (corruption[0] == "duplicate-row" and corruption[1] <= 3), corruption
    assert all(math.isfinite(v) and 0 <= v <= 1 for v in parsed.values.values())
    assert len(parsed.tokens) == 3


# ------------------------------------------------------------------------------ HUGSIM eval.json and scenario YAMLs


def _hugsim_tree(root: Path, eval_text: str, yaml_text: str):
    (root / "scenarios" / "waymo").mkdir(parents=True, exist_ok=True)
    (root / "scenarios" / "waymo" / "s-easy-00.yaml").write_text(yaml_text)
    episode = root / "out" / "waymo_wajepa" / "s_easy_00"
    episode.mkdir(parents=True, exist_ok=True)
    (episode / "eval.json").write_text(eval_text)
    return root / "out", root / "scenarios"


VALID_EVAL = {**{m: 0.5 for m in METRICS}, "rc": 1.0}  # hdscore = pdms * rc, as HUGSIM writes it
VALID_YAML = yaml.safe_dump({"scene_name": "s", "mode": "easy_00"})


@given(st.sampled_from(METRICS), BAD_VALUES, st.booleans(), st.floats(0, 1))
def test_a_corrupted_eval_json_is_read_correctly_or_named(tmp_path, metric, value, duplicate_key, cut):
    text = json.dumps({**VALID_EVAL, metric: value})
    if duplicate_key:  # a second, contradicting copy of the key (json keeps the last)
        text = text[:-1] + f', "{metric}": 0.25}}'
    elif cut < 0.5:
        text = _truncate(text.encode(), cut).decode()
    results, scenarios = _hugsim_tree(tmp_path, text, VALID_YAML)
    try:
        episodes = read_episodes(results, scenarios)
    except HugsimStatsError as error:
        assert "eval.json" in str(error)
        return
    assert all(math.isfinite(v) and 0 <= v <= 1 for v in episodes[0].scores.values())


@given(st.sampled_from(["scene_name", "mode"]), BAD_VALUES, st.floats(0, 1))
def test_a_corrupted_scenario_yaml_is_read_or_named(tmp_path, key, value, cut):
    text = yaml.safe_dump({"scene_name": "s", "mode": "easy_00", key: value})
    if cut < 0.3:
        text = text[: int(len(text) * cut)]
    results, scenarios = _hugsim_tree(tmp_path, json.dumps(VALID_EVAL), text)
    try:
        read_episodes(results, scenarios)
    except HugsimStatsError as error:
        assert ".yaml" in str(error) or "eval.json" in str(error) or "results folder" in str(error)


# ------------------------------------------------------------------------------ OpenScene pickles, JPEGs, checkpoints


def _bytes_of(writer) -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "file"
        writer(path)
        return path.read_bytes()


VALID_LOG = _bytes_of(lambda p: write_portable_pickle(p, [{"token": "a", "timestamp": 1, "ego2global": np.eye(4)}]))
VALID_JPEG = encode_jpeg(np.full((36, 64, 3), 120, np.uint8))
VALID_CKPT = _bytes_of(lambda p: torch.save({"state_dict": {"model.w": torch.ones(3)}}, p))
BYTE_CORRUPTIONS = st.one_of(st.tuples(st.just("truncate"), st.floats(0, 0.99)),
                             st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(1, 255)))


def _corrupt_bytes(data: bytes, corruption) -> bytes:
    if corruption[0] == "truncate":
        return _truncate(data, corruption[1])
    position = corruption[1] % len(data)
    return data[:position] + bytes([data[position] ^ corruption[2]]) + data[position + 1:]


@pytest.mark.parametrize("kind", ["log", "jpeg", "checkpoint"])
@given(corruption=BYTE_CORRUPTIONS)
def test_a_corrupted_binary_file_is_read_or_named(tmp_path, kind, corruption):
    valid, read, error_type = {
        # a flipped byte may turn a numpy name into one off the allow-list: refused by the unpickler, file named
        "log": (VALID_LOG, load_log, (OpenSceneError, UnsafePickleError, UnreadablePickleError, AllowedClassMissingError)),
        "jpeg": (VALID_JPEG, lambda p: load_camera_image(p, (32, 64)), CameraImageError),
        "checkpoint": (VALID_CKPT, lambda p: load_lightning_state(str(p), "model."), CheckpointError),
    }[kind]
    path = tmp_path / f"corrupt.{kind}"
    path.write_bytes(_corrupt_bytes(valid, corruption))
    try:
        read(path)
    except error_type as error:
        assert str(path) in str(error)


def test_an_odd_sized_frame_in_a_camera_stream_is_named_in_a_warning(tmp_path):
    stream = tmp_path / "log" / "CAM_F0"
    stream.mkdir(parents=True)
    for k, (h, w) in enumerate([(216, 384), (216, 384), (200, 300)]):
        (stream / f"{k}.jpg").write_bytes(encode_jpeg(np.full((h, w, 3), 100, np.uint8)))
    load_camera_image(stream / "0.jpg", (32, 64))
    load_camera_image(stream / "1.jpg", (32, 64))
    with pytest.warns(UserWarning, match=r"2\.jpg is 300x200, the other frames of .*CAM_F0 are 384x216"):
        assert load_camera_image(stream / "2.jpg", (32, 64)).shape == (3, 32, 64)


def test_an_odd_sized_hugsim_camera_is_named_in_a_warning():
    from navsim_wajepa.closed_loop.hugsim import _camera_image

    with pytest.warns(UserWarning, match="HUGSIM camera CAM_FRONT is 100x100, not HUGSIM's 800x450"):
        _camera_image({"rgb": {"CAM_FRONT": np.zeros((100, 100, 3), np.uint8)}}, "CAM_FRONT")
