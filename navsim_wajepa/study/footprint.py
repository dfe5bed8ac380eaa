"""How large a person is in the model's cameras, and who the plans hit: the pedestrian look of docs/study.md.

A study's held-out scenes of one situation (``pedestrian`` by default) are read again with the four model
cameras of their current frame, so each camera's calibration is the log's own. Every pedestrian box of the
current frame is projected into each camera. Its *footprint* is the area, in pixels of the image the model sees
(the camera image cropped to the study's aspect and resized to its image size, as ``data.cameras`` does), of the
rectangle around what of the box lies in front of the camera, projected and clipped to that image. The boxes are
in the ego frame, as the synthetic world writes them.

Per scene, :func:`pedestrian_look` gives two things:
- the declared figures: the people near the ego's ground-truth path, their largest footprint and distance, and
  each planner's collision rate and distance travelled;
- the persons the planners' samples actually hit, with their footprint at the current frame.

Nothing is trained or sampled again: the planners' predictions are their cells' ``cell.npz``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import shapely

from ..data.cameras import aspect_crop_box
from ..devkit import CAMERA_FIELD_NAMES, SensorConfig
from ..devkit.scene_loading import OpenSceneLogs
from ..devkit.training import scene_entries
from ..eval import openloop
from ..fileio import UsageError, atomic_write_text, check_output_file
from ..vehicle import MODEL_CAMERA_ORDER
from ..world.render import LIDAR_TO_EGO_TRANSLATION, NEAR_PLANE_M, box_corners
from ..world.situations import read_situations, situation_tags
from .protocol import PLANNER_KEYS
from .stage1 import TEST_SPLIT, study_scene_filter

NEAR_PATH_M = 5.0  # a person "near the path": box centre within this distance of the ground-truth path (or the ego)
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]  # box_corners' 12 edges


def in_front(corners: np.ndarray, near: float = NEAR_PLANE_M) -> np.ndarray:
    """``[K, 3]``: the part of a box (its 8 camera-frame ``corners``, in ``box_corners``' order) at depth ``z >=
    near`` (by default the renderer's near plane, so the part the world draws), as the points whose hull it is:
    the corners in front, and where the box's edges cross the near plane. Empty when the whole box is behind it."""
    depth = corners[:, 2]
    points = [corners[depth >= near]]
    for i, j in _EDGES:
        if (depth[i] - near) * (depth[j] - near) < 0:
            t = (near - depth[i]) / (depth[j] - depth[i])
            points.append((corners[i] + t * (corners[j] - corners[i]))[None])
    return np.concatenate(points)


def footprint_px(box_in_ego: Sequence[float], camera: Any, image_size: Tuple[int, int],
                 lidar_to_ego: Sequence[float] = LIDAR_TO_EGO_TRANSLATION) -> float:
    """Pixels a box covers in one camera at the model's ``image_size`` (H, W): the area of the rectangle around
    the projection of its part in front of the camera (:func:`in_front`), clipped to the image the model sees; 0
    when all of it is behind the camera.

    ``box_in_ego`` is in the ego frame, as the synthetic world's annotation boxes are; the camera is NAVSIM's
    ``Camera`` with its image, ``sensor2lidar_rotation`` / ``_translation`` (camera to lidar) and ``intrinsics``
    for that image. The image points are mapped as the model's input is made: the centred crop to the aspect of
    ``image_size`` (``data.cameras.aspect_crop_box``), then the resize to it."""
    rotation = np.asarray(camera.sensor2lidar_rotation, dtype=np.float64)
    translation = np.asarray(camera.sensor2lidar_translation, dtype=np.float64)
    box = np.asarray(box_in_ego, dtype=np.float64)
    in_lidar = box_corners(box[None, :3], box[None, 3:6], box[None, 6])[0] - np.asarray(lidar_to_ego, dtype=np.float64)
    in_camera = in_front((in_lidar - translation) @ rotation)  # R^T (p - t), row-wise
    if not len(in_camera):
        return 0.0
    height, width = (int(v) for v in np.asarray(camera.image).shape[:2])
    top, left, bottom, right = aspect_crop_box(height, width, int(image_size[0]), int(image_size[1]))
    uv = (in_camera @ np.asarray(camera.intrinsics, dtype=np.float64).T)[:, :2] / in_camera[:, 2:3]
    uv = (uv - [left, top]) * np.array([image_size[1] / (right - left), image_size[0] / (bottom - top)])
    low = np.clip(uv.min(axis=0), 0, [image_size[1], image_size[0]])
    high = np.clip(uv.max(axis=0), 0, [image_size[1], image_size[0]])
    return float(np.prod(np.maximum(high - low, 0.0)))


def largest_footprint(box_in_ego: Sequence[float], cameras: Mapping[str, Any], image_size: Tuple[int, int]) -> float:
    """The box's footprint in the camera where it is largest."""
    return max(footprint_px(box_in_ego, camera, image_size) for camera in cameras.values())


def _current_cameras(scene) -> Dict[str, Any]:
    """The model cameras of the scene's current frame; an error naming the scene and camera without an image."""
    frame = scene.frames[scene.scene_metadata.num_history_frames - 1]
    cameras = {name: getattr(frame.cameras, name) for name in MODEL_CAMERA_ORDER}
    for name, camera in cameras.items():
        if getattr(camera, "image", None) is None:
            raise UsageError(f"scene {scene.scene_metadata.initial_token} of log {scene.scene_metadata.log_name}: "
                             f"camera {name} has no image at the current frame (is its sensor blob missing?)")
    return cameras


def distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Metres from each ``points`` ``[K, 2]`` to the polyline ``path`` ``[P, 2]`` (its segments, not only its
    vertices)."""
    line = shapely.LineString(path) if len(path) > 1 else shapely.Point(path[0])
    return np.asarray(shapely.distance(line, shapely.points(np.asarray(points, dtype=np.float64).reshape(-1, 2))))


def _cells(out: Path, planner: str, seeds: Sequence[int]) -> List[Path]:
    """The done cells of ``planner`` at every training seed; an error naming the first that is not done."""
    cells = [out / "runs" / planner / f"seed_{seed}" for seed in seeds]
    for cell in cells:
        if not (cell / "cell.json").is_file() or not (cell / "cell.npz").is_file():
            raise UsageError(f"{out}: the cell {planner}/{cell.name} is not done (no {cell / 'cell.json'} and "
                             f"cell.npz); run the study with --planners {planner} first")
    return cells


def _predictions(cells: Sequence[Path]) -> np.ndarray:
    """``[training seeds x sampling seeds, N, 8, 3]``: the cells' held-out predictions, stacked."""
    arrays = []
    for cell in cells:
        with np.load(cell / "cell.npz", allow_pickle=False) as data:
            arrays.append(np.asarray(data["predictions"], dtype=np.float64))
    return np.concatenate(arrays)


def _study_settings(out: Path) -> Dict[str, Any]:
    """The study's settings from its ``results.json``, with the two the look reads checked."""
    results = out / "results.json"
    if not (out / "world" / "study_world.json").is_file() or not results.is_file():
        raise UsageError(f"{out}: not a study folder (expected world/study_world.json and results.json)")
    try:
        settings = json.loads(results.read_text()).get("settings")
    except (ValueError, AttributeError) as error:
        raise UsageError(f"{results}: expected the JSON object `wajepa study` writes ({error})") from error
    if not isinstance(settings, dict):
        raise UsageError(f"{results}: expected a 'settings' object, got {type(settings).__name__}")
    seeds, size = settings.get("training_seeds"), settings.get("image_size")
    if not isinstance(seeds, list) or not seeds or not all(isinstance(v, int) for v in seeds):
        raise UsageError(f"{results}: settings.training_seeds: expected a list of integers, got {seeds!r}")
    if not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
        raise UsageError(f"{results}: settings.image_size: expected [height, width] in pixels, got {size!r}")
    return settings


def _person_hits(scene, preds: Mapping[str, np.ndarray], cameras, image_size) -> List[Dict[str, Any]]:
    """Every pedestrian track of the next 8 frames that some sample hits: where it is at the current frame,
    its footprint there, and each planner's rate of hitting it."""
    nh = scene.scene_metadata.num_history_frames
    current = scene.frames[nh - 1].annotations
    future = scene.frames[nh:nh + 8]
    tracks = sorted({t for f in future for t, n in zip(f.annotations.track_tokens, f.annotations.names) if n == "pedestrian"})
    hits = []
    for track in tracks:
        per_step = openloop.future_boxes(scene, lambda t, _name, track=track: t == track)
        rates = {p: float(np.mean(openloop.collision_flags(samples, [per_step] * len(samples)))) for p, samples in preds.items()}
        if max(rates.values()) == 0.0:
            continue
        entry: Dict[str, Any] = {"track": track, "hit_rate": rates, "position_m": None, "footprint_px": 0.0}
        if track in current.track_tokens:
            box = np.asarray(current.boxes)[list(current.track_tokens).index(track)]
            entry.update(position_m=[round(float(box[0]), 2), round(float(box[1]), 2)],
                         footprint_px=largest_footprint(box, cameras, image_size))
        hits.append(entry)
    return hits


def pedestrian_look(out: Path, planners: Sequence[str] = ("regression", "regression_blind"), tag: str = "pedestrian",
                    near_path_m: float = NEAR_PATH_M) -> Dict[str, Any]:
    """The look, per held-out scene tagged ``tag`` of the study in ``out`` (see the module docstring)."""
    out = Path(out)
    if tag not in situation_tags():
        raise UsageError(f"--tag {tag!r}: expected one of {', '.join(situation_tags())}")
    unknown = [p for p in planners if p not in PLANNER_KEYS]
    if unknown:
        raise UsageError(f"--planners: unknown planner {unknown[0]!r}; expected keys of {', '.join(PLANNER_KEYS)}")
    settings = _study_settings(out)
    cells = {p: _cells(out, p, settings["training_seeds"]) for p in planners}
    image_size = tuple(int(v) for v in settings["image_size"])
    root = out / "world"
    scene_filter = study_scene_filter()
    poses = OpenSceneLogs.from_data_root(root, TEST_SPLIT, scene_filter=scene_filter, sensor_config=SensorConfig.build_no_sensors())
    entries = scene_entries(poses)
    tokens = [token for _, token, _ in entries]
    tags = read_situations(root / "synthetic_world" / TEST_SPLIT / "situations.json", [(log, t) for log, t, _ in entries])
    picked = [i for i, token in enumerate(tokens) if tags[token]["tag"] == tag]
    if not picked:
        raise UsageError(f"{out}: no held-out scene is tagged {tag!r}")
    preds = {}
    for p in planners:
        every = _predictions(cells[p])
        if every.shape[1] != len(tokens):
            raise UsageError(f"{out}: the cells of {p} hold predictions of {every.shape[1]} scenes; world/ has "
                             f"{len(tokens)} held-out scenes (were they trained on another world?)")
        preds[p] = every[:, picked]
    current = scene_filter.num_history_frames - 1
    cameras_only = SensorConfig(**{name: ([current] if name in MODEL_CAMERA_ORDER else False)
                                   for name in CAMERA_FIELD_NAMES}, lidar_pc=False)
    with_cameras = OpenSceneLogs.from_data_root(root, TEST_SPLIT, scene_filter=scene_filter, sensor_config=cameras_only)
    scenes = [with_cameras.get_scene_from_token(tokens[i]) for i in picked]
    boxes, _ = openloop.scene_geometry(scenes, root, TEST_SPLIT)
    rows = []
    for k, scene in enumerate(scenes):
        annotations = scene.frames[current].annotations
        gt = np.asarray(scene.get_future_trajectory(8).poses, dtype=np.float64)
        path = np.vstack([[0.0, 0.0], gt[:, :2]])
        cameras = _current_cameras(scene)
        pedestrians = [np.asarray(b, dtype=np.float64) for b, n in zip(annotations.boxes, annotations.names) if n == "pedestrian"]
        near = distance_to_path(np.array([b[:2] for b in pedestrians]).reshape(-1, 2), path) <= near_path_m
        people = [b for b, is_near in zip(pedestrians, near) if is_near]
        ped_boxes = openloop.future_boxes(scene, lambda _track, name: name == "pedestrian")
        row: Dict[str, Any] = {
            "token": tokens[picked[k]], "log": scene.scene_metadata.log_name,
            "responding_now": bool(tags[tokens[picked[k]]]["responding_now"]), "people_near_path": len(people),
            "largest_footprint_px": max([largest_footprint(b, cameras, image_size) for b in people], default=0.0),
            "nearest_m": min([float(np.hypot(b[0], b[1])) for b in people], default=None),
            "ground_truth_travel_m": float(np.hypot(*gt[-1, :2])), "planners": {}}
        for p, samples in preds.items():
            s = samples[:, k]
            row["planners"][p] = {
                "collision_rate": float(np.mean(openloop.collision_flags(s, [boxes[k]] * len(s)))),
                "pedestrian_collision_rate": float(np.mean(openloop.collision_flags(s, [ped_boxes] * len(s)))),
                "travel_m": float(np.mean(np.hypot(s[:, -1, 0], s[:, -1, 1])))}
        row["hits"] = _person_hits(scene, {p: v[:, k] for p, v in preds.items()}, cameras, image_size)
        rows.append(row)
    return {"study": str(out), "tag": tag, "image_size": list(image_size), "near_path_m": near_path_m,
            "planners": list(planners), "scenes": rows, "summary": look_summary(rows, planners)}


def look_summary(rows: Sequence[Mapping[str, Any]], planners: Sequence[str]) -> Dict[str, Any]:
    """Per phase (approach: the history does not show the response yet; responding) and over all scenes: the
    mean travel and collision rate of each planner; and the declared reading: the median largest footprint of
    the scenes where the first planner collides in at least half its samples."""
    phases = {"all": list(rows), "approach": [r for r in rows if not r["responding_now"]],
              "responding": [r for r in rows if r["responding_now"]]}
    out: Dict[str, Any] = {}
    for name, group in phases.items():
        if not group:
            continue
        out[name] = {"scenes": len(group), "ground_truth_travel_m": float(np.mean([r["ground_truth_travel_m"] for r in group]))}
        for p in planners:
            out[name][p] = {m: float(np.mean([r["planners"][p][m] for r in group]))
                            for m in ("travel_m", "collision_rate", "pedestrian_collision_rate")}
    colliding = [r for r in rows if r["planners"][planners[0]]["collision_rate"] >= 0.5]
    hit = [h["footprint_px"] for r in rows for h in r["hits"] if h["position_m"] is not None]
    out["declared"] = {"planner": planners[0], "scenes_colliding_at_least_half": len(colliding),
                       "median_largest_footprint_px": (float(np.median([r["largest_footprint_px"] for r in colliding]))
                                                       if colliding else None)}
    out["hit_persons"] = {"count": len(hit), "footprint_px_min": min(hit, default=None), "footprint_px_max": max(hit, default=None)}
    return out


def format_look(look: Mapping[str, Any]) -> str:
    """The per-scene table and the summary, as markdown."""
    planners = look["planners"]
    head = ["log", "responding", "people near path", "largest px", "nearest m", "gt travel m"]
    head += [f"{p} travel m" for p in planners] + [f"{p} collides" for p in planners] + ["persons hit (px at the current frame)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in look["scenes"]:
        hits = ", ".join("-" if h["position_m"] is None else f"{h['footprint_px']:.1f}" for h in r["hits"]) or "-"
        cells = [r["log"], str(r["responding_now"]), str(r["people_near_path"]), f"{r['largest_footprint_px']:.2f}",
                 "-" if r["nearest_m"] is None else f"{r['nearest_m']:.1f}", f"{r['ground_truth_travel_m']:.1f}"]
        cells += [f"{r['planners'][p]['travel_m']:.1f}" for p in planners]
        cells += [f"{r['planners'][p]['collision_rate']:.3f}" for p in planners] + [hits]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "```json", json.dumps(look["summary"], indent=1), "```"]
    return "\n".join(lines)


def footprint_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wajepa footprint",
        description="How many pixels the people of a study's held-out scenes of one situation take at the model's "
                    "image size, and whom the planners' samples hit (docs/study.md, the pedestrian look). Reads the "
                    "study folder only; trains and samples nothing.")
    parser.add_argument("study", type=Path, help="a `wajepa study --out` folder with the planners' done cells")
    parser.add_argument("--planners", default="regression,regression_blind",
                        help="comma-separated planner keys (default: regression,regression_blind); the first is the "
                             "one the declared reading names")
    parser.add_argument("--tag", default="pedestrian", help="the situation tag of the scenes (default: pedestrian)")
    parser.add_argument("--near-path", type=float, default=NEAR_PATH_M,
                        help=f"metres from the ground-truth path within which a person counts (default {NEAR_PATH_M})")
    parser.add_argument("--out", type=Path, help="also write the look as JSON here (atomically)")
    parser.add_argument("--force", action="store_true", help="let --out replace an existing file that is not JSON")
    args = parser.parse_args(argv)
    planners = [p for p in args.planners.split(",") if p]
    if not planners:
        raise UsageError("--planners: expected at least one planner key")
    if not args.near_path > 0:
        raise UsageError(f"--near-path: expected a positive number of metres, got {args.near_path}")
    if args.out is not None:
        check_output_file(args.out, [args.study], kinds=("JSON",), force=args.force)
    look = pedestrian_look(args.study, planners, args.tag, args.near_path)
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(look, indent=1) + "\n")
    print(format_look(look))
    return 0
