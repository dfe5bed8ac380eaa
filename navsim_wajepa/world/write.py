"""``write_world``: every log of a split built, rendered and written (frame dicts, sensors,
world records), then the maps, the NAVSIM configs and, optionally, the second stage, all
under a temporary sibling directory renamed into place at the end; and ``make_world_cli``,
the ``wajepa make-world`` command."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import ContextManager, List, Optional, Sequence, Tuple

from navsim_wajepa.fileio import (
    WORLD_RECORD_CLASSES,
    atomic_write_text,
    check_output_dir,
    folder_lock,
    load_pickle,
    write_portable_pickle,
)
from navsim_wajepa.world.logs import build_log_world, make_renderer, render_log, world_record
from navsim_wajepa.world.maps import write_maps
from navsim_wajepa.world.render import camera_rig
from navsim_wajepa.world.scenarios import SCENARIO_MIXES, scenario_mix
from navsim_wajepa.world.situations import situation_shares
from navsim_wajepa.world.splits import WorldInfo, scene_filter_yaml, split_yaml
from navsim_wajepa.world.two_stage import TWO_STAGE_NUM_FUTURE, two_stage_for_log

# --------------------------------------------------------------------------------------------
# The public entry point and the CLI
# --------------------------------------------------------------------------------------------


def _geopandas_available() -> bool:
    try:
        import geopandas  # noqa: F401
        import pyogrio  # noqa: F401
    except ImportError:
        return False
    return True


MAPS_MARKER = ".written-by-wajepa-make-world"  # marks maps/ as ours: rebuilt from every split's records
COMMIT_JOURNAL = ".make-world-commit.json"  # in the target while a world is being moved into place
STAGING_PREFIX = ".{name}.make-world-"


def _replaced_paths(split: str, maps_on: bool) -> List[str]:
    """Every path (relative to the target) that writing ``split`` replaces or removes, in commit order."""
    tts = "navsim_config/train_test_split"
    paths = [f"sensor_blobs/{split}", f"synthetic_world/{split}", f"{split}_two_stage",
             f"{tts}/synthetic_{split}.yaml", f"{tts}/scene_filter/synthetic_{split}.yaml",
             f"{tts}/synthetic_{split}_two_stage.yaml", f"{tts}/scene_filter/synthetic_{split}_two_stage.yaml"]
    if maps_on:
        paths.append("maps")
    paths.append(f"navsim_logs/{split}")  # last: NAVSIM discovers logs here
    return paths


def _conflicts(out: Path, paths: Sequence[str]) -> List[str]:
    """The paths of ``paths`` that exist in ``out`` and hold data this world would lose (our own
    maps are not: they are rebuilt to cover every split, so adding a split to a world keeps them)."""
    found = []
    for rel in paths:
        target = out / rel
        if not (target.exists() or target.is_symlink()):
            continue
        if rel == "maps" and (target / MAPS_MARKER).is_file():
            continue
        found.append(rel)
    return found


def conflicting_paths(out_dir, split: str, maps: Optional[bool] = None) -> List[str]:
    """What writing ``split`` into ``out_dir`` would replace that ``make-world`` did not write there
    (empty: the write needs no ``overwrite``); ``maps=None`` as in ``write_world``."""
    maps_on = _geopandas_available() if maps is None else bool(maps)
    return _conflicts(Path(out_dir).expanduser().resolve(), _replaced_paths(split, maps_on))


_move = os.replace  # one rename; a module attribute so that a test can cut a commit short


def _move_into_place(staging: Path, out: Path, paths: Sequence[str], present: Sequence[str]) -> None:
    """Idempotent: each step checks what is already done, so a crashed commit can be run again.
    A path in ``present`` moves from ``staging`` to ``out`` (the old version moved aside first);
    any other path of ``paths`` is moved aside (it is not part of the new world)."""
    trash = staging / ".replaced"
    for rel in paths:
        src, dst, aside = staging / rel, out / rel, trash / rel
        if rel in present:
            if not src.exists():
                continue  # moved in by an earlier, interrupted commit
            if (dst.exists() or dst.is_symlink()) and not aside.exists():
                aside.parent.mkdir(parents=True, exist_ok=True)
                _move(dst, aside)
            dst.parent.mkdir(parents=True, exist_ok=True)
            _move(src, dst)
        elif (dst.exists() or dst.is_symlink()) and not aside.exists():
            aside.parent.mkdir(parents=True, exist_ok=True)
            _move(dst, aside)


def _commit(staging: Path, out: Path, paths: Sequence[str]) -> None:
    """Move the new world from ``staging`` into ``out``. A journal written first names the staging
    folder and the paths, so a commit cut short (Ctrl-C, kill -9, power loss) is completed by the
    next ``make-world`` on ``out`` (``recover_interrupted``): the world is the old one until the
    journal exists, and the new one once the next run has rolled it forward."""
    out.mkdir(parents=True, exist_ok=True)
    present = [rel for rel in paths if (staging / rel).exists()]
    journal = out / COMMIT_JOURNAL
    atomic_write_text(journal, json.dumps({"staging": str(staging), "paths": list(paths), "present": present}) + "\n")
    _move_into_place(staging, out, paths, present)
    journal.unlink()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


LOCK_NAME = ".{name}.make-world.lock"  # beside the target, while a run writes it: names that run


def world_lock(out: Path) -> ContextManager[Path]:
    """Hold the lock of the world folder ``out`` while a world is written into it (``fileio.folder_lock``): two
    runs into one folder at once would each replace the other's world. The second is refused with a
    ``FolderInUseError`` naming the first's process; a lock file left by a killed run is taken."""
    return folder_lock(out, "make-world", out.parent / LOCK_NAME.format(name=out.name))


def recover_interrupted(out: Path) -> List[str]:
    """Finish a commit that was cut short, and delete the staging folders of killed runs.
    Returns what was done, one line each (the CLI prints them)."""
    done: List[str] = []
    journal = out / COMMIT_JOURNAL
    if journal.is_file():
        entry = json.loads(journal.read_text())
        staging = Path(entry["staging"])
        if staging.is_dir():
            _move_into_place(staging, out, entry["paths"], entry["present"])
            done.append(f"completed the interrupted commit of {staging.name} into {out}")
        journal.unlink()
    for staging in sorted(out.parent.glob(STAGING_PREFIX.format(name=out.name) + "*")):
        pid = staging.name[len(STAGING_PREFIX.format(name=out.name)):].split("-")[0]
        if staging.is_dir() and pid.isdigit() and not _pid_alive(int(pid)) and int(pid) != os.getpid():
            shutil.rmtree(staging, ignore_errors=True)
            done.append(f"removed {staging} (left by an interrupted make-world, process {pid})")
    return done


def write_world(
    out_dir,
    split: str = "mini",
    num_logs: int = 4,
    num_frames: int = 60,
    seed: int = 0,
    image_size: Tuple[int, int] = (384, 216),
    maps: Optional[bool] = None,
    two_stage: bool = False,
    two_stage_scenes_per_log: int = 3,
    write_lidar: bool = True,
    jpeg_quality: int = 90,
    progress: bool = False,
    scenarios: str = "default",
    overwrite: bool = False,
) -> WorldInfo:
    """Write a synthetic OpenScene-format world (see the ``navsim_wajepa.world`` docstring for the layout).

    ``maps=None`` writes nuPlan GPKG maps when geopandas is installed; maps always cover every split
    present in ``out_dir``. A target that already holds anything this split would replace (its logs,
    sensors, configs, or maps that ``make-world`` did not write) is refused unless ``overwrite``; even
    then only the paths of this split (and our maps) are replaced, listed in ``WorldInfo.replaced``. ``scenarios`` names the
    scenario mix (``world.scenarios``: ``default`` or ``vision``); every scene's situation tag is
    written with the world (``synthetic_world/<split>/situations.json`` and each log's record).
    """
    mix = scenario_mix(scenarios)
    if not split or not all(ch.isalnum() or ch in "_-" for ch in split):
        raise ValueError(f"split must be a non-empty name of letters, digits, '_' or '-', got {split!r}")
    if num_logs < 1:
        raise ValueError(f"num_logs must be >= 1, got {num_logs}")
    if num_frames < 14:
        raise ValueError(f"num_frames must be >= 14 (one NAVSIM scene = 4 history + 10 future frames), got {num_frames}")
    if two_stage and num_frames < 4 + 2 * TWO_STAGE_NUM_FUTURE + 1:
        raise ValueError(f"two_stage needs num_frames >= {4 + 2 * TWO_STAGE_NUM_FUTURE + 1}, got {num_frames}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    image_size = (int(image_size[0]), int(image_size[1]))
    maps_on = _geopandas_available() if maps is None else bool(maps)
    if maps_on and not _geopandas_available():
        raise ImportError("maps=True needs geopandas and pyogrio: pip install 'navsim-wajepa[maps]'")
    out = Path(out_dir).expanduser().resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with world_lock(out):
        return _write_world_locked(out, split, num_logs, num_frames, seed, image_size, maps_on, two_stage,
                                   two_stage_scenes_per_log, write_lidar, jpeg_quality, progress, mix, overwrite)


def _write_world_locked(out: Path, split: str, num_logs: int, num_frames: int, seed: int, image_size: Tuple[int, int],
                        maps_on: bool, two_stage: bool, two_stage_scenes_per_log: int, write_lidar: bool,
                        jpeg_quality: int, progress: bool, mix, overwrite: bool) -> WorldInfo:
    """``write_world`` once its arguments are checked and the folder's lock is held."""
    recovered = recover_interrupted(out)
    paths = _replaced_paths(split, maps_on)
    conflicts = _conflicts(out, paths)
    if conflicts and not overwrite:
        raise FileExistsError(
            f"{out} already holds {', '.join(conflicts)}, which writing split {split!r} would replace; choose another "
            "folder or split, or pass overwrite=True (make-world --overwrite) to replace exactly these paths")
    tmp = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX.format(name=out.name) + f"{os.getpid()}-", dir=out.parent))
    try:
        logs_dir = tmp / "navsim_logs" / split
        sensor_dir = tmp / "sensor_blobs" / split
        world_dir = tmp / "synthetic_world" / split
        two_dir = tmp / f"{split}_two_stage"
        for d in (logs_dir, sensor_dir, world_dir):
            d.mkdir(parents=True)
        if two_stage:
            (two_dir / "sensor_blobs").mkdir(parents=True)
            (two_dir / "synthetic_scene_pickles").mkdir(parents=True)
        records, log_names, locations, frame_tokens = [], [], {}, {}
        mapping, stage_one, synthetic = [], [], []
        rig = camera_rig(image_size)
        for i in range(num_logs):
            world = build_log_world(split, i, seed, num_frames, mix)
            bar = _progress_bar(world.log_name, num_frames, progress)
            renderer = make_renderer(world, rig)
            frames = render_log(world, renderer, sensor_dir, write_lidar, jpeg_quality, bar)
            if bar is not None:
                bar.close()
            write_portable_pickle(logs_dir / f"{world.log_name}.pkl", frames)
            record = world_record(world)
            write_portable_pickle(world_dir / f"{world.log_name}.pkl", record)
            if two_stage:
                m, s1, s2 = two_stage_for_log(world, renderer, two_dir / "sensor_blobs", two_dir / "synthetic_scene_pickles",
                                               two_stage_scenes_per_log, write_lidar, jpeg_quality)
                mapping += m
                stage_one += s1
                synthetic += s2
            records.append(record)
            log_names.append(world.log_name)
            locations[world.log_name] = world.location
            frame_tokens[world.log_name] = world.frame_tokens
            del world, renderer, frames
        situations = {e["token"]: {"log": r["log_name"], **{k: e[k] for k in ("frame", "tag", "tags", "responding_now")}}
                      for r in records for e in r["situations"]}
        summary = {"scenario_mix": mix.name, "num_scenes": len(situations),
                   "shares": situation_shares(list(situations.values())), "scenes": situations}
        atomic_write_text(world_dir / "situations.json", json.dumps(summary, indent=1) + "\n")
        if maps_on:
            others = []
            for other_dir in sorted((out / "synthetic_world").glob("*")) if (out / "synthetic_world").is_dir() else []:
                if other_dir.name != split and other_dir.is_dir():
                    for path in sorted(other_dir.glob("*.pkl")):  # the log records (not situations.json)
                        others.append(load_pickle(path, WORLD_RECORD_CLASSES))
            write_maps(tmp / "maps", others + records)
        cfg = tmp / "navsim_config" / "train_test_split"
        (cfg / "scene_filter").mkdir(parents=True)
        split_config = f"synthetic_{split}"
        two_config = f"synthetic_{split}_two_stage"
        (cfg / f"{split_config}.yaml").write_text(split_yaml(split_config, split))
        (cfg / "scene_filter" / f"{split_config}.yaml").write_text(scene_filter_yaml(log_names, 10))
        if two_stage:
            (cfg / f"{two_config}.yaml").write_text(split_yaml(two_config, split, mapping))
            (cfg / "scene_filter" / f"{two_config}.yaml").write_text(
                scene_filter_yaml(log_names, TWO_STAGE_NUM_FUTURE, tokens=stage_one, synthetic_tokens=synthetic))
        if maps_on:
            (tmp / "maps" / MAPS_MARKER).write_text("maps written by wajepa make-world; rebuilt with every split\n")
        _commit(tmp, out, paths)
    finally:
        if not (out / COMMIT_JOURNAL).is_file():  # a commit cut short keeps its staging for the next run
            shutil.rmtree(tmp, ignore_errors=True)
    return WorldInfo(
        out, split, log_names, locations, frame_tokens, num_frames, image_size, maps_on, split_config,
        two_config if two_stage else None, mapping, synthetic, scenario_mix=mix.name, situation_shares=summary["shares"],
        replaced=conflicts, recovered=recovered,
    )


def _progress_bar(name: str, total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="frame")


def _image_size(text: str) -> Tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 384x216, got {text!r}") from None
    return w, h


def make_world_cli(argv: List[str]) -> int:
    parser = argparse.ArgumentParser(prog="wajepa make-world", description="Write a synthetic OpenScene-format world with nuPlan maps.")
    parser.add_argument("out", help="output directory (becomes OPENSCENE_DATA_ROOT)")
    parser.add_argument("--split", default="mini", help="data split name (navsim_logs/<split>)")
    parser.add_argument("--logs", type=int, default=4, help="number of logs")
    parser.add_argument("--frames", type=int, default=60, help="frames per log (2 Hz)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=_image_size, default=(384, 216), help="camera image size WxH (nuPlan: 1920x1080)")
    parser.add_argument("--maps", dest="maps", action="store_true", default=None, help="write nuPlan GPKG maps (default: when geopandas imports)")
    parser.add_argument("--no-maps", dest="maps", action="store_false")
    parser.add_argument("--two-stage", action="store_true", help="also write second-stage synthetic scenes and a two-stage split")
    parser.add_argument("--no-lidar", action="store_true", help="do not write MergedPointCloud .pcd files")
    parser.add_argument("--scenarios", choices=sorted(SCENARIO_MIXES), default="default",
                        help="scenario mix: default (NAVSIM smoke benchmark) or vision (most scenes set by what only the "
                             "cameras show: red lights, obstacles, crossing pedestrians, braking lead vehicles, curves)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace this split's logs, sensors and configs (and maps make-world did not write) if present")
    args = parser.parse_args(argv)
    check_output_dir(args.out, option="OUT")
    try:
        info = write_world(
            args.out, split=args.split, num_logs=args.logs, num_frames=args.frames, seed=args.seed, image_size=args.image_size,
            maps=args.maps, two_stage=args.two_stage, write_lidar=not args.no_lidar, progress=True, scenarios=args.scenarios,
            overwrite=args.overwrite,
        )
    except (ValueError, FileExistsError, ImportError) as error:
        print(f"wajepa make-world: error: {error}", file=sys.stderr)  # the message alone, no traceback
        return 2
    except PermissionError as error:
        print(f"wajepa make-world: error: cannot write {error.filename}: {error.strerror}", file=sys.stderr)
        return 2
    for line in info.recovered:
        print(line)
    if info.replaced:
        print(f"replaced in {info.out_dir}: {', '.join(info.replaced)}")
    print(info.instructions())
    return 0
