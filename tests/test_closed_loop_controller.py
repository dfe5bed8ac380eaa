"""``closed_loop.controller``: HUGSIM's ego controller (traj2control -> nuPlan's iLQR -> HUGSIM's bicycle)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navsim_wajepa.closed_loop.controller import (
    MAX_ACCEL,
    MAX_STEER,
    MAX_STEER_RATE,
    PLAN_DT,
    WHEELBASE,
    BicycleState,
    bicycle_step,
    plan_reference,
    solve_inputs,
    step_with_plan,
    track,
)

TIMES = PLAN_DT * np.arange(1, 9)  # the 8 waypoints of a plan, t + 0.5 s ... t + 4 s


def _plan(forward, left) -> np.ndarray:
    """A plan in HUGSIM's layout, (x right, y forward), from forward and left offsets."""
    return np.stack([-np.asarray(left, dtype=np.float64), np.asarray(forward, dtype=np.float64)], axis=1)


def test_a_straight_plan_at_the_current_speed_keeps_speed_and_heading():
    accel, steer_rate = track(_plan(6.0 * TIMES, np.zeros(8)), speed=6.0, steer=0.0)
    assert accel == pytest.approx(0.0, abs=1e-9)
    assert steer_rate == pytest.approx(0.0, abs=1e-12)


def test_a_faster_plan_accelerates_and_a_slower_one_decelerates():
    faster, _ = track(_plan(6.0 * TIMES + 0.5 * 1.0 * TIMES**2, np.zeros(8)), speed=6.0, steer=0.0)
    slower, _ = track(_plan(6.0 * TIMES - 0.5 * 1.0 * TIMES**2, np.zeros(8)), speed=6.0, steer=0.0)
    assert faster > 0.3
    assert slower < -0.3


def test_a_plan_that_stops_brakes():
    stop_at = 8.0**2 / (2 * 2.0)  # 8 m/s, braking at 2 m/s^2: stops after 16 m, at t = 4 s
    forward = np.minimum(8.0 * TIMES - 0.5 * 2.0 * TIMES**2, stop_at)
    accel, steer_rate = track(_plan(forward, np.zeros(8)), speed=8.0, steer=0.0)
    assert accel < -1.5
    assert steer_rate == pytest.approx(0.0, abs=1e-12)


def test_a_stopped_car_with_a_stationary_plan_stays_put():
    accel, steer_rate = track(np.zeros((8, 2)), speed=0.0, steer=0.0)
    assert (accel, steer_rate) == (0.0, 0.0)


def test_a_left_curving_plan_steers_left():
    radius, speed = 30.0, 6.0
    angle = speed * TIMES / radius
    plan = _plan(radius * np.sin(angle), radius * (1.0 - np.cos(angle)))
    accel, steer_rate = track(plan, speed=speed, steer=0.0)
    assert steer_rate > 0.05
    assert abs(accel) < 0.5


def test_a_mirrored_plan_gives_the_mirrored_command():
    rng = np.random.default_rng(3)
    plan = np.stack([rng.normal(0.0, 1.0, 8), 5.0 * TIMES + rng.normal(0.0, 0.3, 8)], axis=1)
    mirrored = plan * [-1.0, 1.0]
    accel, steer_rate = track(plan, speed=5.0, steer=0.05)
    accel_m, steer_rate_m = track(mirrored, speed=5.0, steer=-0.05)
    assert accel_m == pytest.approx(accel, abs=1e-9)
    assert steer_rate_m == pytest.approx(-steer_rate, abs=1e-9)
    assert abs(steer_rate) > 0.01  # the case is not trivially symmetric


def test_the_reference_is_hugsims_mirrored_frame_with_folded_headings():
    plan = np.array([[0.0, 1.0], [1.0, 2.0], [1.0, 1.0]])  # (x right, y forward): ahead, ahead-right, back
    reference = plan_reference(plan, speed=4.0, steer=0.2)
    expected = np.array(
        [
            [0.0, 0.0, 0.0, 4.0, -0.2],  # the current state; HUGSIM's steering is positive to the right
            [1.0, 0.0, 0.0, 0.0, 0.0],  # (forward, right), heading of the segment from the origin
            [2.0, 1.0, math.pi / 4, 0.0, 0.0],  # turned right: positive heading
            [1.0, 1.0, 0.0, 0.0, 0.0],  # pointing backwards: pi folded into [-pi/2, pi/2]
        ]
    )
    np.testing.assert_allclose(reference, expected, atol=1e-15)


def test_the_reference_speed_and_steering_columns_do_not_change_the_inputs():
    rng = np.random.default_rng(5)
    plan = np.stack([rng.normal(0.0, 0.5, 8), 4.0 * TIMES], axis=1)
    reference = plan_reference(plan, speed=3.0, steer=0.1)
    hugsims = reference.copy()
    hugsims[:, 3:] = 0.0  # what HUGSIM's traj2control hands the solver
    state = reference[0].copy()
    np.testing.assert_array_equal(solve_inputs(state, reference), solve_inputs(state, hugsims))


# Plans, current (speed, steer) and nuPlan's first input (accel, our steering rate): nuplan-devkit v1.2's
# ILQRSolver with HUGSIM's parameters and max_solve_time = 60 s, fed HUGSIM's traj2control reference.
NUPLAN_CASES = [
    (  # 31 iterations, cruising at 8.95 m/s with a slight right drift
        [[0.5, 4.05], [0.33, 8.75], [0.28, 13.78], [0.91, 18.82], [1.56, 23.6], [2.35, 29.45], [3.7, 34.91], [4.68, 40.62]],
        8.95, -0.03, 0.6894933581097538, 0.05652716599256318,
    ),
    (  # 38 iterations, a left turn at 5.72 m/s
        [[0.07, 3.08], [-1.0, 7.08], [-2.21, 10.86], [-4.43, 14.12], [-7.43, 17.37], [-11.87, 20.86], [-16.06, 23.08],
         [-21.91, 24.19]],
        5.72, 0.11, 2.7600655811489516, 0.14480910488995843,
    ),
    (  # 61 iterations, a slow wiggle with a waypoint behind the previous one
        [[0.29, 0.24], [0.17, 0.8], [0.27, 1.1], [-0.11, 1.53], [-0.33, 1.57], [0.21, 1.8], [0.65, 2.2], [-0.24, 1.44]],
        1.4, -0.23, -1.4616403615902205, -0.16428444773959844,
    ),
    (  # 74 iterations, starting from standstill
        [[0.6, 0.44], [0.25, 0.96], [-0.02, 0.55], [-0.15, 1.21], [-0.04, 1.01], [-0.1, 1.34], [-0.02, 0.33], [-0.22, 0.4]],
        0.0, -0.03, 0.38046261133185416, 0.35159570488994,
    ),
]


@pytest.mark.parametrize("plan, speed, steer, accel, steer_rate", NUPLAN_CASES)
def test_track_matches_nuplans_solver_on_recorded_plans(plan, speed, steer, accel, steer_rate):
    got = track(np.array(plan), speed, steer)
    assert got == pytest.approx((accel, steer_rate), abs=1e-12)


def test_inputs_respect_the_limits():
    rng = np.random.default_rng(11)
    saturated = set()
    for _ in range(12):
        speed = float(rng.uniform(0.0, 20.0))
        steer = float(rng.uniform(-1.0, 1.0))  # up to just under MAX_STEER = pi/3
        plan = np.cumsum(rng.normal([0.0, 4.0], [6.0, 8.0], (8, 2)), axis=0)  # wild jumps, sideways and back
        accel, steer_rate = track(plan, speed, steer)
        assert abs(accel) <= MAX_ACCEL
        assert abs(steer_rate) <= MAX_STEER_RATE + 1e-12
        assert abs(steer + steer_rate * PLAN_DT) <= MAX_STEER + 1e-12  # never steers past the limit
        saturated.update(name for name, v, lim in (("a", accel, MAX_ACCEL), ("r", steer_rate, MAX_STEER_RATE))
                         if abs(v) >= lim - 1e-9)
    assert saturated == {"a", "r"}  # the plans were wild enough to reach both limits


def test_near_the_steering_limit_a_hard_left_plan_only_steers_up_to_it():
    angle = 2.0 * TIMES / 1.2  # 2 m/s on a circle of 1.2 m radius: needs 66 deg of steering, past MAX_STEER
    plan = _plan(1.2 * np.sin(angle), 1.2 * (1.0 - np.cos(angle)))
    steer = 1.0
    _, steer_rate = track(plan, speed=2.0, steer=steer)
    assert 0.0 < steer_rate <= (MAX_STEER - steer) / PLAN_DT + 1e-12


@pytest.mark.parametrize(
    "plan, what",
    [
        (np.zeros((8, 3)), r"shape \(8, 3\), dtype float64"),
        (np.zeros(16), r"shape \(16,\), dtype float64"),
        (np.zeros((0, 2)), r"shape \(0, 2\)"),
        (np.zeros((1, 2)), r"shape \(1, 2\).*two waypoints|two waypoints.*shape \(1, 2\)"),
        (np.zeros((8, 2), dtype=np.int64), r"shape \(8, 2\), dtype int64"),
        (np.array([[0.0, 1.0], [np.nan, 2.0]]), r"1 non-finite value"),
        (np.array([[0.0, 1.0], [np.inf, -np.inf]]), r"2 non-finite value"),
        ([[0.0, 1.0], [0.0, 2.0]], r"got a list"),
    ],
)
def test_bad_plans_are_refused(plan, what):
    with pytest.raises(ValueError, match=r"plan must be a finite float array of shape \(N, 2\) with N >= 2") as info:
        track(plan, 5.0, 0.0)
    assert info.match(what)


@pytest.mark.parametrize("speed, steer, name", [(math.nan, 0.0, "speed"), (5.0, math.pi / 2, "steer"), (5.0, math.inf, "steer")])
def test_a_bad_current_state_is_refused(speed, steer, name):
    with pytest.raises(ValueError, match=name):
        track(np.zeros((8, 2)), speed, steer)


def test_the_bicycle_integrates_like_hugsim():
    # HUGSimEnv.step: speed and steering first, then the position at the new speed along the old yaw,
    # then the yaw at the new speed and steering. 5 m/s + 2 m/s^2 * 0.25 s = 5.5 m/s; 0.1 - 0.2 * 0.25 = 0.05 rad.
    new = bicycle_step(BicycleState(x=1.0, y=2.0, yaw=0.0, speed=5.0, steer=0.1), accel=2.0, steer_rate=-0.2)
    assert new.speed == pytest.approx(5.5, abs=1e-15)
    assert new.steer == pytest.approx(0.05, abs=1e-15)
    assert new.x == pytest.approx(1.0 + 5.5 * 0.25, abs=1e-15)  # 2.375
    assert new.y == pytest.approx(2.0, abs=1e-15)  # the old yaw, 0: no sideways motion yet
    assert new.yaw == pytest.approx(5.5 * math.tan(0.05) / 2.7 * 0.25, abs=1e-15)
    assert new.yaw == pytest.approx(0.0254842033, abs=1e-10)  # 1.375 m * tan(0.05) / 2.7 m = 1.375 * 0.0500417 / 2.7

    facing_left = bicycle_step(BicycleState(x=0.0, y=0.0, yaw=math.pi / 2, speed=4.0, steer=0.0), 0.0, 0.0, dt=0.5)
    assert (facing_left.x, facing_left.y, facing_left.yaw) == pytest.approx((0.0, 2.0, math.pi / 2), abs=1e-15)


def test_the_bicycle_clips_nothing_like_hugsim():
    new = bicycle_step(BicycleState(0.0, 0.0, 0.0, speed=0.5, steer=1.0), accel=-4.0, steer_rate=0.4)
    assert new.speed == pytest.approx(-0.5)  # reverses, as HUGSIM's does
    assert new.steer == pytest.approx(1.1)  # past MAX_STEER = 1.047: HUGSIM's step does not clip it
    assert new.x == pytest.approx(-0.125)
    assert new.yaw == pytest.approx(-0.5 * math.tan(1.1) / WHEELBASE * 0.25)


# ----------------------------------------------------------------------------------------------------------
# closed loop: a plan regenerated every step from a reference path, as a planner would answer


def _arc_path(straight: float, radius: float):
    """A path that runs straight along x, then turns left on a circle: (points of arc length s, dense samples)."""

    def at(s):
        s = np.asarray(s, dtype=np.float64)
        turned = np.clip(s - straight, 0.0, None) / radius
        x = np.where(s < straight, s, straight + radius * np.sin(turned))
        y = np.where(s < straight, 0.0, radius * (1.0 - np.cos(turned)))
        return np.stack([x, y], axis=-1)

    dense_s = np.arange(0.0, 150.0, 0.02)
    return at, dense_s, at(dense_s)


def _drive_along(straight: float, radius: float, speed: float, steps: int):
    """Drive ``steps`` simulator steps, each answering the 8 path points ahead of the car's projection at
    ``speed``; returns the signed offsets from the path (positive: left of it) and the states."""
    at, dense_s, dense = _arc_path(straight, radius)
    state = BicycleState(0.0, 0.0, 0.0, speed, 0.0)
    offsets, states = [], [state]
    for _ in range(steps + 1):
        nearest = int(np.argmin(np.hypot(*(dense - [state.x, state.y]).T)))
        cos, sin = math.cos(state.yaw), math.sin(state.yaw)
        to_path = dense[nearest] - [state.x, state.y]
        offsets.append(-(to_path @ [-sin, cos]))
        if len(states) > steps:
            break
        ahead = at(dense_s[nearest] + speed * TIMES) - [state.x, state.y]
        plan = np.stack([-(ahead @ [-sin, cos]), ahead @ [cos, sin]], axis=1)
        state, _, _ = step_with_plan(state, plan)
        states.append(state)
    return np.array(offsets), states


def test_following_a_constant_speed_plan_for_40_steps_stays_on_it():
    offsets, states = _drive_along(straight=10.0, radius=60.0, speed=5.0, steps=40)  # 10 s, 50 m, into a curve
    assert np.abs(offsets).max() < 0.3
    assert all(abs(s.speed - 5.0) < 0.1 for s in states)
    assert math.hypot(states[-1].x, states[-1].y) > 45.0  # it did drive the 50 m
    assert states[-1].yaw > 0.5  # and it did turn (40 m of a 60 m circle: 0.67 rad)


def test_on_a_tight_curve_the_car_settles_inside_it():
    # HUGSIM's controller plans with a 0.5 s Euler model but the car moves in 0.25 s steps: it turns more
    # than the solver predicts and cuts the corner, by a steady offset that grows with speed and curvature.
    offsets, _ = _drive_along(straight=10.0, radius=25.0, speed=6.0, steps=40)
    assert 0.2 < offsets[-1] < 0.6  # inside (left of) a left curve
    assert np.ptp(offsets[-8:]) < 0.05  # settled
