"""The service's scheduler (server/service/scheduler.py): one thread steps every session.

Real parts: an in-process zenoh router on a loopback port, a client session, Pinocchio
models and the SQLite store; the scheduler's clock is a fake one, and ticks are driven by hand.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh

from server.service.robot_link import RobotChannel
from server.service.scheduler import Scheduler
from server.service.session import Session, hash_token
from server.store import SessionRow, Store
from server.wire import keys
from server.wire.fabric import open_router, open_session
from tests.support.stack import free_port

DT = 0.002


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


@pytest.fixture(scope="module")
def fabric():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    z = open_session(endpoint)
    yield z
    z.close()
    router.close()


@pytest.fixture
def world(fabric, tmp_path):
    """A scheduler with sessions for two planar3 robots and one talos_left_arm."""
    clock = FakeClock()
    scheduler = Scheduler(DT, clock=clock)
    store = Store(tmp_path)
    sessions, subs = [], {}
    for i, model in enumerate(("planar3", "planar3", "talos_left_arm")):
        rid = f"unit-{model}-{i}-{time.monotonic_ns()}"
        row = SessionRow(
            id=f"s-{i}",
            robot_id=rid,
            model=model,
            params={},
            token_hash=hash_token("t"),
            created_at=0.0,
            updated_at=0.0,
            coached_weights=[],
            pattern="coached",
            behaviour_id=None,
            calibration=None,
        )
        link = RobotChannel.declare(fabric, rid)  # as the host does, before the session is built
        s = Session(row, [], store, scheduler.lock, control_period=DT, gesture_timeout=0.2, link=link)
        subs[rid] = fabric.declare_subscriber(keys.robot_command(rid), zenoh.handlers.FifoChannel(100000))
        scheduler.add(s.runtime)
        sessions.append(s)
    yield clock, scheduler, sessions, subs, fabric
    for s in sessions:
        scheduler.remove(s.runtime)
        s.runtime.link.close()
    for sub in subs.values():
        sub.undeclare()
    store.close()


def _publish_state(z, s, q, seq=1):
    z.put(
        keys.robot_state(s.robot_id),
        json.dumps({"v": 1, "seq": seq, "t": 0.0, "q": list(q), "qd": [0.0] * len(q), "x": [0.0, 0.0, 0.0]}),
    )


def _wait_state_taken(s, clock, scheduler, after: int = 0):
    """Tick until the scheduler took a robot state beyond the first ``after`` (zenoh delivers
    asynchronously)."""
    for _ in range(2000):
        if s.runtime.feed.count > after:
            return
        clock.t += DT
        scheduler.tick(0, clock.t)
        time.sleep(0.001)  # let zenoh deliver; the loop exits on the event, not on time
    raise AssertionError("the robot's state never reached the session")


def _commands(sub, n, timeout=10.0):
    out = []
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.001)
            continue
        out.append(json.loads(sample.payload.to_bytes()))
    assert len(out) == n, f"{len(out)} of {n} commands arrived"
    return out


def test_one_tick_commands_every_session_and_starts_at_the_robot_state(world):
    clock, scheduler, sessions, subs, z = world
    assert len(scheduler.groups) == 2  # planar3 batched together, talos apart
    starts = []
    for s in sessions:
        q0 = np.array(s.loop.dmp.y) + 0.01
        starts.append(q0)
        s.runtime.robot_alive_at_start(True)
        _publish_state(z, s, q0)
    for s in sessions:
        _wait_state_taken(s, clock, scheduler)
    for _ in range(50):
        clock.t += DT
        scheduler.tick(0, clock.t)
    for s, q0 in zip(sessions, starts):
        cmds = _commands(subs[s.robot_id], 50)
        assert np.allclose(cmds[0]["q"], np.clip(q0, s.limits.hard_lower, s.limits.hard_upper))
        assert [c["seq"] for c in cmds] == list(range(1, 51))
        assert s.runtime.feed.commanding


def test_late_ticks_are_counted_per_session(world):
    clock, scheduler, sessions, subs, z = world
    for s in sessions:
        _publish_state(z, s, s.loop.dmp.y)
    for s in sessions:
        _wait_state_taken(s, clock, scheduler)
    before = [s.runtime.late_ticks for s in sessions]
    deadline = clock.t
    clock.t = deadline + 3 * DT  # the tick finishes after the next deadline
    scheduler.tick(0, deadline)
    assert [s.runtime.late_ticks for s in sessions] == [b + 1 for b in before]


def test_a_session_whose_tick_fails_is_counted_and_the_others_still_command(world, monkeypatch):
    clock, scheduler, sessions, subs, z = world
    for s in sessions:
        _publish_state(z, s, s.loop.dmp.y)
    for s in sessions:
        _wait_state_taken(s, clock, scheduler)
    for _ in range(2):  # every session is commanding
        clock.t += DT
        scheduler.tick(0, clock.t)
    broken, planar_twin = sessions[0], sessions[1]
    group, row = broken.runtime.limiter_row
    phase = group.batch.dmp.phase[row]

    def fail(*args):
        raise RuntimeError("prepare failed")

    monkeypatch.setattr(broken.runtime, "prepare", fail)
    seq = [s.runtime.commands.seq for s in sessions]
    for _ in range(5):
        clock.t += DT
        scheduler.tick(0, clock.t)
    assert broken.runtime.counters["tick_errors"] == 5
    assert [s.runtime.commands.seq - n for s, n in zip(sessions, seq)] == [0, 5, 5]
    assert group.batch.dmp.phase[row] == phase  # its row did not step, its twin's did
    assert group.batch.dmp.phase[planar_twin.runtime.limiter_row[1]] != phase


def test_no_weights_drive_a_command_out_of_the_limits(world):
    clock, scheduler, sessions, subs, z = world
    for s in sessions:
        _publish_state(z, s, s.loop.dmp.y)
    for s in sessions:
        _wait_state_taken(s, clock, scheduler)
    for s in sessions:
        with scheduler.lock:
            s.loop.weights = np.full_like(s.loop.weights, 3e3)  # what the parameters learned
    n = 600
    for _ in range(n):
        clock.t += DT
        scheduler.tick(0, clock.t)
    for s in sessions:
        lm = s.limits
        cmds = _commands(subs[s.robot_id], n, timeout=20.0)[-n:]
        q = np.array([c["q"] for c in cmds])
        assert np.all(q >= lm.lower - 1e-9) and np.all(q <= lm.upper + 1e-9)
        v = np.diff(q, axis=0) / DT
        assert np.all(np.abs(v) <= lm.velocity * (1 + 1e-6) + 1e-9)
        hits = s.runtime.limiter_hits()
        assert sum(hits["weight"]) > 0  # the bound clipped the weights, counted per joint
        assert np.all(s.loop.weights <= s.runtime.weight_bounds[1][:, None] + 1e-12)


def test_recordings_are_encoded_by_the_scheduler_in_the_slack_of_its_ticks(world, tmp_path):
    from server.recording.recorder import SessionRecorder

    clock, scheduler, sessions, subs, z = world
    s = sessions[0]
    rec = SessionRecorder(
        tmp_path / "rec", s.id, robot={"robot_id": s.robot_id, "model": "planar3"}, encode_in_writer=False
    )
    try:
        s.runtime.recorder = rec
        s.runtime.robot_alive_at_start(True)
        _publish_state(z, s, np.array(s.loop.dmp.y))
        _wait_state_taken(s, clock, scheduler)
        # a tick that began a period late has no slack: what it queued waits
        encoded = rec.stats()["messages"]
        assert len(rec._queue) == 0
        scheduler.tick(0, clock.t - DT)
        assert rec.stats()["messages"] == encoded and len(rec._queue) > 0
        for _ in range(20):  # ticks on time: the fake clock never reaches the next deadline
            clock.t += DT
            scheduler.tick(0, clock.t)
        stats = rec.stats()
        assert len(rec._queue) == 0 and stats["messages"] >= encoded + 21  # 21 commands, states, telemetry
        assert scheduler.stats()["stage_us_per_session_tick"]["record"] >= 0.0
    finally:
        s.runtime.recorder = None
        rec.close()


@pytest.mark.parametrize("lease_ms, holds_s, stale_s", [(None, 0.15, 0.25), (600, 0.5, 0.65)])
def test_a_gesture_holds_for_its_lease_then_goes_stale(world, lease_ms, holds_s, stale_s):
    from server.wire.protocol import PointGesture

    clock, scheduler, sessions, _, _ = world
    rt = sessions[0].runtime
    rt.submit_gestures([PointGesture(o=[1.8, -0.6], d=[0.0, 1.0], lease_ms=lease_ms)], "rest")
    received = rt.gestures.queue[-1].received
    stale = rt.counters["gestures_stale"]
    for at, active in ((0.001, True), (holds_s, True), (stale_s, False)):
        clock.t = received + at
        scheduler.tick()
        assert rt.gestures.active is active, f"{at * 1e3:.0f} ms after a gesture with lease_ms={lease_ms}"
    assert rt.counters["gestures_stale"] == stale + 1


def _commanding_with_calls(world) -> list:
    """Every session commanding; returns the log of when each takes its robot's states and when
    its tick's output is published, ``(session_id, "states" | "publish")``."""
    clock, scheduler, sessions, _, z = world
    for s in sessions:
        _publish_state(z, s, s.loop.dmp.y)
    for s in sessions:
        _wait_state_taken(s, clock, scheduler)
    log = []
    for s in sessions:
        rt = s.runtime
        take, publish = rt.take_states, rt.publish
        rt.take_states = lambda rt=rt, take=take: (log.append((rt.session_id, "states")), take())[1]
        rt.publish = lambda c, t, rt=rt, publish=publish: (log.append((rt.session_id, "publish")), publish(c, t))[1]
    return log


def test_a_commanding_session_takes_its_robot_states_after_its_command_is_out(world):
    clock, scheduler, sessions, subs, z = world
    log = _commanding_with_calls(world)
    waiting = sessions[2].runtime
    waiting.robot_alive(False)
    waiting.robot_alive(True)  # back: waits for a state to start commanding again
    clock.t += DT
    scheduler.tick(0, clock.t)
    for s in sessions[:2]:
        assert s.runtime.feed.commanding
        mine = [what for sid, what in log if sid == s.id]
        assert mine == ["publish", "states"], mine
    mine = [what for sid, what in log if sid == waiting.session_id]
    assert mine[0] == "states", mine  # it needs one to start: taken before its (idle) tick
    # a state that arrives while commanding is taken (after the next command), still counted
    s = sessions[0]
    count = s.runtime.feed.count
    _publish_state(z, s, s.loop.dmp.y, seq=2)
    _wait_state_taken(s, clock, scheduler, after=count)
    assert s.runtime.feed.count == count + 1


def test_without_slack_every_session_still_takes_its_states_within_state_turns_ticks(world):
    from server.service.scheduler import STATE_TURNS

    clock, scheduler, sessions, subs, z = world
    log = _commanding_with_calls(world)
    n = len(sessions)
    assert n <= STATE_TURNS  # one session per tick at the least
    for _ in range(n):
        clock.t += DT
        scheduler.tick(0, clock.t - DT)  # a period late: no slack at all
    served = [sid for sid, what in log if what == "states"]
    assert sorted(served) == sorted(s.id for s in sessions)  # each once, in turn
