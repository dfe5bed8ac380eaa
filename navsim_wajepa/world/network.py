"""The road network of one log, in local world coordinates: the records (lanes and lane
connectors, lane groups, junctions and their arms, roads, buildings: plain dataclasses that are
pickled into the world file and read by ``maps.py``), the builder that gives them ids unique
within the log, junction finalisation (stop lines, crosswalks, connectors) and the procedural
generation of a route network (``generate_network``): curved two-way roads, signalised four-way
and T junctions, stub roads, sidewalks, crosswalks, a car park and buildings."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from navsim_wajepa.world.geometry import (
    as_polygon,
    bump_kappa,
    connector_curve,
    cumulative_length,
    direction_vector,
    integrate_curvature,
    offset_polyline,
    polygon_between,
    polyline_length,
)

LANE_WIDTH = 3.6
SIDEWALK_GAP, SIDEWALK_WIDTH = 0.5, 2.5
CORRIDOR_EXTRA = SIDEWALK_GAP + SIDEWALK_WIDTH + 1.5  # half-width beyond the lanes kept free of other roads
JUNCTION_MARGIN = 9.0  # junction box half-size beyond the widest arm (room for turning)
STOP_LINE_SETBACK = (3.0, 3.5)  # stop line band, metres before the junction edge
CROSSWALK_SETBACK = (0.3, 2.8)
SPEED_LIMITS = (8.9, 11.2, 13.4, 15.6)  # 20, 25, 30, 35 mph
LATERAL_ACCEL = 2.5  # comfortable lateral acceleration, sets curve and turn speeds
TRAFFIC_LIGHT_STOP_LINE = 2  # nuPlan stop_polygon_type_fid of a traffic-light stop line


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
    # zebra crossings between junctions (scenario incidents): fid -> (centre, unit direction along the
    # road, half width of the road); their polygons are in ``crosswalks`` too
    midblock_crosswalks: Dict[int, Tuple[np.ndarray, np.ndarray, float]] = field(default_factory=dict)

    def new_fid(self) -> int:
        """An id above every id of the network (for objects added after it was built)."""
        ids = [*self.lanes, *self.groups, *self.boundaries, *self.roads, *self.junctions, *self.stop_lines,
               *self.crosswalks, *self.walkways, *self.carparks, *self.generic_areas]
        return max(ids) + 1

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


CURVE_COUNTS = (0, 1, 1, 2)  # curves per road, drawn uniformly
CURVE_ANGLE_DEG = (15.0, 70.0)
CURVE_LENGTH_PER_RAD = (120.0, 220.0)  # m of road per radian of turn (the bump profile's min radius is half)


def _sample_road_shape(rng: np.random.Generator, length: float, allow_curves: bool, ds: float = 0.5,
                       curve_counts: Sequence[int] = CURVE_COUNTS, curve_angle_deg: Tuple[float, float] = CURVE_ANGLE_DEG,
                       curve_length_per_rad: Tuple[float, float] = CURVE_LENGTH_PER_RAD) -> np.ndarray:
    """Curvature profile of a road: straight - [curve] - straight - [curve] - straight (>= 25 m)."""
    pieces = []
    remaining = length
    n_curves = 0 if not allow_curves else int(rng.choice(list(curve_counts)))
    for _ in range(n_curves):
        angle = np.deg2rad(rng.uniform(*curve_angle_deg)) * rng.choice([-1.0, 1.0])
        curve_len = abs(angle) * rng.uniform(*curve_length_per_rad)  # min radius = len / (2 angle): >= 60 m by default
        if curve_len > remaining - 40:
            break
        lead = rng.uniform(10.0, max(10.0, (remaining - curve_len - 25.0) / 2))
        pieces.append(np.zeros(int(lead / ds)))
        pieces.append(bump_kappa(curve_len, angle, ds))
        remaining -= lead + curve_len
    pieces.append(np.zeros(max(int(25.0 / ds), int(remaining / ds))))
    return np.concatenate(pieces)


def generate_network(rng: np.random.Generator, id_base: int, route_length: float,
                     curve_counts: Sequence[int] = CURVE_COUNTS, curve_angle_deg: Tuple[float, float] = CURVE_ANGLE_DEG,
                     curve_length_per_rad: Tuple[float, float] = CURVE_LENGTH_PER_RAD) -> Tuple[RoadNetwork, List[int]]:
    """Build a network whose route (roads and junction maneuvers) is at least ``route_length``
    long. Returns the network and the route as the ordered list of lane-group fids (roadblocks
    and roadblock connectors) of the ego's direction. ``curve_counts`` and ``curve_angle_deg``
    and ``curve_length_per_rad`` shape the roads' curves (``_sample_road_shape``)."""
    curves = (curve_counts, curve_angle_deg, curve_length_per_rad)
    for _attempt in range(12):
        result = _try_generate_network(rng, id_base, route_length, curves)
        if result is not None:
            return result
    raise RuntimeError("could not lay out a non-overlapping synthetic road network (12 attempts)")


def _try_generate_network(rng: np.random.Generator, id_base: int, route_length: float, curves: tuple):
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
            kappa = _sample_road_shape(rng, length, allow_curves=tries < 18, curve_counts=curves[0],
                                       curve_angle_deg=curves[1], curve_length_per_rad=curves[2])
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
