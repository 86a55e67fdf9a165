"""The simulated robot when commands stop (a braking stop) and when a tick has zero or several
commands (the newest valid one is followed; none: the last one on its own time)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robot_sim.braking import brake
from robot_sim.sim import RobotSimulator
from server.coaching.parameters import LimitParameters
from server.models.robots import load_robot


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class FakePayload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class FakeSample:
    def __init__(self, data: bytes):
        self.payload = FakePayload(data)


class FakeSubscriber:
    """A command subscriber's ring: what ``put`` queued, read oldest first."""

    def __init__(self):
        self.queue: list[FakeSample] = []

    def put(self, data) -> None:
        self.queue.append(FakeSample(data if isinstance(data, bytes) else data.encode()))

    def try_recv(self):
        return self.queue.pop(0) if self.queue else None


@pytest.fixture(scope="module", params=["planar3", "talos_left_arm"])
def robot(request):
    return load_robot(request.param)


def cmd(q, qd, seq=0) -> str:
    return json.dumps({"v": 1, "seq": seq, "t": 0.0, "q": list(map(float, q)), "qd": list(map(float, qd))})


def make_sim(robot):
    clock = FakeClock()
    sim = RobotSimulator(robot, "r1", None, clock=clock)
    sub = FakeSubscriber()
    sim.commands.rings = [sub]  # the fabric's ring, without the fabric
    return sim, clock, sub


def tick(sim, clock) -> dict:
    clock.t += sim.period
    now = clock()
    sim.commands.take(now)
    return json.loads(sim.step(now)[0])


def test_brake_kernel_bounds_the_deceleration_and_stops():
    q, qd = np.array([0.0, 0.0, 3.0]), np.array([2.7, -1.0, 2.7])
    lower, upper, dt, dv = np.full(3, -3.1), np.full(3, 3.1), 0.002, 0.054
    speeds = [qd]
    for _ in range(60):
        q, qd = brake(q, qd, dv, dt, lower, upper)
        speeds.append(qd)
    speeds = np.array(speeds)
    free = speeds[:, :2]  # the first two joints never reach a limit
    assert np.all(np.abs(np.diff(free, axis=0)) <= dv + 1e-9)  # bounded deceleration ...
    assert np.all(np.sign(speeds[1:]) * np.sign(speeds[:1]) >= 0)  # ... never reversing
    assert np.all(speeds[-1] == 0.0) and q[2] == 3.1  # at rest; the third joint at its limit


def test_a_robot_brakes_within_its_acceleration_bound_when_commands_stop(robot):
    sim, clock, sub = make_sim(robot)
    n = robot.n_joints
    amax = sim.tracking.vmax / LimitParameters().acceleration_time
    np.testing.assert_allclose(sim.braking.amax, amax)
    # drive every joint at half speed away from its nearer limit, then stop commanding
    q = sim.q[0].copy()
    direction = np.where(q - sim.tracking.lower > sim.tracking.upper - q, -0.5, 0.5)
    for k in range(50):
        q = q + direction * sim.tracking.vmax * sim.period
        sub.put(cmd(np.clip(q, sim.tracking.lower, sim.tracking.upper), direction * sim.tracking.vmax, seq=k))
        tick(sim, clock)
    states = [tick(sim, clock) for _ in range(200)]
    qd = np.array([s["qd"] for s in states])
    qs = np.array([s["q"] for s in states])
    acc = np.diff(qd, axis=0) / sim.period
    assert np.all(np.abs(acc) <= amax * (1 + 1e-9) + 1e-6)  # the stop keeps the bound ...
    assert np.max(np.abs(qd[:45])) > 0.4 * np.min(sim.tracking.vmax)  # ... so the robot is still moving at first
    assert sim.braking.holding[0]
    np.testing.assert_array_equal(qs[-1], qs[-20])  # at rest, holding the position it stopped at
    assert np.all(qd[-1] == 0.0)
    assert np.all(qs >= sim.tracking.lower - 1e-12) and np.all(qs <= sim.tracking.upper + 1e-12)
    # a new command resumes tracking
    target = np.clip(qs[-1] - 0.1 * direction, sim.tracking.lower, sim.tracking.upper)
    for k in range(1500):
        sub.put(cmd(target, np.zeros(n), seq=1000 + k))
        tick(sim, clock)
    np.testing.assert_allclose(sim.q[0], target, atol=1e-6)
    assert not sim.braking.holding[0]


def test_the_newest_valid_command_of_a_tick_is_followed_and_the_rest_counted(robot):
    sim, clock, sub = make_sim(robot)
    n = robot.n_joints
    a = np.clip(sim.q[0] + 0.2, sim.tracking.lower, sim.tracking.upper)
    b = np.clip(sim.q[0] - 0.2, sim.tracking.lower, sim.tracking.upper)
    for k in range(1000):  # each valid command is followed, in the same tick, by invalid ones
        sub.put(cmd(a, np.zeros(n), seq=2 * k))
        sub.put(cmd(b, np.zeros(n), seq=2 * k + 1))
        sub.put(b"{not json")
        sub.put(cmd([float("nan")] * n, np.zeros(n)))
        tick(sim, clock)
    np.testing.assert_allclose(sim.q[0], b, atol=1e-6)  # the newest valid one: b, every tick
    st = sim.stats("r1")
    assert st["accepted"] == 2000 and st["dropped_total"] == 2000
    assert st["commands_per_tick"] == {"0": 0, "1": 0, "2": 1000, "3+": 0}
    assert st["superseded"] == 1000
    figures = sim.command_figures()
    assert figures["fresh_share"] == 1.0 and figures["robots"] == {"r1": 1.0}


def test_a_tick_without_a_command_steps_on_the_commands_own_time(robot):
    """Commands every tick, but every fourth tick none and the next one two: the robot moves as
    when each tick has its own command (a ramp), not stalling and jumping."""
    sim, clock, sub = make_sim(robot)
    ref, ref_clock, ref_sub = make_sim(robot)
    n = robot.n_joints
    v = 0.2 * np.min(sim.tracking.vmax) * np.ones(n)
    q0 = sim.q[0].copy()
    missed, gaps = [], []
    for k in range(400):
        c = cmd(np.clip(q0 + v * k * sim.period, sim.tracking.lower, sim.tracking.upper), v, seq=k)
        ref_sub.put(c)
        if k % 4 == 3:
            missed.append(c)  # late: arrives with the next one
        else:
            sub.put(c)
            if missed:
                sub.put(c)  # the next tick gets two: the late one is superseded by this one
                missed.clear()
        s, r = tick(sim, clock), tick(ref, ref_clock)
        gaps.append(np.max(np.abs(np.array(s["q"]) - np.array(r["q"]))))
    assert max(gaps[50:]) < 1e-6  # extrapolating by qd over one tick is the ramp itself
    per = sim.stats("r1")["commands_per_tick"]
    assert per["0"] == 100 and per["2"] == 99
    assert sim.command_figures()["fresh_share"] == pytest.approx(0.75)


def test_until_the_brake_the_robot_follows_the_last_command_on_its_own_time(robot):
    sim, clock, sub = make_sim(robot)
    n = robot.n_joints
    q0 = sim.q[0].copy()
    v = 0.1 * np.min(sim.tracking.vmax) * np.ones(n)
    sub.put(cmd(q0, v))
    tick(sim, clock)
    ticks = int(round(sim.braking.hold_after_s / sim.period))
    for _ in range(ticks - 1):
        tick(sim, clock)
    assert not sim.braking.holding[0]
    np.testing.assert_allclose(sim.q[0], q0 + v * ticks * sim.period, atol=1e-9)
    tick(sim, clock)
    tick(sim, clock)
    assert sim.braking.holding[0]  # braking: slower than the command, never faster
    assert np.all(np.abs(sim.qd[0]) < np.abs(v))
