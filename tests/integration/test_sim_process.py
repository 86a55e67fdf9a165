"""The robot simulator as a separate process on a real zenoh router on loopback."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from server.wire import keys
from server.wire.fabric import open_router, open_session, source_info_of
from server.wire.protocol import RobotInfo, StatePayload

from tests.support.stack import free_port

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def endpoint():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(ep)
    yield ep
    router.close()


@pytest.fixture(scope="module")
def client(endpoint):
    """The test's session, acting as a coaching service: a sim takes commands only from a session
    holding a service instance token, put with its publisher's source info."""
    session = open_session(endpoint)
    token = session.liveliness().declare_token(keys.alive_service_instance("test", str(session.zid())))
    yield session
    token.undeclare()
    session.close()


def commander(client, rid):
    """``put(payload)`` on the robot's command key, as a coaching service does."""
    pub = client.declare_publisher(keys.robot_command(rid))
    source = source_info_of(pub)

    def put(payload):
        pub.put(payload, source_info=source)

    put.undeclare = pub.undeclare
    return put


def sim_cmd(*args: str) -> list[str]:
    # The sim's own entry point (the same command as `dmp-coach sim`).
    return [sys.executable, "-m", "robot_sim.commands", "sim", *args]


#: The router of these tests is open: the sims must not pick up a stack's credentials.
SIM_ENV = {
    **{k: v for k, v in os.environ.items() if not k.startswith("DMP_COACH_")},
    "DMP_COACH_DATA_DIR": str(ROOT / ".no-such-data-dir"),
}


def start_sim(endpoint: str, robot: str, rid: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        sim_cmd("--robot", robot, "--id", rid, "--connect", endpoint, *extra),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=SIM_ENV,
    )


def stop(proc: subprocess.Popen, sig=signal.SIGTERM) -> int:
    """Signal the sim and wait for it, draining its pipes (a full pipe must not hold its exit
    up); its stderr is kept in ``proc.stderr_text`` for the asserts."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.stderr_text = proc.communicate(timeout=20)[1] or ""
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail("the sim did not stop on a signal")
    return proc.returncode


class States:
    def __init__(self, session, rid):
        self.lock = threading.Lock()
        self.items: list[bytes] = []
        self.sub = session.declare_subscriber(keys.robot_state(rid), self._cb)

    def _cb(self, sample):  # no zenoh API in callbacks
        data = sample.payload.to_bytes()
        with self.lock:
            self.items.append(data)

    def count(self):
        with self.lock:
            return len(self.items)

    def last(self):
        with self.lock:
            return StatePayload.model_validate_json(self.items[-1]) if self.items else None

    def all(self):
        with self.lock:
            return [StatePayload.model_validate_json(d) for d in self.items]

    def close(self):
        self.sub.undeclare()


def wait_for(pred, timeout=20.0, step=0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()


def alive_robots(session) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(keys.ALIVE_ROBOTS, timeout=2.0) if r.ok}


#: The sim's last log line: "... N commands accepted, M dropped".
FINAL_COUNTS = re.compile(r"(\d+) commands accepted, (\d+) dropped")


def hostile(put, i: int) -> None:
    """Invalid commands of every kind: garbage, NaN, wrong size, now and then a huge one."""
    put(b"{not json")
    put(b'{"v":1,"seq":1,"t":0,"q":[NaN,0,0],"qd":[0,0,0]}')
    put(json.dumps({"v": 1, "seq": i, "t": 0.0, "q": [0.0] * 4, "qd": [0.0] * 4}))
    if i % 50 == 0:
        put(b"[" * 200_000)


def test_sim_publishes_answers_and_goes_away(endpoint, client):
    """What the sim promises, on its states and its counters (no timing): invalid commands never
    move it; a valid one among invalid ones in the same tick is followed (docs/simulator.md,
    "Commands per robot tick"); without commands it comes to rest; every drop is counted."""
    rid = "simtest1"
    states = States(client, rid)
    proc = start_sim(endpoint, "planar3", rid)
    try:
        assert wait_for(lambda: states.count() > 50), proc.stderr.read() if proc.poll() is not None else "no states"
        seqs = [x.seq for x in states.all()]
        assert all(b > a for a, b in zip(seqs, seqs[1:]))
        s = states.last()
        assert len(s.q) == 3 and np.all(np.isfinite(s.q))
        q0 = np.array(s.q)

        # Info queryable.
        replies = [r.ok for r in client.get(keys.robot_info(rid), timeout=5.0) if r.ok]
        assert replies
        info = RobotInfo.model_validate_json(replies[0].payload.to_bytes())
        assert info.robot_id == rid and info.model == "planar3" and info.n_joints == 3

        # Liveliness token.
        assert keys.alive_robot(rid) in wait_for(
            lambda: keys.alive_robot(rid) in alive_robots(client) and alive_robots(client)
        )

        # Invalid commands only: the robot does not move.
        put = commander(client, rid)
        for i in range(100):
            hostile(put, i)
        mark = states.count()
        assert wait_for(lambda: states.count() > mark + 20)  # states published after all of them
        for x in states.all():
            np.testing.assert_array_equal(x.q, q0)
            np.testing.assert_array_equal(x.qd, 0.0)

        # Far targets (clamped to the limits) among invalid commands, the valid one last of each
        # burst, until the robot has moved towards them.
        target = np.array([np.pi, -np.pi, np.pi])
        i = 0

        def moved() -> bool:
            nonlocal i
            i += 1
            hostile(put, i)
            put(json.dumps({"v": 1, "seq": i, "t": 0.0, "q": [100.0, -100.0, 100.0], "qd": [1e5, -1e5, 1e5]}))
            q = np.array(states.last().q)
            return bool(np.all(np.sign(q - q0) == np.sign(target - q0)) and np.all(np.abs(q - q0) > 0.05))

        assert wait_for(moved, timeout=60, step=0.002), (q0, states.last().q)
        put.undeclare()
        # commands stopped: the robot comes to rest (it brakes 100 ms after the last valid one)
        assert wait_for(lambda: np.allclose(states.last().qd, 0.0, atol=1e-9), timeout=30)
        seen = states.all()
        q = np.array([x.q for x in seen])
        qd = np.array([x.qd for x in seen])
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd))
        assert np.all(np.abs(q) <= np.pi + 1e-9)
        assert np.all(np.abs(qd) <= 10.0 + 1e-9)
        assert proc.poll() is None, "the sim crashed"
    finally:
        rc = stop(proc, signal.SIGTERM)
        states.close()
    assert rc == 0
    err = proc.stderr_text
    assert "dropped a command" in err and "Traceback" not in err
    counts = FINAL_COUNTS.search(err)
    assert counts, err[-2000:]
    accepted, dropped = map(int, counts.groups())
    assert accepted >= 1 and dropped >= 1, counts.group(0)
    # The token disappears with the process.
    assert wait_for(lambda: keys.alive_robot(rid) not in alive_robots(client), timeout=10)


def test_token_disappears_when_sim_is_killed(endpoint, client):
    rid = "simtest2"
    proc = start_sim(endpoint, "talos_left_arm", rid)
    try:
        assert wait_for(lambda: keys.alive_robot(rid) in alive_robots(client), timeout=30)
        replies = [r.ok for r in client.get(keys.robot_info(rid), timeout=5.0) if r.ok]
        info = RobotInfo.model_validate_json(replies[0].payload.to_bytes())
        assert info.model == "talos_left_arm" and info.n_joints == 7
    finally:
        proc.kill()
        proc.wait()
    # The router notices the closed transport and drops the token.
    assert wait_for(lambda: keys.alive_robot(rid) not in alive_robots(client), timeout=20)


def test_sigint_is_a_clean_exit(endpoint, client):
    rid = "simtest3"
    states = States(client, rid)
    proc = start_sim(endpoint, "planar3", rid, "--q0", "0.1,0.2,0.3", "--rate", "250")
    try:
        assert wait_for(lambda: states.count() > 10)
        np.testing.assert_allclose(states.last().q, [0.1, 0.2, 0.3])
    finally:
        rc = stop(proc, signal.SIGINT)
        states.close()
    assert rc == 0
    assert "Traceback" not in proc.stderr_text


@pytest.mark.parametrize(
    "args, message",
    [
        (("--robot", "nope"), "unknown robot"),
        (("--robot", "planar3", "--q0", "1,2"), "q0 must be 3 finite joint positions"),
        (("--robot", "planar3", "--q0", "1,nan,2"), "q0 must be 3 finite joint positions"),
        (("--robot", "planar3", "--q0", "1,x,2"), "--q0 must be 3 numbers"),
        (("--robot", "planar3", "--rate", "0.5"), "rate must be within [1, 2000] Hz"),
        (("--robot", "planar3", "--rate", "2001"), "rate must be within [1, 2000] Hz"),
        (("--robot", "planar3", "--id", "bad/id"), "invalid robot id"),
        (("--robot", "planar3", "--id", "bad/id", "--count", "3"), "invalid robot id"),
        (("--robot", "planar3", "--count", "0"), "count must be within [1, 100]"),
        (("--robot", "planar3", "--count", "101"), "count must be within [1, 100]"),
        (("--robot", "planar3", "--id", "a" * 63, "--count", "10"), "is too long"),
    ],
)
def test_bad_arguments_are_one_line_errors(args, message):
    proc = subprocess.run(
        sim_cmd(*args, "--connect", "tcp/127.0.0.1:1"), cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_dmp_coach_sim_is_the_same_command():
    exe = Path(sys.executable).with_name("dmp-coach")
    exe = str(exe) if exe.exists() else shutil.which("dmp-coach")
    if exe is None:
        pytest.skip("dmp-coach is not installed")
    proc = subprocess.run(
        [exe, "sim", "--robot", "nope"], capture_output=True, text=True, timeout=60, env={**os.environ}
    )
    assert proc.returncode == 2
    assert "unknown robot" in proc.stderr and "Traceback" not in proc.stderr


def test_one_process_hosts_many_robots_each_its_own(endpoint, client):
    """A count-3 sim: three robots live, each follows its own commands only, each publishes
    its own states with increasing seq; an id already on the fabric is refused."""
    ids = ["multi-1", "multi-2", "multi-3"]
    states = {rid: States(client, rid) for rid in ids}
    proc = start_sim(endpoint, "planar3", "multi", "--count", "3", "--q0", "0,0,0")
    try:
        for rid in ids:
            assert wait_for(lambda: states[rid].count() > 20), (
                proc.stderr.read() if proc.poll() is not None else f"no states of {rid}"
            )
        assert wait_for(lambda: set(map(keys.alive_robot, ids)) <= alive_robots(client))
        for rid in ids:
            replies = [r.ok for r in client.get(keys.robot_info(rid), timeout=5.0) if r.ok]
            info = RobotInfo.model_validate_json(replies[0].payload.to_bytes())
            assert info.robot_id == rid and info.model == "planar3"

        # Robot 1 and robot 3 get different targets; robot 2 gets none.
        targets = {"multi-1": [0.5, -0.5, 0.25], "multi-3": [-1.0, 0.75, 1.5]}
        pubs = {rid: commander(client, rid) for rid in targets}

        def reached() -> bool:
            for i, (rid, target) in enumerate(targets.items()):
                pubs[rid](json.dumps({"v": 1, "seq": i, "t": 0.0, "q": target, "qd": [0.0] * 3}))
            return all(np.allclose(states[rid].last().q, t, atol=1e-3) for rid, t in targets.items())

        assert wait_for(reached, timeout=30, step=0.01)
        for pub in pubs.values():
            pub.undeclare()
        np.testing.assert_allclose(states["multi-2"].last().q, [0.0, 0.0, 0.0], atol=1e-12)

        # Each robot's own stream: strictly increasing seq, in limits, finite.
        for rid in ids:
            seen = states[rid].all()
            seqs = [x.seq for x in seen]
            assert all(b > a for a, b in zip(seqs, seqs[1:])), rid
            assert np.all(np.abs(np.array([x.q for x in seen])) <= np.pi + 1e-9)

        # The same id from another process is refused before it is declared twice.
        dup = subprocess.run(
            sim_cmd("--robot", "planar3", "--id", "multi-2", "--connect", endpoint),
            cwd=ROOT,
            env=SIM_ENV,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert dup.returncode == 2
        assert "'multi-2' is already on the fabric" in dup.stderr and "Traceback" not in dup.stderr
        assert len(dup.stderr.strip().splitlines()) == 1
        assert proc.poll() is None
    finally:
        rc = stop(proc, signal.SIGTERM)
        for st in states.values():
            st.close()
    assert rc == 0, proc.stderr_text
    assert wait_for(lambda: not set(map(keys.alive_robot, ids)) & alive_robots(client), timeout=10)
