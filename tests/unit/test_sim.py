"""The simulated robot without the fabric: tracking, limits, input safety, hold."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.models.robots import load_robot
from robot_sim.sim import (
    DROP_REASONS,
    MAX_COMMAND_BYTES,
    CommandFence,
    CommandRejected,
    RobotSimulator,
    default_q0,
    encode_state,
    parse_command,
)
from robot_sim.tracking import track, tracking_gain
from server.wire.keys import robot_ids
from server.wire.protocol import CommandPayload, ProtocolError, RobotInfo, StatePayload, decode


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


def cmd(q, qd=None, seq=0, fence=None):
    q = list(map(float, q))
    c = {"v": 1, "seq": seq, "t": 0.0, "q": q, "qd": [0.0] * len(q) if qd is None else list(qd)}
    if fence is not None:
        c["fence"] = fence
    return json.dumps(c)


def step(sim, i=0):
    """One tick; robot ``i``'s published state, decoded."""
    return json.loads(sim.step()[i])


def run(sim, clock, steps, command=None):
    states = []
    for _ in range(steps):
        clock.t += sim.period
        if command is not None:
            sim.on_command(command)
        states.append(step(sim))
    return states


def assert_safe(sim, states):
    q = np.array([s["q"] for s in states])
    qd = np.array([s["qd"] for s in states])
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd))
    assert np.all(q >= sim.tracking.lower - 1e-12) and np.all(q <= sim.tracking.upper + 1e-12)
    assert np.all(np.abs(qd) <= sim.tracking.vmax * (1 + 1e-9))
    # Published velocity is consistent with the positions (no hidden jumps).
    dq = np.diff(q, axis=0) / sim.period
    assert np.all(np.abs(dq) <= sim.tracking.vmax * (1 + 1e-9))


def test_default_q0_is_first_demo_sample_inside_limits(robot):
    from server.models.demos import default_demonstration

    q0 = default_q0(robot)
    np.testing.assert_allclose(
        q0, np.clip(default_demonstration(robot).positions[0], robot.lower_limits, robot.upper_limits)
    )
    assert robot.within_limits(q0)


def test_far_out_of_range_commands_respect_position_and_velocity_limits(robot):
    sim, clock = make_sim(robot)
    n = robot.n_joints
    far = np.where(np.arange(n) % 2 == 0, 1e5, -1e5)
    states = run(sim, clock, 3000, cmd(far, qd=np.sign(far) * 1e5))
    assert_safe(sim, states)
    # It ends at the (clamped) target: the limits themselves.
    np.testing.assert_allclose(states[-1]["q"], np.clip(far, sim.tracking.lower, sim.tracking.upper), atol=1e-6)
    # And going back the other way at full speed, still within velocity limits.
    states = run(sim, clock, 3000, cmd(-far, qd=-np.sign(far) * 1e5))
    np.testing.assert_allclose(states[-1]["q"], np.clip(-far, sim.tracking.lower, sim.tracking.upper), atol=1e-6)
    # Inconsistent feed-forward (pushing the other way) still cannot leave the limits.
    states = run(sim, clock, 1000, cmd(far, qd=-np.sign(far) * 1e5))
    assert_safe(sim, states)
    assert_safe(sim, states)


def test_tracks_a_moving_command(robot):
    sim, clock = make_sim(robot)
    q0 = sim.q[0].copy()
    w = 2 * np.pi * 0.5
    amp = 0.2
    errs = []
    for k in range(2000):
        clock.t += sim.period
        t = k * sim.period
        sim.on_command(cmd(q0 + amp * np.sin(w * t), qd=amp * w * np.cos(w * t) * np.ones(robot.n_joints)))
        s = step(sim)
        errs.append(np.max(np.abs(np.array(s["q"]) - (q0 + amp * np.sin(w * t)))))
    assert max(errs[500:]) < 0.01  # feed-forward + kp: tight tracking once settled


BAD_PAYLOADS = [
    (b"not json", "schema"),
    (b"", "size"),
    (b"[1, 2, 3]", "schema"),
    (b"null", "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [NaN, 0, 0], "qd": [0, 0, 0]}', "non_finite"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [Infinity, 0, 0], "qd": [0, 0, 0]}', "non_finite"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [-Infinity, 0, 0]}', "non_finite"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [1e400, 0, 0], "qd": [0, 0, 0]}', "non_finite"),
    (b'{"v": 1, "seq": 0, "t": 1e400, "q": [0, 0, 0], "qd": [0, 0, 0]}', "non_finite"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [2e6, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0], "qd": [0, 0]}', "n_joints"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0, 0, 0], "qd": [0, 0, 0, 0]}', "n_joints"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [0, 0]}', "n_joints"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": ["a", 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": ["1", "2", "3"], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [[0], [0], [0]], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [1' + b"0" * 400 + b', 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": {"a": 1}, "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": null, "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": 0, "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 0, "t": -1, "q": [0, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 2, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": true, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": -1, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "seq": 1.5, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b'{"v": 1, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}', "schema"),
    (b"\xff\xfe\x00garbage", "schema"),
    (b"[" * 10_000, "schema"),
    (b"[" * 100_000, "size"),
    (b'{"v": 1, "seq": 0, "t": 0, "q": [' + b"0," * 20_000 + b"0]}", "size"),
    (b" " * (MAX_COMMAND_BYTES + 1), "size"),
]


@pytest.mark.parametrize("payload, reason", BAD_PAYLOADS, ids=range(len(BAD_PAYLOADS)))
def test_bad_commands_are_dropped_and_counted_per_reason(payload, reason):
    robot = load_robot("planar3")
    sim, clock = make_sim(robot)
    q_before = sim.q[0].copy()
    assert sim.on_command(payload) is False
    st = sim.stats("r1")
    assert st["dropped_total"] == 1 and st["accepted"] == 0
    assert st["dropped"][reason] == 1, st["dropped"]
    states = run(sim, clock, 50)
    assert_safe(sim, states)
    np.testing.assert_allclose(states[-1]["q"], q_before)  # nothing moved it


def test_the_schema_rejects_what_parse_command_rejects():
    # parse_command is a fast path of the CommandPayload schema, a little stricter: it does not
    # coerce strings or booleans to numbers. Every other payload above the schema refuses too.
    stricter = {
        b'{"v": 1, "seq": 0, "t": 0, "q": ["1", "2", "3"], "qd": [0, 0, 0]}',
        b'{"v": true, "seq": 0, "t": 0, "q": [0, 0, 0], "qd": [0, 0, 0]}',
    }
    for payload, reason in BAD_PAYLOADS:
        if reason == "n_joints" or (reason == "size" and payload) or payload in stricter:
            continue  # the joint count is the robot's rule; the size cap is the sim's own
        with pytest.raises(ProtocolError):
            decode(CommandPayload, payload)
    good = cmd([0.1, -0.2, 0.3], qd=[1.0, 2.0, -3.0], seq=7)
    q, qd, seq, fence = parse_command(good, 3)
    ref = decode(CommandPayload, good)
    assert q == ref.q and qd == ref.qd and seq == ref.seq == 7 and fence == ref.fence == 0
    assert parse_command(cmd([0.0] * 3, fence=4), 3)[3] == 4
    for bad_fence in (-1, 1.5, "2", True, None, 2**63):
        with pytest.raises(CommandRejected) as err:
            parse_command(json.dumps({**json.loads(good), "fence": bad_fence}), 3)
        assert err.value.reason == "schema", bad_fence
    with pytest.raises(CommandRejected) as err:
        parse_command(good, 4)
    assert err.value.reason == "n_joints"
    assert set(DROP_REASONS) == set(RobotSimulator(robot_ids=["a"], robot=load_robot("planar3")).stats("a")["dropped"])


def test_bad_commands_between_good_ones_do_not_disturb(robot):
    sim, clock = make_sim(robot)
    n = robot.n_joints
    target = np.clip(sim.q[0] + 0.3, sim.tracking.lower, sim.tracking.upper)
    good = cmd(target)
    bad = [b"{", cmd([float("nan")] * n), cmd([float("inf")] * n), cmd([0.0] * (n + 1)), None, b"x" * 10**6]
    states = []
    for k in range(1500):
        clock.t += sim.period
        sim.on_command(good)
        sim.on_command(bad[k % len(bad)])
        states.append(step(sim))
    assert_safe(sim, states)
    np.testing.assert_allclose(states[-1]["q"], target, atol=1e-6)
    st = sim.stats("r1")
    assert st["accepted"] == 1500 and st["dropped_total"] == 1500


def test_holds_position_when_commands_stop(robot):
    sim, clock = make_sim(robot)
    n = robot.n_joints
    # Command a motion towards a far target (velocity-saturated), then stop commanding.
    target = np.clip(sim.q[0] + 2.0, sim.tracking.lower, sim.tracking.upper)
    run(sim, clock, 20, cmd(target, qd=np.zeros(n)))
    assert not sim.braking.holding[0]
    moving_q = sim.q[0].copy()
    states = run(sim, clock, int(0.1 / sim.period) + 1)  # within the hold timeout it still moves
    assert sim.braking.holding[0]
    held = np.array(states[-1]["q"])
    assert not np.allclose(held, moving_q)
    later = run(sim, clock, 500)
    q_later = np.array([s["q"] for s in later])
    # Holding: a braking stop of at most v_max / a_max (0.1 s), then no motion at all
    # (the brake itself: tests/unit/test_braking.py).
    stopped = int(np.ceil(np.max(sim.tracking.vmax / sim.braking.amax) / sim.period)) + 1
    np.testing.assert_allclose(q_later[-1], q_later[stopped], atol=1e-12)
    assert np.allclose(later[-1]["qd"], 0.0)
    assert_safe(sim, states + later)
    # A new command resumes tracking.
    run(sim, clock, 2000, cmd(target))
    np.testing.assert_allclose(sim.q[0], target, atol=1e-6)


def test_state_and_info_match_the_protocol(robot):
    sim, clock = make_sim(robot)
    clock.t += sim.period
    state = StatePayload.model_validate_json(sim.step()[0])
    assert len(state.q) == robot.n_joints
    np.testing.assert_allclose(state.x, robot.ee_position(np.array(state.q)))
    info = RobotInfo.model_validate_json(sim.fabric.info_bytes[0])
    assert info.model == robot.name and info.n_joints == robot.n_joints
    assert load_robot(info.model).n_joints == robot.n_joints


def test_q0_override_is_clamped_and_checked():
    robot = load_robot("planar3")
    sim, _ = make_sim(robot, q0=[10.0, 0.0, -10.0])
    np.testing.assert_allclose(sim.q[0], [np.pi, 0.0, -np.pi])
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
    assert sim.tracking.kp * sim.period > 2
    for offset in (0.3, -1.5):  # one step inside the speed limit, one saturated
        target = np.clip(sim.q[0] + offset, sim.tracking.lower, sim.tracking.upper)
        e0 = target - sim.q[0]
        states = run(sim, clock, 60, cmd(target))
        assert_safe(sim, states)
        err = target - np.array([s["q"] for s in states])
        assert np.all(err * e0 >= -1e-12), "overshoot"  # never past the target
        assert np.all(np.diff(np.abs(err), axis=0) <= 1e-12), "not monotonic"
        np.testing.assert_allclose(states[-1]["q"], target, atol=1e-9)


def test_tracking_step_is_the_exact_first_order_decay():
    lo, hi, v = np.array([-10.0]), np.array([10.0]), np.array([100.0])
    for dt in (0.002, 0.05, 0.2, 1.0):
        q, _ = track(np.array([0.0]), np.array([1.0]), np.array([0.0]), dt, 50.0, lo, hi, v)
        assert 1.0 - q[0] == pytest.approx(np.exp(-50.0 * dt), rel=1e-9, abs=1e-15)
        assert 0 < tracking_gain(50.0, dt) * dt <= 1  # never past the target in one period
    assert tracking_gain(50.0, 1e-4) == pytest.approx(50.0, rel=1e-2)  # ~kp at high rates


def test_info_queries_are_polled_every_few_ticks_spread_over_the_robots():
    robot = load_robot("planar3")
    sim = RobotSimulator(robot, ["a", "b", "c"], None, rate=500.0)
    polls = []

    class Queryable:
        def __init__(self, i):
            self.i = i

        def try_recv(self):
            polls.append((ticks[0], self.i))
            return None

    sim.fabric.queryables = [Queryable(i) for i in range(3)]
    ticks = [0]
    tick = sim._tick

    def counted_tick(k, deadline):
        tick(k, deadline)
        ticks[0] += 1
        if ticks[0] == 100:
            sim.stop()

    sim.loop.step = counted_tick
    sim.run()
    assert ticks[0] == 100
    # every robot every 25th tick at 500 Hz (every 50 ms), each at its own tick
    for i in range(3):
        assert [t for t, j in polls if j == i] == [i, 25 + i, 50 + i, 75 + i]


def test_kp_and_rate_are_checked():
    robot = load_robot("planar3")
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="kp"):
            make_sim(robot, kp=bad)
    for bad in (0.5, 2001.0, float("nan")):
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


def test_robot_ids_of_a_process():
    assert robot_ids("planar3", 1) == ["planar3"]
    assert robot_ids("p", 3) == ["p-1", "p-2", "p-3"]
    assert len(robot_ids("p", 100)) == 100
    for bad in (0, 101, -1):
        with pytest.raises(ValueError, match=r"count must be within \[1, 100\]"):
            robot_ids("p", bad)
    with pytest.raises(ValueError, match="invalid robot id"):
        robot_ids("bad/id", 2)
    with pytest.raises(ValueError, match="too long"):
        robot_ids("a" * 63, 12)  # "aaa...-12" has 66 characters
    assert robot_ids("a" * 64, 1) == ["a" * 64]
    with pytest.raises(ValueError, match="distinct"):
        RobotSimulator(load_robot("planar3"), ["a", "a"])


def test_a_batch_steps_each_robot_exactly_as_a_robot_alone(robot):
    """Three robots in one process: each follows its own commands, as three single sims would."""
    ids = ["b-1", "b-2", "b-3"]
    clock = FakeClock()
    batch = RobotSimulator(robot, ids, None, clock=clock)
    alone = [RobotSimulator(robot, rid, None, clock=clock) for rid in ids]
    n = robot.n_joints
    rng = np.random.default_rng(3)
    targets = [np.clip(batch.q[0] + rng.uniform(-1, 1, n), batch.tracking.lower, batch.tracking.upper) for _ in ids]
    for k in range(400):
        clock.t += batch.period
        for i, target in enumerate(targets):
            if i == 1 and k >= 100:
                continue  # robot 2 stops being commanded: it alone goes into hold
            c = cmd(target, qd=0.1 * np.ones(n), seq=k)
            batch.on_command(c, i)
            alone[i].on_command(c)
        if k % 7 == 0:
            batch.on_command(b"{bad", 2)
            alone[2].on_command(b"{bad")
        got = batch.step()
        for i in range(3):
            assert got[i] == alone[i].step()[0]
    assert batch.braking.holding.tolist() == [False, True, False]
    states = [StatePayload.model_validate_json(p) for p in batch.step()]
    assert [s.seq for s in states] == [401] * 3
    assert not np.allclose(states[0].q, states[2].q)  # different commands, different robots
    assert batch.stats("b-3")["dropped"]["schema"] == 58 and batch.stats("b-1")["dropped_total"] == 0
    assert [batch.stats(r)["accepted"] for r in ids] == [400, 100, 400]
    infos = [RobotInfo.model_validate_json(b) for b in batch.fabric.info_bytes]
    assert [i.robot_id for i in infos] == ids


def test_encoded_states_are_the_protocol_and_exact():
    q, qd, x = [0.1, -2.5e-17, 3.0], [1e5, -0.0, 7.0], [1 / 3, 2.0, -1.0]
    raw = encode_state(12, 0.25, q, qd, x)
    state = StatePayload.model_validate_json(raw)
    assert state.seq == 12 and state.t == 0.25
    assert state.q == q and state.qd == qd and state.x[1:] == x[1:]  # short values exactly
    assert state.x[0] == pytest.approx(1 / 3, rel=1e-12, abs=0)  # 12 significant digits
    rng = np.random.default_rng(0)
    for _ in range(200):
        v = rng.normal(0, 10.0 ** rng.integers(-8, 6), 17).tolist()
        back = json.loads(encode_state(1, 1e6 + 0.123456789, v[:7], v[7:14], v[14:]))
        np.testing.assert_allclose(back["q"] + back["qd"] + back["x"], v, rtol=5e-12, atol=0)
        assert back["t"] == 1e6 + 0.123456789  # the time stamp is exact


def test_a_command_of_an_older_fence_is_dropped_and_the_newer_owner_followed(robot):
    """The robot's half of session ownership (docs/fleet.md): once a command of fence 2 (the
    service that took the session over) was taken, commands of fence 1 (the stale owner) and of
    none (0) are dropped as ``fence``, and the robot goes on following the fence-2 commands."""
    sim, clock = make_sim(robot)
    n = robot.n_joints
    new_owner = np.clip(sim.q[0] + 0.2, sim.tracking.lower, sim.tracking.upper)
    stale_owner = np.clip(sim.q[0] - 0.2, sim.tracking.lower, sim.tracking.upper)
    assert sim.on_command(cmd(stale_owner, fence=1))
    assert sim.on_command(cmd(new_owner, seq=1, fence=2))
    assert not sim.on_command(cmd(stale_owner, seq=2, fence=1))
    assert not sim.on_command(cmd(stale_owner, seq=3))
    stats = sim.stats("r1")
    assert stats["dropped"]["fence"] == 2 and stats["fence"] == 2
    states = run(sim, clock, 1500, cmd(new_owner, seq=5, fence=2))
    np.testing.assert_allclose(states[-1]["q"], new_owner, atol=1e-3)
    assert sim.on_command(cmd(new_owner, seq=4, fence=3))  # a later owner again
    assert sim.stats("r1")["fence"] == 3 and n == len(states[-1]["q"])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=6), max_size=40))
def test_command_fence_invariant(fences):
    """``CommandFence``: an admitted fence is never below one admitted before it, and every
    fence at least the highest so far is admitted."""
    fence, highest = CommandFence(), 0
    for f in fences:
        admitted = fence.admit(f)
        assert admitted == (f >= highest)
        highest = max(highest, f) if admitted else highest
        assert fence.highest == highest
