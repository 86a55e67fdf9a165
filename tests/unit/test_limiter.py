"""Command limiter and weight bound (docs/limits.md): property tests on the real engine.

The bounds are checked on what a driver sees: the backward finite differences at dt of the
positions the limiter outputs (and, for the first command, of the measured position).
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.models.demos import default_demonstration
from server.models.robots import load_robot
from server.coaching.dmp import PeriodicDMP
from server.coaching.gestures import PointGesture
from server.coaching.limiter import CommandLimiter, JointLimits, LimiterState
from server.coaching.limiter_kernels import LIMIT_KINDS, residual_velocity, stop_step
from server.coaching.parameters import (
    COUPLING_RANGES,
    GESTURE_RANGES,
    LIMIT_RANGES,
    PAPER_COUPLING,
    CouplingParameters,
    DMPParameters,
    EngineParameters,
    GestureParameters,
    LimitParameters,
    clamp_to_range,
)
from server.coaching.session import CoachingLoop
from server.coaching.weight_bound import bound_weights, bound_weights_batch, weight_bounds

DT = 0.002
PROPERTY = settings(max_examples=25, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
ROBOTS = {name: load_robot(name) for name in ("planar3", "talos_left_arm")}
LIMITS = {name: JointLimits.from_robot(robot, DT) for name, robot in ROBOTS.items()}


def finite_differences(q0, qd0, outputs):
    """Velocities, accelerations and jerks a driver computes from the commands it receives."""
    q = np.vstack([q0, outputs])
    v = np.diff(q, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    return v, a, np.diff(a, axis=0) / DT


def assert_within(limits: JointLimits, q0, qd0, outputs, lower=None, upper=None):
    """Every command finite, inside [lower, upper] and inside the derivative bounds (up to rounding)."""
    lower = limits.lower if lower is None else lower
    upper = limits.upper if upper is None else upper
    assert np.all(np.isfinite(outputs))
    assert np.all(outputs >= lower - 1e-12) and np.all(outputs <= upper + 1e-12)
    v, a, j = finite_differences(q0, qd0, outputs)
    assert np.all(np.abs(v) <= limits.velocity * (1 + 1e-9) + 1e-9), np.abs(v).max(axis=0)
    assert np.all(np.abs(a) <= limits.acceleration * (1 + 1e-9) + 1e-6), np.abs(a).max(axis=0)
    assert np.all(np.abs(j) <= limits.jerk * (1 + 1e-9) + 1e-3), np.abs(j).max(axis=0)


# --------------------------------------------------------------------------- input streams
WILD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),  # anything a float can be
    st.sampled_from([np.nan, np.inf, -np.inf, 100.0, -100.0, 1e9, -1e9, 0.0]),
    st.floats(-4.0, 4.0),
)


@st.composite
def input_streams(draw, n_joints: int):
    """Segments of held values, jumps, fast ramps and smooth sines, with non-finite bursts."""
    rows = []
    for _ in range(draw(st.integers(1, 6))):
        length = draw(st.integers(1, 120))
        kind = draw(st.sampled_from(["hold", "ramp", "sine", "wild"]))
        start = np.array([draw(WILD) for _ in range(n_joints)])
        if kind == "hold":
            rows.append(np.tile(start, (length, 1)))
        elif kind == "ramp":  # up to 1e9 rad/s
            speed = np.array([draw(st.sampled_from([1e9, -1e9, 50.0, -3.0, 0.5])) for _ in range(n_joints)])
            rows.append(start + np.outer(np.arange(length) * DT, speed))
        elif kind == "sine":
            amp, hz = draw(st.floats(0.0, 5.0)), draw(st.floats(0.05, 5.0))
            t = np.arange(length) * DT
            rows.append(np.nan_to_num(start, posinf=0, neginf=0)[None] % 3 + amp * np.sin(2 * np.pi * hz * t)[:, None])
        else:
            rows.append(np.array([[draw(WILD) for _ in range(n_joints)] for _ in range(length)]))
    return np.vstack(rows)


def measured_states(limits: JointLimits):
    """Measured (q, qd) at reset: inside the margin, inside the robot's limits, or far outside."""
    k = limits.lower.shape[0]
    where = st.floats(-0.3, 1.3)  # fraction of the hard range; < 0 or > 1 is outside the robot's limits
    return st.tuples(
        st.lists(where, min_size=k, max_size=k),
        st.lists(st.floats(-3.0, 3.0), min_size=k, max_size=k),  # fraction of v_max
    ).map(
        lambda x: (
            limits.hard_lower + np.array(x[0]) * (limits.hard_upper - limits.hard_lower),
            np.array(x[1]) * limits.velocity,
        )
    )


# --------------------------------------------------------------------------- the limiter
@pytest.mark.parametrize("name", ["planar3", "talos_left_arm"])
@PROPERTY
@given(data=st.data())
def test_any_input_gives_commands_inside_limits_and_bounds(name, data):
    limits = LIMITS[name]
    limiter = CommandLimiter(limits)
    stream = data.draw(input_streams(limits.lower.shape[0]))
    q0 = data.draw(st.lists(st.floats(0.0, 1.0), min_size=limits.lower.shape[0], max_size=limits.lower.shape[0]))
    q0 = limits.lower + np.array(q0) * (limits.upper - limits.lower)
    limiter.reset(q0, np.zeros_like(q0))
    outputs = np.array([limiter.limit(target)[0].copy() for target in stream])
    assert_within(limits, q0, np.zeros_like(q0), outputs)
    assert limiter.hits[:, LIMIT_KINDS.index("nonfinite")].tolist() == (~np.isfinite(stream)).sum(axis=0).tolist()


@pytest.mark.parametrize("name", ["planar3", "talos_left_arm"])
@PROPERTY
@given(data=st.data())
def test_reset_from_any_measured_state_recovers_inside_the_margin(name, data):
    limits = LIMITS[name]
    q_meas, qd_meas = data.draw(measured_states(limits))
    target = data.draw(st.lists(st.floats(0.0, 1.0), min_size=q_meas.shape[0], max_size=q_meas.shape[0]))
    target = limits.lower + np.array(target) * (limits.upper - limits.lower)
    limiter = CommandLimiter(limits)
    limiter.reset(q_meas, qd_meas)
    q0 = limiter.state.q[0].copy()
    assert np.all((limits.hard_lower <= q0) & (q0 <= limits.hard_upper))
    # The bounds in force start at the margin, widened to the reach of the start's own stop...
    low, high = limiter.state.low[0].copy(), limiter.state.high[0].copy()
    assert np.all((limits.hard_lower <= low) & (low <= limits.lower))
    assert np.all((limits.upper <= high) & (high <= limits.hard_upper))
    ticks = int(np.ceil((np.max((limits.upper - limits.lower) / limits.velocity) + 0.5) / DT))
    outputs, lows, highs = [], [low], [high]
    for _ in range(ticks):
        outputs.append(limiter.limit(target)[0].copy())
        lows.append(limiter.state.low[0].copy())
        highs.append(limiter.state.high[0].copy())
    outputs, lows, highs = np.array(outputs), np.array(lows), np.array(highs)
    # ... every command is inside the bounds of the tick before, and they only shrink back.
    assert np.all((lows[:-1] <= outputs) & (outputs <= highs[:-1]))
    assert np.all(np.diff(lows, axis=0) >= 0) and np.all(np.diff(highs, axis=0) <= 0)
    # On the target once it had time to cross the range at v_max and stop, inside the margin.
    np.testing.assert_allclose(outputs[-1], target, atol=1e-9)
    np.testing.assert_array_equal(limiter.state.low[0], limits.lower)
    np.testing.assert_array_equal(limiter.state.high[0], limits.upper)


def test_a_feasible_input_passes_through_unchanged_and_counts_nothing():
    limits = LIMITS["talos_left_arm"]
    limiter = CommandLimiter(limits)
    mid, half = 0.5 * (limits.lower + limits.upper), 0.3 * (limits.upper - limits.lower)
    w = 2 * np.pi * 0.5
    amp = np.minimum(half, 0.5 * limits.velocity / w)
    t = np.arange(2000) * DT
    stream = mid + amp * np.sin(w * t)[:, None]
    limiter.reset(stream[0], amp * w)
    outputs = np.array([limiter.limit(target)[0].copy() for target in stream[1:]])
    np.testing.assert_allclose(outputs, stream[1:], atol=1e-12)
    assert limiter.hits.sum() == 0


def test_each_kind_of_hit_is_counted_on_its_joint():
    limits = LIMITS["planar3"]
    limiter = CommandLimiter(limits)
    limiter.reset(np.zeros(3))
    limiter.limit([0.0, 0.0, 0.0])
    # joint 0 beyond its limit, joint 1 a 1 rad jump, joint 2 a step that breaks only the jerk bound
    step = 0.5 * limits.jerk[2] * DT**3 * 3
    limiter.limit([100.0, 1.0, step])
    counts = limiter.hit_counts()
    assert set(counts) == set(LIMIT_KINDS)
    assert counts["position"] == [1, 0, 0]
    assert counts["velocity"] == [1, 1, 0]
    assert counts["jerk"] == [0, 0, 1]
    assert counts["nonfinite"] == [0, 0, 0]
    limiter.limit([np.nan, np.inf, 0.0])
    assert limiter.hit_counts()["nonfinite"] == [1, 1, 0]


def test_a_nonfinite_input_holds_the_last_command_decelerating_within_bounds():
    limits = LIMITS["planar3"]
    limiter = CommandLimiter(limits)
    t = np.arange(300) * DT
    stream = np.stack([1.5 * np.sin(2 * np.pi * t)] * 3, axis=1)
    limiter.reset(stream[0], [1.5 * 2 * np.pi] * 3)
    outputs = [limiter.limit(target)[0].copy() for target in stream[:80]]  # moving fast
    outputs += [limiter.limit([np.nan, np.inf, -np.inf])[0].copy() for _ in range(200)]
    outputs = np.array(outputs)
    assert_within(limits, stream[0], 1.5 * 2 * np.pi, outputs)
    np.testing.assert_array_equal(outputs[-1], outputs[-2])  # at rest
    assert np.all(np.abs(limiter.state.qd[0]) < 1e-12)
    assert limiter.hit_counts()["nonfinite"] == [200, 200, 200]


def test_the_batched_kernel_equals_one_limiter_per_session():
    limits = LIMITS["talos_left_arm"]
    rng = np.random.default_rng(7)
    sessions, k, ticks = 5, 7, 400
    streams = rng.normal(0.0, 1.0, (ticks, sessions, k)).cumsum(axis=0) * 0.05
    streams[rng.random((ticks, sessions, k)) < 0.02] = np.nan
    state = LimiterState.zeros(sessions, k)
    singles = [CommandLimiter(limits) for _ in range(sessions)]
    for s in range(sessions):
        q0 = np.clip(streams[0, s], limits.lower, limits.upper)
        state.reset(s, limits, q0)
        singles[s].reset(q0)
    for n in range(ticks):
        state.limit(np.ascontiguousarray(streams[n]), limits)
        for s in range(sessions):
            q, qd = singles[s].limit(streams[n, s])
            np.testing.assert_array_equal(state.q[s], q)
            np.testing.assert_array_equal(state.qd[s], qd)
    for s in range(sessions):
        np.testing.assert_array_equal(state.hits[s], singles[s].hits)


@settings(max_examples=150, deadline=None, database=None)
@given(v=st.floats(-20.0, 20.0), a=st.floats(-1.0, 1.0))
def test_the_stop_policy_reaches_rest_within_its_own_bounds(v, a):
    amax, jmax = 100.0, 5000.0
    da = jmax * DT
    a *= amax
    speed = max(abs(v), abs(residual_velocity(v, a, da, DT)))
    for _ in range(200):
        a1 = stop_step(v, a, da, amax, DT)
        assert abs(a1) <= amax and abs(a1 - a) <= da * (1 + 1e-12)
        v, a = v + a1 * DT, a1
        assert abs(v) <= speed * (1 + 1e-12) + 1e-12  # never faster than max(|v|, |v_r|)
    assert abs(v) < 1e-9 and abs(a) < 1e-9


def test_limits_from_the_robot_model_and_defaults():
    robot, limits = ROBOTS["talos_left_arm"], LIMITS["talos_left_arm"]
    span = robot.upper_limits - robot.lower_limits
    np.testing.assert_allclose(limits.lower, robot.lower_limits + 0.02 * span)
    np.testing.assert_allclose(limits.upper, robot.upper_limits - 0.02 * span)
    np.testing.assert_allclose(limits.velocity, robot.velocity_limits)
    np.testing.assert_allclose(limits.acceleration, robot.velocity_limits / 0.1)
    np.testing.assert_allclose(limits.jerk, robot.velocity_limits / 0.1 / 0.02)
    custom = JointLimits.from_robot(robot, DT, LimitParameters(margin_fraction=0.1, acceleration_time=0.5), jerk=1e3)
    np.testing.assert_allclose(custom.margin, 0.1 * span)
    np.testing.assert_allclose(custom.acceleration, robot.velocity_limits / 0.5)
    np.testing.assert_allclose(custom.jerk, 1e3)
    with pytest.raises(ValueError, match="jerk"):
        JointLimits.from_robot(robot, DT, jerk=0.0)
    with pytest.raises(ValueError, match="margin"):
        JointLimits.from_robot(robot, DT, margin=10.0)


# --------------------------------------------------------------------------- the weight bound
def test_the_dmp_impulse_response_is_nonnegative_with_unit_gain_in_discrete_time():
    """The bound's premise, for the semi-implicit Euler step the engine runs (Omega dt < 1/8)."""
    p = DMPParameters()
    for h in (1e-3, 2 * np.pi * 0.002, 0.05, 0.12):
        z, e, total, low = h, h * h, h * h, 0.0  # unit impulse of f
        for _ in range(100000):
            z += h * (p.alpha_z * (p.beta_z * -e - z))
            e += h * z
            total += e
            low = min(low, e)
        assert low >= 0.0
        assert total == pytest.approx(1.0 / (p.alpha_z * p.beta_z), rel=1e-9)


@pytest.mark.parametrize("name", ["planar3", "talos_left_arm"])
@settings(max_examples=25, deadline=None, database=None)
@given(data=st.data())
def test_weights_inside_the_bound_keep_the_limit_cycle_inside_the_limits(name, data):
    robot, limits = ROBOTS[name], LIMITS[name]
    k = robot.n_joints
    where = data.draw(st.lists(st.floats(0.0, 1.0), min_size=k, max_size=k))
    # lower + 1.0 * (upper - lower) can round past upper: clip onto the closed interval
    goal = np.clip(limits.lower + np.array(where) * (limits.upper - limits.lower), limits.lower, limits.upper)
    params = DMPParameters(amplitude=data.draw(st.floats(0.2, 5.0)))
    dmp = PeriodicDMP(k, params, goal)
    w_lo, w_hi = limits.weight_bounds(goal, params)
    u = np.array(data.draw(st.lists(st.sampled_from([0.0, 1.0, 0.5, 0.1, 0.9]), min_size=k * 25, max_size=k * 25)))
    weights = w_lo[:, None] + u.reshape(k, 25) * (w_hi - w_lo)[:, None]
    omega = data.draw(st.floats(0.5, 20.0))
    cycle = dmp.limit_cycle(omega, DT, n_samples=400, weights=weights)
    assert np.all(cycle >= limits.lower - 1e-9) and np.all(cycle <= limits.upper + 1e-9)


def test_the_bound_is_tight_weights_beyond_it_leave_the_limits():
    limits = LIMITS["planar3"]
    goal = np.array([0.5, -1.0, 2.0])
    dmp = PeriodicDMP(3, DMPParameters(), goal)
    w_lo, w_hi = limits.weight_bounds(goal, dmp.parameters)
    at_bound = dmp.limit_cycle(np.pi, DT, weights=np.repeat(w_hi[:, None], 25, axis=1), periods=10)
    np.testing.assert_allclose(at_bound.max(axis=0), limits.upper, atol=1e-6)
    beyond = dmp.limit_cycle(np.pi, DT, weights=np.repeat(1.05 * w_hi[:, None], 25, axis=1), periods=10)
    assert np.all(beyond.max(axis=0) > limits.upper)


def test_weight_bounds_follow_the_formula_and_refuse_a_goal_outside():
    lower, upper, goal = np.array([-1.0, 0.0]), np.array([1.0, 2.0]), np.array([0.5, 0.2])
    w_lo, w_hi = weight_bounds(lower, upper, goal, DMPParameters(amplitude=2.0), margin=0.1)
    np.testing.assert_allclose(w_lo, 16.0 * (lower + 0.1 - goal) / 2.0)
    np.testing.assert_allclose(w_hi, 16.0 * (upper - 0.1 - goal) / 2.0)
    with pytest.raises(ValueError, match="joint\\(s\\) 1"):
        weight_bounds(lower, upper, np.array([0.0, 1.95]), DMPParameters(), margin=0.1)


def test_bound_weights_clips_and_counts_per_joint():
    weights = np.array([[0.0, 5.0, -5.0, np.nan], [1.0, 2.0, 3.0, 4.0]])
    hits = np.zeros(2, np.int64)
    assert bound_weights(weights, np.array([-1.0, 0.0]), np.array([1.0, 3.5]), hits) == 4
    np.testing.assert_array_equal(weights, [[0.0, 1.0, -1.0, 0.0], [1.0, 2.0, 3.0, 3.5]])
    np.testing.assert_array_equal(hits, [3, 1])
    batch = np.stack([weights * 3, weights])  # [[0, 3, -3, 0], [3, 6, 9, 10.5]] and the clipped ones
    batch_hits = np.zeros((2, 2), np.int64)
    assert bound_weights_batch(batch, np.array([[-1.0, 0.0]] * 2), np.array([[1.0, 3.5]] * 2), batch_hits) == 5
    np.testing.assert_array_equal(batch_hits, [[2, 3], [0, 0]])
    np.testing.assert_array_equal(batch[0], [[0.0, 1.0, -1.0, 0.0], [3.0, 3.5, 3.5, 3.5]])


# --------------------------------------------------------------------------- parameter ranges
def test_parameter_ranges_hold_the_paper_values_and_clamp_the_extremes():
    for coupling in PAPER_COUPLING.values():
        for name, (lo, hi) in COUPLING_RANGES.items():
            assert lo <= getattr(coupling, name) <= hi
    for name, (lo, hi) in GESTURE_RANGES.items():
        assert lo <= getattr(GestureParameters(), name) <= hi
    for name, (lo, hi) in LIMIT_RANGES.items():
        assert lo <= getattr(LimitParameters(), name) <= hi
    values, clamped = clamp_to_range({"gamma": 10000, "eta": 10000, "r_m": 100, "beta": 0}, COUPLING_RANGES)
    assert values == {"gamma": 1000.0, "eta": 1000.0, "r_m": 10.0, "beta": 0}
    assert clamped == ["gamma", "eta", "r_m"]
    with pytest.raises(ValueError, match="gamma"):
        clamp_to_range({"gamma": math.nan}, COUPLING_RANGES)


# --------------------------------------------------------------------------- the engine, end to end
@pytest.fixture(scope="module")
def planar_loop():
    robot = ROBOTS["planar3"]
    return CoachingLoop.from_demonstration(robot, default_demonstration(robot))


def in_range(name):
    lo, hi = COUPLING_RANGES[name]
    # the extremes themselves (gamma = 10000 clamped to the maximum) and anything between
    return st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi))


@st.composite
def gesture_streams(draw):
    """(ticks, gesture or None) segments in the planar arm's task plane."""
    segments = []
    for _ in range(draw(st.integers(1, 8))):
        ticks = draw(st.integers(20, 600))
        if draw(st.booleans()):
            origin = np.array([draw(st.floats(-3.5, 3.5)), draw(st.floats(-3.5, 3.5))])
            angle = draw(st.floats(0.0, 2 * np.pi))
            segments.append((ticks, PointGesture(origin, np.array([np.cos(angle), np.sin(angle)]))))
        else:
            segments.append((ticks, None))
    return segments


@settings(max_examples=12, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    gamma=in_range("gamma"), eta=in_range("eta"), r_m=in_range("r_m"), beta=in_range("beta"), gestures=gesture_streams()
)
def test_coaching_with_any_parameters_in_range_stays_inside_the_limits(planar_loop, gamma, eta, r_m, beta, gestures):
    base = planar_loop
    robot, limits = base.robot, LIMITS["planar3"]
    params = replace(base.parameters, coupling=CouplingParameters(gamma=gamma, eta=eta, r_m=r_m, beta=beta))
    dmp = copy.deepcopy(base.dmp)
    loop = CoachingLoop(robot, dmp, copy.deepcopy(base.phase_source), params)
    loop.coaching = True
    w_lo, w_hi = limits.weight_bounds(dmp.goal, params.dmp)
    weight_hits = np.zeros(robot.n_joints, np.int64)
    limiter = CommandLimiter(limits)
    q0 = dmp.y.copy()
    limiter.reset(q0, dmp.y_dot)
    outputs = []
    for ticks, gesture in gestures:
        loop.set_gesture(gesture)
        for _ in range(ticks):
            state = loop.tick()
            bound_weights(dmp.weights, w_lo, w_hi, weight_hits)
            outputs.append(limiter.limit(state.q)[0].copy())
    outputs = np.array(outputs)
    assert_within(limits, q0, dmp.y_dot, outputs)
    assert np.all((w_lo[:, None] <= dmp.weights) & (dmp.weights <= w_hi[:, None]))
    cycle = loop.joint_cycle(400)
    assert np.all(cycle >= limits.lower - 1e-9) and np.all(cycle <= limits.upper + 1e-9)


def test_the_issue_parameters_clamped_to_the_ranges_stay_inside_the_limits(planar_loop):
    """gamma = eta = 10000, r_m = 100, beta = 0 (clamped), 4 s of gestures: the reported blow-up."""
    base = planar_loop
    values, _ = clamp_to_range({"gamma": 10000.0, "eta": 10000.0, "r_m": 100.0, "beta": 0.0}, COUPLING_RANGES)
    params = replace(base.parameters, coupling=CouplingParameters(**values))
    dmp = copy.deepcopy(base.dmp)
    loop = CoachingLoop(base.robot, dmp, copy.deepcopy(base.phase_source), params)
    loop.coaching = True
    limits = LIMITS["planar3"]
    w_lo, w_hi = limits.weight_bounds(dmp.goal, params.dmp)
    hits = np.zeros(3, np.int64)
    limiter = CommandLimiter(limits)
    q0 = dmp.y.copy()
    limiter.reset(q0, dmp.y_dot)
    loop.set_gesture(PointGesture(np.array([1.0, 1.0]), np.array([1.0, 0.0])))
    outputs = []
    for _ in range(2000):
        state = loop.tick()
        bound_weights(dmp.weights, w_lo, w_hi, hits)
        outputs.append(limiter.limit(state.q)[0].copy())
    outputs = np.array(outputs)
    assert_within(limits, q0, dmp.y_dot, outputs)
    assert hits.sum() > 0  # the bound did the work: without it the weights grow to 3e3
    cycle = loop.joint_cycle(400)
    assert np.all(cycle >= limits.lower - 1e-9) and np.all(cycle <= limits.upper + 1e-9)


def test_engine_parameters_carry_the_limit_parameters():
    assert EngineParameters().limits == LimitParameters()
