"""A session's parts (server/service/): the gesture inbox and its lease, the robot link (the
zenoh entities, what the session knows of its robot, the command stream), and a session that
runs without zenoh (``RobotChannel.unlinked``)."""

from __future__ import annotations

import json
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

from server.coaching.parameters import GestureParameters
from server.service.gesture_inbox import INBOX_LIMIT, GestureInbox
from server.service.host import SessionsHost
from server.service.robot_link import CommandStream, RobotChannel, RobotFeed
from server.service.scheduler import Scheduler
from server.service.session import Session, hash_token
from server.store import SessionRow, Store
from server.wire.protocol import PointGesture, ProtocolError, ReleaseGesture, RobotStatus

DT = 0.002


def _inbox(timeout=0.2) -> GestureInbox:
    return GestureInbox(2, timeout, GestureParameters())


def _row(model="planar3") -> SessionRow:
    return SessionRow(
        id="s-1",
        robot_id="r1",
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


# ----------------------------------------------------------------------- gesture inbox
def test_a_batch_is_converted_once_and_its_last_gesture_sets_the_lease():
    inbox = _inbox()
    gestures = [PointGesture(o=[1.0, 0.0], d=[0.0, 2.0], seq=4), PointGesture(o=[1.5, 0.5], d=[1.0, 0.0], lease_ms=600)]
    item = inbox.batch(gestures, "rest", np.zeros(3))
    assert (item.hand, item.o, item.d, item.seq, item.n) == ("point", [1.5, 0.5], [1.0, 0.0], 4, 2)
    assert item.lease == pytest.approx(0.6) and item.hands == Counter({"rest:point": 2})
    release = inbox.batch([ReleaseGesture()], "ws", np.zeros(3))
    assert release.pg is None and release.o is None and release.lease == pytest.approx(0.2)  # the timeout


def test_a_batch_with_one_invalid_gesture_is_refused_naming_it():
    inbox = GestureInbox(3, 0.2, GestureParameters())  # a 3-D robot: a planar point does not fit
    bad = [PointGesture(o=[1.0, 0.0, 0.5], d=[0.0, 1.0, 0.0]), PointGesture(o=[1.0, 0.0], d=[0.0, 1.0])]
    with pytest.raises(ProtocolError, match="^gesture 1: o and d: 2 entries"):
        inbox.batch(bad, "rest", np.zeros(3))


def test_a_full_inbox_drops_its_oldest_batch_and_the_rate_counts_gestures():
    inbox, drops = _inbox(), Counter()
    item = inbox.batch([PointGesture(o=[1.0, 0.0], d=[0.0, 1.0])] * 3, "zenoh", np.zeros(3))
    for _ in range(INBOX_LIMIT + 1):
        inbox.put(item, drops)
    assert len(inbox.queue) == INBOX_LIMIT and drops == Counter({"zenoh_gesture_overflow": 3})
    assert inbox.rate(item.received + 0.5) == len(inbox.times) == 4096  # the receipts it keeps, each gesture's
    assert inbox.rate(item.received + 2.0) == 0.0


def test_the_latency_percentiles_are_in_milliseconds():
    inbox = _inbox()
    assert inbox.latency_ms() == {}
    inbox.latencies.extend([0.001, 0.002, 0.003])
    lat = inbox.latency_ms()
    assert lat["p50"] == pytest.approx(2.0) and lat["max"] == pytest.approx(3.0) and lat["n"] == 3


# ----------------------------------------------------------------------- robot link
def test_the_feed_waits_again_when_the_robot_comes_back_and_stops_when_it_goes():
    feed = RobotFeed(3)
    feed.status, feed.count, feed.need_reset, feed.commanding = RobotStatus.ALIVE, 7, False, True
    assert not feed.came_back()  # not gone: nothing changes
    assert feed.went() and not feed.went()  # the second time it was gone already
    assert (feed.status, feed.commanding, feed.need_reset) == (RobotStatus.GONE, False, True)
    assert feed.came_back()
    assert (feed.status, feed.count_at_wait) == (RobotStatus.WAITING, 7)


def test_the_feed_drops_a_latest_state_that_does_not_decode_or_fit():
    feed, drops = RobotFeed(3), Counter()
    assert feed.decoded(drops) is None and not drops
    feed.latest = json.dumps({"v": 1, "seq": 1, "t": 0.0, "q": [0.0] * 2, "qd": [0.0] * 2, "x": [0.0] * 3}).encode()
    assert feed.decoded(drops) is None and feed.latest is None
    feed.latest = b'{"v": 1, "q": "no"}'
    assert feed.decoded(drops) is None
    assert drops == Counter({"state_dimension": 1, "state_invalid": 1})
    feed.latest = json.dumps(
        {"v": 1, "seq": 1, "t": 0.0, "q": [0.1, 0.2, 0.3], "qd": [0.0] * 3, "x": [0.0] * 3}
    ).encode()
    assert feed.decoded(drops).q == [0.1, 0.2, 0.3]


def test_the_command_stream_expands_the_engine_joints_to_the_robots():
    out = CommandStream(0.0, [0.0, 0.0], np.zeros(3), active=[0, 2], hold=[9.0, 8.0, 7.0, 6.0])
    assert out.expand([1.0, 3.0], [0.1, 0.3]) == ([1.0, 8.0, 3.0, 6.0], [0.1, 0.0, 0.3, 0.0])


class _Entity:
    def __init__(self, log, name):
        self.log, self.name = log, name

    def undeclare(self):
        self.log.append(self.name)


class _FailingSubscriber:
    """A zenoh session whose state subscriber cannot be declared."""

    def __init__(self):
        self.undeclared = []

    def declare_publisher(self, key, **options):
        return _Entity(self.undeclared, key)

    def declare_subscriber(self, key, handler):
        raise RuntimeError("no subscriber")


def test_a_channel_that_cannot_be_declared_undeclares_what_it_had():
    z = _FailingSubscriber()
    with pytest.raises(RuntimeError):
        RobotChannel.declare(z, "r1")
    assert sorted(z.undeclared) == ["coach/robot/r1/command", "coach/robot/r1/telemetry"]


def test_the_host_undeclares_the_channel_of_a_session_it_cannot_build(tmp_path):
    z, store = _FailingSubscriber(), Store(tmp_path)
    z.declare_subscriber = lambda key, handler: _Entity(z.undeclared, key)
    host = SimpleNamespace(
        zsession=z,
        store=store,
        scheduler=Scheduler(DT),
        options=SimpleNamespace(control_period=DT, gesture_timeout=0.2),
    )
    try:
        with pytest.raises(Exception):
            SessionsHost._build(host, _row(model="no_such_model"), [])
    finally:
        store.close()
    assert len(z.undeclared) == 3  # both publishers and the state subscriber


# ----------------------------------------------------------------------- a session without zenoh
def test_an_unlinked_session_ticks_takes_gestures_and_reports_them(tmp_path):
    clock = SimpleNamespace(t=1000.0)
    scheduler, store = Scheduler(DT, clock=lambda: clock.t), Store(tmp_path)
    try:
        s = Session(
            _row(), [], store, scheduler.lock, control_period=DT, gesture_timeout=0.2, link=RobotChannel.unlinked()
        )
        rt = s.runtime
        scheduler.add(rt)
        rt.submit_gestures([PointGesture(o=[1.8, -0.6], d=[0.0, 1.0], seq=5)], "rest")
        for _ in range(30):  # the robot is waiting: no command, telemetry every 25 ticks (to nowhere)
            clock.t += DT
            scheduler.tick(0, clock.t)
        state = s.state()
        assert state["robot"] == RobotStatus.WAITING and not state["commanding"]
        assert state["gesture_active"] and state["gesture_o"] == [1.8, -0.6] and state["gesture_seq"] == 5
        assert state["gesture_rate_hz"] == 1.0 and state["gestures_received"] == 1
        assert state["parameters"]["gesture_timeout"] == 0.2 and "publish_errors" not in state["counters"]
        assert rt.ticks == 30 and rt.commands.seq == 0
        original, current = s.paths()
        assert original.shape == current.shape and original.shape[1] == 3
        scheduler.remove(rt)
    finally:
        store.close()
