"""Situation tags: what sets the ego's next 4 s in each scene of a synthetic log.

A scene's current frame is frame ``f`` of its log; its horizon is the next 8 frames (4 s, the
trajectory NAVSIM scores). Every situation is declared once, in ``DECLARED`` below: its tag, whether
it is a vision situation (its cue is in the cameras and not in the ego's status: velocity,
acceleration, driving command, which names turns), its priority, the simulation cause that produces
it and any further condition. A scene's tag is the situation of highest priority (lowest number)
that holds over its horizon, ``free`` when none does:

- ``pedestrian``: the ego brakes for, or waits at, a crosswalk where pedestrians are crossing;
- ``red_light``: the ego brakes for, or waits at, a red light;
- ``obstacle``: the ego brakes for, or waits behind, a stationary vehicle in its lane;
- ``lead_vehicle``: the ego brakes because the vehicle ahead slows down (it brakes harder than
  ``LEAD_BRAKING`` from half a second before the scene's current frame to the end of the horizon);
- ``turn``: the ego turns left or right through a junction;
- ``curve``: the road curves (the ego's heading turns by more than ``CURVE_DEG``) outside junctions;
- ``free``: none of these: the ego follows its lane at its own speed.

A situation with a ``cause`` comes from the simulation itself: at every step the driver model records
which constraint set the ego's acceleration (``traffic.CAUSES``, recorded in ``traffic.drive``), and
the situation holds when that constraint makes the ego brake (deceleration beyond ``BRAKING``) or
hold still within the horizon. The others (``turn``, ``curve``) come from the ego's path through their
``condition``. Everything that reads the tags (the world's ``situations.json`` shares, the study's
groups, its report and plots, the tests) reads them from ``situation_tags()``, ``vision_situations()``
and ``priority_order()``, so a new situation is one entry of ``DECLARED`` (docs/world.md, "How to add
a situation").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from navsim_wajepa.world.traffic import CAUSES, STEPS_PER_FRAME, EgoTrack, Track

HORIZON_FRAMES = 8
BRAKING = -0.3  # m/s^2: the ego counts as braking for a cause below this acceleration
STANDING = 0.3  # m/s: ... or as held by it below this speed
MIN_HELD_STEPS = 5  # ... for at least this many steps (0.5 s) of the horizon
CURVE_DEG = 10.0
LEAD_BRAKING = -0.8  # m/s^2 (the brake-light threshold of the vision mix)


def horizon_steps(frame: int) -> np.ndarray:
    """Simulation steps of the horizon of the scene whose current frame is ``frame``."""
    c = frame * STEPS_PER_FRAME
    return np.arange(c + 1, c + HORIZON_FRAMES * STEPS_PER_FRAME + 1)


def held_by(ego: EgoTrack, steps: np.ndarray, cause: str) -> bool:
    """Whether ``cause`` makes the ego brake or hold still during ``MIN_HELD_STEPS`` of ``steps``."""
    code = CAUSES.index(cause)
    bound = ego.cause[steps] == code
    standing = (ego.v[steps] < STANDING) & (ego.a[steps] <= 0.05)  # held still, not pulling away
    return int(np.sum(bound & ((ego.a[steps] < BRAKING) | standing))) >= MIN_HELD_STEPS


def turns_within(net, ego: EgoTrack, steps: np.ndarray) -> bool:
    """Whether the ego's path over ``steps`` enters a left or right junction connector."""
    s0, s1 = float(ego.s[steps[0] - 1]), float(ego.s[steps[-1]])
    path = ego.path
    for k, fid in enumerate(path.lane_fids):
        lane = net.lanes[fid]
        if lane.is_connector and lane.maneuver in ("left", "right") and path.lane_start[k] < s1 and path.lane_end[k] > s0:
            return True
    return False


def heading_change_deg(ego: EgoTrack, steps: np.ndarray) -> float:
    """Largest heading change [deg] over ``steps`` from the current heading."""
    h0 = ego.heading[steps[0] - 1]
    return float(np.degrees(np.abs(ego.heading[steps] - h0).max()))


def lead_braking(tracks: Sequence[Track], num_steps: int) -> np.ndarray:
    """Per step: whether a vehicle the ego follows (its lead, or the obstacle truck once it moves) brakes."""
    out = np.zeros(num_steps, dtype=bool)
    for track in tracks:
        if track.role in ("lead", "obstacle") and track.accel is not None:
            out |= track.valid[:num_steps] & (track.accel[:num_steps] < LEAD_BRAKING)
    return out


@dataclass(frozen=True)
class Horizon:
    """What a situation's condition may read: the scene's current ``frame``, the simulation ``steps`` of
    its horizon, the ``window`` from half a second before the current frame to the horizon's end, and
    per step whether a vehicle the ego follows brakes (``braking_ahead``; None without tracks)."""

    net: object
    ego: EgoTrack
    frame: int
    steps: np.ndarray
    window: np.ndarray
    braking_ahead: Optional[np.ndarray]


@dataclass(frozen=True)
class Situation:
    """One situation, declared once. It holds over a horizon when its ``cause`` (a ``traffic.CAUSES``
    name; None: no cause) makes the ego brake or stand (``held_by``) and its ``condition`` (None: none)
    is true. ``priority``: lower wins when several hold; None only for the fallback ``free``."""

    tag: str
    vision: bool
    priority: Optional[int]
    cause: Optional[str] = None
    condition: Optional[Callable[[Horizon], bool]] = None

    def __post_init__(self) -> None:
        if self.cause is not None and self.cause not in CAUSES:
            raise ValueError(f"situation {self.tag!r}: cause {self.cause!r} is not one of traffic.CAUSES {list(CAUSES)}")
        if self.priority is None and (self.cause is not None or self.condition is not None):
            raise ValueError(f"situation {self.tag!r}: a situation with a cause or condition needs a priority")

    def holds(self, horizon: Horizon) -> bool:
        if self.cause is not None and not held_by(horizon.ego, horizon.steps, self.cause):
            return False
        return self.condition is None or bool(self.condition(horizon))


def _lead_brakes(h: Horizon) -> bool:
    return h.braking_ahead is not None and bool(h.braking_ahead[h.window].any())


def _turns(h: Horizon) -> bool:
    return turns_within(h.net, h.ego, h.steps)


def _curves_outside_junctions(h: Horizon) -> bool:
    return not turns_within(h.net, h.ego, h.steps) and heading_change_deg(h.ego, h.steps) > CURVE_DEG


FREE = "free"
# Every situation, in the order of the report's columns. The lead vehicle's hard braking is
# traffic.py's (``_lead_braking_events``, part of the lead's own drive); the obstacle truck and the
# crossing pedestrians are incidents.py's.
DECLARED: Tuple[Situation, ...] = (
    Situation(FREE, vision=False, priority=None),
    Situation("red_light", vision=True, priority=2, cause="red_light"),
    Situation("obstacle", vision=True, priority=3, cause="obstacle"),
    Situation("pedestrian", vision=True, priority=1, cause="pedestrian"),
    Situation("lead_vehicle", vision=True, priority=4, cause="lead_vehicle", condition=_lead_brakes),
    Situation("curve", vision=True, priority=6, condition=_curves_outside_junctions),
    Situation("turn", vision=False, priority=5, condition=_turns),
)


def situation_tags() -> Tuple[str, ...]:
    """Every tag, ``free`` included, in declaration order."""
    return tuple(s.tag for s in DECLARED)


def vision_situations() -> Tuple[str, ...]:
    """The tags whose cue is in the cameras and not in the ego's status."""
    return tuple(s.tag for s in DECLARED if s.vision)


def priority_order() -> Tuple[str, ...]:
    """The tags that can hold, highest priority first (``free`` is what remains)."""
    return tuple(s.tag for s in sorted((s for s in DECLARED if s.priority is not None), key=lambda s: s.priority))


# Import-time snapshots for code that reads them as constants; code that must also see situations
# declared at run time (a test's toy situation) calls the functions above.
SITUATIONS = situation_tags()
VISION_SITUATIONS = vision_situations()
PRIORITY = priority_order()


def scene_situation(net, ego: EgoTrack, frame: int, braking_ahead: Optional[np.ndarray] = None) -> Optional[Dict[str, object]]:
    """The situation of the scene whose current frame is ``frame`` (None when its horizon runs past the
    log): ``tag`` (by priority), every tag that holds (``tags``), and ``responding_now``, whether
    the ego already brakes or stands at the current frame (then its own status shows the response)."""
    steps = horizon_steps(frame)
    if steps[-1] >= len(ego.s):
        return None
    window = np.arange(max(steps[0] - 1 - STEPS_PER_FRAME, 0), steps[-1] + 1)
    horizon = Horizon(net, ego, frame, steps, window, braking_ahead)
    by_tag = {s.tag: s for s in DECLARED}
    tags = [tag for tag in priority_order() if by_tag[tag].holds(horizon)]
    c = frame * STEPS_PER_FRAME
    return {"tag": tags[0] if tags else FREE, "tags": tags or [FREE],
            "responding_now": bool(ego.a[c] < BRAKING or (ego.v[c] < STANDING and ego.a[c] <= 0.05))}


def log_situations(net, ego: EgoTrack, frame_tokens: Sequence[str], tracks: Sequence[Track] = ()) -> List[Dict[str, object]]:
    """One entry per frame that can be a scene's current frame: the frame's token and index and its
    situation (frames whose horizon runs past the log are left out)."""
    out = []
    braking_ahead = lead_braking(tracks, len(ego.s))
    for frame, token in enumerate(frame_tokens):
        situation = scene_situation(net, ego, frame, braking_ahead)
        if situation is not None:
            out.append({"token": token, "frame": frame, **situation})
    return out


def situation_shares(entries: Sequence[Dict[str, object]]) -> Dict[str, float]:
    """Share of scenes per tag, and of ``vision`` (any of ``vision_situations()``)."""
    n = max(len(entries), 1)
    vision = vision_situations()
    shares = {tag: sum(e["tag"] == tag for e in entries) / n for tag in situation_tags()}
    shares["vision"] = sum(e["tag"] in vision for e in entries) / n
    return shares


SHARES_TOLERANCE = 1e-9  # the shares are recomputed from the same scenes: only an edit differs


def read_situations(path, scenes: Optional[Sequence[Tuple[str, str]]] = None) -> Dict[str, Dict[str, object]]:
    """The ``scenes`` of a world's ``situations.json`` ({token: {log, frame, tag, tags, responding_now}}),
    checked for agreement with the file's redundant fields: ``num_scenes`` is the number of scenes,
    ``shares`` are ``situation_shares`` of them, and each scene's ``tag`` is one of its ``tags``. With
    ``scenes`` ((log, token) pairs of the logs being read), each must be listed, under that log. A
    contradiction is a ``ValueError`` naming the file and both fields (an edited file, or one copied
    from another world, is never trusted in one field and ignored in another)."""
    import json
    from pathlib import Path

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: unreadable situations.json: {error}") from None
    listed = data.get("scenes") if isinstance(data, dict) else None
    if not isinstance(listed, dict) or not all(isinstance(e, dict) for e in listed.values()):
        raise ValueError(f"{path}: expected an object with 'scenes': {{token: {{log, frame, tag, tags, ...}}}}")
    if "num_scenes" in data and data["num_scenes"] != len(listed):
        raise ValueError(f"{path}: 'num_scenes' is {data['num_scenes']!r} but 'scenes' lists {len(listed)}; "
                         "the file contradicts itself")
    for token, entry in listed.items():
        if "tag" not in entry:
            raise ValueError(f"{path}: scene {token!r} has no 'tag'")
        if "tags" in entry and entry["tag"] not in entry["tags"]:
            raise ValueError(f"{path}: scene {token!r} has 'tag' {entry['tag']!r}, which is not one of its 'tags' "
                             f"{entry['tags']!r}; the file contradicts itself")
    if isinstance(data.get("shares"), dict):
        recomputed = situation_shares(list(listed.values()))
        for tag, share in sorted(data["shares"].items()):
            if tag in recomputed and not abs(float(share) - recomputed[tag]) <= SHARES_TOLERANCE:
                raise ValueError(f"{path}: 'shares' says {tag}={share!r}, but {recomputed[tag]!r} of its 'scenes' are "
                                 f"tagged so; the file contradicts itself")
    for log, token in scenes or ():
        entry = listed.get(token)
        if entry is None:
            raise ValueError(f"{path}: scene {token!r} of log {log!r} has no situation tag")
        if "log" in entry and entry["log"] != log:
            raise ValueError(f"{path}: scene {token!r} is listed under log {entry['log']!r}, but it is a scene of log "
                             f"{log!r}; situations.json is not this world's")
    return listed
