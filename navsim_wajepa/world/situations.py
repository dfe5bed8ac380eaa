"""Situation tags: what sets the ego's next 4 s in each scene of a synthetic log.

A scene's current frame is frame ``f`` of its log; its horizon is the next 8 frames (4 s, the
trajectory NAVSIM scores). Its tag is the first of these that holds over the horizon:

- ``pedestrian``: the ego brakes for, or waits at, a crosswalk where pedestrians are crossing;
- ``red_light``: the ego brakes for, or waits at, a red light;
- ``obstacle``: the ego brakes for, or waits behind, a stationary vehicle in its lane;
- ``lead_vehicle``: the ego brakes because the vehicle ahead slows down (it brakes harder than
  ``LEAD_BRAKING`` from half a second before the scene's current frame to the end of the horizon);
- ``turn``: the ego turns left or right through a junction;
- ``curve``: the road curves (the ego's heading turns by more than ``CURVE_DEG``) outside junctions;
- ``free``: none of these: the ego follows its lane at its own speed.

The first four come from the simulation itself: at every step the driver model records which
constraint set the ego's acceleration (``traffic.CAUSES``), and a scene carries the tag when that
constraint makes the ego brake (deceleration beyond ``BRAKING``) or hold still within the horizon.
The last three come from the ego's path. ``VISION_SITUATIONS`` are the tags whose cue is in the
cameras and not in the ego's status (velocity, acceleration, driving command), which names turns.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import numpy as np

from navsim_wajepa.world.traffic import CAUSES, STEPS_PER_FRAME, EgoTrack, Track

SITUATIONS = ("free", "red_light", "obstacle", "pedestrian", "lead_vehicle", "curve", "turn")
VISION_SITUATIONS = ("red_light", "obstacle", "pedestrian", "lead_vehicle", "curve")
PRIORITY = ("pedestrian", "red_light", "obstacle", "lead_vehicle", "turn", "curve")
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


def scene_situation(net, ego: EgoTrack, frame: int, braking_ahead: Optional[np.ndarray] = None) -> Optional[Dict[str, object]]:
    """The situation of the scene whose current frame is ``frame`` (None when its horizon runs past the
    log): ``tag`` (by ``PRIORITY``), every tag that holds (``tags``), and ``responding_now``, whether
    the ego already brakes or stands at the current frame (then its own status shows the response)."""
    steps = horizon_steps(frame)
    if steps[-1] >= len(ego.s):
        return None
    holds = {cause: held_by(ego, steps, cause) for cause in ("pedestrian", "red_light", "obstacle", "lead_vehicle")}
    window = np.arange(max(steps[0] - 1 - STEPS_PER_FRAME, 0), steps[-1] + 1)
    holds["lead_vehicle"] = holds["lead_vehicle"] and braking_ahead is not None and bool(braking_ahead[window].any())
    holds["turn"] = turns_within(net, ego, steps)
    holds["curve"] = not holds["turn"] and heading_change_deg(ego, steps) > CURVE_DEG
    tags = [name for name in PRIORITY if holds[name]]
    c = frame * STEPS_PER_FRAME
    return {"tag": tags[0] if tags else "free", "tags": tags or ["free"],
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
    """Share of scenes per tag, and of ``vision`` (any of ``VISION_SITUATIONS``)."""
    n = max(len(entries), 1)
    shares = {tag: sum(e["tag"] == tag for e in entries) / n for tag in SITUATIONS}
    shares["vision"] = sum(e["tag"] in VISION_SITUATIONS for e in entries) / n
    return shares
