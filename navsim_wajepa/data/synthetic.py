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
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from shapely import wkb as shapely_wkb
from shapely.affinity import translate
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from navsim_wajepa.fileio import write_portable_pickle
from navsim_wajepa.vehicle import (
    EGO_FRONT_OVERHANG,
    EGO_HEIGHT,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
)
from navsim_wajepa.world.geometry import (
    as_polygon,
    box_clearance,
    bump_kappa,
    connector_curve,
    cumulative_length,
    direction_vector,
    headings_of,
    integrate_curvature,
    offset_polyline,
    polygon_between,
    polyline_length,
    wrap_angle,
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

__all__ = [
    "OPENSCENE_CAMERA_NAMES",
    "NUPLAN_MAP_LOCATIONS",
    "WorldInfo",
    "write_world",
    "make_world_cli",
    "load_world_geometry",
]

NUPLAN_MAP_LOCATIONS: Tuple[str, ...] = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")
DRIVING_LOCATIONS: Tuple[str, ...] = ("us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")
# projected CRS (UTM zone of the city, as nuPlan uses) and a plausible base position in it
LOCATION_CRS: Dict[str, Tuple[str, float, float]] = {
    "sg-one-north": ("EPSG:32648", 365_000.0, 143_000.0),
    "us-ma-boston": ("EPSG:32619", 330_000.0, 4_689_000.0),
    "us-nv-las-vegas-strip": ("EPSG:32611", 664_000.0, 3_996_000.0),
    "us-pa-pittsburgh-hazelwood": ("EPSG:32617", 587_000.0, 4_474_000.0),
}
WORLD_FORMAT_VERSION = 1
FRAME_INTERVAL_S = 0.5
SIM_DT = 0.1
STEPS_PER_FRAME = 5
CELL_SIZE_M = 5_000.0  # every log's world lives in its own cell of this size
CELL_GRID = 127  # cells per row of the layout grid
MAX_LOGS_PER_SPLIT = 1000

LANE_WIDTH = 3.6
SIDEWALK_GAP, SIDEWALK_WIDTH = 0.5, 2.5
CORRIDOR_EXTRA = SIDEWALK_GAP + SIDEWALK_WIDTH + 1.5  # half-width beyond the lanes kept free of other roads
JUNCTION_MARGIN = 9.0  # junction box half-size beyond the widest arm (room for turning)
STOP_LINE_SETBACK = (3.0, 3.5)  # stop line band, metres before the junction edge
CROSSWALK_SETBACK = (0.3, 2.8)
SPEED_LIMITS = (8.9, 11.2, 13.4, 15.6)  # 20, 25, 30, 35 mph
LATERAL_ACCEL = 2.5  # comfortable lateral acceleration, sets curve and turn speeds
TRAFFIC_LIGHT_STOP_LINE = 2  # nuPlan stop_polygon_type_fid of a traffic-light stop line


def stable_token(*parts: object, length: int = 16) -> str:
    """Deterministic hex token of ``length`` characters from the given parts."""
    digest = hashlib.sha1("/".join(str(p) for p in parts).encode("utf8")).hexdigest()
    while len(digest) < length:
        digest += hashlib.sha1(digest.encode("utf8")).hexdigest()
    return digest[:length]


# --------------------------------------------------------------------------------------------
# Road network records (plain dataclasses: they are pickled into the world file and read by maps.py)
# --------------------------------------------------------------------------------------------


@dataclass
class LaneRecord:
    """A lane (``is_connector`` False) or a lane connector through a junction."""

    fid: int
    group_fid: int
    index: int  # 0 = leftmost lane of its group
    centre: np.ndarray
    left: np.ndarray
    right: np.ndarray
    left_boundary_fid: int
    right_boundary_fid: int
    speed_limit: float
    polygon: Polygon
    is_connector: bool = False
    from_lane: int = -1  # connector: upstream lane (nuPlan exit_lane_fid)
    to_lane: int = -1  # connector: downstream lane (nuPlan entry_lane_fid)
    stop_line_fids: List[int] = field(default_factory=list)
    junction_fid: int = -1
    maneuver: str = ""
    successors: List[int] = field(default_factory=list)
    predecessors: List[int] = field(default_factory=list)


@dataclass
class GroupRecord:
    """A roadblock (lane group) or a roadblock connector (lane group connector)."""

    fid: int
    is_connector: bool
    lane_fids: List[int]
    polygon: Polygon
    from_group: int = -1
    to_group: int = -1
    intersection_fid: int = -1
    road_fid: int = -1
    maneuver: str = ""


@dataclass
class ArmRecord:
    road_fid: int
    in_group: int
    out_group: int
    edge_point: np.ndarray
    inward: np.ndarray  # unit vector pointing into the junction
    half_width: float
    phase: int  # traffic-light phase group (0: the ego's approach axis, 1: the crossing axis)
    stop_line_fid: int = -1


@dataclass
class JunctionRecord:
    fid: int
    centre: np.ndarray
    heading: float
    half_size: float
    polygon: Polygon
    arms: Dict[int, ArmRecord] = field(default_factory=dict)


@dataclass
class RoadRecord:
    fid: int
    ref: np.ndarray
    heading: np.ndarray
    num_lanes: int
    speed_limit: float
    fwd_group: int
    bwd_group: int
    polygon: Polygon
    is_route: bool


@dataclass
class BuildingRecord:
    centre: np.ndarray
    size: np.ndarray
    yaw: float
    colour: np.ndarray


@dataclass
class RoadNetwork:
    lanes: Dict[int, LaneRecord] = field(default_factory=dict)
    groups: Dict[int, GroupRecord] = field(default_factory=dict)
    boundaries: Dict[int, np.ndarray] = field(default_factory=dict)
    roads: Dict[int, RoadRecord] = field(default_factory=dict)
    junctions: Dict[int, JunctionRecord] = field(default_factory=dict)
    stop_lines: Dict[int, Polygon] = field(default_factory=dict)
    crosswalks: Dict[int, Polygon] = field(default_factory=dict)
    walkways: Dict[int, Polygon] = field(default_factory=dict)
    walk_paths: List[np.ndarray] = field(default_factory=list)
    carparks: Dict[int, Polygon] = field(default_factory=dict)
    parking_slots: List[Tuple[np.ndarray, float]] = field(default_factory=list)
    generic_areas: Dict[int, Polygon] = field(default_factory=dict)
    buildings: List[BuildingRecord] = field(default_factory=list)

    def drivable_area(self):
        """Union of road segments, intersections, generic drivable areas and car parks
        (nuPlan's DRIVABLE_AREA), in local world coordinates."""
        parts = [r.polygon for r in self.roads.values()] + [j.polygon for j in self.junctions.values()]
        parts += list(self.generic_areas.values()) + list(self.carparks.values())
        return unary_union(parts)


class _NetworkBuilder:
    """Creates records with ids unique within the log (ids start at ``id_base``)."""

    def __init__(self, id_base: int):
        self._next_id = id_base
        self.net = RoadNetwork()
        self.occupied: List[Tuple[int, Polygon]] = []  # (owner id, keep-out polygon)

    def new_id(self) -> int:
        self._next_id += 1
        return self._next_id

    def blocked(self, poly: Polygon, ignore: Sequence[int] = ()) -> bool:
        for owner, other in self.occupied:
            if owner in ignore:
                continue
            if poly.intersects(other) and poly.intersection(other).area > 0.5:
                return True
        return False

    def add_road(self, ref: np.ndarray, heading: np.ndarray, num_lanes: int, speed_limit: float, is_route: bool) -> RoadRecord:
        net, w = self.net, LANE_WIDTH
        road_fid = self.new_id()
        hw = num_lanes * w
        groups = {}
        for direction in ("fwd", "bwd"):
            group_fid = self.new_id()
            sign = -1.0 if direction == "fwd" else 1.0  # fwd lanes on the right of the reference line
            bounds = []
            for k in range(num_lanes + 1):
                line = offset_polyline(ref, heading, sign * k * w)
                line = line if direction == "fwd" else line[::-1]
                fid = self.new_id()
                net.boundaries[fid] = line
                bounds.append(fid)
            lane_fids = []
            for i in range(num_lanes):
                centre = offset_polyline(ref, heading, sign * (i + 0.5) * w)
                centre = centre if direction == "fwd" else centre[::-1]
                left, right = net.boundaries[bounds[i]], net.boundaries[bounds[i + 1]]
                lane = LaneRecord(
                    fid=self.new_id(), group_fid=group_fid, index=i, centre=centre, left=left, right=right,
                    left_boundary_fid=bounds[i], right_boundary_fid=bounds[i + 1], speed_limit=speed_limit,
                    polygon=polygon_between(left, right),
                )
                net.lanes[lane.fid] = lane
                lane_fids.append(lane.fid)
            outer_left, outer_right = net.boundaries[bounds[0]], net.boundaries[bounds[-1]]
            net.groups[group_fid] = GroupRecord(group_fid, False, lane_fids, polygon_between(outer_left, outer_right), road_fid=road_fid)
            groups[direction] = group_fid
        polygon = polygon_between(offset_polyline(ref, heading, hw), offset_polyline(ref, heading, -hw))
        road = RoadRecord(road_fid, ref, heading, num_lanes, speed_limit, groups["fwd"], groups["bwd"], polygon, is_route)
        net.roads[road_fid] = road
        for side in (1.0, -1.0):
            inner = offset_polyline(ref, heading, side * (hw + SIDEWALK_GAP))
            outer = offset_polyline(ref, heading, side * (hw + SIDEWALK_GAP + SIDEWALK_WIDTH))
            net.walkways[self.new_id()] = polygon_between(inner, outer)
            net.walk_paths.append(offset_polyline(ref, heading, side * (hw + SIDEWALK_GAP + SIDEWALK_WIDTH / 2)))
        self.occupied.append((road_fid, _corridor(ref, hw)))
        return road

    def add_junction(self, centre: np.ndarray, heading: float, half_size: float) -> JunctionRecord:
        fid = self.new_id()
        corners = [centre + half_size * (direction_vector(heading + a) + direction_vector(heading + a + np.pi / 2)) for a in (0, np.pi / 2, np.pi, 1.5 * np.pi)]
        junction = JunctionRecord(fid, centre, heading, half_size, Polygon(corners))
        self.net.junctions[fid] = junction
        self.occupied.append((fid, junction.polygon.buffer(1.0, join_style="mitre")))
        return junction


def _corridor(ref: np.ndarray, half_width: float) -> Polygon:
    trimmed = ref[2:-2] if len(ref) > 6 else ref
    return LineString(trimmed).buffer(half_width + CORRIDOR_EXTRA, cap_style="flat")


def _arm_direction(junction: JunctionRecord, arm: int) -> float:
    """Outward heading of junction arm ``arm``: 0 behind the ego's approach, 1 right, 2 ahead, 3 left."""
    return junction.heading + np.pi + arm * np.pi / 2


MANEUVER_OF_ARM_STEP = {1: "right", 2: "straight", 3: "left"}
ARM_OF_MANEUVER = {"right": 1, "straight": 2, "left": 3}


def _attach_arm(builder: _NetworkBuilder, junction: JunctionRecord, arm: int, road: RoadRecord, road_ends_here: bool) -> None:
    out_heading = _arm_direction(junction, arm)
    edge = road.ref[-1] if road_ends_here else road.ref[0]
    in_group, out_group = (road.fwd_group, road.bwd_group) if road_ends_here else (road.bwd_group, road.fwd_group)
    junction.arms[arm] = ArmRecord(
        road.fid, in_group, out_group, edge.copy(), -direction_vector(out_heading), road.num_lanes * LANE_WIDTH, phase=arm % 2,
    )


def _finalize_junction(builder: _NetworkBuilder, junction: JunctionRecord) -> None:
    """Stop lines, crosswalks, roadblock connectors and lane connectors of a junction."""
    net = builder.net
    for arm in junction.arms.values():
        lateral = np.array([-arm.inward[1], arm.inward[0]])  # left of the inward travel direction
        e, d = arm.edge_point, arm.inward
        hw = arm.half_width
        s0, s1 = STOP_LINE_SETBACK
        stop = Polygon([e - d * s1, e - d * s1 - lateral * hw, e - d * s0 - lateral * hw, e - d * s0])
        arm.stop_line_fid = builder.new_id()
        net.stop_lines[arm.stop_line_fid] = stop
        c0, c1 = CROSSWALK_SETBACK
        net.crosswalks[builder.new_id()] = Polygon([e - d * c1 + lateral * hw, e - d * c1 - lateral * hw, e - d * c0 - lateral * hw, e - d * c0 + lateral * hw])
    for a, arm_in in junction.arms.items():
        for c, arm_out in junction.arms.items():
            step = (c - a) % 4
            if step == 0:
                continue
            maneuver = MANEUVER_OF_ARM_STEP[step]
            in_lanes = net.groups[arm_in.in_group].lane_fids
            out_lanes = net.groups[arm_out.out_group].lane_fids
            n_in, n_out = len(in_lanes), len(out_lanes)
            group_fid = builder.new_id()
            lane_fids = []
            for i, in_fid in enumerate(in_lanes):
                j = max(0, n_out - n_in + i) if maneuver == "right" else min(i, n_out - 1)
                src, dst = net.lanes[in_fid], net.lanes[out_lanes[j]]
                p, q = src.centre[-1], dst.centre[0]
                hp = float(np.arctan2(*(src.centre[-1] - src.centre[-2])[::-1]))
                hq = float(np.arctan2(*(dst.centre[1] - dst.centre[0])[::-1]))
                centre, heads = connector_curve(p, hp, q, hq)
                kappa = np.abs(np.gradient(np.unwrap(heads)) / np.maximum(np.linalg.norm(np.gradient(centre, axis=0), axis=1), 1e-6))
                limit = min(src.speed_limit, dst.speed_limit)
                if maneuver != "straight":
                    limit = min(limit, float(np.sqrt(LATERAL_ACCEL / max(kappa.max(), 1e-3))))
                left, right = offset_polyline(centre, heads, LANE_WIDTH / 2), offset_polyline(centre, heads, -LANE_WIDTH / 2)
                lb, rb = builder.new_id(), builder.new_id()
                net.boundaries[lb], net.boundaries[rb] = left, right
                lane = LaneRecord(
                    fid=builder.new_id(), group_fid=group_fid, index=i, centre=centre, left=left, right=right,
                    left_boundary_fid=lb, right_boundary_fid=rb, speed_limit=round(limit, 2),
                    polygon=polygon_between(left, right), is_connector=True, from_lane=in_fid, to_lane=dst.fid,
                    stop_line_fids=[arm_in.stop_line_fid], junction_fid=junction.fid, maneuver=maneuver,
                    successors=[dst.fid], predecessors=[in_fid],
                )
                net.lanes[lane.fid] = lane
                src.successors.append(lane.fid)
                dst.predecessors.append(lane.fid)
                lane_fids.append(lane.fid)
            polygon = as_polygon(unary_union([net.lanes[f].polygon for f in lane_fids]))
            net.groups[group_fid] = GroupRecord(
                group_fid, True, lane_fids, polygon, from_group=arm_in.in_group, to_group=arm_out.out_group,
                intersection_fid=junction.fid, maneuver=maneuver,
            )


# --------------------------------------------------------------------------------------------
# Procedural network generation
# --------------------------------------------------------------------------------------------


def _sample_road_shape(rng: np.random.Generator, length: float, allow_curves: bool, ds: float = 0.5) -> np.ndarray:
    """Curvature profile of a road: straight - [curve] - straight - [curve] - straight (>= 25 m)."""
    pieces = []
    remaining = length
    n_curves = 0 if not allow_curves else int(rng.choice([0, 1, 1, 2]))
    for _ in range(n_curves):
        angle = np.deg2rad(rng.uniform(15, 70)) * rng.choice([-1.0, 1.0])
        curve_len = abs(angle) * rng.uniform(120.0, 220.0)  # min radius = len / (2 angle) >= 60 m
        if curve_len > remaining - 40:
            break
        lead = rng.uniform(10.0, max(10.0, (remaining - curve_len - 25.0) / 2))
        pieces.append(np.zeros(int(lead / ds)))
        pieces.append(bump_kappa(curve_len, angle, ds))
        remaining -= lead + curve_len
    pieces.append(np.zeros(max(int(25.0 / ds), int(remaining / ds))))
    return np.concatenate(pieces)


def _route_length_needed(num_frames: int, start_offset: float) -> float:
    duration = (num_frames - 1) * FRAME_INTERVAL_S
    return start_offset + max(SPEED_LIMITS) * 1.05 * duration + 160.0


def _generate_network(rng: np.random.Generator, id_base: int, route_length: float) -> Tuple[RoadNetwork, List[int]]:
    """Build a network whose route (roads and junction maneuvers) is at least ``route_length``
    long. Returns the network and the route as the ordered list of lane-group fids (roadblocks
    and roadblock connectors) of the ego's direction."""
    for _attempt in range(12):
        result = _try_generate_network(rng, id_base, route_length)
        if result is not None:
            return result
    raise RuntimeError("could not lay out a non-overlapping synthetic road network (12 attempts)")


def _try_generate_network(rng: np.random.Generator, id_base: int, route_length: float):
    builder = _NetworkBuilder(id_base)
    position, heading = np.zeros(2), float(rng.uniform(-np.pi, np.pi))
    total = 0.0
    num_lanes = 2 if rng.random() < 0.8 else 1
    route_roads: List[RoadRecord] = []
    route_junctions: List[Tuple[JunctionRecord, str]] = []
    pending_junction: Optional[JunctionRecord] = None
    pending_arm = -1
    first = True
    while True:
        limit = float(rng.choice(SPEED_LIMITS, p=[0.15, 0.3, 0.35, 0.2]))
        for tries in range(25):
            length = rng.uniform(110.0, 190.0) if first else rng.uniform(70.0, 170.0)
            kappa = _sample_road_shape(rng, length, allow_curves=tries < 18)
            ref, heads = integrate_curvature(position, heading, kappa, 0.5)
            ignore = [pending_junction.fid] if pending_junction is not None else []
            if not builder.blocked(_corridor(ref, num_lanes * LANE_WIDTH), ignore):
                break
        else:
            return None
        road = builder.add_road(ref, heads, num_lanes, limit, is_route=True)
        if pending_junction is not None:
            _attach_arm(builder, pending_junction, pending_arm, road, road_ends_here=False)
        route_roads.append(road)
        total += polyline_length(ref)
        first = False
        if total >= route_length:
            break
        # a junction at the end of this road
        end, end_heading = ref[-1], float(heads[-1])
        next_lanes = 2 if rng.random() < 0.8 else 1
        stub_lanes = {arm: (2 if rng.random() < 0.4 else 1) for arm in (1, 2, 3)}
        maneuvers = list(rng.permutation(["left", "straight", "right", "straight"]))
        placed = False
        for maneuver in dict.fromkeys(maneuvers):
            exit_arm = ARM_OF_MANEUVER[maneuver]
            stub_lanes[exit_arm] = next_lanes
            half = max(num_lanes, max(stub_lanes.values())) * LANE_WIDTH + JUNCTION_MARGIN
            centre = end + half * direction_vector(end_heading)
            probe = Polygon([centre + half * (direction_vector(end_heading + a) + direction_vector(end_heading + a + np.pi / 2)) for a in (0, np.pi / 2, np.pi, 1.5 * np.pi)])
            if builder.blocked(probe.buffer(1.0, join_style="mitre"), ignore=[road.fid]):
                continue
            exit_start = centre + half * direction_vector(end_heading + (np.pi + exit_arm * np.pi / 2))
            exit_probe = _corridor(np.linspace(exit_start, exit_start + 40.0 * direction_vector(end_heading + np.pi + exit_arm * np.pi / 2), 81), next_lanes * LANE_WIDTH)
            if builder.blocked(exit_probe, ignore=[road.fid]):
                continue
            placed = True
            break
        if not placed:
            return None
        junction = builder.add_junction(centre, end_heading, half)
        _attach_arm(builder, junction, 0, road, road_ends_here=True)
        route_junctions.append((junction, maneuver))
        # stub roads on the other arms (some dropped: T junctions)
        for arm in (1, 2, 3):
            if arm == exit_arm or rng.random() < 0.2:
                continue
            out_heading = _arm_direction(junction, arm)
            start = centre + half * direction_vector(out_heading)
            for stub_len in (rng.uniform(45.0, 80.0), 25.0):
                ref_s, heads_s = integrate_curvature(start, out_heading, np.zeros(int(stub_len / 0.5)), 0.5)
                if not builder.blocked(_corridor(ref_s, stub_lanes[arm] * LANE_WIDTH), ignore=[junction.fid]):
                    stub = builder.add_road(ref_s, heads_s, stub_lanes[arm], float(rng.choice(SPEED_LIMITS[:3])), is_route=False)
                    _attach_arm(builder, junction, arm, stub, road_ends_here=False)
                    break
        pending_junction, pending_arm = junction, exit_arm
        position, heading = centre + half * direction_vector(_arm_direction(junction, exit_arm)), float(_arm_direction(junction, exit_arm))
        num_lanes = next_lanes
    for junction in builder.net.junctions.values():
        _finalize_junction(builder, junction)
    _add_carpark(builder, rng, route_roads)
    _add_buildings(builder, rng)
    # route = roadblock, connector, roadblock, ... in the ego's direction
    net = builder.net
    route: List[int] = [route_roads[0].fwd_group]
    for k in range(len(route_junctions)):
        nxt = route_roads[k + 1]
        conn = [g for g in net.groups.values() if g.is_connector and g.from_group == route[-1] and g.to_group == nxt.fwd_group]
        if len(conn) != 1:
            raise AssertionError("route junction without exactly one connector")
        route += [conn[0].fid, nxt.fwd_group]
    return net, route


def _add_carpark(builder: _NetworkBuilder, rng: np.random.Generator, roads: Sequence[RoadRecord]) -> None:
    """One car park beside a route road, joined to it by a driveway (generic drivable area)."""
    net = builder.net
    for road in rng.permutation(np.array(roads, dtype=object)):
        n = len(road.ref)
        if n < 140:
            continue
        i = int(rng.integers(50, n - 50))
        p, h = road.ref[i], float(road.heading[i])
        side = float(rng.choice([-1.0, 1.0]))
        hw = road.num_lanes * LANE_WIDTH
        along, across = direction_vector(h), side * np.array([-np.sin(h), np.cos(h)])
        depth, length = 20.0, 30.0
        near = hw + SIDEWALK_GAP + SIDEWALK_WIDTH + 1.5
        c0 = p + across * near
        lot = Polygon([c0 - along * length / 2, c0 + along * length / 2, c0 + along * length / 2 + across * depth, c0 - along * length / 2 + across * depth])
        if builder.blocked(lot.buffer(1.0), ignore=[road.fid]):
            continue
        drive = Polygon([p + across * hw - along * 3, p + across * hw + along * 3, c0 + along * 3, c0 - along * 3])
        lot_fid = builder.new_id()
        net.carparks[lot_fid] = lot
        net.generic_areas[builder.new_id()] = drive
        builder.occupied.append((lot_fid, lot.buffer(1.0)))
        # parking slots (centre, yaw): two rows facing the aisle
        for row_depth in (3.0, depth - 3.0):
            for k in range(int(length // 2.8)):
                centre = c0 - along * (length / 2 - 1.4 - 2.8 * k) + across * row_depth
                net.parking_slots.append((centre, float(np.arctan2(across[1], across[0]))))
        return


def _add_buildings(builder: _NetworkBuilder, rng: np.random.Generator) -> None:
    net = builder.net
    taken: List[Polygon] = []
    palette = np.array([[150, 140, 130], [120, 110, 105], [170, 165, 155], [110, 120, 135], [140, 105, 90], [185, 180, 170]])
    for road in net.roads.values():
        hw = road.num_lanes * LANE_WIDTH
        cum = cumulative_length(road.ref)
        for side in (1.0, -1.0):
            s = rng.uniform(0.0, 12.0)
            while s < cum[-1] - 10:
                size_along, depth, height = rng.uniform(8, 24), rng.uniform(8, 18), rng.uniform(5, 24)
                i = int(np.searchsorted(cum, s + size_along / 2))
                i = min(i, len(cum) - 1)
                h = float(road.heading[i])
                lateral = hw + SIDEWALK_GAP + SIDEWALK_WIDTH + rng.uniform(2.0, 7.0) + depth / 2
                centre = road.ref[i] + side * lateral * np.array([-np.sin(h), np.cos(h)])
                along, across = direction_vector(h), np.array([-np.sin(h), np.cos(h)])
                fp = Polygon([centre + sa * along * size_along / 2 + sc * across * depth / 2 for sa, sc in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
                if rng.random() < 0.7 and not builder.blocked(fp.buffer(0.5)) and not any(fp.buffer(1.0).intersects(t) for t in taken):
                    taken.append(fp)
                    colour = palette[int(rng.integers(len(palette)))] + rng.integers(-15, 15, 3)
                    net.buildings.append(BuildingRecord(np.array([centre[0], centre[1], height / 2]), np.array([size_along, depth, height]), h, np.clip(colour, 0, 255)))
                s += size_along + rng.uniform(3.0, 15.0)


# --------------------------------------------------------------------------------------------
# Paths along lanes and longitudinal driving
# --------------------------------------------------------------------------------------------

PATH_DS = 0.25


class LanePath:
    """A lane sequence resampled every ``PATH_DS`` metres: xy, heading, curvature, lane per sample."""

    def __init__(self, net: RoadNetwork, lane_fids: Sequence[int]):
        self.lane_fids = list(lane_fids)
        points, owner = [], []
        for k, fid in enumerate(self.lane_fids):
            c = net.lanes[fid].centre
            if points and np.linalg.norm(points[-1][-1] - c[0]) < 1e-3:
                c = c[1:]
            points.append(c)
            owner.append(np.full(len(c), k))
        xy_raw = np.concatenate(points)
        owner_raw = np.concatenate(owner)
        cum = cumulative_length(xy_raw)
        self.s = np.arange(0.0, cum[-1], PATH_DS)
        self.xy = np.stack([np.interp(self.s, cum, xy_raw[:, 0]), np.interp(self.s, cum, xy_raw[:, 1])], axis=1)
        self.lane_index = owner_raw[np.clip(np.searchsorted(cum, self.s, side="right") - 1, 0, len(owner_raw) - 1)]
        self.heading = np.unwrap(headings_of(self.xy))
        kappa = np.gradient(self.heading) / PATH_DS
        self.kappa = np.convolve(np.pad(kappa, 4, mode="edge"), np.ones(9) / 9, mode="valid")
        self.lane_start = np.array([self.s[self.lane_index == k].min() if np.any(self.lane_index == k) else np.inf for k in range(len(self.lane_fids))])
        self.lane_end = np.array([self.s[self.lane_index == k].max() + PATH_DS if np.any(self.lane_index == k) else -np.inf for k in range(len(self.lane_fids))])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """x, y, heading, curvature at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.s[-1])
        return (np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1]),
                np.interp(s, self.s, self.heading), np.interp(s, self.s, self.kappa))

    def lane_at(self, s: float) -> int:
        i = int(np.clip(round(s / PATH_DS), 0, len(self.s) - 1))
        return self.lane_fids[int(self.lane_index[i])]


@dataclass
class Driver:
    """Longitudinal driver model (IDM with jerk limits)."""

    speed_factor: float = 0.95
    accel_max: float = 1.5
    decel_comfort: float = 2.0
    headway: float = 1.4
    min_gap: float = 2.0
    jerk_up: float = 2.5
    jerk_down: float = 3.5
    front: float = EGO_FRONT_OVERHANG  # reference point -> front bumper


@dataclass
class StopRule:
    """A stop line on a path. ``red(t)`` says whether it must be respected at time t; a queue
    leader rule (``wait`` set) instead stays red until the vehicle has stood for ``wait`` s."""

    s_line: float
    junction_fid: int
    red: Optional[Callable[[float], bool]] = None
    wait: Optional[float] = None
    release: Optional[float] = None
    ignored: bool = False

    def is_red(self, t: float) -> bool:
        if self.red is not None:
            return self.red(t)
        return self.release is None or t < self.release


def _speed_caps(net: RoadNetwork, path: LanePath, factor: float, brake: float = 1.8) -> np.ndarray:
    """Desired speed along the path: lane speed limit x factor, curvature limit, and the speed
    from which the driver can brake comfortably to what lies ahead."""
    limits = np.array([net.lanes[f].speed_limit for f in path.lane_fids])[path.lane_index] * factor
    caps = np.minimum(limits, np.sqrt(LATERAL_ACCEL / np.maximum(np.abs(path.kappa), 1e-4)))
    for i in range(len(caps) - 2, -1, -1):
        caps[i] = min(caps[i], math.sqrt(caps[i + 1] ** 2 + 2 * brake * PATH_DS))
    return np.maximum(caps, 0.5)


def _drive(
    path: LanePath,
    caps: np.ndarray,
    s0: float,
    v0: float,
    num_steps: int,
    driver: Driver,
    stops: Sequence[StopRule],
    lead: Optional[Tuple[np.ndarray, np.ndarray, float]] = None,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate IDM at ``SIM_DT``: arc length, speed, acceleration (num_steps + 1,). ``lead`` =
    (s, v, half length) of a vehicle ahead on the same path."""
    s = np.zeros(num_steps + 1)
    v = np.zeros(num_steps + 1)
    a = np.zeros(num_steps + 1)
    s[0], v[0] = s0, v0
    sqrt_ab = math.sqrt(driver.accel_max * driver.decel_comfort)
    for k in range(num_steps):
        t = k * SIM_DT
        sk, vk = s[k], v[k]
        i = min(int(sk / PATH_DS), len(caps) - 1)
        desired = caps[i]
        acc = driver.accel_max * (1.0 - (vk / desired) ** 4)
        obstacles = []  # (gap, obstacle speed, min gap)
        nose = sk + driver.front
        for rule in stops:
            if rule.ignored or nose > rule.s_line - 0.3 + 0.05:
                continue
            if rule.is_red(t):
                # stop with the nose at the line: constant deceleration once it is needed
                gap = rule.s_line - 0.3 - nose
                needed = vk**2 / (2 * max(gap, 0.01))
                if rule.red is not None and needed > 4.0 and gap > 0.5:
                    rule.ignored = True  # too close when it turned red: drive through
                    continue
                if gap <= 0.05:
                    acc = min(acc, -vk / SIM_DT)
                elif needed >= 0.4 * driver.decel_comfort or gap < 3.0:
                    acc = min(acc, -needed)
        if lead is not None:
            lead_s, lead_v, lead_half = lead
            if lead_s[k] > sk:
                obstacles.append((lead_s[k] - lead_half - nose, lead_v[k], driver.min_gap))
        for gap, obstacle_v, min_gap in obstacles:
            s_star = min_gap + max(0.0, vk * driver.headway + vk * (vk - obstacle_v) / (2 * sqrt_ab))
            acc = min(acc, driver.accel_max * (1.0 - (vk / desired) ** 4 - (s_star / max(gap, 0.05)) ** 2))
        acc = float(np.clip(acc, a[k] - driver.jerk_down * SIM_DT, a[k] + driver.jerk_up * SIM_DT))
        acc = max(acc, -6.0)
        v_next = max(0.0, vk + acc * SIM_DT)
        s_next = sk + 0.5 * (vk + v_next) * SIM_DT
        for rule in stops:  # never pass a red stop line (safety net behind the IDM)
            if not rule.ignored and rule.is_red(t) and nose <= rule.s_line - 0.25 and s_next + driver.front > rule.s_line - 0.3:
                s_next, v_next = rule.s_line - 0.3 - driver.front, 0.0
        for rule in stops:
            if rule.wait is not None and rule.release is None and v_next < 0.05 and rule.s_line - (s_next + driver.front) < 4.0:
                rule.release = t + SIM_DT + rule.wait
        s[k + 1], v[k + 1] = s_next, v_next
        a[k + 1] = (v_next - vk) / SIM_DT
    return s, v, a


def _junction_events(net: RoadNetwork, path: LanePath) -> List[Tuple[int, float, int]]:
    """(junction fid, stop-line s, phase) for every junction the path enters."""
    events = []
    for k, fid in enumerate(path.lane_fids):
        lane = net.lanes[fid]
        if lane.is_connector and np.isfinite(path.lane_start[k]):
            junction = net.junctions[lane.junction_fid]
            arm = next(a for a in junction.arms.values() if a.in_group == net.lanes[lane.from_lane].group_fid)
            events.append((junction.fid, path.lane_start[k] - STOP_LINE_SETBACK[1], arm.phase))
    return events


class TrafficLights:
    """Light plan of the log: phase 0 (the ego's approach axis) is green unless the ego had to
    wait there; then phase 0 turns green at ``release`` and phase 1 is red from 2 s before."""

    def __init__(self, releases: Dict[int, float]):
        self.releases = dict(releases)

    def is_red(self, junction_fid: int, phase: int, t: float) -> bool:
        release = self.releases.get(junction_fid)
        if release is None:
            return phase == 1
        return t < release if phase == 0 else t >= release - 2.0


@dataclass
class Track:
    """An object over the simulation steps (centre pose; ``valid`` False when it is gone)."""

    token: str
    name: str
    size: np.ndarray  # l, w, h
    colour: np.ndarray
    valid: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray


@dataclass
class EgoTrack:
    path: LanePath
    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    kappa: np.ndarray

    def centre_xy(self) -> np.ndarray:
        return self.xy + EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)


def _track_from_drive(path: LanePath, s: np.ndarray):
    """Positions (T, 2), headings and curvatures of a vehicle at arc lengths ``s`` on ``path``."""
    x, y, h, k = path.pose(s)
    return np.stack([x, y], axis=1), h, k


_VEHICLE_COLOURS = np.array([[235, 235, 235], [25, 25, 28], [160, 162, 168], [95, 98, 105], [160, 25, 30], [30, 60, 140], [30, 80, 50], [200, 170, 60], [120, 70, 40]])


def _sample_vehicle_size(rng: np.random.Generator) -> np.ndarray:
    kind = rng.random()
    if kind < 0.55:
        return np.array([rng.uniform(4.3, 4.9), rng.uniform(1.78, 1.95), rng.uniform(1.42, 1.6)])
    if kind < 0.9:
        return np.array([rng.uniform(4.8, 5.2), rng.uniform(1.92, 2.05), rng.uniform(1.68, 1.85)])
    return np.array([rng.uniform(6.0, 8.5), rng.uniform(2.2, 2.45), rng.uniform(2.6, 3.2)])


def _random_continuation(net: RoadNetwork, rng: np.random.Generator, first_lane: int, length: float) -> List[int]:
    lanes = [first_lane]
    total = polyline_length(net.lanes[first_lane].centre)
    while total < length:
        succ = net.lanes[lanes[-1]].successors
        if not succ:
            break
        nxt = int(succ[int(rng.integers(len(succ)))])
        lanes.append(nxt)
        total += polyline_length(net.lanes[nxt].centre)
    return lanes


def _simulate_ego(net: RoadNetwork, route: List[int], rng: np.random.Generator, num_steps: int, start_offset: float):
    """Ego (and optional lead vehicle) on the route; returns ego track, lead track or None, lights."""
    lane_index = int(rng.integers(len(net.groups[route[0]].lane_fids)))
    lane_fids = []
    for g in route:
        group = net.groups[g]
        if not lane_fids:
            lane_fids.append(group.lane_fids[lane_index])
            continue
        prev = lane_fids[-1]
        nxt = [f for f in net.lanes[prev].successors if net.lanes[f].group_fid == g]
        if len(nxt) != 1:
            raise AssertionError(f"route group {g} is not reachable from lane {prev}")
        lane_fids.append(nxt[0])
    path = LanePath(net, lane_fids)
    driver = Driver(
        speed_factor=rng.uniform(0.95, 1.03), accel_max=rng.uniform(1.2, 1.8), decel_comfort=rng.uniform(1.8, 2.5),
        headway=rng.uniform(1.2, 1.8),
    )
    caps = _speed_caps(net, path, driver.speed_factor)
    i0 = int(start_offset / PATH_DS)
    v0 = 0.0 if rng.random() < 0.15 else float(caps[i0] * rng.uniform(0.55, 1.0))
    stop_junctions = {}
    stop_margin = start_offset + EGO_FRONT_OVERHANG + v0**2 / (2 * 1.5) + 15.0  # can stop comfortably
    for junction_fid, s_line, _phase in _junction_events(net, path):
        if s_line > stop_margin and rng.random() < 0.45:
            stop_junctions[junction_fid] = (s_line, float(rng.uniform(2.0, 7.0)))
    lead = None
    releases: Dict[int, float] = {}
    if rng.random() < 0.5:
        size = _sample_vehicle_size(rng)
        lead_driver = Driver(speed_factor=rng.uniform(0.65, 0.95), accel_max=rng.uniform(1.0, 1.6), front=size[0] / 2)
        lead_caps = _speed_caps(net, path, lead_driver.speed_factor)
        s_lead0 = start_offset + EGO_FRONT_OVERHANG + rng.uniform(12.0, 35.0) + size[0] / 2
        lead_rules = [StopRule(s_line, j, wait=w) for j, (s_line, w) in stop_junctions.items() if s_line > s_lead0 + size[0] / 2 + 8]
        ls, lv, la = _drive(path, lead_caps, s_lead0, min(v0 * rng.uniform(0.8, 1.1), float(lead_caps[int(s_lead0 / PATH_DS)])), num_steps, lead_driver, lead_rules)
        for rule in lead_rules:
            if rule.release is not None:
                releases[rule.junction_fid] = rule.release
        lead = (ls, lv, la, size)
    ego_rules = []
    for j, (s_line, w) in stop_junctions.items():
        if j in releases:
            t_release = releases[j]
            ego_rules.append(StopRule(s_line, j, red=lambda t, r=t_release: t < r))
        else:
            ego_rules.append(StopRule(s_line, j, wait=w))
    s, v, a = _drive(path, caps, start_offset, v0, num_steps, driver, ego_rules,
                     lead=None if lead is None else (lead[0], lead[1], lead[3][0] / 2))
    for rule in ego_rules:
        if rule.wait is not None:
            releases[rule.junction_fid] = rule.release if rule.release is not None else np.inf
    for j in stop_junctions:
        releases.setdefault(j, np.inf)
    xy, heading, kappa = _track_from_drive(path, s)
    ego = EgoTrack(path, s, v, a, xy, heading, kappa)
    lead_track = None
    if lead is not None:
        ls, lv, la, size = lead
        lxy, lh, _ = _track_from_drive(path, ls)
        lead_track = Track("lead", "vehicle", size, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))],
                           ls < path.length - 1.0, lxy, lh, lv)
    return ego, lead_track, TrafficLights(releases)


def _simulate_traffic(
    net: RoadNetwork, rng: np.random.Generator, ego: EgoTrack, lights: TrafficLights, lead: Optional[Track], num_steps: int
) -> List[Track]:
    """Other vehicles by rejection sampling (no overlap with the ego, incl. its 1 s constant
    velocity projection, or with each other), pedestrians on sidewalks and parked cars."""
    ego_size = np.array([EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT])
    ego_centre = ego.centre_xy()
    ego_valid = np.ones(num_steps + 1, dtype=bool)
    ego_dir = np.stack([np.cos(ego.heading), np.sin(ego.heading)], axis=1)
    ego_probes = [ego_centre + (ego.v * tau)[:, None] * ego_dir for tau in (0.5, 1.0)]
    tracks: List[Track] = [] if lead is None else [lead]
    driven = LineString(ego.xy[:: max(1, len(ego.xy) // 200)]) if len(ego.xy) > 1 else Point(ego.xy[0])
    candidates = [lane for lane in net.lanes.values() if not lane.is_connector and LineString(lane.centre).distance(driven) < 120.0]
    lengths = np.array([polyline_length(lane.centre) for lane in candidates])
    duration = num_steps * SIM_DT
    target = int(rng.integers(8, 17))
    for _ in range(target * 4):
        if len(tracks) - (lead is not None) >= target or not candidates:
            break
        lane = candidates[int(rng.choice(len(candidates), p=lengths / lengths.sum()))]
        lane_fids = _random_continuation(net, rng, lane.fid, max(SPEED_LIMITS) * duration + 60.0)
        path = LanePath(net, lane_fids)
        size = _sample_vehicle_size(rng)
        s0 = rng.uniform(size[0] / 2, max(size[0] / 2 + 0.1, path.lane_end[0] - 1.0))
        driver = Driver(speed_factor=rng.uniform(0.7, 1.0), accel_max=rng.uniform(1.0, 2.0), front=size[0] / 2, headway=rng.uniform(1.0, 1.8))
        caps = _speed_caps(net, path, driver.speed_factor)
        v0 = float(caps[min(int(s0 / PATH_DS), len(caps) - 1)] * rng.uniform(0.6, 1.0))
        rules = [StopRule(s_line, j, red=lambda t, j=j, ph=phase: lights.is_red(j, ph, t))
                 for j, s_line, phase in _junction_events(net, path) if s_line > s0 + size[0] / 2]
        if any(r.is_red(0.0) and r.s_line - (s0 + size[0] / 2) < 2.0 for r in rules):
            continue
        s, v, _ = _drive(path, caps, s0, v0, num_steps, driver, rules)
        xy, heading, _ = _track_from_drive(path, s)
        valid = s < path.length - 1.0
        if box_clearance(ego_centre, ego.heading, ego_size, ego_valid, xy, heading, size, valid) < 1.0:
            continue
        if any(box_clearance(p, ego.heading, ego_size, ego_valid, xy, heading, size, valid) < 0.0 for p in ego_probes):
            continue
        if any(box_clearance(t.xy, t.heading, t.size, t.valid, xy, heading, size, valid) < 0.3 for t in tracks if t.name == "vehicle"):
            continue
        colour = _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))]
        tracks.append(Track(f"veh{len(tracks)}", "vehicle", size, colour, valid, xy, heading, v))
    # pedestrians walking on sidewalks near the route
    walk = [p for p in net.walk_paths if LineString(p).distance(driven) < 60.0]
    for k in range(int(rng.integers(2, 8)) if walk else 0):
        line = walk[int(rng.integers(len(walk)))]
        line = line if rng.random() < 0.5 else line[::-1]
        cum = cumulative_length(line)
        speed = rng.uniform(0.9, 1.5)
        s = rng.uniform(0.0, cum[-1]) + speed * np.arange(num_steps + 1) * SIM_DT
        valid = s < cum[-1]
        s = np.minimum(s, cum[-1])
        xy = np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], axis=1)
        heading = np.interp(s, cum[:-1], np.arctan2(np.diff(line[:, 1]), np.diff(line[:, 0])))
        size = np.array([0.6, 0.6, rng.uniform(1.6, 1.85)])
        colour = np.array([rng.integers(40, 200), rng.integers(40, 200), rng.integers(40, 200)])
        tracks.append(Track(f"ped{k}", "pedestrian", size, colour, valid, xy, heading, np.full(num_steps + 1, speed) * valid))
    # parked cars in the car park
    for k, (centre, yaw) in enumerate(net.parking_slots):
        if rng.random() < 0.55:
            size = _sample_vehicle_size(rng)
            size[0] = min(size[0], 5.0)
            n = num_steps + 1
            tracks.append(Track(f"parked{k}", "vehicle", size, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))],
                                np.ones(n, bool), np.tile(centre, (n, 1)), np.full(n, yaw), np.zeros(n)))
    return tracks


# --------------------------------------------------------------------------------------------
# One log: world, frames, sensors
# --------------------------------------------------------------------------------------------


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
    net, route = _generate_network(rng, id_base, _route_length_needed(num_frames, start_offset))
    num_steps = (num_frames - 1) * STEPS_PER_FRAME
    ego, lead, lights = _simulate_ego(net, route, rng, num_steps, start_offset)
    tracks = _simulate_traffic(net, rng, ego, lights, lead, num_steps)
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
    events = _junction_events(world.net, world.ego.path)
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
            from navsim_wajepa.data import maps as maps_module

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
