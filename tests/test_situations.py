"""The synthetic world's situation tags agree with its ground truth, and the vision mix is as promised.

The tags come from the driver model's record of what bound the ego's acceleration; these tests check
each tag against the world's geometry and tracks instead (stop lines and their lights, crossing
pedestrians, the obstacle truck, the lead's braking, the ego's lanes and heading)."""

from __future__ import annotations

import numpy as np
import pytest

from navsim_wajepa.vehicle import EGO_FRONT_OVERHANG, EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH
from navsim_wajepa.world.geometry import box_clearance
from navsim_wajepa.world.logs import build_log_world
from navsim_wajepa.world.scenarios import SCENARIO_MIXES, scenario_mix
from navsim_wajepa.world.situations import (
    HORIZON_FRAMES,
    SITUATIONS,
    VISION_SITUATIONS,
    log_situations,
    priority_order,
    situation_shares,
)
from navsim_wajepa.world.traffic import SIM_DT, STEPS_PER_FRAME, junction_events

NUM_LOGS, NUM_FRAMES = 14, 60


@pytest.fixture(scope="module")
def vision_worlds():
    worlds = [build_log_world("tags", i, 3, NUM_FRAMES, scenario_mix("vision")) for i in range(NUM_LOGS)]
    return [(w, log_situations(w.net, w.ego, w.frame_tokens, w.tracks)) for w in worlds]


def _horizon(frame):
    c = frame * STEPS_PER_FRAME
    return c, np.arange(c + 1, c + HORIZON_FRAMES * STEPS_PER_FRAME + 1)


def _slows_or_stands(ego, steps):
    return bool(((ego.a[steps] < -0.3) | ((ego.v[steps] < 0.3) & (ego.a[steps] <= 0.05))).any())


def _ahead_on_path(world, xy, steps, reach=90.0):
    """Per step: the arc length along the ego's path of ``xy`` (a point near the path) minus the ego's nose,
    or nan where it is off the path (more than 2.5 m sideways) or out of reach."""
    path, ego = world.ego.path, world.ego
    out = np.full(len(steps), np.nan)
    for i, k in enumerate(steps):
        d = np.linalg.norm(path.xy - xy[k], axis=1)
        j = int(np.argmin(d))
        ahead = path.s[j] - (ego.s[k] + EGO_FRONT_OVERHANG)
        if d[j] < 2.5 and -1.0 < ahead < reach:
            out[i] = ahead
    return out


def red_light_holds(world, frame) -> bool:
    """A red stop line ahead within reach, that the ego never passes while it is red, and the ego slows or stands."""
    ego = world.ego
    c, steps = _horizon(frame)
    for junction, s_line, phase in junction_events(world.net, ego.path):
        nose = ego.s[steps] + EGO_FRONT_OVERHANG
        red = np.array([world.lights.is_red(junction, phase, (k - 1) * SIM_DT) for k in steps])  # when the step began
        behind = nose <= s_line - 0.3 + 0.06
        within = s_line - (ego.s[c] + EGO_FRONT_OVERHANG) < ego.v[c] * 4.0 + 60.0
        if red.any() and within and behind[red].all() and behind[0] and _slows_or_stands(ego, steps):
            return True
    return False


def pedestrian_holds(world, frame) -> bool:
    """A crossing pedestrian in the ego's lane ahead during the horizon, the ego behind them, slowing or standing."""
    ego = world.ego
    _, steps = _horizon(frame)
    for ped in (t for t in world.tracks if t.role == "crossing"):
        ahead = _ahead_on_path(world, ped.xy, steps)
        in_lane = ped.valid[steps] & ~np.isnan(ahead)
        if in_lane.any() and (ahead[in_lane] > 0).all() and _slows_or_stands(ego, steps):
            return True
    return False


def obstacle_holds(world, frame) -> bool:
    """The stationary truck ahead in the ego's lane at some horizon step (as the ego perceives it: up to its
    reaction time earlier), the ego behind it, slowing or standing."""
    ego = world.ego
    _, steps = _horizon(frame)
    delay = int(round(scenario_mix("vision").reaction_time[1] / SIM_DT))
    for truck in (t for t in world.tracks if t.role == "obstacle"):
        rear = truck.xy - truck.size[0] / 2 * np.stack([np.cos(truck.heading), np.sin(truck.heading)], axis=1)
        ahead = _ahead_on_path(world, rear, steps)
        seen = np.array([truck.speed[max(k - delay, 0):k + 1].min() for k in steps])
        standing = (seen < 0.2) & ~np.isnan(ahead)
        if standing.any() and (ahead[standing] > 0).all() and _slows_or_stands(ego, steps):
            return True
    return False


def lead_vehicle_holds(world, frame) -> bool:
    """A vehicle ahead on the ego's path brakes (from half a second before now) and the ego slows down."""
    ego = world.ego
    c, steps = _horizon(frame)
    window = np.arange(max(c - STEPS_PER_FRAME, 0), steps[-1] + 1)
    for lead in (t for t in world.tracks if t.role in ("lead", "obstacle")):
        ahead = _ahead_on_path(world, lead.xy, window, reach=150.0)
        braking = lead.valid[window] & (lead.accel[window] < -0.8) & ~np.isnan(ahead)
        if braking.any() and (ego.a[steps] < -0.3).any():
            return True
    return False


def _connectors(world, frame):
    _, steps = _horizon(frame)
    lanes = {world.ego.path.lane_at(float(s)) for s in world.ego.s[np.concatenate([[steps[0] - 1], steps])]}
    return [world.net.lanes[f] for f in lanes if world.net.lanes[f].is_connector]


def turn_holds(world, frame) -> bool:
    return any(lane.maneuver in ("left", "right") for lane in _connectors(world, frame))


def curve_holds(world, frame) -> bool:
    ego = world.ego
    c, steps = _horizon(frame)
    return not turn_holds(world, frame) and float(np.degrees(np.abs(ego.heading[steps] - ego.heading[c]).max())) > 10.0


CHECKS = {"red_light": red_light_holds, "pedestrian": pedestrian_holds, "obstacle": obstacle_holds,
          "lead_vehicle": lead_vehicle_holds, "turn": turn_holds, "curve": curve_holds}


def test_every_declared_situation_has_a_ground_truth_check():
    assert sorted(CHECKS) == sorted(priority_order())


@pytest.mark.parametrize("tag", sorted(CHECKS))
def test_every_scene_tagged_with_a_situation_shows_it_in_the_ground_truth(vision_worlds, tag):
    checked = 0
    for world, entries in vision_worlds:
        for entry in entries:
            if entry["tag"] == tag:
                assert CHECKS[tag](world, entry["frame"]), f"{world.log_name} frame {entry['frame']} tagged {tag}"
                checked += 1
    assert checked >= 5, f"only {checked} scenes tagged {tag} in {NUM_LOGS} vision logs"


def test_free_driving_scenes_neither_turn_nor_curve(vision_worlds):
    free = [(w, e) for w, entries in vision_worlds for e in entries if e["tag"] == "free"]
    assert len(free) > 20
    for world, entry in free:
        assert not turn_holds(world, entry["frame"]) and not curve_holds(world, entry["frame"])


def test_vision_mix_sets_most_scenes_by_what_only_the_cameras_show(vision_worlds):
    entries = [e for _, es in vision_worlds for e in es]
    shares = situation_shares(entries)
    assert set(shares) == set(SITUATIONS) | {"vision"}
    assert shares["vision"] >= 0.40, shares
    assert all(shares[tag] > 0.03 for tag in VISION_SITUATIONS), shares
    # a good part of them before the ego responds: its own status does not show what is coming yet
    onset = [e for e in entries if e["tag"] in VISION_SITUATIONS and not e["responding_now"]]
    assert len(onset) / len(entries) > 0.15


def test_ground_truth_of_the_vision_mix_has_no_collision(vision_worlds):
    size = np.array([EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT])
    for world, _ in vision_worlds:
        ego = world.ego
        valid = np.ones(len(ego.s), bool)
        for track in world.tracks:
            gap = box_clearance(ego.centre_xy(), ego.heading, size, valid, track.xy, track.heading, track.size, track.valid)
            assert gap > 0.0, (world.log_name, track.token, gap)


def test_the_default_mix_draws_nothing_from_the_scenario_stream(monkeypatch):
    """The default world is the historical one: its ego and traffic do not depend on the scenario generator."""
    import navsim_wajepa.world.logs as logs

    first = build_log_world("mini", 1, 0, 30, SCENARIO_MIXES["default"])
    real = np.random.default_rng
    monkeypatch.setattr(logs.np.random, "default_rng", lambda seed: real([*seed, 1]) if seed[-1] == 104729 else real(seed))
    second = build_log_world("mini", 1, 0, 30, SCENARIO_MIXES["default"])
    np.testing.assert_array_equal(first.ego.s, second.ego.s)
    assert [t.token for t in first.tracks] == [t.token for t in second.tracks]
    np.testing.assert_array_equal(np.concatenate([t.xy for t in first.tracks]), np.concatenate([t.xy for t in second.tracks]))


def test_unknown_scenario_mix_is_a_clear_error():
    with pytest.raises(ValueError, match="vision"):
        scenario_mix("visoin")
