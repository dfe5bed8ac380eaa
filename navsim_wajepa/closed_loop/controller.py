"""HUGSIM's ego controller, in numpy: a plan of waypoints becomes one (acceleration, steering rate) command,
applied for one simulator step to a kinematic bicycle.

What HUGSIM (hyzhou404/HUGSIM at ead17f2) does with the plan a client answers, and what this module
reproduces:

1. ``sim/utils/sim_utils.py::traj2control`` turns the plan, (N, 2) waypoints (x right, y forward) in the
   current ego frame at t = 0.5 s, 1.0 s, ..., into an (N + 1, 5) reference of states
   (forward, right, heading, speed, steering) and the current state (0, 0, 0, speed, steering):
   :func:`plan_reference`.
2. ``sim/ilqr/lqr.py::plan2control`` runs nuPlan's iLQR tracker (``sim/ilqr/lqr_solver.py`` is
   nuplan-devkit v1.2's ``ILQRSolver``) on it and keeps the FIRST input: :func:`track`.
3. ``sim/hugsim_env/envs/hug_sim.py::HUGSimEnv.step`` integrates that input for 0.25 s:
   :func:`bicycle_step`. :func:`step_with_plan` is the two together.

Frames. HUGSIM's controller works in a mirrored frame, (forward, right): its positive heading and
steering turn the car to the right. Everything this module takes or returns, except the reference of
:func:`plan_reference`, is in our simulator's frame: x forward, y left, yaw counter-clockwise, steering
positive to the left. The solver's dynamics and costs are mirror-symmetric, so the mirrored problem has
the mirrored solution; :func:`track` only flips the sign of the steering rate on the way out.

One deliberate difference: HUGSIM stops its iLQR after 0.05 s of wall-clock time (or 100 iterations, or
convergence, whichever comes first), so its controls depend on the machine's speed. Ours stops after at
most :data:`MAX_ITERATIONS` iterations or on the same convergence test, and is deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

WHEELBASE = 2.7  # [m] HUGSIM's configs/sim/kinematic.yaml: Lr + Lf = 1.35 + 1.35; also the iLQR's wheelbase
SIM_DT = 0.25  # [s] one HUGSIM simulator step (kinematic.yaml: dt)
PLAN_DT = 0.5  # [s] waypoint spacing of a plan = the iLQR's discretization time

# The iLQR of HUGSIM's sim/ilqr/lqr.py (nuPlan's solver with HUGSIM's parameters).
MAX_ACCEL = 3.0  # [m/s^2] |acceleration| the solver allows
MAX_STEER = math.pi / 3.0  # [rad] |steering angle| the solver allows (its state constraint)
MAX_STEER_RATE = 0.4  # [rad/s] |steering rate| the solver allows
MAX_ITERATIONS = 100  # HUGSIM's max_ilqr_iterations; here the only budget (no wall-clock limit)
CONVERGENCE_THRESHOLD = 1e-6  # stop when the inputs change by less than this (Frobenius norm)
MIN_LINEARIZATION_SPEED = 0.01  # [m/s] speeds closer to 0 are linearized at +-this
STATE_WEIGHTS = np.diag([1.0, 1.0, 10.0, 0.0, 0.0])  # (forward, right, heading, speed, steering) errors
INPUT_WEIGHTS = np.diag([1.0, 10.0])  # (acceleration, steering rate)
STATE_TRUST_REGION = np.eye(5)  # penalty on the change of the states from one iterate to the next
INPUT_TRUST_REGION = np.eye(2)  # penalty on the change of the inputs from one iterate to the next

# The warm start (nuPlan's ILQRWarmStartParameters as HUGSIM sets them, and tracker_utils' fit).
SPEED_FEEDBACK_GAIN = 0.5
STEER_FEEDBACK_GAIN = 0.05
LATERAL_LOOKAHEAD = 15.0  # [m]
LATERAL_GAIN = 0.1
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10


@dataclass(frozen=True)
class BicycleState:
    """The ego in our simulator's world frame: position [m] (x forward, y left), yaw [rad]
    counter-clockwise), speed [m/s] and steering angle [rad], positive to the left."""

    x: float
    y: float
    yaw: float
    speed: float
    steer: float


# ----------------------------------------------------------------------------------------------------------
# input checks


def _check_plan(plan: np.ndarray) -> np.ndarray:
    """The plan as float64, or a ValueError naming what it is and what was expected."""
    expected = "a finite float array of shape (N, 2) with N >= 2 (x right, y forward; metres)"
    if not isinstance(plan, np.ndarray):
        raise ValueError(f"plan must be {expected}; got a {type(plan).__name__}")
    described = f"shape {plan.shape}, dtype {plan.dtype}"
    if plan.dtype.kind != "f" or plan.ndim != 2 or plan.shape[1] != 2:
        raise ValueError(f"plan must be {expected}; got {described}")
    if plan.shape[0] < 2:
        # nuPlan's warm start extends its fitted accelerations by repeating the last one, and a single
        # waypoint yields none: HUGSIM's solver fails on it (IndexError), so we refuse it.
        raise ValueError(f"plan must be {expected} (the iLQR warm start needs two waypoints); got {described}")
    bad = int(np.count_nonzero(~np.isfinite(plan)))
    if bad:
        raise ValueError(f"plan must be {expected}; got {described} with {bad} non-finite value(s)")
    return plan.astype(np.float64)


def _check_current(speed: float, steer: float) -> None:
    """The current speed and steering angle are finite, the steering within +-pi/2 (tan's pole)."""
    if not math.isfinite(speed):
        raise ValueError(f"speed must be a finite number [m/s]; got {speed!r}")
    if not (math.isfinite(steer) and abs(steer) < math.pi / 2.0):
        raise ValueError(f"steer must be a finite angle with |steer| < pi/2 [rad]; got {steer!r}")


# ----------------------------------------------------------------------------------------------------------
# the reference (HUGSIM's traj2control)


def _wrap(angle):
    """An angle (or array of angles) mapped into [-pi, pi), like nuPlan's ``principal_value``."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def plan_reference(plan: np.ndarray, speed: float, steer: float) -> np.ndarray:
    """HUGSIM's reference for its iLQR, following ``traj2control`` (sim/utils/sim_utils.py, ead17f2).

    ``plan`` is (N, 2), x right, y forward, in the current ego frame, 0.5 s apart from t + 0.5 s;
    ``speed`` [m/s] and ``steer`` [rad, our sign: positive left] are the current state.
    Returns the (N + 1, 5) array in HUGSIM's mirrored (forward, right) frame: row 0 is the current state
    (0, 0, 0, speed, -steer); row k >= 1 holds (forward, right) of waypoint k, the heading of the segment
    from the previous point, arctan2(d_right, d_forward) folded into [-pi/2, pi/2] (a segment pointing
    backwards gets the heading of the opposite direction), and zero speed and steering.

    HUGSIM itself leaves row 0's speed and steering at 0 and passes the current state separately; those
    two columns have zero weight in the tracking cost and the warm start reads only the poses, so the
    controls do not depend on them.
    """
    points = _check_plan(plan)
    _check_current(speed, steer)
    forward_right = points[:, [1, 0]]
    steps = np.diff(np.vstack([np.zeros(2), forward_right]), axis=0)
    heading = np.arctan2(steps[:, 1], steps[:, 0])
    heading = np.where(heading > np.pi / 2.0, heading - np.pi, heading)
    heading = np.where(heading < -np.pi / 2.0, heading + np.pi, heading)
    reference = np.zeros((len(points) + 1, 5))
    reference[0] = [0.0, 0.0, 0.0, speed, -steer]
    reference[1:, :2] = forward_right
    reference[1:, 2] = heading
    return reference


# ----------------------------------------------------------------------------------------------------------
# the warm start (nuPlan's ILQRSolver._input_warm_start and tracker_utils' least-squares fits)


def _rate_profile(start: float, rates: np.ndarray, dt: float) -> np.ndarray:
    """A quantity that starts at ``start`` and changes at ``rates`` for ``dt`` each: len(rates) + 1 values."""
    return start + np.concatenate([[0.0], np.cumsum(rates * dt)])


def _fit_speeds(steps: np.ndarray, headings: np.ndarray, dt: float) -> Tuple[np.ndarray, np.ndarray]:
    """Initial speed and constant-per-interval accelerations that best explain the M displacements
    ``steps`` along ``headings`` (least squares with a jerk penalty), as nuPlan's
    ``_fit_initial_velocity_and_acceleration_profile``. Returns (M speeds, M - 1 accelerations)."""
    m = len(steps)
    direction = np.stack([np.cos(headings), np.sin(headings)], axis=1)  # (M, 2)
    design = np.zeros((m, 2, m))
    design[:, :, 0] = direction * dt  # the initial speed moves every interval
    for k in range(1, m):
        design[k, :, 1 : k + 1] = direction[k][:, None] * dt**2  # accelerations 0..k-1 add speed by interval k
    design = design.reshape(2 * m, m)
    jerk = np.zeros((max(m - 2, 0), m))
    for row in range(m - 2):
        jerk[row, row + 1], jerk[row, row + 2] = -1.0, 1.0
    normal = design.T @ design + JERK_PENALTY * jerk.T @ jerk
    solution = np.linalg.solve(normal, design.T @ steps.reshape(-1))
    accels = solution[1:]
    return _rate_profile(solution[0], accels, dt), accels


def _fit_curvatures(turns: np.ndarray, speeds: np.ndarray, dt: float) -> Tuple[np.ndarray, np.ndarray]:
    """Initial curvature and curvature rates that best explain the M heading changes ``turns`` at
    ``speeds`` (least squares, penalised curvature rates), as nuPlan's
    ``_fit_initial_curvature_and_curvature_rate_profile``. Returns (M curvatures, M - 1 rates)."""
    m = len(turns)
    design = np.tril(np.ones((m, m)))
    design[1:, 1:] *= speeds[1:, None] * dt**2
    design[:, 0] = speeds * dt
    penalty = np.full(m, CURVATURE_RATE_PENALTY)
    penalty[0] = INITIAL_CURVATURE_PENALTY
    solution = np.linalg.solve(design.T @ design + np.diag(penalty), design.T @ turns)
    rates = solution[1:]
    return _rate_profile(solution[0], rates, dt), rates


def _kinematic_guess(poses: np.ndarray, dt: float) -> Tuple[np.ndarray, np.ndarray]:
    """Speeds, steering angles and inputs that drive a bicycle through ``poses`` (N + 1, 3), as nuPlan's
    ``complete_kinematic_state_and_inputs_from_poses``: (N + 1, 2) (speed, steering) and (N, 2) inputs.
    The fits give N states and N - 1 inputs; the last input is repeated and the last state extrapolated."""
    steps = np.diff(poses[:, :2], axis=0)
    turns = _wrap(np.diff(poses[:, 2]))
    speeds, accels = _fit_speeds(steps, poses[:-1, 2], dt)
    curvatures, _ = _fit_curvatures(turns, speeds, dt)
    steers = np.arctan(WHEELBASE * curvatures)
    steer_rates = np.diff(steers) / dt
    accels = np.append(accels, accels[-1])
    steer_rates = np.append(steer_rates, steer_rates[-1])
    speeds = np.append(speeds, speeds[-1] + accels[-1] * dt)
    steers = np.append(steers, steers[-1] + steer_rates[-1] * dt)
    return np.stack([speeds, steers], axis=1), np.stack([accels, steer_rates], axis=1)


def _steer_feedback(current_pose: np.ndarray, reference_pose: np.ndarray) -> float:
    """Steering correction for an initial pose error, as nuPlan's ``compute_steering_angle_feedback`` is
    called by its warm start (the current pose in the role of its "reference" argument). Zero when the
    two poses agree, which they always do here (both are the origin of the ego frame)."""
    dx, dy = reference_pose[:2] - current_pose[:2]
    heading = current_pose[2]
    lateral = -dx * math.sin(heading) + dy * math.cos(heading)
    heading_error = _wrap(reference_pose[2] - heading)
    return float(-LATERAL_GAIN * (lateral + LATERAL_LOOKAHEAD * heading_error))


def _warm_start_inputs(state: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The first guess of the N inputs: those of the fitted bicycle, the first one corrected for the
    current speed and steering (nuPlan's ``ILQRSolver._input_warm_start``)."""
    fitted_states, inputs = _kinematic_guess(reference[:, :3], PLAN_DT)
    speed_ref, steer_ref = fitted_states[0]
    inputs[0, 0] -= SPEED_FEEDBACK_GAIN * (state[3] - speed_ref)
    steer_wanted = steer_ref + _steer_feedback(state[:3], reference[0, :3])
    inputs[0, 1] -= STEER_FEEDBACK_GAIN * (state[4] - steer_wanted)
    return inputs


# ----------------------------------------------------------------------------------------------------------
# the iLQR (nuPlan's ILQRSolver, without its wall-clock budget)


def _solver_step(state: np.ndarray, control: np.ndarray):
    """One 0.5 s Euler step of the solver's bicycle, with its constraints, and its linearization, as
    nuPlan's ``ILQRSolver._dynamics_and_jacobian``: the input is clipped, the new steering angle is
    clipped to +-MAX_STEER and the steering rate replaced by the one actually applied.
    Returns (next state, applied input, d next / d state, d next / d input)."""
    _, _, heading, speed, steer = state
    accel, steer_rate = np.clip(control, (-MAX_ACCEL, -MAX_STEER_RATE), (MAX_ACCEL, MAX_STEER_RATE))
    dt = PLAN_DT
    new_steer = float(np.clip(steer + steer_rate * dt, -MAX_STEER, MAX_STEER))
    nxt = state + dt * np.array(
        [speed * math.cos(heading), speed * math.sin(heading), speed * math.tan(steer) / WHEELBASE, accel, 0.0]
    )
    nxt[2] = _wrap(nxt[2])
    nxt[4] = new_steer
    applied = np.array([accel, (new_steer - steer) / dt])

    lin_speed = speed
    if abs(speed) <= MIN_LINEARIZATION_SPEED:  # keep steering controllable when (nearly) stopped
        lin_speed = MIN_LINEARIZATION_SPEED if speed >= 0.0 else -MIN_LINEARIZATION_SPEED
    a_mat = np.eye(5)
    a_mat[0, 2] = -lin_speed * math.sin(heading) * dt
    a_mat[0, 3] = math.cos(heading) * dt
    a_mat[1, 2] = lin_speed * math.cos(heading) * dt
    a_mat[1, 3] = math.sin(heading) * dt
    a_mat[2, 3] = math.tan(steer) / WHEELBASE * dt
    a_mat[2, 4] = lin_speed * dt / (WHEELBASE * math.cos(steer) ** 2)
    b_mat = np.zeros((5, 2))
    b_mat[3, 0] = dt
    b_mat[4, 1] = dt
    return nxt, applied, a_mat, b_mat


@dataclass
class _Rollout:
    """States (N + 1, 5), applied inputs (N, 2) and the linearization (N, 5, 5), (N, 5, 2) of one pass."""

    states: np.ndarray
    inputs: np.ndarray
    a_mats: np.ndarray
    b_mats: np.ndarray


def _rollout(
    start: np.ndarray,
    inputs: np.ndarray,
    policy: Optional[Tuple[np.ndarray, np.ndarray]] = None,
    nominal: Optional[_Rollout] = None,
) -> _Rollout:
    """Drive the solver's bicycle from ``start``. Open loop: apply ``inputs``. Closed loop (``policy`` =
    (gains, offsets) about ``nominal``): apply nominal input + gain @ (state - nominal state) + offset, as
    nuPlan's ``_update_inputs_with_policy`` (its follow-up rollout repeats the same states)."""
    n = len(inputs)
    out = _Rollout(np.zeros((n + 1, 5)), np.zeros((n, 2)), np.zeros((n, 5, 5)), np.zeros((n, 5, 2)))
    out.states[0] = start
    for k in range(n):
        control = inputs[k]
        if policy is not None:
            deviation = out.states[k] - nominal.states[k]
            deviation[2] = _wrap(deviation[2])
            control = nominal.inputs[k] + policy[0][k] @ deviation + policy[1][k]
        out.states[k + 1], out.inputs[k], out.a_mats[k], out.b_mats[k] = _solver_step(out.states[k], control)
    return out


def _lqr_policy(nominal: _Rollout, reference: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Gains and offsets of the input change that minimise the quadratic model of the tracking cost plus
    the trust-region penalties around ``nominal`` (nuPlan's ``_run_lqr_backward_recursion``).
    The cost-to-go of a state change dz is dz' P dz + 2 q' dz."""
    errors = nominal.states - reference
    errors[:, 2] = _wrap(errors[:, 2])
    state_hessian = STATE_WEIGHTS + STATE_TRUST_REGION
    input_hessian = INPUT_WEIGHTS + INPUT_TRUST_REGION
    p_mat = state_hessian.copy()
    q_vec = STATE_WEIGHTS @ errors[-1]
    n = len(nominal.inputs)
    gains, offsets = np.zeros((n, 2, 5)), np.zeros((n, 2))
    for k in range(n - 1, -1, -1):
        a_mat, b_mat, control = nominal.a_mats[k], nominal.b_mats[k], nominal.inputs[k]
        pb = p_mat @ b_mat
        curvature = input_hessian + b_mat.T @ pb
        gain = -np.linalg.solve(curvature, b_mat.T @ p_mat @ a_mat)
        offset = -np.linalg.solve(curvature, INPUT_WEIGHTS @ control + b_mat.T @ q_vec)
        closed = a_mat + b_mat @ gain
        p_mat = state_hessian + gain.T @ input_hessian @ gain + closed.T @ p_mat @ closed
        q_vec = (
            STATE_WEIGHTS @ errors[k]
            + gain.T @ (INPUT_WEIGHTS @ (offset + control) + INPUT_TRUST_REGION @ offset)
            + closed.T @ (pb @ offset + q_vec)
        )
        gains[k], offsets[k] = gain, offset
    return gains, offsets


def solve_inputs(state: np.ndarray, reference: np.ndarray, max_iterations: int = MAX_ITERATIONS) -> np.ndarray:
    """The iLQR of nuPlan's ``ILQRSolver.solve`` (nuplan-devkit v1.2, HUGSIM's sim/ilqr/lqr_solver.py) with
    HUGSIM's parameters: the (N, 2) inputs (acceleration, steering rate) of its last iterate, for
    ``state`` (5,) and ``reference`` (N + 1, 5), both in HUGSIM's (forward, right) frame.

    Iterates at most ``max_iterations`` times and stops early when the inputs change by less than
    :data:`CONVERGENCE_THRESHOLD`; unlike nuPlan, no wall-clock limit (deterministic)."""
    current = _rollout(state, _warm_start_inputs(state, reference))
    for _ in range(max_iterations):
        policy = _lqr_policy(current, reference)
        following = _rollout(state, current.inputs, policy, current)
        change = np.linalg.norm(following.inputs - current.inputs)
        current = following
        if change < CONVERGENCE_THRESHOLD:
            break
    return current.inputs


# ----------------------------------------------------------------------------------------------------------
# the public contract


def track(plan: np.ndarray, speed: float, steer: float) -> Tuple[float, float]:
    """The command HUGSIM applies for ``plan`` at the current ``speed`` [m/s] and ``steer`` [rad, positive
    left]: ``traj2control`` (sim/utils/sim_utils.py) -> ``plan2control`` (sim/ilqr/lqr.py) -> nuPlan's
    iLQR, of whose inputs only the first is kept. Returns (acceleration [m/s^2], steering rate [rad/s])
    in our sign convention (positive steering rate turns left), within +-MAX_ACCEL and +-MAX_STEER_RATE,
    and never steering past +-MAX_STEER within the solver's 0.5 s step. Deterministic: at most
    MAX_ITERATIONS iterations instead of HUGSIM's 0.05 s budget."""
    reference = plan_reference(plan, speed, steer)
    inputs = solve_inputs(reference[0].copy(), reference)
    accel, steer_rate = inputs[0]
    return float(accel), float(-steer_rate)


def bicycle_step(state: BicycleState, accel: float, steer_rate: float, dt: float = SIM_DT) -> BicycleState:
    """One simulator step of HUGSIM's kinematic bicycle (``HUGSimEnv.step``, sim/hugsim_env/envs/hug_sim.py
    ~L282-289), in our frame. Its order: speed += accel dt and steering += steer_rate dt first; then the
    position moves dt at the NEW speed along the OLD yaw; then yaw += new speed * tan(new steering) / L * dt.
    Like HUGSIM, nothing is clipped here (speed may turn negative, steering may pass MAX_STEER): the
    limits live in the controller. Its action space declares |acc| <= 2 and |steer_rate| <= 15 deg/s,
    but ``step`` never enforces them."""
    values = (state.x, state.y, state.yaw, state.speed, state.steer, accel, steer_rate, dt)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"bicycle_step needs finite state, inputs and dt; got {state}, {accel!r}, {steer_rate!r}, {dt!r}")
    speed = state.speed + accel * dt
    steer = state.steer + steer_rate * dt
    return BicycleState(
        x=state.x + speed * math.cos(state.yaw) * dt,
        y=state.y + speed * math.sin(state.yaw) * dt,
        yaw=state.yaw + speed * math.tan(steer) / WHEELBASE * dt,
        speed=speed,
        steer=steer,
    )


def step_with_plan(state: BicycleState, plan: np.ndarray) -> Tuple[BicycleState, float, float]:
    """HUGSIM's closed-loop step (closed_loop.py: ``traj2control`` then ``env.step``): :func:`track` the
    plan from the state's speed and steering, then one :func:`bicycle_step` of SIM_DT.
    Returns (new state, acceleration, steering rate), the last two in our sign convention."""
    accel, steer_rate = track(plan, state.speed, state.steer)
    return bicycle_step(state, accel, steer_rate), accel, steer_rate
