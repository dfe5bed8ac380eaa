"""The synthetic OpenScene-format world: frame dicts, sensors, determinism, atomic writes, two-stage data."""

from __future__ import annotations

import pickle
import pickletools
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from navsim_wajepa.cli import main as main_cli
from navsim_wajepa.fileio import dump_portable_pickle
from navsim_wajepa.world import (
    NUPLAN_MAP_LOCATIONS,
    OPENSCENE_CAMERA_NAMES,
    load_world_geometry,
    make_world_cli,
    write_world,
)
from navsim_wajepa.world import logs as world_logs
from navsim_wajepa.world import two_stage as world_two_stage
from navsim_wajepa.world import write as world_write
from navsim_wajepa.world.render import camera_rig, decode_pcd
from navsim_wajepa.world.traffic import STEPS_PER_FRAME

FRAME_KEYS = {
    "token", "frame_idx", "timestamp", "log_name", "log_token", "scene_name", "scene_token", "map_location",
    "roadblock_ids", "vehicle_name", "can_bus", "lidar_path", "lidar2ego_translation", "lidar2ego_rotation",
    "ego2global_translation", "ego2global_rotation", "ego2global", "lidar2ego", "lidar2global", "ego_dynamic_state",
    "traffic_lights", "driving_command", "cams", "sample_prev", "sample_next", "anns",
}
CAMERA_KEYS = {"data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic", "distortion"}
ANN_KEYS = {"gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens"}
IMAGE_SIZE = (96, 54)


def _yaw(quat) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _pickle_globals(data: bytes):
    """'module.name' of every GLOBAL / STACK_GLOBAL opcode of a pickle byte stream."""
    names, strings, memo = [], [], {}
    for op, arg, _ in pickletools.genops(data):
        if op.name == "GLOBAL":
            names.append(arg.replace(" ", "."))
        elif op.name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"):
            strings.append(arg)
        elif op.name == "MEMOIZE":
            memo[len(memo)] = strings[-1] if strings else None
        elif op.name in ("BINPUT", "LONG_BINPUT", "PUT"):
            memo[int(arg)] = strings[-1] if strings else None
        elif op.name in ("BINGET", "LONG_BINGET", "GET"):
            strings.append(memo.get(int(arg)))
        elif op.name == "STACK_GLOBAL":
            names.append(f"{strings[-2]}.{strings[-1]}")
    return names


def _assert_numpy1_loadable(data: bytes, where) -> None:
    names = _pickle_globals(data)
    assert names, where
    private = [n for n in names if n.startswith(("numpy._core", "numpy.core"))]
    assert not private, f"{where}: {private}"
    assert b"numpy._core" not in data and b"numpy.core" not in data, where


def _load_logs(info):
    return {name: pickle.load(open(info.logs_dir / f"{name}.pkl", "rb")) for name in info.log_names}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("world") / "openscene"
    info = write_world(out, split="mini", num_logs=2, num_frames=24, seed=0, image_size=IMAGE_SIZE, maps=False, two_stage=True,
                       two_stage_scenes_per_log=1)
    return info, _load_logs(info)


def test_frame_dicts_have_every_key_navsim_reads_with_all_eight_cameras(world):
    info, logs = world
    assert sorted(logs) == sorted(info.log_names) and len(logs) == 2
    for name, frames in logs.items():
        assert len(frames) == 24
        for k, f in enumerate(frames):
            assert FRAME_KEYS <= set(f), FRAME_KEYS - set(f)
            assert len(f["token"]) == 16 and int(f["token"], 16) >= 0
            assert f["frame_idx"] == k and f["log_name"] == name
            assert f["map_location"] in NUPLAN_MAP_LOCATIONS
            assert f["roadblock_ids"] and all(isinstance(r, str) for r in f["roadblock_ids"])
            assert isinstance(f["lidar_path"], str)
            assert list(f["cams"]) == list(OPENSCENE_CAMERA_NAMES) and len(f["cams"]) == 8
            for cam, entry in f["cams"].items():
                assert set(entry) == CAMERA_KEYS
                assert entry["data_path"] == f"{name}/{cam}/{f['token']}.jpg"
                assert np.asarray(entry["cam_intrinsic"]).shape == (3, 3)
                assert np.allclose(np.asarray(entry["sensor2lidar_rotation"]) @ np.asarray(entry["sensor2lidar_rotation"]).T, np.eye(3))
            assert set(f["anns"]) == ANN_KEYS
            n = len(f["anns"]["gt_boxes"])
            assert f["anns"]["gt_boxes"].shape == (n, 7) and f["anns"]["gt_velocity_3d"].shape == (n, 3)
            assert len(f["anns"]["gt_names"]) == len(f["anns"]["instance_tokens"]) == len(f["anns"]["track_tokens"]) == n
            assert f["sample_prev"] == (frames[k - 1]["token"] if k else None)
            assert f["sample_next"] == (frames[k + 1]["token"] if k + 1 < len(frames) else None)
        stamps = np.array([f["timestamp"] for f in frames])
        assert np.all(np.diff(stamps) == 500_000)  # 2 Hz in microseconds
        assert len({f["token"] for f in frames}) == len(frames)


def test_sensor_files_exist_with_the_recorded_image_size_and_a_readable_point_cloud(world):
    info, logs = world
    frame = logs[info.log_names[0]][5]
    for entry in frame["cams"].values():
        img = np.asarray(Image.open(info.sensor_dir / entry["data_path"]))
        assert img.shape == (IMAGE_SIZE[1], IMAGE_SIZE[0], 3) and img.dtype == np.uint8
        k = np.asarray(entry["cam_intrinsic"])
        assert 0 < k[0, 2] < IMAGE_SIZE[0] and 0 < k[1, 2] < IMAGE_SIZE[1]
    points = decode_pcd((info.sensor_dir / frame["lidar_path"]).read_bytes())
    assert points.shape[0] == 6 and points.shape[1] > 100
    assert np.all(np.linalg.norm(points[:3], axis=0) < 71.0)


def test_driving_command_is_one_hot_over_left_forward_right_unknown(world):
    _, logs = world
    for frames in logs.values():
        for f in frames:
            cmd = np.asarray(f["driving_command"])
            assert cmd.shape == (4,) and cmd.dtype.kind == "i" and cmd.sum() == 1 and cmd[3] == 0


def test_driving_command_announces_the_turn_of_the_route_ahead():
    world = world_logs.build_log_world("mini", 0, 0, 60)
    path = world.ego.path
    turns = [(k, world.net.lanes[f].maneuver) for k, f in enumerate(path.lane_fids) if world.net.lanes[f].maneuver in ("left", "right")]
    assert turns, "expected the route of this log to contain a turn"
    k, maneuver = turns[0]
    just_before = path.lane_start[k] - 5.0
    cmd = world_logs.driving_command(world.net, path, just_before)
    assert cmd[0 if maneuver == "left" else 2] == 1
    far_before = path.lane_start[k] - 200.0
    if far_before > 0 and not any(path.lane_start[j] - far_before < 40 and path.lane_end[j] > far_before for j, _ in turns):
        assert world_logs.driving_command(world.net, path, far_before)[1] == 1


def test_poses_velocities_and_transforms_are_consistent(world):
    _, logs = world
    for frames in logs.values():
        for a, b in zip(frames[:-1], frames[1:]):
            ya, yb = _yaw(a["ego2global_rotation"]), _yaw(b["ego2global_rotation"])
            # global displacement over 0.5 s, expressed in frame a's ego frame
            d = np.asarray(b["ego2global_translation"][:2]) - np.asarray(a["ego2global_translation"][:2])
            local = np.array([d[0] * np.cos(ya) + d[1] * np.sin(ya), -d[0] * np.sin(ya) + d[1] * np.cos(ya)])
            va, vb = a["ego_dynamic_state"][0], b["ego_dynamic_state"][0]
            assert abs(local[0] - 0.5 * (va + vb) * 0.5) < 0.15 + 0.05 * abs(va)
            assert abs(local[1]) < 0.6
            assert abs(a["ego_dynamic_state"][1]) < 1e-9  # rear axle moves along the heading
            dv = (vb - va) / 0.5
            assert abs(dv - 0.5 * (a["ego_dynamic_state"][2] + b["ego_dynamic_state"][2])) < 0.6
            if va > 1.0 and vb > 1.0:
                yaw_rate = float(np.angle(np.exp(1j * (yb - ya)))) / 0.5
                assert abs(yaw_rate - 0.5 * (a["ego_dynamic_state"][3] / va + b["ego_dynamic_state"][3] / vb)) < 0.12
        for f in frames:
            e2g = np.asarray(f["ego2global"])
            assert np.allclose(e2g[:3, 3], f["ego2global_translation"])
            assert np.isclose(np.arctan2(e2g[1, 0], e2g[0, 0]), _yaw(f["ego2global_rotation"]))
            assert np.allclose(np.asarray(f["lidar2global"]), e2g @ np.asarray(f["lidar2ego"]))


def test_annotated_boxes_move_consistently_with_their_velocities_in_the_ego_frame(world):
    _, logs = world
    checked = 0
    for frames in logs.values():
        for a, b in zip(frames[:-1], frames[1:]):
            def to_global(f, i):
                yaw = _yaw(f["ego2global_rotation"])
                x, y = f["anns"]["gt_boxes"][i, :2]
                vx, vy = f["anns"]["gt_velocity_3d"][i, :2]
                c, s = np.cos(yaw), np.sin(yaw)
                t = np.asarray(f["ego2global_translation"][:2])
                return t + np.array([c * x - s * y, s * x + c * y]), np.array([c * vx - s * vy, s * vx + c * vy])
            index_b = {tok: i for i, tok in enumerate(b["anns"]["track_tokens"])}
            for i, tok in enumerate(a["anns"]["track_tokens"]):
                if tok not in index_b:
                    continue
                pa, va = to_global(a, i)
                pb, vb = to_global(b, index_b[tok])
                assert np.linalg.norm((pb - pa) - 0.25 * (va + vb)) < 0.5 + 0.1 * np.linalg.norm(va)
                checked += 1
    assert checked > 50


def test_same_seed_writes_identical_worlds_and_another_seed_differs(tmp_path):
    kwargs = dict(split="mini", num_logs=1, num_frames=14, image_size=(48, 27), maps=False, write_lidar=False)
    a = write_world(tmp_path / "a", seed=3, **kwargs)
    b = write_world(tmp_path / "b", seed=3, **kwargs)
    c = write_world(tmp_path / "c", seed=4, **kwargs)
    log_a = (a.logs_dir / f"{a.log_names[0]}.pkl").read_bytes()
    assert log_a == (b.logs_dir / f"{b.log_names[0]}.pkl").read_bytes()
    jpgs_a = sorted(p.relative_to(a.sensor_dir) for p in a.sensor_dir.rglob("*.jpg"))
    assert jpgs_a == sorted(p.relative_to(b.sensor_dir) for p in b.sensor_dir.rglob("*.jpg")) and len(jpgs_a) == 14 * 8
    assert all((a.sensor_dir / p).read_bytes() == (b.sensor_dir / p).read_bytes() for p in jpgs_a[::9])
    frames_a = pickle.loads(log_a)
    frames_c = pickle.load(open(c.logs_dir / f"{c.log_names[0]}.pkl", "rb"))
    track_a = np.array([f["ego2global_translation"][:2] - frames_a[0]["ego2global_translation"][:2] for f in frames_a])
    track_c = np.array([f["ego2global_translation"][:2] - frames_c[0]["ego2global_translation"][:2] for f in frames_c])
    assert not np.allclose(track_a, track_c, atol=0.5)
    assert {f["token"] for f in frames_a}.isdisjoint({f["token"] for f in frames_c})


def _find_log_with_a_stop(max_seeds: int = 6):
    for seed in range(max_seeds):
        for idx in range(3):
            world = world_logs.build_log_world("mini", idx, seed, 40)
            v = world.ego.v[:: STEPS_PER_FRAME]
            if ((v[:-1] < 0.01) & (v[1:] < 0.01)).any() and ((v[:-1] > 3.0) & (v[1:] > 3.0)).any():
                return world
    raise AssertionError("no log with both a stop and driving found")


def test_front_camera_changes_while_driving_and_is_still_while_stopped(tmp_path):
    world = _find_log_with_a_stop()
    rig = camera_rig((64, 36))
    renderer = world_logs.make_renderer(world, rig)
    frames = world_logs.render_log(world, renderer, tmp_path, write_lidar=False, quality=95)
    images = [np.asarray(Image.open(tmp_path / f["cams"]["CAM_F0"]["data_path"])).astype(np.float64) for f in frames]
    speed = np.array([f["ego_dynamic_state"][0] for f in frames])
    diff = np.array([np.abs(b - a).mean() for a, b in zip(images[:-1], images[1:])])
    moving = (speed[:-1] > 3.0) & (speed[1:] > 3.0)
    stopped = (speed[:-1] < 0.01) & (speed[1:] < 0.01)
    assert moving.any() and stopped.any()
    assert diff[moving].min() > 2.0
    assert diff[stopped].max() < 0.5


def test_interrupted_generation_leaves_nothing_half_written(tmp_path, monkeypatch):
    out = tmp_path / "out"
    kwargs = dict(split="mini", num_logs=2, num_frames=14, image_size=(32, 18), maps=False, write_lidar=False)
    real = world_write.render_log
    calls = []

    def failing(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("simulated interruption")
        return real(*args, **kw)

    monkeypatch.setattr(world_write, "render_log", failing)
    with pytest.raises(KeyboardInterrupt):
        write_world(out, **kwargs)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary sibling left behind
    # an existing world survives a failed regeneration unchanged
    monkeypatch.setattr(world_write, "render_log", real)
    info = write_world(out, seed=1, **kwargs)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.suffix == ".pkl"}
    calls.clear()
    monkeypatch.setattr(world_write, "render_log", failing)
    with pytest.raises(KeyboardInterrupt):
        write_world(out, seed=2, overwrite=True, **kwargs)
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.suffix == ".pkl"}
    assert before == after and len(before) == 4
    assert (info.logs_dir / f"{info.log_names[0]}.pkl").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


SMALL_WORLD = dict(num_logs=1, num_frames=14, image_size=(32, 18), maps=False, write_lidar=False)


def test_make_world_refuses_to_replace_data_it_did_not_write_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "openscene"
    real_log = out / "navsim_logs" / "mini" / "real_log.pkl"
    real_maps = out / "maps" / "nuplan-maps-v1.0.json"
    other_split = out / "navsim_logs" / "trainval" / "keep.pkl"
    for path in (real_log, real_maps, other_split):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("precious")
    with pytest.raises(FileExistsError, match="navsim_logs/mini.*overwrite"):
        write_world(out, split="mini", **SMALL_WORLD)
    assert real_log.read_text() == "precious" and not any(p.name.startswith(".openscene") for p in tmp_path.iterdir())
    assert main_cli(["make-world", str(out), "--split", "mini", "--logs", "1", "--frames", "14", "--no-maps"]) == 2
    assert "already holds navsim_logs/mini" in capsys.readouterr().err  # the message, not a traceback
    info = write_world(out, split="mini", overwrite=True, **SMALL_WORLD)
    assert info.replaced == ["navsim_logs/mini"] and not real_log.exists()
    assert real_maps.read_text() == "precious" and other_split.read_text() == "precious"  # maps=False: not touched


def test_make_world_works_without_simplejpeg(tmp_path, monkeypatch):
    from navsim_wajepa import fileio

    monkeypatch.setattr(fileio, "simplejpeg", None)  # a NAVSIM environment without it: PIL writes the JPEGs
    info = write_world(tmp_path / "w", split="mini", **SMALL_WORLD)
    image = next((info.sensor_dir / info.log_names[0] / "CAM_F0").glob("*.jpg"))
    assert Image.open(image).size == SMALL_WORLD["image_size"]


def test_a_second_split_keeps_the_worlds_own_maps_without_overwrite(tmp_path):
    pytest.importorskip("geopandas")
    pytest.importorskip("pyogrio")
    out = tmp_path / "w"
    small = dict(SMALL_WORLD, maps=True)
    write_world(out, split="a", **small)
    info = write_world(out, split="b", **small)  # maps rebuilt for both splits: nothing of value replaced
    assert info.replaced == [] and (out / "maps" / world_write.MAPS_MARKER).is_file()
    with pytest.raises(FileExistsError, match="navsim_logs/a"):
        write_world(out, split="a", **small)


def test_a_commit_cut_short_is_completed_by_the_next_run_and_stale_staging_is_removed(tmp_path, monkeypatch):
    out = tmp_path / "w"
    old = write_world(out, split="mini", seed=1, **SMALL_WORLD)
    old_logs = sorted(p.name for p in old.logs_dir.iterdir())
    real_move, moves = world_write._move, []

    def cut_short(src, dst):
        moves.append(dst)
        if len(moves) == 3:  # old sensors aside, new sensors in, old world record aside: then the interruption
            raise KeyboardInterrupt("Ctrl-C during the final renames")
        real_move(src, dst)

    monkeypatch.setattr(world_write, "_move", cut_short)
    with pytest.raises(KeyboardInterrupt):
        write_world(out, split="mini", seed=2, overwrite=True, **SMALL_WORLD)
    monkeypatch.setattr(world_write, "_move", real_move)
    assert (out / world_write.COMMIT_JOURNAL).is_file()  # the staging folder and its journal survive
    stale = tmp_path / ".w.make-world-999999-abc"  # a kill -9'd run (no such process)
    stale.mkdir()
    done = world_write.recover_interrupted(out)
    assert any("completed the interrupted commit" in line for line in done) and any(str(stale) in line for line in done)
    assert not (out / world_write.COMMIT_JOURNAL).exists() and not stale.exists()
    new_logs = sorted(p.name for p in (out / "navsim_logs" / "mini").iterdir())
    assert new_logs != old_logs  # the new world (seed 2), complete: logs, sensors and records of the same logs
    names = {Path(n).stem for n in new_logs}
    assert {p.name for p in (out / "sensor_blobs" / "mini").iterdir()} == names
    assert {p.stem for p in (out / "synthetic_world" / "mini").glob("*.pkl")} == names


def test_split_configs_are_navsim_scene_filters_over_the_logs(world):
    info, _ = world
    cfg = info.config_dir / "train_test_split"
    split = yaml.safe_load((cfg / f"{info.split_config}.yaml").read_text())
    assert split["data_split"] == "mini" and split["defaults"] == [{"scene_filter": info.split_config}]
    scene_filter = yaml.safe_load((cfg / "scene_filter" / f"{info.split_config}.yaml").read_text())
    assert scene_filter["_target_"] == "navsim.common.dataclasses.SceneFilter"
    assert scene_filter["log_names"] == info.log_names
    assert scene_filter["num_history_frames"] == 4 and scene_filter["num_future_frames"] == 10 and scene_filter["has_route"] is True
    text = info.instructions()
    for var in ("OPENSCENE_DATA_ROOT", "NUPLAN_MAPS_ROOT", "NAVSIM_EXP_ROOT", "run_metric_caching.py", "run_pdm_score.py",
                "hydra.searchpath=[pkg://navsim.planning.script.config.common,file://", "trainer.params.accelerator=cpu"):
        assert var in text


def test_navsim_training_validates_on_the_last_tenth_of_the_logs_and_never_trains_on_them():
    from navsim_wajepa.world.splits import train_val_logs

    names = [f"log_{i:03d}" for i in range(108)]
    train, val = train_val_logs(reversed(names))
    assert val == names[-11:] and train == names[:-11] and not set(train) & set(val)
    assert train_val_logs(["b", "a"]) == (["a"], ["b"])  # at least one validation log
    assert train_val_logs(["a"]) == (["a"], ["a"])  # one log: it trains and validates


def test_a_split_digest_is_the_sha256_of_sha256sums_lines_in_bytewise_path_order_and_sees_one_byte(tmp_path):
    import hashlib
    import shutil
    import subprocess

    from navsim_wajepa.world.splits import split_digest

    files = {"navsim_logs/s/b.pkl": b"bb", "navsim_logs/s/a.pkl": b"a", "sensor_blobs/s/log/CAM_F0/0.jpg": b"\xff\xd8",
             "synthetic_world/s/situations.json": b"{}"}
    for rel, content in {**files, "navsim_logs/other/z.pkl": b"z", "maps/m.gpkg": b"m"}.items():  # not split s's
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(content)
    lines = "".join(f"{hashlib.sha256(files[rel]).hexdigest()}  {rel}\n" for rel in sorted(files))
    digest = split_digest(tmp_path, "s")
    assert digest == {"files": 4, "sha256": hashlib.sha256(lines.encode()).hexdigest()[:16]}
    if shutil.which("sha256sum") and shutil.which("find"):  # the shell command its docstring gives prints the same
        shell = ("find navsim_logs/s sensor_blobs/s synthetic_world/s -type f | LC_ALL=C sort | xargs -d '\\n' sha256sum "
                 "| sha256sum | cut -c1-16")
        printed = subprocess.run(["bash", "-c", shell], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
        assert printed.strip() == digest["sha256"]
    (tmp_path / "navsim_logs/s/b.pkl").write_bytes(b"bc")
    assert split_digest(tmp_path, "s")["sha256"] != digest["sha256"]
    with pytest.raises(FileNotFoundError, match="'missing'.*navsim_logs/missing/"):
        split_digest(tmp_path, "missing")


def test_two_stage_scenes_are_scene_pickles_with_17_character_tokens_and_a_mapping(world):
    info, logs = world
    root = info.two_stage_dir
    cfg = info.config_dir / "train_test_split"
    split = yaml.safe_load((cfg / f"{info.two_stage_config}.yaml").read_text())
    scene_filter = yaml.safe_load((cfg / "scene_filter" / f"{info.two_stage_config}.yaml").read_text())
    mapping = split["reactive_all_mapping"]
    assert mapping and mapping == info.two_stage_mapping
    assert scene_filter["include_synthetic_scenes"] is True and scene_filter["num_future_frames"] == 8
    assert scene_filter["synthetic_scene_tokens"] == scene_filter["reactive_synthetic_initial_tokens"] == info.synthetic_scene_tokens
    _two_stage_tokens_are_unique(mapping, scene_filter)
    original = {f["token"]: (name, f) for name, frames in logs.items() for f in frames}
    for now, prev, pairs in mapping:
        assert isinstance(now, str) and isinstance(prev, str) and now in scene_filter["tokens"] and prev in scene_filter["tokens"]
        assert original[now][1]["frame_idx"] == original[prev][1]["frame_idx"] + 1
        for s2_now, s2_prev in pairs:
            assert len(s2_now) == len(s2_prev) == 17
            for token, orig_initial in ((s2_now, now), (s2_prev, prev)):
                scene = pickle.load(open(root / "synthetic_scene_pickles" / f"{token}.pkl", "rb"))
                meta = scene["scene_metadata"]
                assert meta["initial_token"] == meta["scene_token"] == token
                assert meta["num_history_frames"] == 4 and meta["num_future_frames"] == 8 and len(scene["frames"]) == 12
                assert meta["corresponding_original_initial_token"] == orig_initial
                name, orig_frame = original[meta["corresponding_original_scene"]]
                current = scene["frames"][3]
                assert current["token"] == token and current["timestamp"] == orig_frame["timestamp"]
                assert orig_frame["frame_idx"] == original[orig_initial][1]["frame_idx"] + 8
                assert np.linalg.norm(current["ego_status"]["ego_pose"][:2] - orig_frame["ego2global_translation"][:2]) < 4.0
                assert set(current["camera_dict"]) == {c.lower() for c in OPENSCENE_CAMERA_NAMES}
                assert (root / "sensor_blobs" / current["camera_dict"]["cam_f0"]["data_path"]).is_file()
                assert set(current["annotations"]) == {"boxes", "names", "velocity_3d", "instance_tokens", "track_tokens"}
                assert current["ego_status"]["in_global_frame"] is True
                assert scene["extended_traffic_light_data"] is None and scene["extended_detections_tracks"] is None


def test_world_record_keeps_the_drivable_area_and_the_ego_stays_inside_it(world):
    info, logs = world
    from shapely.geometry import Point

    for name in info.log_names:
        record = load_world_geometry(info.out_dir, info.split, name)
        area = record["drivable_area"]
        for f in logs[name]:
            assert area.contains(Point(*f["ego2global_translation"][:2]))


def test_cli_writes_a_world_and_prints_the_environment(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = make_world_cli([str(out), "--split", "cli", "--logs", "1", "--frames", "14", "--seed", "2", "--image-size", "32x18", "--no-maps", "--no-lidar"])
    assert rc == 0
    assert len(list((out / "navsim_logs" / "cli").glob("*.pkl"))) == 1
    printed = capsys.readouterr().out
    assert f"export OPENSCENE_DATA_ROOT={out.resolve()}" in printed
    with pytest.raises(SystemExit):
        make_world_cli([str(out), "--image-size", "big"])


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="num_frames"):
        write_world(Path("/nonexistent/never"), num_frames=5)
    with pytest.raises(ValueError, match="split"):
        write_world(Path("/nonexistent/never"), split="a/b")


def test_portable_pickles_name_no_numpy_core_module_and_restore_value_dtype_and_shape():
    payload = {
        "rotation": np.arange(9, dtype=np.float64).reshape(3, 3) / 7.0,
        "ints": np.array([[1, -2], [3, 2**40]], dtype=np.int64),
        "small_ints": np.array([0, 255], dtype=np.uint8),
        "floats32": np.array([0.1, 1e-30, -3.5], dtype=np.float32),
        "mask": np.array([True, False]),
        "zero_d": np.array(2.5),
        "empty_boxes": np.zeros((0, 7), dtype=np.float32),
        "names": np.array(["vehicle", "pedestrian"], dtype=object),
        "unicode": np.array(["a", "bcd"]),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "scalars": [np.float64(1 / 3), np.float32(0.1), np.int64(-7), np.bool_(True), np.uint8(200)],
        "dtype": np.dtype("<f4"),
        "plain": [1, 2.0, "x", None, (3, 4)],
    }
    data = dump_portable_pickle(payload)
    _assert_numpy1_loadable(data, "payload")
    assert set(_pickle_globals(data)) <= {"numpy.array", "numpy.reshape", "numpy.dtype", "_operator.getitem"}
    loaded = pickle.loads(data)
    for key in ("rotation", "ints", "small_ints", "floats32", "mask", "zero_d", "empty_boxes", "names", "unicode", "fortran"):
        a, b = payload[key], loaded[key]
        assert type(b) is np.ndarray and b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b), key
        assert b.flags.writeable, key
    for a, b in zip(payload["scalars"], loaded["scalars"]):
        assert type(b) is type(a) and b == a
    assert loaded["dtype"] == np.dtype("<f4") and loaded["plain"] == payload["plain"]
    with pytest.raises(TypeError, match="object arrays"):
        dump_portable_pickle(np.array([[1], None], dtype=object))


def test_every_pickle_of_the_world_is_loadable_by_numpy_1(world):
    info, _ = world
    paths = sorted(info.out_dir.rglob("*.pkl"))
    kinds = {p.relative_to(info.out_dir).parts[0] for p in paths}
    assert kinds == {"navsim_logs", "synthetic_world", "mini_two_stage"}
    for path in paths:
        _assert_numpy1_loadable(path.read_bytes(), path)
    assert not [p for p in info.out_dir.rglob("*") if p.name.endswith(".tmp")]


def _two_stage_tokens_are_unique(mapping, scene_filter) -> None:
    entry_tokens = [t for now, prev, _ in mapping for t in (now, prev)]
    assert len(entry_tokens) == len(set(entry_tokens)), entry_tokens
    second = [t for _, _, pairs in mapping for pair in pairs for t in pair]
    assert len(second) == len(set(second)) and not set(second) & set(entry_tokens)
    for key in ("tokens", "synthetic_scene_tokens", "reactive_synthetic_initial_tokens"):
        assert len(scene_filter[key]) == len(set(scene_filter[key])), key
    assert scene_filter["tokens"] == entry_tokens and scene_filter["synthetic_scene_tokens"] == second


def test_two_stage_picks_are_two_frames_apart_and_as_many_as_fit():
    for n in range(0, 12):
        candidates = list(range(4, 4 + n))
        for count in range(1, 6):
            picks = world_two_stage._two_stage_picks(candidates, count)
            assert set(picks) <= set(candidates) and all(b - a >= 2 for a, b in zip(picks, picks[1:]))
            assert len(picks) == min(count, (n + 1) // 2)


def test_two_stage_mapping_never_reuses_a_token_even_when_the_log_is_short(tmp_path, monkeypatch):
    # 24 frames leave current frames 4..7 for three scenes: adjacent picks would share a token
    for module in (world_logs, world_two_stage):  # each calls render_frame under its own name
        monkeypatch.setattr(module, "render_frame", lambda *args, **kwargs: None)
    info = write_world(tmp_path / "w", split="mini", num_logs=1, num_frames=24, image_size=(32, 18), maps=False,
                       write_lidar=False, two_stage=True, two_stage_scenes_per_log=3)
    cfg = info.config_dir / "train_test_split"
    mapping = yaml.safe_load((cfg / f"{info.two_stage_config}.yaml").read_text())["reactive_all_mapping"]
    scene_filter = yaml.safe_load((cfg / "scene_filter" / f"{info.two_stage_config}.yaml").read_text())
    assert len(mapping) == 2
    _two_stage_tokens_are_unique(mapping, scene_filter)
