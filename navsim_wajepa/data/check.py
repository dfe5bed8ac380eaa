"""``wajepa check-data ROOT``: a pre-flight check of an OpenScene / NAVSIM data tree.

Run it once after a download and before NAVSIM reads the tree. NAVSIM's own loaders open every
log and synthetic-scene pickle with plain ``pickle.load``, which runs whatever a tampered file
names; this command opens each of them with our restricted unpickler instead
(``fileio.load_pickle``), so a file that names anything but data is reported, never run. It
also checks what NAVSIM would otherwise discover hours into a run:

- every entry of ``navsim_logs/<split>/`` (NAVSIM opens every file there, not only ``*.pkl``)
  and of ``<folder>/synthetic_scene_pickles/`` loads, and holds what it should (a list of frame
  dicts; a scene dict with ``frames``): refused, truncated, non-pickle, unreadable and
  wrong-kind files are named;
- every camera image and lidar file a log references exists under ``sensor_blobs/<split>/``
  (a synthetic scene's under ``<folder>/sensor_blobs/``); with ``--decode`` every image is also
  decoded (without it no image is opened, which keeps a navtrain-sized tree to minutes);
- the maps (``--maps``, else ``$NUPLAN_MAPS_ROOT``, else ``ROOT/maps``) have
  ``nuplan-maps-v1.0.json`` and ``<location>/<version>/map.gpkg`` for every location used.

Files are checked in parallel (a process pool of ``--jobs`` workers) behind a progress bar; the
summary at the end is plain text to paste into an issue. Exit status: 0 when nothing is wrong,
1 when anything is, 2 for a usage error, 130 when interrupted. Nothing is written anywhere.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

from ..fileio import DATA_CLASSES, UnreadablePickleError, UnsafePickleError, load_pickle_recording

MAP_VERSION_FILE = "nuplan-maps-v1.0.json"
LIDAR = "lidar"
MAX_LISTED = 20  # problems of one kind printed in the summary; the count is always complete


@dataclass
class FileResult:
    """What checking one pickle found (returned from a worker process, so plain data only)."""

    path: str
    kind: str  # "log" or "synthetic scene"
    problem: Optional[str] = None  # refused | truncated | not a pickle | unreadable | wrong kind
    detail: str = ""
    classes: List[str] = field(default_factory=list)
    frames: int = 0
    blobs: int = 0
    missing: List[str] = field(default_factory=list)  # the first missing path of each sensor
    missing_by_sensor: Dict[str, int] = field(default_factory=dict)
    undecodable: List[str] = field(default_factory=list)
    locations: List[str] = field(default_factory=list)


@dataclass
class Task:
    kind: str
    path: str
    sensor_root: str
    decode: bool


def _load_problem(error: BaseException) -> Tuple[str, str]:
    """(category, detail) of a failed load."""
    if isinstance(error, UnsafePickleError):
        return "refused", f"names {error.name}, not on the allow-list (nothing was run)"
    if isinstance(error, OSError):
        return "unreadable", f"{type(error).__name__}: {error}"
    cause = error.__cause__ if isinstance(error, UnreadablePickleError) and error.__cause__ is not None else error
    text = f"{type(cause).__name__}: {cause}"
    if isinstance(cause, EOFError) or "truncated" in str(cause):
        return "truncated", text
    return "not a pickle", text


def _log_references(frames: list) -> Iterator[Tuple[str, Optional[str]]]:
    """(sensor, relative path) of every camera image and lidar file a log's frames name."""
    for frame in frames:
        for camera, entry in (frame.get("cams") or {}).items():
            yield str(camera), entry.get("data_path") if isinstance(entry, dict) else None
        if frame.get("lidar_path") is not None:
            yield LIDAR, frame.get("lidar_path")


def _scene_references(frames: list) -> Iterator[Tuple[str, Optional[str]]]:
    """The same for a synthetic scene (``camera_dict`` entries are ``{}`` for cameras not rendered)."""
    for frame in frames:
        for camera, entry in (frame.get("camera_dict") or {}).items():
            if entry:
                yield str(camera).upper(), entry.get("data_path") if isinstance(entry, dict) else None
        if frame.get("lidar_path"):
            yield LIDAR, frame.get("lidar_path")


def _shape_problem(kind: str, data: object) -> Optional[str]:
    """Why ``data`` is not a ``kind`` file, or None."""
    if kind == "log":
        if not isinstance(data, list) or not all(isinstance(frame, dict) for frame in data):
            return f"an OpenScene log must be a list of frame dicts, got {type(data).__name__}"
        for index, frame in enumerate(data):
            for key in ("token", "cams", "map_location"):
                if key not in frame:
                    return f"frame {index} has no key {key!r}"
        return None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or "scene_metadata" not in data:
        return f"a synthetic scene must be a dict with 'scene_metadata' and a 'frames' list, got {type(data).__name__}"
    if not all(isinstance(frame, dict) for frame in data["frames"]):
        return "its 'frames' must be dicts"
    return None


def _decodes(path: str) -> bool:
    from PIL import Image

    try:
        with Image.open(path) as image:
            image.load()
        return True
    except Exception:  # any decoder failure: truncated, corrupt, not an image
        return False


def check_file(task: Task) -> FileResult:
    """Load one pickle with the restricted unpickler and check what it references."""
    result = FileResult(path=task.path, kind=task.kind)
    try:
        data, found = load_pickle_recording(task.path, DATA_CLASSES)
    except Exception as error:  # every failure is a finding about this file, none stops the check
        result.problem, result.detail = _load_problem(error)
        return result
    result.classes = sorted(found)
    shape = _shape_problem(task.kind, data)
    if shape is not None:
        result.problem, result.detail = "wrong kind", shape
        return result
    try:
        _check_references(task, data, result)
    except Exception as error:  # e.g. a frame whose "cams" is not a dict: a finding, not a crash of the pool
        result.problem, result.detail = "wrong kind", f"unexpected content: {type(error).__name__}: {error}"
    return result


def _check_references(task: Task, data: object, result: FileResult) -> None:
    """Fill in the frames, locations and sensor blobs of a file that loaded as the right kind."""
    if task.kind == "log":
        frames = data
        references = _log_references(frames)
        locations = {str(frame.get("map_location")) for frame in frames}
    else:
        frames = data["frames"]
        references = _scene_references(frames)
        metadata = data.get("scene_metadata") or {}
        locations = {str(metadata.get("map_name"))} if isinstance(metadata, dict) else set()
    result.frames, result.locations = len(frames), sorted(locations)
    missing_by_sensor: Counter = Counter()
    for sensor, relative in references:
        result.blobs += 1
        path = os.path.join(task.sensor_root, str(relative)) if relative else None
        if path is None or not os.path.isfile(path):
            missing_by_sensor[sensor] += 1
            if missing_by_sensor[sensor] == 1:  # one example per sensor keeps results small on a big tree
                result.missing.append(str(relative))
        elif task.decode and sensor != LIDAR and not _decodes(path):
            result.undecodable.append(str(relative))
    result.missing_by_sensor = dict(missing_by_sensor)


# ------------------------------------------------------------------------------------- the tree


def _entries(folder: Path) -> List[Path]:
    return sorted(folder.iterdir()) if folder.is_dir() else []


def plan_tasks(root: Path, split: Optional[str], decode: bool) -> Tuple[List[Task], List[str], List[str]]:
    """(tasks, folders checked, problems found while listing) for a data tree."""
    tasks: List[Task] = []
    folders: List[str] = []
    problems: List[str] = []
    log_root = root / "navsim_logs"
    splits = [split] if split is not None else [p.name for p in _entries(log_root) if p.is_dir()]
    for name in splits:
        folder = log_root / name
        if not folder.is_dir():
            continue
        folders.append(str(folder))
        entries = _entries(folder)
        if not entries:
            problems.append(f"{folder}: no log files")
        for entry in entries:  # NAVSIM opens every entry of this folder, so every entry is checked
            if entry.is_file():
                tasks.append(Task("log", str(entry), str(root / "sensor_blobs" / name), decode))
            else:
                problems.append(f"{entry}: not a file (NAVSIM's SceneLoader opens every entry of {folder})")
    for scenes in sorted(root.glob("*/synthetic_scene_pickles")):
        if split is not None and not scenes.parent.name.startswith(split):
            continue
        folders.append(str(scenes))
        for entry in _entries(scenes):
            if entry.is_file():
                tasks.append(Task("synthetic scene", str(entry), str(scenes.parent / "sensor_blobs"), decode))
            else:
                problems.append(f"{entry}: not a file")
    return tasks, folders, problems


def maps_root(root: Path, maps: Optional[Path]) -> Optional[Path]:
    if maps is not None:
        return maps
    if os.environ.get("NUPLAN_MAPS_ROOT"):
        return Path(os.environ["NUPLAN_MAPS_ROOT"])
    return root / "maps" if (root / "maps").is_dir() else None


def check_maps(root: Optional[Path], locations: Iterable[str]) -> Tuple[List[str], List[str]]:
    """(locations present, problems) for nuPlan's map layout: the version json and one GeoPackage
    ``<location>/<version>/map.gpkg`` per location (what nuPlan's ``GPKGMapsDB`` opens)."""
    locations = sorted(set(locations))
    if not locations:
        return [], []
    if root is None:
        return [], [f"no maps folder: pass --maps, set NUPLAN_MAPS_ROOT or put them in ROOT/maps "
                    f"(locations used: {', '.join(locations)})"]
    version_file = root / MAP_VERSION_FILE
    try:
        versions = json.loads(version_file.read_text())
    except (OSError, ValueError) as error:
        return [], [f"{version_file}: unreadable map version file ({type(error).__name__}: {error})"]
    present, problems = [], []
    for location in locations:
        entry = versions.get(location) if isinstance(versions, dict) else None
        if not isinstance(entry, dict) or "version" not in entry:
            problems.append(f"{version_file}: no version for map location {location!r}")
            continue
        gpkg = root / location / str(entry["version"]) / "map.gpkg"
        if gpkg.is_file() and gpkg.stat().st_size > 0:
            present.append(location)
        else:
            problems.append(f"{gpkg}: missing map of location {location!r}")
    return present, problems


def run_checks(tasks: Sequence[Task], jobs: int, progress: bool = True) -> List[FileResult]:
    """``check_file`` over ``tasks``: inline for one job, else in a process pool; in task order."""
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc="check-data", unit="file", disable=not progress, file=sys.stderr)
    try:
        if jobs == 1:
            results = []
            for task in tasks:
                results.append(check_file(task))
                bar.update()
            return results
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = []
            for result in pool.map(check_file, tasks, chunksize=max(1, len(tasks) // (jobs * 8))):
                results.append(result)
                bar.update()
            return results
    finally:
        bar.close()


# ------------------------------------------------------------------------------------- summary


def _by_sensor(counts: Dict[str, int]) -> str:
    return ", ".join(f"{name} {count}" for name, count in sorted(counts.items()))


def _listed(lines: Sequence[str], limit: int = MAX_LISTED) -> List[str]:
    shown = [f"  - {line}" for line in lines[:limit]]
    if len(lines) > limit:
        shown.append(f"  - ... and {len(lines) - limit} more")
    return shown


def summarize(root: Path, split: Optional[str], folders: Sequence[str], results: Sequence[FileResult],
              listing_problems: Sequence[str], maps: Optional[Path], decode: bool) -> Tuple[str, bool]:
    """(paste-able summary, whether anything is wrong)."""
    logs = [r for r in results if r.kind == "log"]
    scenes = [r for r in results if r.kind == "synthetic scene"]
    classes: Counter = Counter(name for r in results for name in r.classes)
    bad_files = [r for r in results if r.problem is not None]
    missing_count = sum(sum(r.missing_by_sensor.values()) for r in results)
    missing = [f"{r.path}: {sum(r.missing_by_sensor.values())} of {r.blobs} missing ({_by_sensor(r.missing_by_sensor)}), "
               f"e.g. {', '.join(r.missing)}" for r in results if r.missing]
    by_sensor: Counter = Counter()
    for r in results:
        by_sensor.update(r.missing_by_sensor)
    undecodable = [f"{r.path}: {u}" for r in results for u in r.undecodable]
    present, map_problems = check_maps(maps, (loc for r in results for loc in r.locations))
    problems = list(listing_problems) + map_problems
    wrong = bool(problems or bad_files or missing_count or undecodable or not results)
    lines = [
        f"wajepa check-data {root}" + (f" --split {split}" if split else "") + (" --decode" if decode else ""),
        f"folders:          {', '.join(folders) if folders else 'none found'}",
        f"logs:             {len(logs)} files, {sum(r.frames for r in logs)} frames",
        f"synthetic scenes: {len(scenes)} files, {sum(r.frames for r in scenes)} frames",
        "classes found:    " + (", ".join(f"{name} ({count} files)" for name, count in sorted(classes.items()))
                                or "none (containers and scalars only)"),
    ]
    for category in ("refused", "truncated", "not a pickle", "unreadable", "wrong kind"):
        files = [f"{r.path}: {r.detail}" for r in bad_files if r.problem == category]
        lines.append(f"{category + ':':17} {len(files)}")
        lines += _listed(files)
    referenced = sum(r.blobs for r in results)
    lines.append(f"sensor blobs:     {referenced} referenced, {missing_count} missing"
                 + (f" ({_by_sensor(by_sensor)})" if by_sensor else ""))
    lines += _listed(missing)
    if decode:
        lines.append(f"decoded images:   {len(undecodable)} failed to decode")
        lines += _listed(undecodable)
    else:
        lines.append("decoded images:   not checked (pass --decode)")
    lines.append(f"maps:             {maps if maps is not None else 'none'}: "
                 f"{len(present)} locations present ({', '.join(present) or '-'})")
    lines.append(f"other problems:   {len(problems)}")
    lines += _listed(problems)
    if not results:
        lines.append("no log or scene file found: is ROOT the OpenScene data root (navsim_logs/, sensor_blobs/)?")
    lines.append(f"result:           {'PROBLEMS FOUND' if wrong else 'OK'}")
    return "\n".join(lines), wrong


def _jobs(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def check_data_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wajepa check-data",
        description="Pre-flight check of an OpenScene/NAVSIM data tree: every log and scene pickle opened with the "
                    "restricted unpickler (nothing in them is run), sensor blobs and maps present. "
                    "Exit 0 when all is well, 1 when anything is wrong.",
    )
    parser.add_argument("root", type=Path, help="the data root (OPENSCENE_DATA_ROOT: navsim_logs/, sensor_blobs/, ...)")
    parser.add_argument("--split", help="check only navsim_logs/SPLIT and the synthetic-scene folders named SPLIT*")
    parser.add_argument("--maps", type=Path, help="nuPlan maps root (default: $NUPLAN_MAPS_ROOT, else ROOT/maps)")
    parser.add_argument("--decode", action="store_true", help="also decode every camera image (slow)")
    parser.add_argument("--jobs", type=_jobs, default=os.cpu_count() or 1, help="worker processes (default: all CPUs)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if not args.root.is_dir():
        parser.error(f"ROOT {args.root} is not a folder")
    if args.split is not None and (not args.split or "/" in args.split or args.split in (".", "..")):
        parser.error(f"--split must be a folder name under navsim_logs/, got {args.split!r}")
    try:
        tasks, folders, listing_problems = plan_tasks(args.root, args.split, args.decode)
        if args.split is not None and not folders:
            parser.error(f"--split {args.split}: neither {args.root / 'navsim_logs' / args.split} nor a "
                         f"{args.root}/{args.split}*/synthetic_scene_pickles folder exists")
        results = run_checks(tasks, args.jobs, progress=not args.no_progress)
    except KeyboardInterrupt:
        print("wajepa check-data: interrupted; nothing was written", file=sys.stderr)
        return 130
    except BrokenProcessPool as error:  # a worker killed (out of memory?): no summary can be trusted
        print(f"wajepa check-data: error: a worker process died ({error}); try fewer --jobs", file=sys.stderr)
        return 1
    summary, wrong = summarize(args.root, args.split, folders, results, listing_problems,
                               maps_root(args.root, args.maps), args.decode)
    print(summary)
    return 1 if wrong else 0
