"""The synthetic world as a closed-loop simulator that speaks HUGSIM's protocol.

One episode replays a window of a held-out log of a world written by ``wajepa make-world``: the same
roads, light plan, incidents and other agents, rebuilt exactly from the log's name (the world is
procedural; ``log_world`` checks the rebuilt ego track against the log's world record). What changes is
the ego: it starts at the log's pose and speed and then follows the client's plans, through HUGSIM's
controller contract (``controller.py``: the plan's first input of an iLQR, applied for 0.25 s to a
kinematic bicycle), and the cameras show the world from where the ego actually is.

- **Other agents**: replayed from the log (non-reactive, as in NAVSIM), or ``reactive``: vehicles keep
  their logged paths and never get ahead of their log (so they keep its stops at lights and yields),
  and brake for the ego by IDM when it is in their path ahead. Pedestrians always cross as in the log.
- **Observations**: HUGSIM's keys, dtypes and shapes (``fake_hugsim.py`` is the contract): six
  cameras (``CAM_FRONT`` = the world's ``cam_f0``, ``CAM_FRONT_LEFT`` = ``cam_l0``, ``CAM_FRONT_RIGHT`` =
  ``cam_r0``, ``CAM_BACK`` = ``cam_b0``, ``CAM_BACK_LEFT`` = ``cam_l2``, ``CAM_BACK_RIGHT`` = ``cam_r2``),
  rendered at the world's camera size and resized to HUGSIM's 450 x 800; ``semantic`` and ``depth`` are
  zeros (the world does not supply them). Poses are in the episode's frame: the log's ego pose at the
  start is the origin, x forward, y left, yaw counter-clockwise. The ego reference point is the world's
  (nuPlan's) rear axle, not HUGSIM's front camera, so a plan's origin is where the agent was trained.
- **Episode end**: a collision (the ego's box overlaps an agent's box or a static object), the ego's
  centre off the drivable area or more than 10 m from the route, or the end of the window (never so late
  that a plan would run past the log's end, where the replay ends). ``rc`` is HUGSIM's, over the route the
  log's ego drove in the window; unlike HUGSIM, reaching ``rc >= 1`` does not end the episode before the
  window does: the log's ego often ends a window waiting at a red light, and what the ego does there
  must be seen. An episode that ran its window with ``rc >= 1`` ends as "route complete".
- **Events** beyond HUGSIM's: the ego's front bumper entering a junction's lane connector while the ego's
  light is red (a red-light violation, NAVSIM's traffic-light compliance), recorded in ``episode.json``;
  they do not end the episode.

The HD-Score of an episode is computed afterwards from the recorded frames (``hd_score.py``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..vehicle import EGO_HEIGHT, EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from . import controller

STEP_S = 0.25  # HUGSIM's simulator step
PLAN_DT = 0.5  # HUGSIM's waypoint spacing
HUGSIM_SIZE = (450, 800)  # (height, width) of HUGSIM's cameras
CAMERA_MAP = {"CAM_FRONT": "cam_f0", "CAM_FRONT_LEFT": "cam_l0", "CAM_FRONT_RIGHT": "cam_r0", "CAM_BACK": "cam_b0",
              "CAM_BACK_LEFT": "cam_l2", "CAM_BACK_RIGHT": "cam_r2"}
# NAVSIM's one-hot [left, straight, right, unknown] -> HUGSIM's command (0 right, 1 left, 2 forward)
NAVSIM_TO_HUGSIM_COMMAND = {0: 1, 1: 2, 2: 0, 3: 2}
OFF_ROUTE_M = 10.0  # HUGSIM ends an episode this far from the recorded route
ROUTE_DS = 0.5  # spacing of the densified route (rc)
ROUTE_AHEAD_M = 40.0  # the route goes on this far past the window's end (an ego ahead of the log is not off it)
HISTORY_FRAMES = 3  # an episode starts at a frame with 1.5 s of log before it (NAVSIM's 4 history frames)
LOG_NAME = re.compile(r"^synthetic_(?P<split>.+)_s(?P<seed>\d+)_(?P<index>\d{4})$")


class WorldSimError(ValueError):
    """A world, log or episode the simulator cannot run."""


# ------------------------------------------------------------------------------------- the log's world


def log_world(root: Path, split: str, log_name: str):
    """The ``LogWorld`` of ``log_name``, rebuilt from its name, frame count and scenario mix, and checked
    against the log's world record (``OUT/synthetic_world/<split>/<log>.pkl``)."""
    from ..world.logs import build_log_world, load_world_geometry
    from ..world.scenarios import SCENARIO_MIXES

    match = LOG_NAME.match(log_name)
    if not match or match["split"] != split:
        raise WorldSimError(f"log {log_name!r}: not a log of split {split!r} written by wajepa make-world "
                            "(expected synthetic_<split>_s<seed>_<index>)")
    record = load_world_geometry(root, split, log_name)
    mix = record.get("scenario_mix", "default")
    if mix not in SCENARIO_MIXES:
        raise WorldSimError(f"log {log_name}: scenario mix {mix!r} of its world record is unknown here "
                            f"(known: {sorted(SCENARIO_MIXES)})")
    world = build_log_world(split, int(match["index"]), int(match["seed"]), len(record["frame_tokens"]), SCENARIO_MIXES[mix])
    recorded = np.stack([record["ego"]["x"], record["ego"]["y"]], axis=1) - np.asarray(record["origin"])
    if recorded.shape != world.ego.xy.shape or np.abs(recorded - world.ego.xy).max() > 1e-6:
        raise WorldSimError(f"log {log_name}: the world rebuilt from its name does not drive the ego of its world "
                            "record; it was written by another version of the world")
    return world


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode: a window of a log, from ``start_frame`` (2 Hz frames) for ``frames`` frames."""

    split: str
    log_name: str
    start_frame: int
    frames: int
    tag: str = "free"  # the situation of highest priority among the window's scenes
    tags: Tuple[str, ...] = ()

    @property
    def scene_name(self) -> str:
        return f"{self.log_name}-f{self.start_frame:03d}"

    @property
    def mode(self) -> str:
        # HUGSIM's folder is <scene_name>_<mode>; its mode names a difficulty level, which the world does
        # not have: every episode is "easy_00" (its situation is in ``tag``)
        return "easy_00"

    @property
    def name(self) -> str:
        return f"{self.scene_name}_{self.mode}"


def split_episodes(root: Path, split: str, window_s: float = 10.0) -> List[EpisodeSpec]:
    """The split's episodes: consecutive windows of ``window_s`` seconds of every log, from its first frame
    with NAVSIM's history on, each tagged with the situations of its scenes (``situations.json``)."""
    from ..world.situations import priority_order, read_situations

    world_dir = Path(root) / "synthetic_world" / split
    if not world_dir.is_dir():
        raise WorldSimError(f"no world split {split!r} under {root} (expected {world_dir}, written by wajepa make-world)")
    window = int(round(window_s / PLAN_DT))
    if window < 2:
        raise WorldSimError(f"window_s must be at least {2 * PLAN_DT} s, got {window_s}")
    situations = read_situations(world_dir / "situations.json")
    by_log: Dict[str, Dict[int, Tuple[str, ...]]] = {}
    for entry in situations.values():
        by_log.setdefault(str(entry["log"]), {})[int(entry["frame"])] = tuple(entry["tags"])
    order = priority_order()
    episodes = []
    for path in sorted(world_dir.glob("synthetic_*.pkl")):
        log_name = path.stem
        frames = by_log.get(log_name, {})
        if not frames:
            continue
        last = max(frames)  # the last frame with a scene's full future: the replay covers every plan
        for start in range(HISTORY_FRAMES, last - window + 2, window):
            tags = sorted({t for f in range(start, start + window) for t in frames.get(f, ())}, key=_tag_order(order))
            held = [t for t in tags if t in order]
            episodes.append(EpisodeSpec(split, log_name, start, window, held[0] if held else "free", tuple(tags)))
    if not episodes:
        raise WorldSimError(f"split {split!r} under {root} has no log long enough for a {window_s} s episode")
    return episodes


def _tag_order(order: Sequence[str]) -> Callable[[str], Tuple[int, str]]:
    return lambda tag: (order.index(tag) if tag in order else len(order), tag)


# ------------------------------------------------------------------------------------- the state


def _box_polygon(x: float, y: float, yaw: float, length: float, width: float):
    from shapely.geometry import Polygon

    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(dx * length / 2, dy * width / 2) for dx, dy in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
    return Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in corners])


def hits(polygon, obstacles: Sequence[Any]) -> bool:
    """Whether a footprint overlaps any of the obstacle polygons."""
    return any(polygon.intersects(p) for p in obstacles)


def ego_polygon(x: float, y: float, yaw: float):
    """The ego's footprint at a rear-axle pose."""
    cx, cy = x + EGO_REAR_AXLE_TO_CENTER * math.cos(yaw), y + EGO_REAR_AXLE_TO_CENTER * math.sin(yaw)
    return _box_polygon(cx, cy, yaw, EGO_LENGTH, EGO_WIDTH)


@dataclass
class Agents:
    """Every other agent at one time: centre xy, heading, speed, size (l, w, h), present, braking."""

    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    present: np.ndarray
    braking: np.ndarray

    def polygons(self, sizes: np.ndarray) -> List[Tuple[int, Any]]:
        return [(i, _box_polygon(float(self.xy[i, 0]), float(self.xy[i, 1]), float(self.heading[i]),
                                 float(sizes[i, 0]), float(sizes[i, 1]))) for i in np.flatnonzero(self.present)]


def _interp_track(values: np.ndarray, index: float) -> np.ndarray:
    i0 = int(np.clip(math.floor(index), 0, len(values) - 1))
    i1 = min(i0 + 1, len(values) - 1)
    w = float(np.clip(index - i0, 0.0, 1.0))
    return values[i0] * (1 - w) + values[i1] * w


@dataclass
class Frame:
    """What one simulator step recorded: the time, the ego's state, the plan it was given (global
    waypoints, rear-axle frame), the agents, rc and collision."""

    time_s: float
    ego: Tuple[float, float, float, float, float]  # x, y, yaw, speed, steer
    plan_xy: Optional[np.ndarray]  # (N, 2) plan waypoints in the episode world (None: no plan)
    agents: Agents
    rc: float
    collision: bool


class WorldSim:
    """One closed-loop episode on the synthetic world (see the module docstring)."""

    def __init__(self, root: Path, spec: EpisodeSpec, world=None, renderer=None, reactive: bool = False,
                 image_size: Optional[Tuple[int, int]] = HUGSIM_SIZE, replay_ego: bool = False):
        from ..world.network import STOP_LINE_SETBACK
        from ..world.traffic import SIM_DT, junction_events

        self.root, self.spec, self.reactive = Path(root), spec, bool(reactive)
        self.replay_ego = bool(replay_ego)  # a check of the simulator: the ego on the log's poses, no controller
        self.record_front = False  # keep the front camera of every observation (pictures.episode_gif)
        self.front_images: List[np.ndarray] = []
        self.world = world if world is not None else log_world(self.root, spec.split, spec.log_name)
        self.renderer = renderer
        self.image_size = image_size
        self.sim_dt = SIM_DT
        ego = self.world.ego
        steps_per_frame = int(round(PLAN_DT / SIM_DT))
        self.t0 = spec.start_frame * PLAN_DT  # log time of the episode's start
        i0 = spec.start_frame * steps_per_frame
        if not 0 <= i0 < len(ego.s):
            raise WorldSimError(f"episode {spec.name}: start frame {spec.start_frame} is outside the log")
        x, y, yaw = (float(v) for v in (ego.xy[i0, 0], ego.xy[i0, 1], ego.heading[i0]))
        self.origin = (x, y, yaw)  # the episode frame's origin, in the log's world frame
        steer = math.atan(float(ego.kappa[i0]) * controller.WHEELBASE)
        self.state = controller.BicycleState(x, y, yaw, float(ego.v[i0]), steer)
        self.accel = self.steer_rate = 0.0
        log_end = (len(ego.s) - 1) * SIM_DT
        # the window, and never so late that a plan's 4 s would run past the log (its replay ends there)
        self.time_limit = min(self.t0 + spec.frames * PLAN_DT, log_end - 4.0 - PLAN_DT) - self.t0
        if self.time_limit < STEP_S:
            raise WorldSimError(f"episode {spec.name}: too close to the log's end for a scored plan")
        # the route: the log ego's path from the start to the end of the window, densified (rc, off-route)
        s_start = float(ego.s[i0])
        s_end = float(ego.s[min(len(ego.s) - 1, (spec.start_frame + spec.frames) * steps_per_frame)])
        s = np.arange(s_start, max(s_end, s_start + ROUTE_DS), ROUTE_DS)
        self.route_points = len(s)  # rc is over the window's route; the route goes on ahead for the off-route check
        px, py, _, _ = ego.path.pose(np.concatenate([s, s[-1] + ROUTE_DS * np.arange(1, int(ROUTE_AHEAD_M / ROUTE_DS) + 1)]))
        self.route_xy = np.stack([px, py], axis=1)
        self.route_progress = 0  # index of the nearest route point so far
        # where the ego enters each junction's lane connector (NAVSIM's traffic-light compliance: entering a
        # connector whose light is red); the ego's own light is phase 0 there (``world.traffic.TrafficLights``)
        self.junction_entries = [(j, s_line + STOP_LINE_SETBACK[1])
                                 for j, s_line, _phase in junction_events(self.world.net, ego.path)]
        self.drivable = self.world.net.drivable_area()
        self.tracks = list(self.world.tracks)
        self.sizes = np.array([t.size for t in self.tracks]) if self.tracks else np.zeros((0, 3))
        self._static = self._static_polygons()
        self._reactive_state = self._init_reactive() if self.reactive else None
        self.step_index = 0
        self.frames: List[Frame] = []
        self.events: List[Dict[str, Any]] = []
        self.done, self.reason = False, ""
        self.agents = self.agents_at(0.0)
        self.collision = False

    # -- time and agents

    def log_index(self, t: float) -> float:
        """The log's simulation-step index (float) at episode time ``t``."""
        return (self.t0 + t) / self.sim_dt

    def replay_at(self, t: float) -> Agents:
        """The log's agents at episode time ``t`` (interpolated between the log's 0.1 s steps)."""
        from ..world.scenarios import BRAKE_LIGHT_DECEL

        n = len(self.tracks)
        xy, heading, speed = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
        present, braking = np.zeros(n, bool), np.zeros(n, bool)
        index = self.log_index(t)
        k = int(np.clip(round(index), 0, len(self.world.ego.s) - 1))
        for i, track in enumerate(self.tracks):
            i0 = int(np.clip(math.floor(index), 0, len(track.valid) - 1))
            i1 = min(i0 + 1, len(track.valid) - 1)
            if not (track.valid[i0] and track.valid[i1]):
                continue
            present[i] = True
            xy[i] = _interp_track(track.xy, index)
            a, b = float(track.heading[i0]), float(track.heading[i1])
            heading[i] = a + math.remainder(b - a, 2 * math.pi) * float(np.clip(index - i0, 0, 1))
            speed[i] = float(_interp_track(track.speed, index))
            braking[i] = bool(self.world.mix.brake_lights and track.accel is not None and track.accel[k] < -BRAKE_LIGHT_DECEL)
        return Agents(xy, heading, speed, present, braking)

    def _init_reactive(self) -> Dict[str, Any]:
        from ..world.geometry import cumulative_length

        state, index = {}, self.log_index(0.0)
        for i, track in enumerate(self.tracks):
            if track.name != "vehicle" or track.role in ("parked", "obstacle"):
                continue
            valid = np.flatnonzero(track.valid)
            if len(valid) < 2:
                continue
            s_log = np.full(len(track.valid), np.nan)
            s_log[valid] = cumulative_length(track.xy[valid])
            state[i] = {"s_log": s_log, "s": float(np.interp(index, valid, s_log[valid])), "v": None}
        return state

    def _reactive_step(self, replay: Agents, t: float) -> Agents:
        """Reactive vehicles one step on: the log's position at ``t``, unless the ego is in the path ahead,
        then IDM (at most the log's position: a reactive vehicle never gets ahead of its log)."""
        from ..world.traffic import Driver

        driver = Driver()
        agents = Agents(replay.xy.copy(), replay.heading.copy(), replay.speed.copy(), replay.present.copy(),
                        replay.braking.copy())
        ego_centre = np.array(ego_polygon(self.state.x, self.state.y, self.state.yaw).centroid.coords[0])
        index = self.log_index(t)
        for i, st in self._reactive_state.items():
            track = self.tracks[i]
            valid = np.flatnonzero(track.valid)
            s_target = float(np.interp(index, valid, st["s_log"][valid]))
            v_log = float(_interp_track(track.speed, index))
            v = v_log if st["v"] is None else st["v"]
            gap = self._ego_gap_ahead(track, st, valid, ego_centre)
            if gap is None:  # free road: back to the log's position, accelerating no harder than the driver
                v_new = max(v_log, v + driver.accel_max * STEP_S)
            else:  # the ego ahead: IDM towards the log's speed, braking at most 8 m/s^2
                desired = max(v_log, 1.0)
                s_star = driver.min_gap + v * driver.headway + v * v / (2 * math.sqrt(driver.accel_max * driver.decel_comfort))
                accel = max(driver.accel_max * (1 - (v / desired) ** 4 - (s_star / max(gap, 0.1)) ** 2), -8.0)
                v_new = max(0.0, v + accel * STEP_S)
            s_new = min(st["s"] + v_new * STEP_S, s_target)
            v_new = max(0.0, (s_new - st["s"]) / STEP_S)
            st["s"], st["v"] = s_new, v_new
            px = np.interp(s_new, st["s_log"][valid], track.xy[valid, 0])
            py = np.interp(s_new, st["s_log"][valid], track.xy[valid, 1])
            k = int(np.clip(np.searchsorted(st["s_log"][valid], s_new), 1, len(valid) - 1))
            agents.xy[i] = (px, py)
            agents.heading[i] = float(track.heading[valid[k]])
            agents.speed[i] = v_new
            agents.braking[i] = bool(self.world.mix.brake_lights and v_new < v - 0.5)
        return agents

    def _ego_gap_ahead(self, track, st, valid: np.ndarray, ego_centre: np.ndarray) -> Optional[float]:
        """Bumper-to-bumper distance to the ego along the vehicle's path, if the ego is on it ahead."""
        ahead = (st["s_log"][valid] > st["s"]) & (st["s_log"][valid] < st["s"] + 60.0)
        if not ahead.any():
            return None
        pts = track.xy[valid][ahead]
        d = np.hypot(pts[:, 0] - ego_centre[0], pts[:, 1] - ego_centre[1])
        j = int(np.argmin(d))
        if d[j] > (track.size[1] + EGO_WIDTH) / 2:
            return None
        return float(st["s_log"][valid][ahead][j] - st["s"] - track.size[0] / 2 - EGO_LENGTH / 2)

    def agents_at(self, t: float) -> Agents:
        replay = self.replay_at(t)
        if self._reactive_state is None:
            return replay
        return self._reactive_step(replay, t)

    # -- geometry

    def _static_polygons(self) -> List[Any]:
        """Static objects low enough to hit (buildings, poles; not the signal heads above the road)."""
        boxes = self.world.static_boxes
        out = []
        for centre, size, yaw in zip(boxes.centre, boxes.size, boxes.yaw):
            if centre[2] - size[2] / 2 < EGO_HEIGHT:
                out.append(_box_polygon(float(centre[0]), float(centre[1]), float(yaw), float(size[0]), float(size[1])))
        return out

    def hits(self, polygon, agents: Agents) -> bool:
        """Whether a footprint overlaps an agent's box or a static object."""
        return hits(polygon, self._static + [p for _, p in agents.polygons(self.sizes)])

    def route_completion(self, x: float, y: float) -> Tuple[float, float]:
        """(rc, distance to the route): HUGSIM's ``(nearest + 1) / (0.9 N)`` over the densified route,
        the nearest point searched ahead of the progress so far (no jumping back)."""
        window = self.route_xy[self.route_progress:self.route_progress + 80]
        d = np.hypot(window[:, 0] - x, window[:, 1] - y)
        j = int(np.argmin(d))
        self.route_progress += j
        full = np.hypot(self.route_xy[:, 0] - x, self.route_xy[:, 1] - y).min()
        return (self.route_progress + 1) / (0.9 * self.route_points), float(full)

    def obstacles_at_time(self, t: float) -> List[Any]:
        """The obstacle footprints at episode time ``t``: static objects and the agents as recorded at that
        step (the log's replay beyond the recorded steps)."""
        k = int(round(t / STEP_S))
        if 0 <= k < len(self.frames):
            agents = self.frames[k].agents
        elif k == len(self.frames):
            agents = self.agents
        else:
            agents = self.replay_at(t)
        return self._static + [p for _, p in agents.polygons(self.sizes)]

    # -- the episode frame

    def to_episode(self, x: float, y: float, yaw: float) -> Tuple[float, float, float]:
        ox, oy, oyaw = self.origin
        c, s = math.cos(oyaw), math.sin(oyaw)
        dx, dy = x - ox, y - oy
        return c * dx + s * dy, -s * dx + c * dy, math.remainder(yaw - oyaw, 2 * math.pi)

    def plan_to_world(self, plan: np.ndarray) -> np.ndarray:
        """HUGSIM's plan (right, forward) in the ego frame -> world xy."""
        c, s = math.cos(self.state.yaw), math.sin(self.state.yaw)
        forward, left = plan[:, 1], -plan[:, 0]
        return np.stack([self.state.x + c * forward - s * left, self.state.y + s * forward + c * left], axis=1)

    # -- observations

    def render(self) -> Dict[str, np.ndarray]:
        """The six cameras at the ego's pose and the current time, HUGSIM's names, at ``image_size``."""
        from ..world.logs import agent_boxes, light_head_boxes
        from ..world.render import BoxSet

        if self.renderer is None:
            self.renderer = make_renderer(self.root, self.world)
        t = self.t0 + self.step_index * STEP_S
        boxes = BoxSet.concat([self.world.static_boxes, light_head_boxes(self.world, t),
                               agent_boxes(self.world, [self.tracks[i] for i in np.flatnonzero(self.agents.present)],
                                           self.agents.xy[self.agents.present], self.agents.heading[self.agents.present],
                                           self.agents.braking[self.agents.present])])
        images = self.renderer.render((self.state.x, self.state.y, self.state.yaw), boxes)
        out = {}
        for hugsim_name, world_name in CAMERA_MAP.items():
            image = images[world_name.upper()]
            if self.image_size is not None and image.shape[:2] != tuple(self.image_size):
                image = _resize(image, self.image_size)
            out[hugsim_name] = image
        return out

    def command(self) -> int:
        from ..world.logs import driving_command

        path = self.world.ego.path
        d = np.hypot(path.xy[:, 0] - self.state.x, path.xy[:, 1] - self.state.y)
        one_hot = driving_command(self.world.net, path, float(path.s[int(np.argmin(d))]))
        return NAVSIM_TO_HUGSIM_COMMAND[int(np.argmax(one_hot))]

    def observation(self) -> Tuple[Dict[str, Any], Dict[str, Any]]:
        """HUGSIM's ``(obs, info)`` of the current step."""
        rgb = self.render()
        h, w = next(iter(rgb.values())).shape[:2]
        if self.record_front:
            self.front_images.append(rgb["CAM_FRONT"])
        obs = {"rgb": rgb, "semantic": {c: np.zeros((h, w), np.uint8) for c in rgb},
               "depth": {c: np.zeros((h, w), np.float32) for c in rgb}}
        ex, ey, eyaw = self.to_episode(self.state.x, self.state.y, self.state.yaw)
        obj_boxes = []
        for i in np.flatnonzero(self.agents.present):
            ax, ay, ayaw = self.to_episode(float(self.agents.xy[i, 0]), float(self.agents.xy[i, 1]), float(self.agents.heading[i]))
            length, width, height = (float(v) for v in self.sizes[i])
            obj_boxes.append([ax, ay, height / 2, width, length, height, ayaw])
        info: Dict[str, Any] = {
            # HUGSIM's ego_pos / ego_rot are in an OpenCV world (x right, y down, z forward at the start)
            "ego_pos": np.array([-ey, 0.0, ex]), "ego_rot": np.array([0.0, -eyaw, 0.0]),
            "ego_velo": float(self.state.speed), "ego_steer": float(self.state.steer), "accelerate": float(self.accel),
            "steer_rate": float(self.steer_rate), "timestamp": float(self.step_index * STEP_S), "command": self.command(),
            "ego_box": [ex, ey, 0.0, EGO_WIDTH, EGO_LENGTH, EGO_HEIGHT, eyaw], "obj_boxes": obj_boxes,
            "cam_params": camera_params(self.renderer.rig, (h, w)),
        }
        if self.step_index > 0:
            info["rc"] = float(min(self.frames[-1].rc, 1.0)) if self.frames else 0.0
            info["collision"] = bool(self.collision)
        return obs, info

    # -- one step

    def apply(self, plan: Optional[np.ndarray]) -> None:
        """The plan of the current step: drive it for 0.25 s, move the world on, record the frame and
        check the episode's end."""
        if self.done:
            raise WorldSimError(f"episode {self.spec.name} has ended ({self.reason}); no further plans")
        before = (self.state.x, self.state.y, self.state.yaw, self.state.speed, self.state.steer)
        agents_before, t_before = self.agents, self.step_index * STEP_S
        plan_xy = None
        if plan is None:
            self.done, self.reason = True, "no plan (the client answered None)"
        else:
            plan_xy = self.plan_to_world(plan)
            s_front_before = self._front_s()
            if self.replay_ego:
                self.state, self.accel, self.steer_rate = self._log_state((self.step_index + 1) * STEP_S)
            else:
                self.state, self.accel, self.steer_rate = controller.step_with_plan(self.state, plan)
            self.step_index += 1
            t = self.step_index * STEP_S
            self.agents = self.agents_at(t)
            self._red_light_events(s_front_before, self._front_s(), t)
        rc, off = self.route_completion(self.state.x, self.state.y)
        footprint = ego_polygon(self.state.x, self.state.y, self.state.yaw)
        self.collision = plan is not None and self.hits(footprint, self.agents)
        self.frames.append(Frame(t_before, before, plan_xy, agents_before, rc, self.collision))
        if self.done:
            return
        centre = footprint.centroid
        if self.collision:
            self.done, self.reason = True, "collision"
        elif not self.drivable.contains(centre) or off > OFF_ROUTE_M:
            self.done, self.reason = True, "left the drivable area" if not self.drivable.contains(centre) else "off the route"
        elif self.step_index * STEP_S >= self.time_limit - 1e-9:
            self.done, self.reason = True, "route complete" if rc >= 1.0 else "time limit"

    def _log_state(self, t: float) -> Tuple[Any, float, float]:
        """The log ego's state at episode time ``t`` (log replay of the ego), its acceleration and steer rate."""
        ego, index = self.world.ego, self.log_index(t)
        x, y = (float(v) for v in _interp_track(ego.xy, index))
        yaw = float(np.interp(index, np.arange(len(ego.s)), ego.heading))
        steer = math.atan(float(_interp_track(ego.kappa, index)) * controller.WHEELBASE)
        state = controller.BicycleState(x, y, yaw, float(_interp_track(ego.v, index)), steer)
        return state, float(_interp_track(ego.a, index)), (steer - self.state.steer) / STEP_S

    def _front_s(self) -> float:
        path = self.world.ego.path
        fx = self.state.x + (EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2) * math.cos(self.state.yaw)
        fy = self.state.y + (EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2) * math.sin(self.state.yaw)
        d = np.hypot(path.xy[:, 0] - fx, path.xy[:, 1] - fy)
        return float(path.s[int(np.argmin(d))])

    def _red_light_events(self, s_before: float, s_after: float, t: float) -> None:
        for junction, s_entry in self.junction_entries:
            if s_before < s_entry <= s_after and self.world.lights.is_red(junction, 0, self.t0 + t):
                self.events.append({"event": "red_light", "time_s": t, "junction": int(junction)})

    def ended_by(self) -> Dict[str, Any]:
        """What ``episode.json`` records beside ``eval.json``."""
        return {"episode": self.spec.name, "log": self.spec.log_name, "start_frame": self.spec.start_frame,
                "tag": self.spec.tag, "tags": list(self.spec.tags), "reactive": self.reactive, "steps": self.step_index,
                "end": self.reason or "not ended", "red_light_violations": sum(e["event"] == "red_light" for e in self.events),
                "collision": any(f.collision for f in self.frames), "events": self.events}


# ------------------------------------------------------------------------------------- helpers


def world_camera_size(root: Path, split: str, log_name: str) -> Tuple[int, int]:
    """(width, height) of the log's camera images (the world's render size)."""
    from PIL import Image

    folder = Path(root) / "sensor_blobs" / split / log_name / "CAM_F0"
    first = next(iter(sorted(folder.glob("*.jpg"))), None)
    if first is None:
        raise WorldSimError(f"log {log_name}: no camera images under {folder}")
    with Image.open(first) as image:
        return image.size


def make_renderer(root: Path, world):
    """The log's renderer for HUGSIM's six cameras at the world's camera size."""
    from ..world.logs import make_renderer as world_renderer
    from ..world.render import camera_rig

    rig = [c for c in camera_rig(world_camera_size(root, world.split, world.log_name)) if c.name.lower() in CAMERA_MAP.values()]
    return world_renderer(world, rig)


def _resize(image: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((size[1], size[0]), Image.BILINEAR))


def camera_params(rig, size: Tuple[int, int]) -> Dict[str, Dict[str, Any]]:
    """HUGSIM's ``cam_params`` of the rig at ``size`` (H, W): intrinsics with fov in radians, ``v2c``
    (vehicle -> camera; the vehicle frame is nuPlan's rear axle, x forward, y left, z up) and ``l2c``
    (HUGSIM's lidar frame, x right, y forward, z up, at the rear axle -> camera)."""
    h, w = size
    by_name = {c.name.lower(): c for c in rig}
    lidar_to_vehicle = np.array([[0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    out = {}
    for hugsim_name, world_name in CAMERA_MAP.items():
        spec = by_name[world_name]
        fx = spec.intrinsic[0, 0] * w / spec.width
        fy = spec.intrinsic[1, 1] * h / spec.height
        intrinsic = {"H": h, "W": w, "cx": spec.intrinsic[0, 2] * w / spec.width, "cy": spec.intrinsic[1, 2] * h / spec.height,
                     "fovx": 2 * math.atan(w / (2 * fx)), "fovy": 2 * math.atan(h / (2 * fy))}
        c2v = np.eye(4)
        c2v[:3, :3], c2v[:3, 3] = spec.cam_to_ego_rotation, spec.cam_to_ego_translation
        v2c = np.linalg.inv(c2v)
        out[hugsim_name] = {"intrinsic": intrinsic, "v2c": v2c, "l2c": v2c @ lidar_to_vehicle}
    return out


__all__ = ["CAMERA_MAP", "EpisodeSpec", "Frame", "WorldSim", "WorldSimError", "camera_params", "ego_polygon", "log_world",
           "split_episodes", "world_camera_size"]
