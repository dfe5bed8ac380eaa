"""The embedded synthetic driving world, written in the OpenScene on-disk format.

``write_world(out_dir, ...)`` procedurally builds, per log, a road network (curved two-way
roads with one or two lanes per direction, signalised four-way and T junctions, stub roads,
sidewalks, crosswalks, a car park), drives an ego vehicle along a route through it with an
IDM-style longitudinal controller (cruise, accelerate, brake behind a lead car, stop at red
lights, turn), adds other traffic (own routes, own speeds, obeying the lights), pedestrians
and parked cars, renders all 8 OpenScene pinhole cameras (``synthetic_render``) and writes:

- ``OUT/navsim_logs/<split>/<log>.pkl``: the list of frame dicts NAVSIM reads (2 Hz, µs);
- ``OUT/sensor_blobs/<split>/<log>/CAM_*/<token>.jpg`` and ``MergedPointCloud/<token>.pcd``;
- ``OUT/synthetic_world/<split>/<log>.pkl``: the road network, the ego track and the
  drivable area (shapely WKB, global coordinates) - the ground truth of the world;
- ``OUT/maps/``: nuPlan GPKG maps of the same roads (``maps.py``), for all four locations;
- ``OUT/navsim_config/train_test_split/``: NAVSIM split and scene-filter configs;
- with ``two_stage``: second-stage synthetic scenes (``Scene.save_to_disk`` format).

Conventions (nuPlan / OpenScene): ego frame = rear axle, x forward, y left, z up; headings CCW;
quaternions (w, x, y, z); box yaw and position in the frame's ego coordinates. Right-hand
traffic everywhere (the ``sg-one-north`` map only gets a placeholder road, see ``maps.py``).
Everything is written under a temporary sibling directory and renamed into place at the end.
Every pickle goes through ``write_portable_pickle``: it names no ``numpy._core`` / ``numpy.core``
module, so a world made under numpy 2 loads in NAVSIM's numpy-1 environment (as OpenScene does).
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import pickle
import shutil
import tempfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from shapely import wkb as shapely_wkb
from shapely.affinity import translate

from navsim_wajepa.fileio import write_portable_pickle
from navsim_wajepa.vehicle import (
    EGO_FRONT_OVERHANG,
    EGO_HEIGHT,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
)
from navsim_wajepa.world.geometry import (
    box_clearance,
    offset_polyline,
    wrap_angle,
)
from navsim_wajepa.world.locations import DRIVING_LOCATIONS, LOCATION_CRS, NUPLAN_MAP_LOCATIONS
from navsim_wajepa.world.network import (
    CROSSWALK_SETBACK,
    LANE_WIDTH,
    SPEED_LIMITS,
    RoadNetwork,
    generate_network,
)
from navsim_wajepa.world.render import (
    BOX_PLAIN,
    BOX_VEHICLE,
    LIDAR_TO_EGO_TRANSLATION,
    OPENSCENE_CAMERA_NAMES,
    SURFACE_CARPARK,
    SURFACE_DRIVEWAY,
    SURFACE_JUNCTION,
    SURFACE_ROAD,
    SURFACE_SIDEWALK,
    SURFACE_WHITE,
    SURFACE_YELLOW,
    BoxSet,
    CameraSpec,
    GroundRaster,
    PaintLine,
    PaintPolygon,
    WorldRenderer,
    camera_rig,
    encode_pcd,
    lidar_rays,
    simulate_lidar,
)
from navsim_wajepa.world.traffic import (
    FRAME_INTERVAL_S,
    SIM_DT,
    STEPS_PER_FRAME,
    EgoTrack,
    LanePath,
    Track,
    TrafficLights,
    junction_events,
    simulate_ego,
    simulate_traffic,
)

__all__ = [
    "OPENSCENE_CAMERA_NAMES",
    "NUPLAN_MAP_LOCATIONS",
    "WorldInfo",
    "write_world",
    "make_world_cli",
    "load_world_geometry",
]

WORLD_FORMAT_VERSION = 1
CELL_SIZE_M = 5_000.0  # every log's world lives in its own cell of this size
CELL_GRID = 127  # cells per row of the layout grid
MAX_LOGS_PER_SPLIT = 1000



def stable_token(*parts: object, length: int = 16) -> str:
    """Deterministic hex token of ``length`` characters from the given parts."""
    digest = hashlib.sha1("/".join(str(p) for p in parts).encode("utf8")).hexdigest()
    while len(digest) < length:
        digest += hashlib.sha1(digest.encode("utf8")).hexdigest()
    return digest[:length]


# --------------------------------------------------------------------------------------------
# One log: world, frames, sensors
# --------------------------------------------------------------------------------------------


def _route_length_needed(num_frames: int, start_offset: float) -> float:
    duration = (num_frames - 1) * FRAME_INTERVAL_S
    return start_offset + max(SPEED_LIMITS) * 1.05 * duration + 160.0


@dataclass
class LogWorld:
    log_name: str
    split: str
    location: str
    origin: np.ndarray  # global (easting, northing) of the local world origin
    id_base: int
    start_us: int
    num_frames: int
    net: RoadNetwork
    route: List[int]
    ego: EgoTrack
    tracks: List[Track]
    lights: TrafficLights
    static_boxes: BoxSet
    light_heads: List[Tuple[int, int, np.ndarray, float]]  # (junction, phase, centre xyz, yaw)

    @property
    def frame_tokens(self) -> List[str]:
        return [stable_token(self.log_name, "frame", k) for k in range(self.num_frames)]


def _cell_of(split: str, log_index: int) -> int:
    if not 0 <= log_index < MAX_LOGS_PER_SPLIT:
        raise ValueError(f"at most {MAX_LOGS_PER_SPLIT} logs per split, got log index {log_index}")
    return (zlib.crc32(split.encode("utf8")) % 16) * MAX_LOGS_PER_SPLIT + log_index


def _build_log_world(split: str, log_index: int, seed: int, num_frames: int) -> LogWorld:
    rng = np.random.default_rng([int(seed), int(log_index), 7919])
    log_name = f"synthetic_{split}_s{seed}_{log_index:04d}"
    location = DRIVING_LOCATIONS[(log_index + seed) % len(DRIVING_LOCATIONS)]
    cell = _cell_of(split, log_index)
    _, base_e, base_n = LOCATION_CRS[location]
    origin = np.array([base_e + (cell % CELL_GRID) * CELL_SIZE_M, base_n + (cell // CELL_GRID) * CELL_SIZE_M])
    id_base = (cell + 1) * 100_000
    start_offset = 45.0
    net, route = generate_network(rng, id_base, _route_length_needed(num_frames, start_offset))
    num_steps = (num_frames - 1) * STEPS_PER_FRAME
    ego, lead, lights = simulate_ego(net, route, rng, num_steps, start_offset)
    tracks = simulate_traffic(net, rng, ego, lights, lead, num_steps)
    extent = np.abs(np.concatenate([ego.xy] + [j.centre[None] for j in net.junctions.values()])).max()
    if extent > CELL_SIZE_M / 2 - 300:
        raise ValueError(f"log {log_name}: the world ({extent:.0f} m) does not fit its {CELL_SIZE_M:.0f} m cell; use fewer frames")
    static_boxes, light_heads = _static_scenery(net)
    start_us = 1_622_000_000_000_000 + (int(seed) % 365) * 86_400_000_000 + log_index * 3_600_000_000
    return LogWorld(log_name, split, location, origin, id_base, start_us, num_frames, net, route, ego, tracks, lights, static_boxes, light_heads)


def _static_scenery(net: RoadNetwork) -> Tuple[BoxSet, List[Tuple[int, int, np.ndarray, float]]]:
    centres, sizes, yaws, colours = [], [], [], []
    for b in net.buildings:
        centres.append(b.centre)
        sizes.append(b.size)
        yaws.append(b.yaw)
        colours.append(b.colour)
    heads = []
    pole_colour = np.array([60, 62, 66])
    for junction in net.junctions.values():
        for arm in junction.arms.values():
            d = arm.inward
            lateral = np.array([-d[1], d[0]])
            base = junction.centre + d * (junction.half_size + 1.0)
            pole = base - lateral * (junction.half_size - 1.0)
            head = base - lateral * (arm.half_width / 2)
            yaw_d = float(np.arctan2(d[1], d[0]))
            centres += [np.array([pole[0], pole[1], 3.2]), np.array([(pole[0] + head[0]) / 2, (pole[1] + head[1]) / 2, 6.3])]
            sizes += [np.array([0.25, 0.25, 6.4]), np.array([np.linalg.norm(pole - head), 0.15, 0.15])]
            yaws += [yaw_d, yaw_d + np.pi / 2]
            colours += [pole_colour, pole_colour]
            heads.append((junction.fid, arm.phase, np.array([head[0], head[1], 5.6]), yaw_d))
    if not centres:
        return BoxSet.empty(), heads
    n = len(centres)
    return BoxSet(np.array(centres, float), np.array(sizes, float), np.array(yaws, float), np.array(colours, np.uint8), np.full(n, BOX_PLAIN)), heads


def _paint_layers(net: RoadNetwork) -> List[object]:
    """What the ground raster shows, in painting order: surfaces, lane markings, then stop
    lines, crosswalk stripes and parking lines on top."""
    items: List[object] = []
    for p in net.walkways.values():
        items.append(PaintPolygon(SURFACE_SIDEWALK, np.asarray(p.exterior.coords)))
    for p in net.carparks.values():
        items.append(PaintPolygon(SURFACE_CARPARK, np.asarray(p.exterior.coords)))
    for p in net.generic_areas.values():
        items.append(PaintPolygon(SURFACE_DRIVEWAY, np.asarray(p.exterior.coords)))
    for road in net.roads.values():
        items.append(PaintPolygon(SURFACE_ROAD, np.asarray(road.polygon.exterior.coords)))
    for junction in net.junctions.values():
        items.append(PaintPolygon(SURFACE_JUNCTION, np.asarray(junction.polygon.exterior.coords)))
    for road in net.roads.values():
        ref, h, n = road.ref, road.heading, road.num_lanes
        for side in (0.18, -0.18):
            items.append(PaintLine(SURFACE_YELLOW, offset_polyline(ref, h, side), 0.15))
        for k in range(1, n):
            for sign in (1.0, -1.0):
                items.append(PaintLine(SURFACE_WHITE, offset_polyline(ref, h, sign * k * LANE_WIDTH), 0.15, dash_m=(3.0, 6.0)))
        for sign in (1.0, -1.0):
            items.append(PaintLine(SURFACE_WHITE, offset_polyline(ref, h, sign * (n * LANE_WIDTH - 0.3)), 0.15))
    for junction in net.junctions.values():
        for arm in junction.arms.values():
            d, e = arm.inward, arm.edge_point
            lateral = np.array([-d[1], d[0]])
            c0, c1 = CROSSWALK_SETBACK
            items.append(PaintPolygon(SURFACE_ROAD, np.array([e - d * (c1 + 0.1) + lateral * arm.half_width, e - d * (c1 + 0.1) - lateral * arm.half_width,
                                                              e - lateral * arm.half_width, e + lateral * arm.half_width])))
            for off in np.arange(-arm.half_width + 0.5, arm.half_width - 0.2, 1.2):
                q = e + lateral * off
                items.append(PaintPolygon(SURFACE_WHITE, np.array([q - d * c1, q - d * c1 + lateral * 0.6, q - d * c0 + lateral * 0.6, q - d * c0])))
    for p in net.stop_lines.values():
        items.append(PaintPolygon(SURFACE_WHITE, np.asarray(p.exterior.coords)))
    for lot in net.carparks.values():
        corners = np.asarray(lot.exterior.coords)[:4]
        along = corners[1] - corners[0]
        across = corners[3] - corners[0]
        u = across / np.linalg.norm(across)
        for k in range(int(np.linalg.norm(along) // 2.8) + 1):
            p0 = corners[0] + along / np.linalg.norm(along) * (k * 2.8)
            for a0, a1 in ((0.0, 5.5), (np.linalg.norm(across) - 5.5, np.linalg.norm(across))):
                items.append(PaintLine(SURFACE_WHITE, np.array([p0 + u * a0, p0 + u * a1]), 0.12))
    return items


def _light_head_boxes(world: LogWorld, t: float) -> BoxSet:
    if not world.light_heads:
        return BoxSet.empty()
    centres, colours, yaws = [], [], []
    for junction_fid, phase, centre, yaw in world.light_heads:
        red = world.lights.is_red(junction_fid, phase, t)
        centres.append(centre)
        colours.append([235, 30, 30] if red else [40, 225, 70])
        yaws.append(yaw)
    n = len(centres)
    return BoxSet(np.array(centres), np.tile([0.45, 0.45, 1.1], (n, 1)), np.array(yaws), np.array(colours, np.uint8), np.full(n, BOX_PLAIN))


def _object_boxes(world: LogWorld, step: int) -> BoxSet:
    sel = [t for t in world.tracks if t.valid[step]]
    if not sel:
        return BoxSet.empty()
    centre = np.array([[t.xy[step, 0], t.xy[step, 1], t.size[2] / 2] for t in sel])
    kind = np.array([BOX_VEHICLE if t.name == "vehicle" else BOX_PLAIN for t in sel])
    return BoxSet(centre, np.array([t.size for t in sel]), np.array([t.heading[step] for t in sel]), np.array([t.colour for t in sel], np.uint8), kind)


def _yaw_quaternion(yaw: float) -> np.ndarray:
    """(w, x, y, z) of a rotation about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def _driving_command(net: RoadNetwork, path: LanePath, s: float, lookahead: float = 40.0) -> np.ndarray:
    """One-hot (left, forward, right, unknown) from the route ahead: the maneuver of the next
    junction turn that starts within ``lookahead`` metres (or that the ego is in)."""
    command = np.zeros(4, dtype=np.int64)
    for k, fid in enumerate(path.lane_fids):
        lane = net.lanes[fid]
        if lane.is_connector and lane.maneuver in ("left", "right") and path.lane_end[k] > s and path.lane_start[k] - s < lookahead:
            command[0 if lane.maneuver == "left" else 2] = 1
            return command
    command[1] = 1
    return command


def _route_ahead(net: RoadNetwork, route: List[int], path: LanePath, s: float) -> List[str]:
    group = net.lanes[path.lane_at(s)].group_fid
    idx = route.index(group) if group in route else 0
    return [str(g) for g in route[idx:]]


def _traffic_light_states(world: LogWorld, ego_xy: np.ndarray, t: float, radius: float = 150.0) -> List[Tuple[int, bool]]:
    states = []
    net = world.net
    for junction in net.junctions.values():
        if np.linalg.norm(junction.centre - ego_xy) > radius:
            continue
        for group in net.groups.values():
            if group.is_connector and group.intersection_fid == junction.fid:
                arm = next(a for a in junction.arms.values() if a.in_group == group.from_group)
                red = bool(world.lights.is_red(junction.fid, arm.phase, t))
                states.extend((int(f), red) for f in group.lane_fids)
    return states


def _annotations(world: LogWorld, step: int, frame_idx: int, pose: Tuple[float, float, float], radius: float = 80.0, frame_key: str = "") -> Dict[str, object]:
    x, y, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    boxes, names, vels, inst, track_tokens = [], [], [], [], []
    for t in world.tracks:
        if not t.valid[step]:
            continue
        dx, dy = t.xy[step, 0] - x, t.xy[step, 1] - y
        if math.hypot(dx, dy) > radius:
            continue
        lx, ly = dx * c + dy * s, -dx * s + dy * c
        rel_yaw = float(wrap_angle(t.heading[step] - yaw))
        boxes.append([lx, ly, t.size[2] / 2, t.size[0], t.size[1], t.size[2], rel_yaw])
        v = t.speed[step]
        vx, vy = v * np.cos(t.heading[step]), v * np.sin(t.heading[step])
        vels.append([vx * c + vy * s, -vx * s + vy * c, 0.0])
        names.append(t.name)
        track = stable_token(world.log_name, "track", t.token)
        track_tokens.append(track)
        inst.append(stable_token(world.log_name, "instance", t.token, frame_idx, frame_key))
    return {
        "gt_boxes": np.array(boxes, dtype=np.float32).reshape(-1, 7),
        "gt_names": np.array(names, dtype=object) if names else np.zeros(0, dtype=object),
        "gt_velocity_3d": np.array(vels, dtype=np.float32).reshape(-1, 3),
        "instance_tokens": inst,
        "track_tokens": track_tokens,
    }


def _camera_entries(rig: Sequence[CameraSpec], log_name: str, token: str) -> Dict[str, Dict[str, object]]:
    return {
        spec.name: {
            "data_path": f"{log_name}/{spec.name}/{token}.jpg",
            "sensor2lidar_rotation": spec.cam_to_lidar_rotation,
            "sensor2lidar_translation": spec.cam_to_lidar_translation,
            "cam_intrinsic": spec.intrinsic.copy(),
            "distortion": np.zeros(5),
        }
        for spec in rig
    }


def _write_sensors(
    root: Path, log_name: str, token: str, images: Dict[str, np.ndarray], points: Optional[np.ndarray], quality: int
) -> None:
    import simplejpeg

    for name, img in images.items():
        (root / log_name / name).mkdir(parents=True, exist_ok=True)
        data = simplejpeg.encode_jpeg(np.ascontiguousarray(img), quality=quality, colorspace="RGB")
        (root / log_name / name / f"{token}.jpg").write_bytes(data)
    if points is not None:
        (root / log_name / "MergedPointCloud").mkdir(parents=True, exist_ok=True)
        (root / log_name / "MergedPointCloud" / f"{token}.pcd").write_bytes(encode_pcd(points))


def _make_renderer(world: LogWorld, rig: Sequence[CameraSpec]) -> WorldRenderer:
    rng = np.random.default_rng([zlib.crc32(world.log_name.encode("utf8")), 17])
    driven = world.ego.xy
    lo, hi = driven.min(axis=0) - 160.0, driven.max(axis=0) + 160.0
    # 10 cm texels; small images (width < 256 px) cannot show that detail, 20 cm is 4x cheaper
    resolution = 0.1 if rig[0].width >= 256 else 0.2
    raster = GroundRaster.build((lo[0], lo[1], hi[0], hi[1]), _paint_layers(world.net), rng, resolution=resolution)
    return WorldRenderer(rig, raster)


def _ego_frame_dict(
    world: LogWorld, rig: Sequence[CameraSpec], frame_idx: int, tokens: List[str], scene_token: str
) -> Dict[str, object]:
    ego, step = world.ego, frame_idx * STEPS_PER_FRAME
    x, y = ego.xy[step]
    yaw = float(wrap_angle(ego.heading[step]))
    v, a, kappa = float(ego.v[step]), float(ego.a[step]), float(ego.kappa[step])
    gx, gy = x + world.origin[0], y + world.origin[1]
    t = step * SIM_DT
    token = tokens[frame_idx]
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
    ego2global = _pose_matrix(rot, np.array([gx, gy, 0.0]))
    lidar2ego = _pose_matrix(np.eye(3), LIDAR_TO_EGO_TRANSLATION)
    quat = _yaw_quaternion(yaw)
    can_bus = np.concatenate([[gx, gy, 0.0], quat, [a, v * v * kappa, 9.81], [0.0, 0.0, v * kappa], [v, 0.0, 0.0], [0.0, 0.0]])
    return {
        "token": token,
        "frame_idx": frame_idx,
        "timestamp": int(world.start_us + frame_idx * int(FRAME_INTERVAL_S * 1e6)),
        "log_name": world.log_name,
        "log_token": stable_token(world.log_name, "log"),
        "scene_name": f"{world.log_name}-scene-0000",
        "scene_token": scene_token,
        "map_location": world.location,
        "roadblock_ids": _route_ahead(world.net, world.route, ego.path, float(ego.s[step])),
        "vehicle_name": "synthetic-pacifica",
        "can_bus": can_bus,
        "lidar_path": f"{world.log_name}/MergedPointCloud/{token}.pcd",
        "lidar2ego_translation": LIDAR_TO_EGO_TRANSLATION.copy(),
        "lidar2ego_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
        "ego2global_translation": np.array([gx, gy, 0.0]),
        "ego2global_rotation": quat,
        "ego2global": ego2global,
        "lidar2ego": lidar2ego,
        "lidar2global": ego2global @ lidar2ego,
        "ego_dynamic_state": [v, 0.0, a, v * v * kappa],
        "traffic_lights": _traffic_light_states(world, ego.xy[step], t),
        "driving_command": _driving_command(world.net, ego.path, float(ego.s[step])),
        "cams": _camera_entries(rig, world.log_name, token),
        "sample_prev": tokens[frame_idx - 1] if frame_idx > 0 else None,
        "sample_next": tokens[frame_idx + 1] if frame_idx + 1 < len(tokens) else None,
        "anns": _annotations(world, step, frame_idx, (x, y, yaw)),
    }


def _render_log(
    world: LogWorld, renderer: WorldRenderer, sensor_root: Path, write_lidar: bool, quality: int, progress=None
) -> List[Dict[str, object]]:
    """Frame dicts of the log; images (and lidar) written under ``sensor_root``."""
    rig = renderer.rig
    rays = lidar_rays() if write_lidar else None
    tokens = world.frame_tokens
    scene_token = stable_token(world.log_name, "scene", 0)
    frames = []
    for k in range(world.num_frames):
        step = k * STEPS_PER_FRAME
        pose = (float(world.ego.xy[step, 0]), float(world.ego.xy[step, 1]), float(world.ego.heading[step]))
        _render_frame(world, renderer, rays, pose, step, sensor_root, tokens[k], quality)
        frames.append(_ego_frame_dict(world, rig, k, tokens, scene_token))
        if progress is not None:
            progress.update(1)
    return frames


def _render_frame(world: LogWorld, renderer: WorldRenderer, rays, pose, step: int, sensor_root: Path, token: str, quality: int) -> None:
    boxes = BoxSet.concat([world.static_boxes, _light_head_boxes(world, step * SIM_DT), _object_boxes(world, step)])
    images = renderer.render(pose, boxes)
    points = simulate_lidar(pose, boxes, rays) if rays is not None else None
    _write_sensors(sensor_root, world.log_name, token, images, points, quality)


def _world_record(world: LogWorld) -> Dict[str, object]:
    """What ``OUT/synthetic_world/<split>/<log>.pkl`` holds: the ground truth of the world."""
    drivable = world.net.drivable_area()
    ego = world.ego
    return {
        "format_version": WORLD_FORMAT_VERSION,
        "log_name": world.log_name,
        "split": world.split,
        "map_location": world.location,
        "crs": LOCATION_CRS[world.location][0],
        "origin": world.origin.copy(),
        "id_base": world.id_base,
        "network": asdict(world.net),
        "route": [str(g) for g in world.route],
        "drivable_area_wkb": shapely_wkb.dumps(translate(drivable, world.origin[0], world.origin[1])),
        "ego": {
            "time_s": np.arange(len(ego.s)) * SIM_DT,
            "x": ego.xy[:, 0] + world.origin[0],
            "y": ego.xy[:, 1] + world.origin[1],
            "heading": wrap_angle(ego.heading),
            "speed": ego.v.copy(),
            "accel": ego.a.copy(),
            "curvature": ego.kappa.copy(),
            "lane_fids": [int(f) for f in ego.path.lane_fids],
        },
        "frame_tokens": world.frame_tokens,
    }


def load_world_geometry(out_dir, split: str, log_name: str) -> Dict[str, object]:
    """The world record of a log, with ``drivable_area`` as a shapely geometry (global coords)."""
    path = Path(out_dir) / "synthetic_world" / split / f"{log_name}.pkl"
    if not path.is_file():
        raise FileNotFoundError(f"no synthetic world record at {path} (expected from write_world)")
    with open(path, "rb") as f:
        record = pickle.load(f)
    record["drivable_area"] = shapely_wkb.loads(record["drivable_area_wkb"])
    return record


# --------------------------------------------------------------------------------------------
# Two-stage (second-stage synthetic scenes, Scene.save_to_disk format)
# --------------------------------------------------------------------------------------------

TWO_STAGE_NUM_FUTURE = 8
TWO_STAGE_VARIANTS = ((0.0, 0.0), (0.4, -3.0), (-0.4, 3.0))  # (lateral [m], longitudinal [m]) ego offsets


def _perturbed_ego(world: LogWorld, first_step: int, last_step: int, t_join: float, lateral: float, longitudinal: float):
    """Ego states over steps [first_step, last_step] shifted by (lateral, longitudinal) up to
    ``t_join`` and blended back onto the logged track over the next 3 s. Returns xy, heading,
    ego-frame velocity (T, 2) and acceleration (T, 2), arc length."""
    ego = world.ego
    steps = np.arange(max(first_step - 2, 0), min(last_step + 2, len(ego.s) - 1) + 1)
    t = steps * SIM_DT
    weight = np.where(t <= t_join, 1.0, 0.5 * (1 + np.cos(np.pi * np.clip((t - t_join) / 3.0, 0.0, 1.0))))
    v_join = float(np.interp(t_join, np.arange(len(ego.v)) * SIM_DT, ego.v))
    s = ego.s[steps] + longitudinal * min(1.0, v_join / 8.0) * weight
    x, y, h, _ = ego.path.pose(s)
    xy = np.stack([x, y], axis=1) + (lateral * weight)[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=1)
    vel = np.gradient(xy, SIM_DT, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    heading = np.where(speed > 0.3, np.arctan2(vel[:, 1], vel[:, 0]), h)
    heading = np.unwrap(heading)
    acc = np.gradient(vel, SIM_DT, axis=0)
    c, sn = np.cos(heading), np.sin(heading)
    vel_ego = np.stack([vel[:, 0] * c + vel[:, 1] * sn, -vel[:, 0] * sn + vel[:, 1] * c], axis=1)
    acc_ego = np.stack([acc[:, 0] * c + acc[:, 1] * sn, -acc[:, 0] * sn + acc[:, 1] * c], axis=1)
    keep = (steps >= first_step) & (steps <= last_step)
    return steps[keep], xy[keep], heading[keep], vel_ego[keep], acc_ego[keep], s[keep]


def _two_stage_picks(candidates: Sequence[int], count: int) -> List[int]:
    """Up to ``count`` current frames c spread over ``candidates`` (increasing), at least 2
    apart: each mapping entry uses frames c and c - 1, and NAVSIM's two-stage aggregation
    (``run_pdm_score.py``) indexes scores by token, so no frame may serve two entries."""
    picks: List[int] = []
    if not candidates:
        return picks
    for position in np.linspace(0, len(candidates) - 1, max(1, count)):
        c = max(candidates[int(round(position))], picks[-1] + 2 if picks else candidates[0])
        if c > candidates[-1]:
            break
        if not picks or c != picks[-1]:
            picks.append(c)
    return picks


def _two_stage_for_log(
    world: LogWorld, renderer: WorldRenderer, sensor_root: Path, scenes_dir: Path, scenes_per_log: int,
    write_lidar: bool, quality: int,
) -> Tuple[List[list], List[str], List[str]]:
    """Second-stage scenes for a few stage-one scenes of the log. Returns (mapping entries
    [now, prev, [[s2_now, s2_prev], ...]], stage-one tokens, synthetic initial tokens)."""
    nh, nf = 4, TWO_STAGE_NUM_FUTURE
    n = world.num_frames
    candidates = list(range(nh, n - 2 * nf))  # current frame c: c-1 has history, c + 2 nf fits the log
    if not candidates:
        return [], [], []
    picks = _two_stage_picks(candidates, scenes_per_log)
    tokens = world.frame_tokens
    rays = lidar_rays() if write_lidar else None
    ego_size = np.array([EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT])
    events = junction_events(world.net, world.ego.path)
    mapping, stage_one, synthetic = [], [], []
    for c in picks:
        pairs = []
        first_frame, last_frame = c + nh, c + 2 * nf  # frames of the perturbed track
        for vi, (lateral, longitudinal) in enumerate(TWO_STAGE_VARIANTS):
            steps, xy, heading, vel, acc, s = _perturbed_ego(
                world, first_frame * STEPS_PER_FRAME, last_frame * STEPS_PER_FRAME, (c + nf) * FRAME_INTERVAL_S, lateral, longitudinal)
            centre = xy + EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], axis=1)
            valid = np.ones(len(steps), bool)
            if any(box_clearance(centre, heading, ego_size, valid, t.xy[steps], t.heading[steps], t.size, t.valid[steps]) < 0.2 for t in world.tracks):
                continue
            if any(world.lights.is_red(j, ph, k * SIM_DT) and s_line - 0.3 < sk + EGO_FRONT_OVERHANG < s_line + 40.0
                   for j, s_line, ph in events for k, sk in zip(steps, s)):
                continue
            frame_tokens = {f: stable_token(world.log_name, "two-stage", c, vi, f, length=17) for f in range(first_frame, last_frame + 1)}
            frame_dicts = {}
            for f in range(first_frame, last_frame + 1):
                i = int(np.searchsorted(steps, f * STEPS_PER_FRAME))
                pose = (float(xy[i, 0]), float(xy[i, 1]), float(heading[i]))
                _render_frame(world, renderer, rays, pose, f * STEPS_PER_FRAME, sensor_root, frame_tokens[f], quality)
                frame_dicts[f] = _synthetic_frame(world, renderer.rig, f, frame_tokens[f], pose, vel[i], acc[i], float(s[i]), write_lidar, f"s2-{c}-{vi}")
            now_token, prev_token = frame_tokens[c + nf], frame_tokens[c + nf - 1]
            for initial, original, original_initial in ((c + nf, tokens[c + nf], tokens[c]), (c + nf - 1, tokens[c + nf - 1], tokens[c - 1])):
                scene = {
                    "scene_metadata": {
                        "log_name": world.log_name, "scene_token": frame_tokens[initial], "map_name": world.location,
                        "initial_token": frame_tokens[initial], "num_history_frames": nh, "num_future_frames": nf,
                        "corresponding_original_scene": original, "corresponding_original_initial_token": original_initial,
                    },
                    "frames": [frame_dicts[f] for f in range(initial - nh + 1, initial + nf + 1)],
                    "extended_traffic_light_data": None,
                    "extended_detections_tracks": None,
                }
                write_portable_pickle(scenes_dir / f"{frame_tokens[initial]}.pkl", scene)
            pairs.append([now_token, prev_token])
            synthetic += [now_token, prev_token]
        if pairs:
            mapping.append([tokens[c], tokens[c - 1], pairs])
            stage_one += [tokens[c], tokens[c - 1]]
    return mapping, stage_one, synthetic


def _synthetic_frame(world: LogWorld, rig, frame_idx: int, token: str, pose, vel, acc, s: float, write_lidar: bool, key: str) -> Dict[str, object]:
    x, y, yaw = pose
    step = frame_idx * STEPS_PER_FRAME
    anns = _annotations(world, step, frame_idx, pose, frame_key=key)
    cams = _camera_entries(rig, world.log_name, token)
    return {
        "token": token,
        "timestamp": int(world.start_us + frame_idx * int(FRAME_INTERVAL_S * 1e6)),
        "roadblock_ids": _route_ahead(world.net, world.route, world.ego.path, s),
        "traffic_lights": _traffic_light_states(world, np.array([x, y]), step * SIM_DT),
        "annotations": {
            "boxes": anns["gt_boxes"], "names": list(anns["gt_names"]), "velocity_3d": anns["gt_velocity_3d"],
            "instance_tokens": anns["instance_tokens"], "track_tokens": anns["track_tokens"],
        },
        "ego_status": {
            "ego_pose": np.array([x + world.origin[0], y + world.origin[1], float(wrap_angle(yaw))], dtype=np.float64),
            "ego_velocity": np.asarray(vel, dtype=np.float32),
            "ego_acceleration": np.asarray(acc, dtype=np.float32),
            "driving_command": _driving_command(world.net, world.ego.path, s),
            "in_global_frame": True,
        },
        "lidar_path": f"{world.log_name}/MergedPointCloud/{token}.pcd" if write_lidar else None,
        "camera_dict": {name.lower(): entry for name, entry in cams.items()},
    }


# --------------------------------------------------------------------------------------------
# NAVSIM configs, the public entry point and the CLI
# --------------------------------------------------------------------------------------------


def _q(value: str) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def _yaml_list(key: str, items: Optional[Sequence[str]]) -> str:
    if items is None:
        return f"{key}: null\n"
    if not items:
        return f"{key}: []\n"
    return f"{key}:\n" + "".join(f"  - {_q(i)}\n" for i in items)


def _scene_filter_yaml(log_names: Sequence[str], num_future: int, tokens=None, synthetic_tokens=None) -> str:
    text = (
        "# written by `wajepa make-world` (navsim_wajepa.data.synthetic)\n"
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\n"
        f"num_history_frames: 4\nnum_future_frames: {num_future}\nframe_interval: 1\nhas_route: true\nmax_scenes: null\n"
    )
    text += _yaml_list("log_names", list(log_names)) + _yaml_list("tokens", tokens)
    if synthetic_tokens is not None:
        text += "include_synthetic_scenes: true\n"
        text += _yaml_list("synthetic_scene_tokens", synthetic_tokens)
        text += _yaml_list("reactive_synthetic_initial_tokens", synthetic_tokens)
    return text


def _split_yaml(filter_name: str, data_split: str, mapping: Optional[List[list]] = None) -> str:
    text = f"# written by `wajepa make-world` (navsim_wajepa.data.synthetic)\ndefaults:\n  - scene_filter: {filter_name}\n\ndata_split: {data_split}\n"
    if mapping is not None:
        text += "reactive_all_mapping:\n"
        for now, prev, pairs in mapping:
            text += f"- - {_q(now)}\n  - {_q(prev)}\n  -"
            for k, (s_now, s_prev) in enumerate(pairs):
                text += f"{' ' if k == 0 else '    '}- - {_q(s_now)}\n      - {_q(s_prev)}\n"
    return text


@dataclass
class WorldInfo:
    """What ``write_world`` wrote, and how to point NAVSIM at it."""

    out_dir: Path
    split: str
    log_names: List[str]
    map_locations: Dict[str, str]
    frame_tokens: Dict[str, List[str]]
    num_frames: int
    image_size: Tuple[int, int]
    maps_written: bool
    split_config: str
    two_stage_config: Optional[str] = None
    two_stage_mapping: List[list] = field(default_factory=list)
    synthetic_scene_tokens: List[str] = field(default_factory=list)

    @property
    def logs_dir(self) -> Path:
        return self.out_dir / "navsim_logs" / self.split

    @property
    def sensor_dir(self) -> Path:
        return self.out_dir / "sensor_blobs" / self.split

    @property
    def world_dir(self) -> Path:
        return self.out_dir / "synthetic_world" / self.split

    @property
    def maps_root(self) -> Path:
        return self.out_dir / "maps"

    @property
    def config_dir(self) -> Path:
        return self.out_dir / "navsim_config"

    @property
    def two_stage_dir(self) -> Path:
        return self.out_dir / f"{self.split}_two_stage"

    def environment(self) -> Dict[str, str]:
        return {
            "OPENSCENE_DATA_ROOT": str(self.out_dir),
            "NUPLAN_MAPS_ROOT": str(self.maps_root),
            "NAVSIM_EXP_ROOT": str(self.out_dir / "exp"),
        }

    def hydra_searchpath(self) -> str:
        return f"hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{self.config_dir}]"

    def navsim_commands(self, agent: str = "constant_velocity_agent") -> List[str]:
        script = "python $NAVSIM_DEVKIT_ROOT/navsim/planning/script"
        sp = f"'{self.hydra_searchpath()}'"
        cpu = ("trainer.params.accelerator=cpu trainer.params.strategy=auto trainer.params.precision=32 "
               "dataloader.params.num_workers=0 dataloader.params.prefetch_factor=null")
        split = f"train_test_split={self.split_config}"
        # NAVSIM intersects the split's logs with cfg.train_logs / cfg.val_logs (its navtrain
        # log lists), so training on the synthetic logs must name them.
        names = sorted(self.log_names)
        train_names, val_names = (names[:-1], names[-1:]) if len(names) > 1 else (names, names)
        logs = f"'train_logs=[{','.join(train_names)}]' 'val_logs=[{','.join(val_names)}]'"
        cmds = [
            f"{script}/run_dataset_caching.py {split} {sp} agent=ego_status_mlp_agent experiment_name=synthetic_dataset_caching worker=sequential",
            f"{script}/run_training.py {split} {sp} agent=ego_status_mlp_agent experiment_name=synthetic_training {logs} trainer.params.max_epochs=1 {cpu}",
            f"{script}/run_metric_caching.py {split} {sp} metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_{self.split} worker=sequential",
            f"{script}/run_pdm_score_one_stage.py {split} {sp} agent={agent} experiment_name=synthetic_{agent} "
            f"metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_{self.split} worker=sequential",
        ]
        if self.two_stage_config:
            two = (f"train_test_split={self.two_stage_config} {sp} synthetic_sensor_path={self.two_stage_dir / 'sensor_blobs'} "
                   f"synthetic_scenes_path={self.two_stage_dir / 'synthetic_scene_pickles'} metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_{self.split}_two_stage")
            cmds += [
                f"{script}/run_metric_caching.py {two} worker=sequential",
                f"{script}/run_pdm_score.py {two} agent={agent} experiment_name=synthetic_two_stage_{agent} worker=sequential",
            ]
        return cmds

    def instructions(self) -> str:
        lines = [f"Synthetic world '{self.split}': {len(self.log_names)} logs x {self.num_frames} frames in {self.out_dir}", ""]
        lines += [f"export {k}={v}" for k, v in self.environment().items()]
        lines += ["export NAVSIM_DEVKIT_ROOT=/path/to/navsim   # your NAVSIM checkout", ""]
        if not self.maps_written:
            lines += ["# no maps were written (install geopandas: pip install 'navsim-wajepa[maps]'); only AgentInput", "# loading works without maps, the commands below need them.", ""]
        lines += [c + "\n" for c in self.navsim_commands()]
        return "\n".join(lines)


def _geopandas_available() -> bool:
    try:
        import geopandas  # noqa: F401
        import pyogrio  # noqa: F401
    except ImportError:
        return False
    return True


def _commit(tmp: Path, out: Path, replace: Sequence[str]) -> None:
    """Move each relative path of ``replace`` from ``tmp`` into ``out`` (each a single rename,
    the old version moved aside first); a path missing in ``tmp`` is removed from ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    trash = tmp / ".replaced"
    for rel in replace:
        src, dst = tmp / rel, out / rel
        if dst.exists() or dst.is_symlink():
            (trash / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(dst, trash / rel)
        if src.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)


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
) -> WorldInfo:
    """Write a synthetic OpenScene-format world (see the module docstring for the layout).

    ``maps=None`` writes nuPlan GPKG maps when geopandas is installed. Regenerating a split
    replaces it; maps always cover every split present in ``out_dir``.
    """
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
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.make-world-", dir=out.parent))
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
            world = _build_log_world(split, i, seed, num_frames)
            bar = _progress_bar(world.log_name, num_frames, progress)
            renderer = _make_renderer(world, rig)
            frames = _render_log(world, renderer, sensor_dir, write_lidar, jpeg_quality, bar)
            if bar is not None:
                bar.close()
            write_portable_pickle(logs_dir / f"{world.log_name}.pkl", frames)
            record = _world_record(world)
            write_portable_pickle(world_dir / f"{world.log_name}.pkl", record)
            if two_stage:
                m, s1, s2 = _two_stage_for_log(world, renderer, two_dir / "sensor_blobs", two_dir / "synthetic_scene_pickles",
                                               two_stage_scenes_per_log, write_lidar, jpeg_quality)
                mapping += m
                stage_one += s1
                synthetic += s2
            records.append(record)
            log_names.append(world.log_name)
            locations[world.log_name] = world.location
            frame_tokens[world.log_name] = world.frame_tokens
            del world, renderer, frames
        if maps_on:
            from navsim_wajepa.world import maps as maps_module

            others = []
            for other_dir in sorted((out / "synthetic_world").glob("*")) if (out / "synthetic_world").is_dir() else []:
                if other_dir.name != split and other_dir.is_dir():
                    for path in sorted(other_dir.glob("*.pkl")):
                        with open(path, "rb") as fh:
                            others.append(pickle.load(fh))
            maps_module.write_maps(tmp / "maps", others + records)
        cfg = tmp / "navsim_config" / "train_test_split"
        (cfg / "scene_filter").mkdir(parents=True)
        split_config = f"synthetic_{split}"
        two_config = f"synthetic_{split}_two_stage"
        (cfg / f"{split_config}.yaml").write_text(_split_yaml(split_config, split))
        (cfg / "scene_filter" / f"{split_config}.yaml").write_text(_scene_filter_yaml(log_names, 10))
        if two_stage:
            (cfg / f"{two_config}.yaml").write_text(_split_yaml(two_config, split, mapping))
            (cfg / "scene_filter" / f"{two_config}.yaml").write_text(
                _scene_filter_yaml(log_names, TWO_STAGE_NUM_FUTURE, tokens=stage_one, synthetic_tokens=synthetic))
        tts = "navsim_config/train_test_split"
        replace = [
            f"sensor_blobs/{split}", f"synthetic_world/{split}", f"{split}_two_stage",
            f"{tts}/{split_config}.yaml", f"{tts}/scene_filter/{split_config}.yaml",
            f"{tts}/{two_config}.yaml", f"{tts}/scene_filter/{two_config}.yaml",
        ]
        if maps_on:
            replace.append("maps")
        replace.append(f"navsim_logs/{split}")  # last: NAVSIM discovers logs here
        _commit(tmp, out, replace)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return WorldInfo(
        out, split, log_names, locations, frame_tokens, num_frames, image_size, maps_on, split_config,
        two_config if two_stage else None, mapping, synthetic,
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
    args = parser.parse_args(argv)
    info = write_world(
        args.out, split=args.split, num_logs=args.logs, num_frames=args.frames, seed=args.seed, image_size=args.image_size,
        maps=args.maps, two_stage=args.two_stage, write_lidar=not args.no_lidar, progress=True,
    )
    print(info.instructions())
    return 0
