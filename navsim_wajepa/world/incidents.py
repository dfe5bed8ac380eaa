"""Incidents of the ``vision`` scenario mix, added to an ego drive that has none: a stationary work
truck in the ego's lane, and groups of pedestrians crossing in front of the ego (at a zebra crossing
between junctions, or at the entry of a junction the ego passes on green).

All are timed from the ego's own drive so that the ego meets them: the truck stands where the ego
would have been mid-log and drives off a few seconds after the ego has stopped behind it; the
pedestrians step into the ego's lane seconds before it reaches their crosswalk, so that it must
yield. The ego is then driven again with them (``EgoSimulation.redrive``). A crossing whose
pedestrians the ego would still touch is dropped (the yield rule keeps the ego behind its line
while anyone is in, or about to enter, its lane, so this is a safety net).

The third incident of the vision mix, the lead vehicle's hard braking, is not here: it is part of the
lead's own drive, so it lives in ``traffic.py`` (``BrakeEvent``, ``_lead_braking_events``, drawn in
``EgoSimulation`` from ``ScenarioMix.lead_braking_events``). The situation each incident produces is
declared in ``situations.DECLARED`` (``cause``: the ``traffic.CAUSES`` name the driver model records).
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np
from shapely.geometry import Polygon

from navsim_wajepa.vehicle import EGO_FRONT_OVERHANG, EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH
from navsim_wajepa.world.geometry import box_clearance
from navsim_wajepa.world.network import CROSSWALK_SETBACK, LANE_WIDTH, SIDEWALK_GAP, STOP_LINE_SETBACK
from navsim_wajepa.world.scenarios import ScenarioMix
from navsim_wajepa.world.traffic import (
    PATH_DS,
    SIM_DT,
    BrakeEvent,
    Driver,
    EgoSimulation,
    Lead,
    StopRule,
    Track,
    drive,
    junction_events,
    speed_caps,
    track_from_drive,
)

OBSTACLE_COLOUR = np.array([245, 130, 20], dtype=np.uint8)  # work-truck orange
HIGH_VIS_COLOURS = np.array([[250, 230, 40], [255, 120, 20], [240, 240, 240], [120, 240, 60]], dtype=np.uint8)
YIELD_ANTICIPATION_S = 1.5  # the ego also waits for a pedestrian who will be in its lane within this time
CONFLICT_MARGIN = 1.0  # m beyond the ego lane's edges that count as "in its lane"
ZEBRA_DEPTH = 3.0  # m along the road


def add_incidents(sim: EgoSimulation, rng: np.random.Generator, mix: ScenarioMix) -> EgoSimulation:
    """The obstacle (probability ``mix.obstacle_probability``) and the pedestrian crossings (a zebra
    crossing with probability ``mix.pedestrian_probability``, and as likely at every junction passed on
    green before the obstacle) of a log without a lead vehicle; the ego is driven again with them."""
    if sim.lead is not None or not mix.has_incidents:
        return sim
    obstacle_s = np.inf
    if rng.random() < mix.obstacle_probability:
        obstacle_s = _place_obstacle(sim, rng)
    crossings = []
    if rng.random() < mix.pedestrian_probability:
        crossings += _zebra_crossing(sim, rng, before_s=obstacle_s - 40.0)
    crossings += _junction_crossings(sim, rng, mix, before_s=obstacle_s - 40.0)
    for peds, rule in crossings:
        sim.incident_tracks.extend(peds)
        sim.yield_rules.append(rule)
    if sim.yield_rules:
        sim.redrive()
        _drop_touched_crossings(sim)
    return sim


def _straight_stretch(sim: EgoSimulation, rng: np.random.Generator, length: float, fractions: Tuple[float, float],
                      min_speed: float = 4.0) -> Optional[float]:
    """Arc length of the start of a ``length`` m stretch of one plain lane of the ego's path, straight
    (radius > 100 m), at least 30 m before and 45 m after every junction (so that the ego sees it from the
    straight road), just ahead of where the ego is
    at some step within ``fractions`` of the log while it drives at ``min_speed`` or more 4 s earlier."""
    ego, path, net = sim.ego, sim.ego.path, sim.net
    steps = np.arange(len(ego.s))
    candidates = steps[(steps > fractions[0] * len(steps)) & (steps < fractions[1] * len(steps))]
    # (stop line, connector end) of every junction on the path
    junctions = [(path.lane_start[k] - STOP_LINE_SETBACK[1], path.lane_end[k])
                 for k, fid in enumerate(path.lane_fids) if net.lanes[fid].is_connector]
    for step in rng.permutation(candidates)[:80]:
        start = float(ego.s[step]) + EGO_FRONT_OVERHANG + 3.0
        end = start + length
        if end > path.length - 30.0 or ego.v[max(step - 40, 0)] < min_speed:
            continue
        lanes = {path.lane_at(x) for x in np.linspace(start, end, 8)}
        if len(lanes) != 1 or net.lanes[next(iter(lanes))].is_connector:
            continue
        if any(s_line - 30.0 < end and start < conn_end + 45.0 for s_line, conn_end in junctions):
            continue
        window = path.kappa[int(start / PATH_DS):int(end / PATH_DS) + 1]
        if window.size and np.abs(window).max() < 1.0 / 100.0:
            return start
    return None


# ------------------------------------------------------------------------------------ obstacle


def _place_obstacle(sim: EgoSimulation, rng: np.random.Generator) -> float:
    """A work truck in the ego's lane where the ego would be between 30% and 75% of the log; it drives
    off 2-5 s after the ego has stopped behind it. Returns the truck's rear arc length (inf: none)."""
    length, width, height = float(rng.uniform(6.5, 8.0)), 2.45, float(rng.uniform(2.8, 3.2))
    rear = _straight_stretch(sim, rng, length, (0.25, 0.75))
    if rear is None:
        return np.inf
    path, net, n = sim.ego.path, sim.net, len(sim.ego.s)
    centre = rear + length / 2
    static = Lead(np.full(n, centre), np.zeros(n), length / 2, kind="obstacle")
    behind = drive(path, sim.caps, sim.start_offset, sim.v0, sim.num_steps, sim.driver, sim.red_light_rules(), leads=[static])
    stopped = np.nonzero((behind.v < 0.05) & (rear - (behind.s + EGO_FRONT_OVERHANG) < 15.0))[0]
    release = (stopped[0] * SIM_DT + float(rng.uniform(2.0, 5.0))) if len(stopped) else np.inf
    truck_driver = Driver(speed_factor=float(rng.uniform(0.7, 0.9)), accel_max=float(rng.uniform(0.8, 1.3)), front=length / 2)
    truck_rules = [rule for rule in sim.red_light_rules() if rule.s_line > rear + length + 2.0]
    moving = drive(path, speed_caps(net, path, truck_driver.speed_factor), centre, 0.0, sim.num_steps, truck_driver,
                   truck_rules, events=[BrakeEvent(0.0, release, 6.0, 0.0)])
    xy, heading, _ = track_from_drive(path, moving.s)
    colour = np.clip(OBSTACLE_COLOUR.astype(int) + rng.integers(-12, 12, 3), 0, 255).astype(np.uint8)
    sim.incident_tracks.append(Track("obstacle", "vehicle", np.array([length, width, height]), colour,
                                     moving.s < path.length - 1.0, xy, heading, moving.v, accel=moving.a, role="obstacle"))
    sim.lead_leads = [Lead(moving.s, moving.v, length / 2, kind="obstacle")]
    sim.redrive()
    return rear


# ------------------------------------------------------------------------------------ pedestrians


def _arrival_step(sim: EgoSimulation, s_line: float) -> Optional[int]:
    """First step at which the ego's nose reaches ``s_line`` (None: never in this log)."""
    reached = np.nonzero(sim.ego.s + EGO_FRONT_OVERHANG >= s_line - 0.3)[0]
    return int(reached[0]) if len(reached) else None


def _zebra_crossing(sim: EgoSimulation, rng: np.random.Generator, before_s: float):
    """A zebra crossing across the road between junctions (added to the network, so the maps and the
    ground paint have it), where the ego would be between 25% and 80% of the log, and its pedestrians."""
    start = _straight_stretch(sim, rng, ZEBRA_DEPTH + 8.0, (0.15, 0.85))
    if start is None or start > before_s:
        return []
    path, net = sim.ego.path, sim.net
    s_mid = start + 6.0 + ZEBRA_DEPTH / 2
    road = next(r for r in net.roads.values() if net.lanes[path.lane_at(s_mid)].group_fid in (r.fwd_group, r.bwd_group))
    x, y, h, _ = path.pose(np.array([s_mid]))
    along = np.array([np.cos(h[0]), np.sin(h[0])])
    lateral = np.array([-along[1], along[0]])
    # the road's reference line (between the two directions) at the ego's position
    i = int(np.argmin(np.linalg.norm(road.ref - np.array([x[0], y[0]]), axis=1)))
    centre = road.ref[i] + along * float(np.dot(np.array([x[0], y[0]]) - road.ref[i], along))
    half_width = road.num_lanes * LANE_WIDTH
    fid = net.new_fid()
    d = along * ZEBRA_DEPTH / 2
    net.crosswalks[fid] = Polygon([centre - d - lateral * half_width, centre + d - lateral * half_width,
                                   centre + d + lateral * half_width, centre - d + lateral * half_width])
    net.midblock_crosswalks[fid] = (centre, along, half_width)
    s_line = s_mid - ZEBRA_DEPTH / 2 - 1.0
    crossing = _crossing(sim, rng, f"zebra{fid}", centre, along, half_width, depth_jitter=ZEBRA_DEPTH / 2 - 0.4,
                         s_line=s_line, junction_fid=-1)
    return [crossing] if crossing is not None else []


def _junction_crossings(sim: EgoSimulation, rng: np.random.Generator, mix: ScenarioMix, before_s: float):
    """Pedestrians on the entry crosswalk of junctions the ego passes on green."""
    net, path = sim.net, sim.ego.path
    out = []
    for junction_fid, s_line, _phase in junction_events(net, path):
        if junction_fid in sim.stop_junctions or s_line > before_s or rng.random() >= mix.pedestrian_probability:
            continue
        junction = net.junctions[junction_fid]
        k = next(k for k, fid in enumerate(path.lane_fids) if net.lanes[fid].is_connector
                 and net.lanes[fid].junction_fid == junction_fid)
        arm = next(a for a in junction.arms.values() if a.in_group == net.lanes[net.lanes[path.lane_fids[k]].from_lane].group_fid)
        depth_mid = (CROSSWALK_SETBACK[0] + CROSSWALK_SETBACK[1]) / 2
        crossing = _crossing(sim, rng, f"crosser{junction_fid}", arm.edge_point - arm.inward * depth_mid, arm.inward,
                             arm.half_width, depth_jitter=0.7, s_line=s_line, junction_fid=junction_fid)
        if crossing is not None:
            out.append(crossing)
    return out


def _crossing(sim: EgoSimulation, rng: np.random.Generator, name: str, centre: np.ndarray, along: np.ndarray,
              half_width: float, depth_jitter: float, s_line: float, junction_fid: int):
    """A group of 3-6 pedestrians crossing the road at ``centre`` (``along``: the ego's direction there;
    the road is ``half_width`` each side), who step into the ego's lane 2.5-4.5 s before the ego would reach
    ``s_line``; and the ego's yield rule at ``s_line``. None when the ego never gets there in time."""
    n = len(sim.ego.s)
    arrival = _arrival_step(sim, s_line)
    if arrival is None or arrival * SIM_DT < 6.0 or arrival >= n - 20:
        return None
    lateral = np.array([-along[1], along[0]])
    x, y, _, _ = sim.ego.path.pose(np.array([s_line + 2.0]))
    ego_lat = float(np.dot(np.array([x[0], y[0]]) - centre, lateral))
    band = (ego_lat - LANE_WIDTH / 2 - CONFLICT_MARGIN, ego_lat + LANE_WIDTH / 2 + CONFLICT_MARGIN)
    speed = float(rng.uniform(1.1, 1.5))
    v_arrival = float(sim.ego.v[max(arrival - 30, 0)])
    lead_time = max(float(rng.uniform(2.5, 4.5)), v_arrival / 3.0 + 1.5)  # never closer than a firm stop
    # from the right kerb (the ego's side, -1) or the left; the right one when the left is too far to walk in time
    for side in (float(rng.choice([-1.0, 1.0])), -1.0):
        kerb, far = side * (half_width + SIDEWALK_GAP + 1.0), -side * (half_width + SIDEWALK_GAP + 1.5)
        band_edge = band[1] if side > 0 else band[0]
        t_walk = (arrival * SIM_DT - lead_time) - abs(kerb - band_edge) / speed
        if t_walk >= 1.0:
            break
    else:
        return None
    t = np.arange(n) * SIM_DT
    peds, conflict = [], np.zeros(n, dtype=bool)
    for i in range(int(rng.integers(3, 7))):
        start = t_walk + float(rng.uniform(0.0, 0.8))
        first = kerb + float(rng.uniform(-1.2, 1.2)) * side
        lat = first - side * np.clip((t - start) * speed, 0.0, abs(first - far))
        done = np.abs(lat - far) < 1e-6
        finished = t > (t[np.argmax(done)] + 2.0) if done.any() else np.zeros(n, bool)
        valid = (t >= start - 3.0) & ~finished  # waiting at the kerb, crossing, 2 s on the far side
        xy = centre[None] + along[None] * float(rng.uniform(-depth_jitter, depth_jitter)) + lat[:, None] * lateral[None]
        heading = np.full(n, float(np.arctan2(-side * lateral[1], -side * lateral[0])))
        moving = (t >= start) & ~done
        colour = HIGH_VIS_COLOURS[int(rng.integers(len(HIGH_VIS_COLOURS)))]
        peds.append(Track(f"{name}_{i}", "pedestrian", np.array([0.6, 0.6, float(rng.uniform(1.65, 1.85))]), colour,
                          valid, xy, heading, speed * moving, role="crossing"))
        ahead = lat - side * speed * YIELD_ANTICIPATION_S * moving  # where the pedestrian will soon be
        lo, hi = np.minimum(lat, ahead), np.maximum(lat, ahead)
        conflict |= (t >= start - 0.5) & ~done & (hi >= band[0]) & (lo <= band[1])
    rule = StopRule(s_line, junction_fid, red=lambda tt, c=conflict: bool(c[min(int(round(tt / SIM_DT)), len(c) - 1)]),
                    kind="pedestrian", crossing=name)
    return peds, rule


def _drop_touched_crossings(sim: EgoSimulation) -> None:
    """Remove any crossing whose pedestrians the ego's box touches (and drive again without it)."""
    size = np.array([EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT])
    for rule in list(sim.yield_rules):
        ego = sim.ego
        valid = np.ones(len(ego.s), bool)
        peds: List[Track] = [t for t in sim.incident_tracks if t.role == "crossing" and t.token.startswith(rule.crossing + "_")]
        if any(box_clearance(ego.centre_xy(), ego.heading, size, valid, p.xy, p.heading, p.size, p.valid) < 0.2 for p in peds):
            sim.yield_rules.remove(rule)
            sim.incident_tracks = [t for t in sim.incident_tracks if t not in peds]
            sim.redrive()
