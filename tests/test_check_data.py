"""``wajepa check-data``: the pre-flight check of an OpenScene/NAVSIM data tree, on a make-world
world and on the hand-written OpenScene fixture, with each kind of damage named."""

from __future__ import annotations

import pickle
import re
import shutil

import pytest
from _malicious_pickle import REFUSED, RunsACommand
from _openscene_fixture import write_openscene_tree

from navsim_wajepa.cli import main
from navsim_wajepa.data.check import check_data_cli


def run(capsys, *argv, progress: bool = False) -> tuple:
    rc = check_data_cli([str(a) for a in argv] + ([] if progress else ["--no-progress"]))
    out = capsys.readouterr()
    return rc, out.out, out.err


def field(summary: str, name: str) -> str:
    match = re.search(rf"^{re.escape(name)}:\s+(.*)$", summary, re.M)
    assert match, f"no {name!r} line in\n{summary}"
    return match.group(1)


@pytest.fixture(autouse=True)
def no_maps_root_from_the_environment(monkeypatch):
    monkeypatch.delenv("NUPLAN_MAPS_ROOT", raising=False)  # the tree's own maps/ (or none) is checked


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A make-world world with two-stage scenes (and maps when geopandas is installed)."""
    from navsim_wajepa.world.write import write_world

    root = tmp_path_factory.mktemp("world") / "world"
    write_world(root, split="mini", num_logs=1, num_frames=22, image_size=(32, 18), two_stage=True,
                two_stage_scenes_per_log=2, write_lidar=True)
    return root


def test_a_make_world_world_passes_and_its_counts_are_reported(world, capsys):
    rc, out, err = run(capsys, world, "--jobs", "2", progress=True)
    assert rc == 0, out
    assert field(out, "logs") == "1 files, 22 frames"
    scenes = sorted((world / "mini_two_stage" / "synthetic_scene_pickles").iterdir())
    assert field(out, "synthetic scenes").startswith(f"{len(scenes)} files, ") and scenes
    assert field(out, "classes found") == f"numpy.array ({1 + len(scenes)} files), numpy.reshape ({1 + len(scenes)} files)"
    log = pickle.loads(next((world / "navsim_logs" / "mini").glob("*.pkl")).read_bytes())
    references = sum(len(frame["cams"]) + 1 for frame in log)  # 8 cameras and the lidar per frame
    for scene in scenes:
        for frame in pickle.loads(scene.read_bytes())["frames"]:
            references += sum(1 for entry in frame["camera_dict"].values() if entry) + bool(frame["lidar_path"])
    assert references > 22 * 9
    assert field(out, "sensor blobs") == f"{references} referenced, 0 missing"
    for category in ("refused", "truncated", "not a pickle", "unreadable", "wrong kind"):
        assert field(out, category) == "0"
    if (world / "maps").is_dir():
        assert "locations present (" in field(out, "maps") and "0 locations" not in field(out, "maps")
    assert field(out, "result") == "OK"
    assert "\r" not in out and "check-data" in err  # the progress bar is on stderr, the summary paste-able


def test_decode_opens_every_image_and_names_one_that_does_not_decode(world, tmp_path, capsys):
    root = tmp_path / "copy"
    shutil.copytree(world, root)
    image = sorted((root / "sensor_blobs" / "mini").rglob("CAM_F0/*.jpg"))[3]
    image.write_bytes(image.read_bytes()[:40])
    assert run(capsys, root, "--jobs", "1")[0] == 0  # without --decode no image is opened
    rc, out, _ = run(capsys, root, "--decode", "--jobs", "1")
    assert rc == 1
    assert field(out, "decoded images") == "1 failed to decode"
    assert str(image.relative_to(root / "sensor_blobs" / "mini")) in out


def test_a_missing_map_location_is_named(world, tmp_path, capsys):
    if not (world / "maps").is_dir():
        pytest.skip("make-world wrote no maps (geopandas not installed)")
    root = tmp_path / "copy"
    shutil.copytree(world, root)
    location = pickle.loads((root / "navsim_logs" / "mini").glob("*.pkl").__next__().read_bytes())[0]["map_location"]
    gpkg = next((root / "maps" / location).rglob("map.gpkg"))
    gpkg.unlink()
    rc, out, _ = run(capsys, root)
    assert rc == 1 and f"{gpkg}: missing map of location {location!r}" in out


def test_the_openscene_fixture_is_counted_and_its_missing_lidar_and_maps_are_named(tmp_path, capsys):
    write_openscene_tree(tmp_path, image_size=(8, 16))  # log_a 16 frames, log_b 14; no lidar files, no maps
    rc, out, _ = run(capsys, tmp_path, "--split", "mini", "--jobs", "2")
    assert rc == 1
    assert field(out, "logs") == "2 files, 30 frames"
    assert field(out, "classes found").startswith("numpy.")
    assert field(out, "sensor blobs") == f"{30 * 9} referenced, 30 missing (lidar 30)"
    assert "log_a.pkl: 16 of 144 missing (lidar 16), e.g. log_a/MergedPointCloud/" in out
    assert "no maps folder" in out and "us-pa-pittsburgh-hazelwood" in out
    assert field(out, "result") == "PROBLEMS FOUND"


def test_refused_truncated_non_pickle_wrong_kind_and_stray_files_are_each_named(tmp_path, capsys):
    write_openscene_tree(tmp_path, num_frames={"log_a": 14}, image_size=(8, 16))
    logs = tmp_path / "navsim_logs" / "mini"
    marker = tmp_path / "marker"
    (logs / "evil.pkl").write_bytes(pickle.dumps([{"token": RunsACommand(marker)}]))
    whole = (logs / "log_a.pkl").read_bytes()
    (logs / "half.pkl").write_bytes(whole[: len(whole) // 2])
    (logs / "photo.pkl").write_bytes(b"\xff\xd8\xff\xe0 not a pickle")
    (logs / "record.pkl").write_bytes(pickle.dumps({"log_name": "a world record, not a log"}))
    (logs / "oddcams.pkl").write_bytes(pickle.dumps([{"token": "a" * 16, "cams": "CAM_F0", "map_location": "x"}]))
    (logs / "README.txt").write_text("NAVSIM's SceneLoader opens this file too\n")
    (logs / "subfolder").mkdir()
    rc, out, _ = run(capsys, tmp_path, "--jobs", "2")
    assert rc == 1 and not marker.exists()
    assert field(out, "refused") == "1" and f"{logs / 'evil.pkl'}: names {REFUSED}" in out
    assert field(out, "truncated") == "1" and f"{logs / 'half.pkl'}:" in out
    assert field(out, "not a pickle") == "2"  # the JPEG and the README
    assert f"{logs / 'photo.pkl'}:" in out and f"{logs / 'README.txt'}:" in out
    assert field(out, "wrong kind") == "2"
    assert f"{logs / 'oddcams.pkl'}: unexpected content: AttributeError" in out
    assert f"{logs / 'record.pkl'}: an OpenScene log must be a list of frame dicts, got dict" in out
    assert f"{logs / 'subfolder'}: not a file" in out
    assert field(out, "logs") == "7 files, 15 frames"  # the bad files are counted (oddcams has one frame)


def test_a_missing_camera_image_is_named_with_its_camera(tmp_path, capsys):
    write_openscene_tree(tmp_path, num_frames={"log_a": 14}, image_size=(8, 16))
    image = sorted((tmp_path / "sensor_blobs" / "mini" / "log_a" / "CAM_L0").iterdir())[5]
    image.unlink()
    rc, out, _ = run(capsys, tmp_path, "--jobs", "1")
    assert rc == 1
    assert field(out, "sensor blobs") == f"{14 * 9} referenced, 15 missing (CAM_L0 1, lidar 14)"
    assert f"log_a.pkl: 15 of {14 * 9} missing (CAM_L0 1, lidar 14), e.g. " in out
    assert f"log_a/CAM_L0/{image.name}" in out


def test_check_data_is_a_wajepa_command(tmp_path, capsys):
    write_openscene_tree(tmp_path, num_frames={"log_a": 14}, image_size=(8, 16))
    assert main(["check-data", str(tmp_path), "--no-progress", "--jobs", "1"]) == 1  # no lidar files, no maps
    assert "logs:             1 files, 14 frames" in capsys.readouterr().out
    assert main(["--help"]) == 0 and "check-data" in capsys.readouterr().out
