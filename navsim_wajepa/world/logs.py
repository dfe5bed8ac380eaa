"""One log's world: ``build_log_world`` (the road network, ego and traffic of a log, laid out
in its own cell of the location's projected CRS), its static scenery (buildings, traffic-light
poles and heads), the ground paint layers, the frame dicts NAVSIM reads (poses, annotations,
traffic lights, route, driving command, camera entries), rendering the log's sensors, and the
world record (``OUT/synthetic_world``) that ``load_world_geometry`` reads back."""

from __future__ import annotations

import hashlib
import math
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from shapely import wkb as shapely_wkb
from shapely.affinity import translate

from navsim_wajepa.fileio import WORLD_RECORD_CLASSES, load_pickle
from navsim_wajepa.world.geometry import offset_polyline, wrap_angle
from navsim_wajepa.world.incidents import add_incidents
from navsim_wajepa.world.locations import DRIVING_LOCATIONS, LOCATION_CRS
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
    encode_pcd,
    lidar_rays,
    simulate_lidar,
)
from navsim_wajepa.world.scenarios import BRAKE_LIGHT_DECEL, SCENARIO_MIXES, ScenarioMix
from navsim_wajepa.world.situations import log_situations
from navsim_wajepa.world.traffic import (
    FRAME_INTERVAL_S,
    SIM_DT,
    STEPS_PER_FRAME,
    EgoTrack,
    LanePath,
    Track,
    TrafficLights,
    simulate_ego,
    simulate_traffic,
)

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
    mix: ScenarioMix = SCENARIO_MIXES["default"]

    @property
    def frame_tokens(self) -> List[str]:
        return [stable_token(self.log_name, "frame", k) for k in range(self.num_frames)]


def _cell_of(split: str, log_index: int) -> int:
    if not 0 <= log_index < MAX_LOGS_PER_SPLIT:
        raise ValueError(f"at most {MAX_LOGS_PER_SPLIT} logs per split, got log index {log_index}")
    return (zlib.crc32(split.encode("utf8")) % 16) * MAX_LOGS_PER_SPLIT + log_index


def build_log_world(split: str, log_index: int, seed: int, num_frames: int,
                    mix: ScenarioMix = SCENARIO_MIXES["default"]) -> LogWorld:
    rng = np.random.default_rng([int(seed), int(log_index), 7919])
    scenario_rng = np.random.default_rng([int(seed), int(log_index), 104729])  # what the mix adds: own stream
    log_name = f"synthetic_{split}_s{seed}_{log_index:04d}"
    location = DRIVING_LOCATIONS[(log_index + seed) % len(DRIVING_LOCATIONS)]
    cell = _cell_of(split, log_index)
    _, base_e, base_n = LOCATION_CRS[location]
    origin = np.array([base_e + (cell % CELL_GRID) * CELL_SIZE_M, base_n + (cell // CELL_GRID) * CELL_SIZE_M])
    id_base = (cell + 1) * 100_000
    start_offset = 45.0
    net, route = generate_network(rng, id_base, _route_length_needed(num_frames, start_offset),
                                  curve_counts=mix.curve_counts, curve_angle_deg=mix.curve_angle_deg,
                                  curve_length_per_rad=mix.curve_length_per_rad)
    num_steps = (num_frames - 1) * STEPS_PER_FRAME
    sim = add_incidents(simulate_ego(net, route, rng, num_steps, start_offset, mix, scenario_rng), scenario_rng, mix)
    ego, lead, lights = sim.ego, sim.lead, sim.lights
    tracks = simulate_traffic(net, rng, ego, lights, lead, num_steps, sim.incident_tracks, mix.brake_lights)
    extent = np.abs(np.concatenate([ego.xy] + [j.centre[None] for j in net.junctions.values()])).max()
    if extent > CELL_SIZE_M / 2 - 300:
        raise ValueError(f"log {log_name}: the world ({extent:.0f} m) does not fit its {CELL_SIZE_M:.0f} m cell; use fewer frames")
    static_boxes, light_heads = _static_scenery(net)
    start_us = 1_622_000_000_000_000 + (int(seed) % 365) * 86_400_000_000 + log_index * 3_600_000_000
    return LogWorld(log_name, split, location, origin, id_base, start_us, num_frames, net, route, ego, tracks, lights, static_boxes,
                    light_heads, mix)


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
    for centre, along, half_width in net.midblock_crosswalks.values():
        lateral = np.array([-along[1], along[0]])
        items.append(PaintPolygon(SURFACE_ROAD, np.array([centre + s * along * 1.6 + t * lateral * half_width
                                                           for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))])))
        for off in np.arange(-half_width + 0.5, half_width - 0.2, 1.2):
            q = centre + lateral * off
            items.append(PaintPolygon(SURFACE_WHITE, np.array([q - along * 1.4, q - along * 1.4 + lateral * 0.6,
                                                               q + along * 1.4 + lateral * 0.6, q + along * 1.4])))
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


def light_head_boxes(world: LogWorld, t: float) -> BoxSet:
    if not world.light_heads:
        return BoxSet.empty()
    centres, colours, yaws = [], [], []
    for junction_fid, phase, centre, yaw in world.light_heads:
        red = world.lights.is_red(junction_fid, phase, t)
        centres.append(centre)
        colours.append([235, 30, 30] if red else [40, 225, 70])
        yaws.append(yaw)
    n = len(centres)
    size = np.array(world.mix.signal_head_size, dtype=float)
    return BoxSet(np.array(centres), np.tile(size, (n, 1)), np.array(yaws), np.array(colours, np.uint8), np.full(n, BOX_PLAIN))


def _object_boxes(world: LogWorld, step: int) -> BoxSet:
    sel = [t for t in world.tracks if t.valid[step]]
    braking = [world.mix.brake_lights and t.accel is not None and t.accel[step] < -BRAKE_LIGHT_DECEL for t in sel]
    return agent_boxes(world, sel, np.array([t.xy[step] for t in sel]).reshape(-1, 2),
                       np.array([t.heading[step] for t in sel]), np.array(braking, bool))


def agent_boxes(world: LogWorld, tracks: Sequence[Track], xy: np.ndarray, heading: np.ndarray, braking: np.ndarray) -> BoxSet:
    """The boxes of ``tracks`` at centre positions ``xy`` and ``heading`` (the log's, or a closed loop's),
    with brake lights on the vehicles ``braking`` says."""
    if not len(tracks):
        return BoxSet.empty()
    centre = np.array([[xy[i, 0], xy[i, 1], t.size[2] / 2] for i, t in enumerate(tracks)])
    kind = np.array([BOX_VEHICLE if t.name == "vehicle" else BOX_PLAIN for t in tracks])
    boxes = BoxSet(centre, np.array([t.size for t in tracks]), np.asarray(heading, float),
                   np.array([t.colour for t in tracks], np.uint8), kind)
    lit = [i for i, b in enumerate(braking) if b]
    if not lit:
        return boxes
    return BoxSet.concat([boxes, _brake_light_boxes([tracks[i] for i in lit], xy[lit], np.asarray(heading, float)[lit])])


def _brake_light_boxes(tracks: Sequence[Track], xy: np.ndarray, heading: np.ndarray) -> BoxSet:
    """A bright red bar across the rear of each braking vehicle (centre ``xy``, ``heading``), at tail-light height."""
    back = np.stack([np.cos(heading), np.sin(heading)], axis=1) * np.array([[t.size[0] / 2 + 0.03] for t in tracks])
    rear = np.asarray(xy) - back
    centre = np.concatenate([rear, np.array([[min(1.0, 0.6 * t.size[2])] for t in tracks])], axis=1)
    size = np.array([[0.08, 0.92 * t.size[1], 0.3] for t in tracks])
    n = len(tracks)
    return BoxSet(centre, size, heading, np.tile(np.array([255, 25, 25], np.uint8), (n, 1)), np.full(n, BOX_PLAIN))


def _yaw_quaternion(yaw: float) -> np.ndarray:
    """(w, x, y, z) of a rotation about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def driving_command(net: RoadNetwork, path: LanePath, s: float, lookahead: float = 40.0) -> np.ndarray:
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


def route_ahead(net: RoadNetwork, route: List[int], path: LanePath, s: float) -> List[str]:
    group = net.lanes[path.lane_at(s)].group_fid
    idx = route.index(group) if group in route else 0
    return [str(g) for g in route[idx:]]


def traffic_light_states(world: LogWorld, ego_xy: np.ndarray, t: float, radius: float = 150.0) -> List[Tuple[int, bool]]:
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


def frame_annotations(world: LogWorld, step: int, frame_idx: int, pose: Tuple[float, float, float], radius: float = 80.0, frame_key: str = "") -> Dict[str, object]:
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


def camera_entries(rig: Sequence[CameraSpec], log_name: str, token: str) -> Dict[str, Dict[str, object]]:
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
    from navsim_wajepa.fileio import encode_jpeg  # simplejpeg when installed, PIL otherwise

    for name, img in images.items():
        (root / log_name / name).mkdir(parents=True, exist_ok=True)
        data = encode_jpeg(np.ascontiguousarray(img), quality, subsampling="444")  # as worlds were always written: byte-identical
        (root / log_name / name / f"{token}.jpg").write_bytes(data)
    if points is not None:
        (root / log_name / "MergedPointCloud").mkdir(parents=True, exist_ok=True)
        (root / log_name / "MergedPointCloud" / f"{token}.pcd").write_bytes(encode_pcd(points))


def make_renderer(world: LogWorld, rig: Sequence[CameraSpec]) -> WorldRenderer:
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
        "roadblock_ids": route_ahead(world.net, world.route, ego.path, float(ego.s[step])),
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
        "traffic_lights": traffic_light_states(world, ego.xy[step], t),
        "driving_command": driving_command(world.net, ego.path, float(ego.s[step])),
        "cams": camera_entries(rig, world.log_name, token),
        "sample_prev": tokens[frame_idx - 1] if frame_idx > 0 else None,
        "sample_next": tokens[frame_idx + 1] if frame_idx + 1 < len(tokens) else None,
        "anns": frame_annotations(world, step, frame_idx, (x, y, yaw)),
    }


def render_log(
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
        render_frame(world, renderer, rays, pose, step, sensor_root, tokens[k], quality)
        frames.append(_ego_frame_dict(world, rig, k, tokens, scene_token))
        if progress is not None:
            progress.update(1)
    return frames


def render_frame(world: LogWorld, renderer: WorldRenderer, rays, pose, step: int, sensor_root: Path, token: str, quality: int) -> None:
    boxes = BoxSet.concat([world.static_boxes, light_head_boxes(world, step * SIM_DT), _object_boxes(world, step)])
    images = renderer.render(pose, boxes)
    points = simulate_lidar(pose, boxes, rays) if rays is not None else None
    _write_sensors(sensor_root, world.log_name, token, images, points, quality)


def world_record(world: LogWorld) -> Dict[str, object]:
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
        "scenario_mix": world.mix.name,
        "situations": log_situations(world.net, ego, world.frame_tokens, world.tracks),
    }


def load_world_geometry(out_dir, split: str, log_name: str) -> Dict[str, object]:
    """The world record of a log, with ``drivable_area`` as a shapely geometry (global coords)."""
    path = Path(out_dir) / "synthetic_world" / split / f"{log_name}.pkl"
    if not path.is_file():
        raise FileNotFoundError(f"no synthetic world record at {path} (expected from write_world)")
    record = load_pickle(path, WORLD_RECORD_CLASSES)
    if not isinstance(record, dict) or "drivable_area_wkb" not in record:
        raise ValueError(f"{path}: not a synthetic world record (a dict with 'drivable_area_wkb'), got {type(record).__name__}")
    record["drivable_area"] = shapely_wkb.loads(record["drivable_area_wkb"])
    return record
