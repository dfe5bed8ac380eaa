"""Vehicles and pedestrians over the simulation steps: paths along lane sequences
(``LanePath``), the IDM driver with jerk limits and stop-line rules (``Driver``, ``StopRule``),
the traffic-light plan, the tracks, and the simulation of the ego (optionally behind a lead
vehicle) and of the other traffic (own routes and speeds, obeying the lights), pedestrians on
the sidewalks and parked cars. The clock: steps of ``SIM_DT`` s, logged every
``STEPS_PER_FRAME`` steps (``FRAME_INTERVAL_S``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from shapely.geometry import LineString, Point

from navsim_wajepa.vehicle import (
    EGO_FRONT_OVERHANG,
    EGO_HEIGHT,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
)
from navsim_wajepa.world.geometry import box_clearance, cumulative_length, headings_of, polyline_length
from navsim_wajepa.world.network import LATERAL_ACCEL, SPEED_LIMITS, STOP_LINE_SETBACK, RoadNetwork
from navsim_wajepa.world.scenarios import SCENARIO_MIXES, ScenarioMix

FRAME_INTERVAL_S = 0.5
SIM_DT = 0.1
STEPS_PER_FRAME = 5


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
    # A stop (red light, yielding) starts once the constant deceleration it needs reaches this fraction
    # of decel_comfort: 0.4 brakes early and gently, 0.9 cruises on and brakes late and firmly.
    brake_onset: float = 0.4
    reaction_time: float = 0.0  # s: vehicles ahead are perceived as they were this long ago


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
    kind: str = "red_light"  # red_light | pedestrian (yield at the crosswalk; never driven through)
    crossing: str = ""  # pedestrian rules: the name of the crossing group (its tracks are "<crossing>_<i>")

    def is_red(self, t: float) -> bool:
        if self.red is not None:
            return self.red(t)
        return self.release is None or t < self.release


def speed_caps(net: RoadNetwork, path: LanePath, factor: float, brake: float = 1.8) -> np.ndarray:
    """Desired speed along the path: lane speed limit x factor, curvature limit, and the speed
    from which the driver can brake comfortably to what lies ahead."""
    limits = np.array([net.lanes[f].speed_limit for f in path.lane_fids])[path.lane_index] * factor
    caps = np.minimum(limits, np.sqrt(LATERAL_ACCEL / np.maximum(np.abs(path.kappa), 1e-4)))
    for i in range(len(caps) - 2, -1, -1):
        caps[i] = min(caps[i], math.sqrt(caps[i + 1] ** 2 + 2 * brake * PATH_DS))
    return np.maximum(caps, 0.5)


# What set a vehicle's acceleration at each step (``Drive.cause``): its own desired speed (speed
# limit, curves), a stop line (red light, yielding to pedestrians), a vehicle ahead (a moving lead or
# a stationary obstacle), or its own braking event.
CAUSES: Tuple[str, ...] = ("free", "red_light", "pedestrian", "lead_vehicle", "obstacle", "own_braking")
_CAUSE = {name: code for code, name in enumerate(CAUSES)}


@dataclass
class Lead:
    """A vehicle ahead on the same path: arc length and speed per step, half length, and what it is."""

    s: np.ndarray
    v: np.ndarray
    half_length: float
    kind: str = "lead_vehicle"  # lead_vehicle | obstacle (a lead_vehicle again once it moves)


@dataclass
class BrakeEvent:
    """A driver's own hard braking: from ``t_start`` decelerate at ``decel`` down to ``v_floor``,
    hold that speed until ``t_end``, then drive on."""

    t_start: float
    t_end: float
    decel: float
    v_floor: float


class Drive(NamedTuple):
    """One vehicle's longitudinal motion: arc length, speed, acceleration and the ``CAUSES`` code that
    bound the acceleration, each (num_steps + 1,)."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    cause: np.ndarray


def drive(
    path: LanePath,
    caps: np.ndarray,
    s0: float,
    v0: float,
    num_steps: int,
    driver: Driver,
    stops: Sequence[StopRule],
    leads: Sequence[Lead] = (),
    events: Sequence[BrakeEvent] = (),
) -> Drive:
    """Integrate IDM at ``SIM_DT`` along ``path`` from arc length ``s0`` and speed ``v0``, with stop
    lines, vehicles ahead (perceived ``driver.reaction_time`` late, extrapolated at their speed then)
    and the driver's own braking events."""
    s = np.zeros(num_steps + 1)
    v = np.zeros(num_steps + 1)
    a = np.zeros(num_steps + 1)
    cause = np.zeros(num_steps + 1, dtype=np.int8)
    s[0], v[0] = s0, v0
    sqrt_ab = math.sqrt(driver.accel_max * driver.decel_comfort)
    delay = int(round(driver.reaction_time / SIM_DT))
    for k in range(num_steps):
        t = k * SIM_DT
        sk, vk = s[k], v[k]
        i = min(int(sk / PATH_DS), len(caps) - 1)
        desired = caps[i]
        acc = driver.accel_max * (1.0 - (vk / desired) ** 4)
        bound = _CAUSE["free"]
        nose = sk + driver.front
        for rule in stops:
            if rule.ignored or nose > rule.s_line - 0.3 + 0.05:
                continue
            if rule.is_red(t):
                # stop with the nose at the line: constant deceleration once it is needed
                gap = rule.s_line - 0.3 - nose
                needed = vk**2 / (2 * max(gap, 0.01))
                if rule.red is not None and rule.kind == "red_light" and needed > 4.0 and gap > 0.5:
                    rule.ignored = True  # too close when it turned red: drive through
                    continue
                if gap <= 0.05:
                    wanted = -vk / SIM_DT
                elif needed >= driver.brake_onset * driver.decel_comfort or gap < 3.0:
                    wanted = -needed
                else:
                    continue
                if wanted < acc:
                    acc, bound = wanted, _CAUSE[rule.kind]
        for lead in leads:
            j = max(k - delay, 0)
            lead_s = lead.s[j] + lead.v[j] * (k - j) * SIM_DT
            if lead.s[k] <= sk:
                continue
            gap = lead_s - lead.half_length - nose
            if lead.kind == "obstacle" and lead.v[j] < 0.2:
                # a standing obstacle is a stop line min_gap behind it (same late-and-firm onset as lights)
                stop_gap = gap - driver.min_gap
                needed = vk**2 / (2 * max(stop_gap, 0.01))
                if stop_gap <= 0.05:
                    wanted = -vk / SIM_DT
                elif needed >= driver.brake_onset * driver.decel_comfort or stop_gap < 3.0:
                    wanted = -needed
                else:
                    continue
                if wanted < acc:
                    acc, bound = wanted, _CAUSE["obstacle"]
                continue
            s_star = driver.min_gap + max(0.0, vk * driver.headway + vk * (vk - lead.v[j]) / (2 * sqrt_ab))
            wanted = driver.accel_max * (1.0 - (vk / desired) ** 4 - (s_star / max(gap, 0.05)) ** 2)
            if wanted < acc:
                acc, bound = wanted, _CAUSE["lead_vehicle"]
        for event in events:
            if event.t_start <= t < event.t_end:
                wanted = -event.decel if vk > event.v_floor + 0.05 else min(0.0, (event.v_floor - vk) / SIM_DT)
                if wanted < acc:
                    acc, bound = wanted, _CAUSE["own_braking"]
        acc = float(np.clip(acc, a[k] - driver.jerk_down * SIM_DT, a[k] + driver.jerk_up * SIM_DT))
        acc = max(acc, -6.0)
        v_next = max(0.0, vk + acc * SIM_DT)
        s_next = sk + 0.5 * (vk + v_next) * SIM_DT
        for rule in stops:  # never pass a red stop line (safety net behind the IDM)
            if not rule.ignored and rule.is_red(t) and nose <= rule.s_line - 0.25 and s_next + driver.front > rule.s_line - 0.3:
                s_next, v_next = rule.s_line - 0.3 - driver.front, 0.0
                bound = _CAUSE[rule.kind]
        for rule in stops:
            if rule.wait is not None and rule.release is None and v_next < 0.05 and rule.s_line - (s_next + driver.front) < 4.0:
                rule.release = t + SIM_DT + rule.wait
        s[k + 1], v[k + 1] = s_next, v_next
        a[k + 1] = (v_next - vk) / SIM_DT
        cause[k + 1] = bound
    return Drive(s, v, a, cause)


def junction_events(net: RoadNetwork, path: LanePath) -> List[Tuple[int, float, int]]:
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
    accel: Optional[np.ndarray] = None  # longitudinal (brake lights; None: never shows them)
    role: str = "traffic"  # traffic | lead | obstacle | crossing (pedestrians yielded to) | sidewalk | parked


@dataclass
class EgoTrack:
    path: LanePath
    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    kappa: np.ndarray
    cause: Optional[np.ndarray] = None  # ``CAUSES`` code per step (``Drive.cause``)

    def centre_xy(self) -> np.ndarray:
        return self.xy + EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)


def track_from_drive(path: LanePath, s: np.ndarray):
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


def route_path(net: RoadNetwork, route: List[int], lane_index: int) -> LanePath:
    """The ego's lane path along the route's lane groups, starting in lane ``lane_index``."""
    lane_fids: List[int] = []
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
    return LanePath(net, lane_fids)


@dataclass
class EgoSimulation:
    """The ego's drive and everything it was simulated with, so that incidents (``world.incidents``)
    can drive it again: its driver, speed caps and start, the light plan, the lead vehicle, and the
    tracks and yield rules added since."""

    net: RoadNetwork
    ego: EgoTrack
    lead: Optional[Track]
    lights: TrafficLights
    driver: Driver
    caps: np.ndarray
    start_offset: float
    v0: float
    num_steps: int
    stop_junctions: Dict[int, float]  # junction fid -> stop-line arc length of the ego's red lights
    lead_leads: List[Lead] = field(default_factory=list)  # what the ego follows (lead vehicle or obstacle)
    yield_rules: List[StopRule] = field(default_factory=list)  # pedestrian crossings the ego yields to
    incident_tracks: List[Track] = field(default_factory=list)  # obstacle and crossing pedestrians

    def red_light_rules(self) -> List[StopRule]:
        """The ego's stop rules of the (now fixed) light plan, fresh (rules keep state while driving)."""
        return [StopRule(s_line, j, red=lambda t, j=j: self.lights.is_red(j, 0, t)) for j, s_line in self.stop_junctions.items()]

    def redrive(self) -> None:
        """Drive the ego again with the light plan, its leads and its yield rules."""
        result = drive(self.ego.path, self.caps, self.start_offset, self.v0, self.num_steps, self.driver,
                       self.red_light_rules() + list(self.yield_rules), leads=self.lead_leads)
        self.ego = ego_track(self.ego.path, result)


def ego_track(path: LanePath, result: Drive) -> EgoTrack:
    xy, heading, kappa = track_from_drive(path, result.s)
    return EgoTrack(path, result.s, result.v, result.a, xy, heading, kappa, result.cause)


def _lead_braking_events(rng: np.random.Generator, mix: ScenarioMix, duration: float) -> List[BrakeEvent]:
    """The lead's hard-braking events of ``mix``: spread over the log, at least 8 s apart."""
    count = int(rng.integers(mix.lead_braking_events[0], mix.lead_braking_events[1] + 1))
    events: List[BrakeEvent] = []
    for _ in range(count):
        t_start = float(rng.uniform(1.5, max(1.6, duration - 6.0)))
        if any(abs(t_start - e.t_start) < 8.0 for e in events):
            continue
        decel = float(rng.uniform(*mix.lead_braking_decel))
        v_floor = float(rng.choice([0.0, rng.uniform(1.0, 5.0)]))
        events.append(BrakeEvent(t_start, t_start + 12.0 / decel + float(rng.uniform(0.5, 2.5)), decel, v_floor))
    return sorted(events, key=lambda e: e.t_start)


def simulate_ego(net: RoadNetwork, route: List[int], rng: np.random.Generator, num_steps: int, start_offset: float,
                 mix: ScenarioMix = SCENARIO_MIXES["default"], scenario_rng: Optional[np.random.Generator] = None
                 ) -> EgoSimulation:
    """The ego (and an optional lead vehicle) on the route, and the light plan. ``rng`` makes every draw
    of the default world in its historical order; what ``mix`` adds is drawn from ``scenario_rng``."""
    srng = scenario_rng if scenario_rng is not None else np.random.default_rng(0)
    lane_index = int(rng.integers(len(net.groups[route[0]].lane_fids)))
    path = route_path(net, route, lane_index)
    driver = Driver(
        speed_factor=rng.uniform(0.95, 1.03), accel_max=rng.uniform(1.2, 1.8), decel_comfort=rng.uniform(1.8, 2.5),
        headway=rng.uniform(1.2, 1.8),
    )
    driver.brake_onset = float(srng.uniform(*mix.brake_onset))
    driver.reaction_time = float(srng.uniform(*mix.reaction_time))
    caps = speed_caps(net, path, driver.speed_factor)
    i0 = int(start_offset / PATH_DS)
    v0 = 0.0 if rng.random() < 0.15 else float(caps[i0] * rng.uniform(0.55, 1.0))
    stop_junctions = {}
    stop_margin = start_offset + EGO_FRONT_OVERHANG + v0**2 / (2 * 1.5) + 15.0  # can stop comfortably
    for junction_fid, s_line, _phase in junction_events(net, path):
        if s_line > stop_margin and rng.random() < mix.red_light_probability:
            stop_junctions[junction_fid] = (s_line, float(rng.uniform(2.0, 7.0)))
    lead = None
    releases: Dict[int, float] = {}
    if rng.random() < mix.lead_probability:
        size = _sample_vehicle_size(rng)
        lead_driver = Driver(speed_factor=rng.uniform(0.65, 0.95), accel_max=rng.uniform(1.0, 1.6), front=size[0] / 2)
        lead_caps = speed_caps(net, path, lead_driver.speed_factor)
        s_lead0 = start_offset + EGO_FRONT_OVERHANG + rng.uniform(12.0, 35.0) + size[0] / 2
        lead_rules = [StopRule(s_line, j, wait=w) for j, (s_line, w) in stop_junctions.items() if s_line > s_lead0 + size[0] / 2 + 8]
        lead_v0 = min(v0 * rng.uniform(0.8, 1.1), float(lead_caps[int(s_lead0 / PATH_DS)]))
        events = _lead_braking_events(srng, mix, num_steps * SIM_DT) if mix.lead_braking_events[1] > 0 else []
        ls, lv, la, _ = drive(path, lead_caps, s_lead0, lead_v0, num_steps, lead_driver, lead_rules, events=events)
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
    leads = [] if lead is None else [Lead(lead[0], lead[1], lead[3][0] / 2)]
    result = drive(path, caps, start_offset, v0, num_steps, driver, ego_rules, leads=leads)
    for rule in ego_rules:
        if rule.wait is not None:
            releases[rule.junction_fid] = rule.release if rule.release is not None else np.inf
    for j in stop_junctions:
        releases.setdefault(j, np.inf)
    ego = ego_track(path, result)
    lead_track = None
    if lead is not None:
        ls, lv, la, size = lead
        lxy, lh, _ = track_from_drive(path, ls)
        lead_track = Track("lead", "vehicle", size, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))],
                           ls < path.length - 1.0, lxy, lh, lv, accel=la, role="lead")
    return EgoSimulation(net, ego, lead_track, TrafficLights(releases), driver, caps, start_offset, v0, num_steps,
                         {j: s_line for j, (s_line, _w) in stop_junctions.items()}, lead_leads=leads)


def simulate_traffic(
    net: RoadNetwork, rng: np.random.Generator, ego: EgoTrack, lights: TrafficLights, lead: Optional[Track], num_steps: int,
    incident_tracks: Sequence[Track] = (), brake_lights: bool = False,
) -> List[Track]:
    """Other vehicles by rejection sampling (no overlap with the ego, incl. its 1 s constant
    velocity projection, or with each other, the lead and the incident tracks: obstacles and
    crossing pedestrians), pedestrians on sidewalks and parked cars."""
    ego_size = np.array([EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT])
    ego_centre = ego.centre_xy()
    ego_valid = np.ones(num_steps + 1, dtype=bool)
    ego_dir = np.stack([np.cos(ego.heading), np.sin(ego.heading)], axis=1)
    ego_probes = [ego_centre + (ego.v * tau)[:, None] * ego_dir for tau in (0.5, 1.0)]
    tracks: List[Track] = ([] if lead is None else [lead]) + list(incident_tracks)
    fixed = len(tracks)
    driven = LineString(ego.xy[:: max(1, len(ego.xy) // 200)]) if len(ego.xy) > 1 else Point(ego.xy[0])
    candidates = [lane for lane in net.lanes.values() if not lane.is_connector and LineString(lane.centre).distance(driven) < 120.0]
    lengths = np.array([polyline_length(lane.centre) for lane in candidates])
    duration = num_steps * SIM_DT
    target = int(rng.integers(8, 17))
    for _ in range(target * 4):
        if len(tracks) - fixed >= target or not candidates:
            break
        lane = candidates[int(rng.choice(len(candidates), p=lengths / lengths.sum()))]
        lane_fids = _random_continuation(net, rng, lane.fid, max(SPEED_LIMITS) * duration + 60.0)
        path = LanePath(net, lane_fids)
        size = _sample_vehicle_size(rng)
        s0 = rng.uniform(size[0] / 2, max(size[0] / 2 + 0.1, path.lane_end[0] - 1.0))
        driver = Driver(speed_factor=rng.uniform(0.7, 1.0), accel_max=rng.uniform(1.0, 2.0), front=size[0] / 2, headway=rng.uniform(1.0, 1.8))
        caps = speed_caps(net, path, driver.speed_factor)
        v0 = float(caps[min(int(s0 / PATH_DS), len(caps) - 1)] * rng.uniform(0.6, 1.0))
        rules = [StopRule(s_line, j, red=lambda t, j=j, ph=phase: lights.is_red(j, ph, t))
                 for j, s_line, phase in junction_events(net, path) if s_line > s0 + size[0] / 2]
        if any(r.is_red(0.0) and r.s_line - (s0 + size[0] / 2) < 2.0 for r in rules):
            continue
        s, v, a, _ = drive(path, caps, s0, v0, num_steps, driver, rules)
        xy, heading, _ = track_from_drive(path, s)
        valid = s < path.length - 1.0
        if box_clearance(ego_centre, ego.heading, ego_size, ego_valid, xy, heading, size, valid) < 1.0:
            continue
        if any(box_clearance(p, ego.heading, ego_size, ego_valid, xy, heading, size, valid) < 0.0 for p in ego_probes):
            continue
        if any(box_clearance(t.xy, t.heading, t.size, t.valid, xy, heading, size, valid) < 0.3 for t in tracks
               if t.name == "vehicle" or t.role == "crossing"):
            continue
        colour = _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))]
        tracks.append(Track(f"veh{len(tracks)}", "vehicle", size, colour, valid, xy, heading, v,
                            accel=a if brake_lights else None))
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
        tracks.append(Track(f"ped{k}", "pedestrian", size, colour, valid, xy, heading, np.full(num_steps + 1, speed) * valid,
                            role="sidewalk"))
    # parked cars in the car park
    for k, (centre, yaw) in enumerate(net.parking_slots):
        if rng.random() < 0.55:
            size = _sample_vehicle_size(rng)
            size[0] = min(size[0], 5.0)
            n = num_steps + 1
            tracks.append(Track(f"parked{k}", "vehicle", size, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))],
                                np.ones(n, bool), np.tile(centre, (n, 1)), np.full(n, yaw), np.zeros(n), role="parked"))
    return tracks
