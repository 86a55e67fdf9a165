"""The simulated robot without the fabric: tracking, limits, input safety, hold."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robot_sim.robots import load_robot
from robot_sim.sim import MAX_COMMAND_BYTES, RobotSimulator, default_q0, track
from server.wire.protocol import RobotInfo, StatePayload


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture(scope="module", params=["planar3", "talos_left_arm"])
def robot(request):
    return load_robot(request.param)


def make_sim(robot, **kw):
    clock = FakeClock()
    sim = RobotSimulator(robot, "r1", None, clock=clock, **kw)
    return sim, clock


def cmd(q, qd=None, seq=0):
    q = list(map(float, q))
    return json.dumps({"v": 1, "seq": seq, "t": 0.0, "q": q, "qd": [0.0] * len(q) if qd is None else list(qd)})


def run(sim, clock, steps, command=None):
    states = []
    for _ in range(steps):
        clock.t += sim.period
        if command is not None:
            sim.on_command(command)
        states.append(sim.step())
    return states


def assert_safe(sim, states):
    q = np.array([s["q"] for s in states])
    qd = np.array([s["qd"] for s in states])
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd))
    assert np.all(q >= sim.lower - 1e-12) and np.all(q <= sim.upper + 1e-12)
    assert np.all(np.abs(qd) <= sim.vmax * (1 + 1e-9))
    # Published velocity is consistent with the positions (no hidden jumps).
    dq = np.diff(q, axis=0) / sim.period
    assert np.all(np.abs(dq) <= sim.vmax * (1 + 1e-9))


def test_default_q0_is_first_demo_sample_inside_limits(robot):
    from robot_sim.demos import default_demonstration

    q0 = default_q0(robot)
    np.testing.assert_allclose(q0, np.clip(default_demonstration(robot).positions[0],
                                           robot.lower_limits, robot.upper_limits))
    assert robot.within_limits(q0)


def test_far_out_of_range_commands_respect_position_and_velocity_limits(robot):
    sim, clock = make_sim(robot)
    n = robot.n_joints
    far = np.where(np.arange(n) % 2 == 0, 1e5, -1e5)
    states = run(sim, clock, 3000, cmd(far, qd=np.sign(far) * 1e5))
    assert_safe(sim, states)
    # It ends at the (clamped) target: the limits themselves.
    np.testing.assert_allclose(states[-1]["q"], np.clip(far, sim.lower, sim.upper), atol=1e-6)
    # And going back the other way at full speed, still within velocity limits.
    states = run(sim, clock, 3000, cmd(-far, qd=-np.sign(far) * 1e5))
    np.testing.assert_allclose(states[-1]["q"], np.clip(-far, sim.lower, sim.upper), atol=1e-6)
    # Inconsistent feed-forward (pushing the other way) still cannot leave the limits.
    states = run(sim, clock, 1000, cmd(far, qd=-np.sign(far) * 1e5))
    assert_safe(sim, states)
    assert_safe(sim, states)


def test_tracks_a_moving_command(robot):
    sim, clock = make_sim(robot)
    q0 = sim.q.copy()
    w = 2 * np.pi * 0.5
    amp = 0.2
    errs = []
    for k in range(2000):
        clock.t += sim.period
        t = k * sim.period
        sim.on_command(cmd(q0 + amp * np.sin(w * t), qd=amp * w * np.cos(w * t) * np.ones(robot.n_joints)))
        s = sim.step()
        errs.append(np.max(np.abs(np.array(s["q"]) - (q0 + amp * np.sin(w * t)))))
    assert max(errs[500:]) < 0.01  # feed-forward + kp: tight tracking once settled


BAD_PAYLOADS = [
    b"not json",
    b"",
    b"[1, 2, 3]",
    b"null",
    b'{"v": 1, "seq": 0, "t": 0, "q": [NaN, 0, 0], "qd": [0, 0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": [Infinity, 0, 0], "qd": [0, 0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [-Infinity, 0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": [1e400, 0, 0], "qd": [0, 0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0], "qd": [0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0, 0, 0], "qd": [0, 0, 0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": ["a", 0, 0], "qd": [0, 0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": {"a": 1}, "qd": [0, 0, 0]}',
    b'{"v": 1, "seq": 0, "t": 0, "q": null, "qd": [0, 0, 0]}',
    b'{"v": 2, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}',
    b'{"v": 1, "seq": -1, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}',
    b"\xff\xfe\x00garbage",
    b"[" * 100_000,
    b'{"v": 1, "seq": 0, "t": 0, "q": [' + b"0," * 20_000 + b"0]}",
    b" " * (MAX_COMMAND_BYTES + 1),
]


@pytest.mark.parametrize("payload", BAD_PAYLOADS, ids=range(len(BAD_PAYLOADS)))
def test_bad_commands_are_dropped_and_counted(payload):
    robot = load_robot("planar3")
    sim, clock = make_sim(robot)
    q_before = sim.q.copy()
    assert sim.on_command(payload) is False
    st = sim.stats()
    assert st["dropped_total"] == 1 and st["accepted"] == 0
    states = run(sim, clock, 50)
    assert_safe(sim, states)
    np.testing.assert_allclose(states[-1]["q"], q_before)  # nothing moved it


def test_bad_commands_between_good_ones_do_not_disturb(robot):
    sim, clock = make_sim(robot)
    n = robot.n_joints
    target = np.clip(sim.q + 0.3, sim.lower, sim.upper)
    good = cmd(target)
    bad = [b"{", cmd([float("nan")] * n), cmd([float("inf")] * n), cmd([0.0] * (n + 1)), None, b"x" * 10**6]
    states = []
    for k in range(1500):
        clock.t += sim.period
        sim.on_command(good)
        sim.on_command(bad[k % len(bad)])
        states.append(sim.step())
    assert_safe(sim, states)
    np.testing.assert_allclose(states[-1]["q"], target, atol=1e-6)
    st = sim.stats()
    assert st["accepted"] == 1500 and st["dropped_total"] == 1500


def test_holds_position_when_commands_stop(robot):
    sim, clock = make_sim(robot)
    n = robot.n_joints
    # Command a motion towards a far target (velocity-saturated), then stop commanding.
    target = np.clip(sim.q + 2.0, sim.lower, sim.upper)
    run(sim, clock, 20, cmd(target, qd=np.zeros(n)))
    assert not sim.holding
    moving_q = sim.q.copy()
    states = run(sim, clock, int(0.1 / sim.period) + 1)  # within the hold timeout it still moves
    assert sim.holding
    held = np.array(states[-1]["q"])
    assert not np.allclose(held, moving_q)
    later = run(sim, clock, 500)
    q_later = np.array([s["q"] for s in later])
    # Holding: at most a few ticks of deceleration-free stop, then no motion at all.
    np.testing.assert_allclose(q_later[-1], q_later[1], atol=1e-12)
    assert np.allclose(later[-1]["qd"], 0.0)
    assert_safe(sim, states + later)
    # A new command resumes tracking.
    run(sim, clock, 2000, cmd(target))
    np.testing.assert_allclose(sim.q, target, atol=1e-6)


def test_state_and_info_match_the_protocol(robot):
    sim, clock = make_sim(robot)
    clock.t += sim.period
    state = StatePayload.model_validate(sim.step())
    assert len(state.q) == robot.n_joints
    np.testing.assert_allclose(state.x, robot.ee_position(np.array(state.q)))
    info = RobotInfo.model_validate_json(sim._info_bytes)
    assert info.model == robot.name and info.n_joints == robot.n_joints
    assert load_robot(info.model).n_joints == robot.n_joints


def test_q0_override_is_clamped_and_checked():
    robot = load_robot("planar3")
    sim, _ = make_sim(robot, q0=[10.0, 0.0, -10.0])
    np.testing.assert_allclose(sim.q, [np.pi, 0.0, -np.pi])
    with pytest.raises(ValueError):
        make_sim(robot, q0=[0.0, 0.0])
    with pytest.raises(ValueError):
        make_sim(robot, q0=[0.0, float("nan"), 0.0])


def test_track_is_pure_and_saturates():
    lo, hi, v = np.array([-1.0]), np.array([1.0]), np.array([2.0])
    q, qd = track(np.array([0.0]), np.array([1e9]), np.array([0.0]), 0.002, 50.0, lo, hi, v)
    assert qd[0] == pytest.approx(2.0) and q[0] == pytest.approx(0.004)
    q, qd = track(np.array([0.999]), np.array([5.0]), np.array([0.0]), 0.002, 50.0, lo, hi, v)
    assert q[0] == 1.0 and qd[0] == pytest.approx(0.5)


@pytest.mark.parametrize("rate", [5.0, 20.0])
def test_low_rates_converge_monotonically_without_overshoot(robot, rate):
    # kp * dt = 10 and 2.5: an Euler step of the error (1 - kp dt < -1) would oscillate.
    sim, clock = make_sim(robot, rate=rate)
    assert sim.kp * sim.period > 2
    for offset in (0.3, -1.5):  # one step inside the speed limit, one saturated
        target = np.clip(sim.q + offset, sim.lower, sim.upper)
        e0 = target - sim.q
        states = run(sim, clock, 60, cmd(target))
        assert_safe(sim, states)
        err = target - np.array([s["q"] for s in states])
        assert np.all(err * e0 >= -1e-12), "overshoot"  # never past the target
        assert np.all(np.diff(np.abs(err), axis=0) <= 1e-12), "not monotonic"
        np.testing.assert_allclose(states[-1]["q"], target, atol=1e-9)


def test_tracking_step_is_the_exact_first_order_decay():
    from robot_sim.sim import tracking_gain

    lo, hi, v = np.array([-10.0]), np.array([10.0]), np.array([100.0])
    for dt in (0.002, 0.05, 0.2, 1.0):
        q, _ = track(np.array([0.0]), np.array([1.0]), np.array([0.0]), dt, 50.0, lo, hi, v)
        assert 1.0 - q[0] == pytest.approx(np.exp(-50.0 * dt), rel=1e-9, abs=1e-15)
        assert 0 < tracking_gain(50.0, dt) * dt <= 1  # never past the target in one period
    assert tracking_gain(50.0, 1e-4) == pytest.approx(50.0, rel=1e-2)  # ~kp at high rates


def test_info_queries_are_polled_every_few_ticks():
    robot = load_robot("planar3")
    sim = RobotSimulator(robot, "r1", None, rate=500.0)

    class Queryable:
        polls = 0

        def try_recv(self):
            Queryable.polls += 1
            return None

    sim._queryable = Queryable()
    ticks = []
    step = sim.step

    def counted_step(now=None):
        ticks.append(1)
        if len(ticks) == 100:
            sim.stop()
        return step(now)

    sim.step = counted_step
    sim.run()
    assert len(ticks) == 100
    assert Queryable.polls == 4  # ticks 0, 25, 50, 75 at 500 Hz (every 50 ms)


def test_kp_and_rate_are_checked():
    robot = load_robot("planar3")
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="kp"):
            make_sim(robot, kp=bad)
    for bad in (0.5, 10_001.0, float("nan")):
        with pytest.raises(ValueError, match="rate"):
            make_sim(robot, rate=bad)


def test_robot_neutral_and_unchecked_ee_position(robot):
    import pinocchio as pin

    q = robot.neutral()
    np.testing.assert_array_equal(q, np.clip(pin.neutral(robot.model), robot.lower_limits, robot.upper_limits))
    assert robot.within_limits(q)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(np.maximum(robot.lower_limits, -3), np.minimum(robot.upper_limits, 3))
        x = robot.ee_position_unchecked(q)
        np.testing.assert_allclose(x, robot.ee_position(q), atol=1e-15)
        x_before = x.copy()
        robot.ee_position_unchecked(q + 0.1)
        np.testing.assert_array_equal(x, x_before)  # a fresh array, not a view into data
