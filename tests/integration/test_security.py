"""The fabric as an attacker tries it (docs/security.md): real router, real processes.

Every attack runs twice: on the default configuration (what ``dmp-coach up`` runs: credentials
created in the data dir, ``dmp-coach router --data-dir`` with the access control list) and on
the docker compose one (``docker/zenoh/zenohd.json5`` loaded by a real zenoh router here, the
users of ``docker/zenoh/credentials.txt``). Each attack is refused or without effect, and the
robot keeps following the service's commands.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np
import pytest
import zenoh

from server.wire import keys
from server.wire.credentials import Credential
from server.wire.fabric import FabricAuthError, open_session
from tests.support.stack import DMP_COACH, ROOT, Stack, commanding_session, wait_until

pytestmark = pytest.mark.integration

DOCKER = ROOT / "docker" / "zenoh"
GOOD = {"v": 1, "kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}
#: Where an attacker drives planar3 (near its joint limits, far from its rhythmic pattern).
FAR = [2.9, -2.9, 2.9]
MARK = 10**15  # seq of the attackers' commands, to recognise them
STRANGERS = ("robot", "coach", "observer", "api")


def docker_users() -> dict:
    pairs = [line.split(":", 1) for line in (DOCKER / "credentials.txt").read_text().split()]
    return {user: Credential(user, password) for user, password in pairs}


def docker_router(endpoint: str):
    """zenohd's own config file, on a loopback port and with the repository's credentials file."""
    cfg = zenoh.Config.from_file(str(DOCKER / "zenohd.json5"))
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(DOCKER / "credentials.txt")))
    return zenoh.open(cfg)


@pytest.fixture(scope="module", params=["up", "docker"])
def fabric(request, tmp_path_factory):
    """A commanding session on robot r1; yields (stack, session id, coach token, client)."""
    base = tmp_path_factory.mktemp(f"security-{request.param}")
    router = None
    if request.param == "up":
        stack = Stack(base)
    else:
        stack = Stack(base, router=False, users=docker_users())
        router = docker_router(stack.zenoh_endpoint)
    try:
        with stack:
            stack.start_sim("planar3", "r1")
            sid, token, client = commanding_session(stack, "r1")
            yield stack, sid, token, client
            client.close()
    finally:
        if router is not None:
            router.close()


class Recorder:
    """Counts and keeps what a session receives on some keys (zenoh callbacks: no zenoh API)."""

    def __init__(self, z, *keys_):
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []
        self.subs = [z.declare_subscriber(k, self._on) for k in keys_]

    def _on(self, sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def count(self, suffix: str = "") -> int:
        with self.lock:
            return sum(1 for k, _ in self.samples if k.endswith(suffix))

    def of(self, suffix: str) -> list[dict]:
        with self.lock:
            return [json.loads(p) for k, p in self.samples if k.endswith(suffix)]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def attack_commands(z, n: int = 300) -> None:
    pub = z.declare_publisher(keys.robot_command("r1"), congestion_control=zenoh.CongestionControl.BLOCK)
    for i in range(n):
        pub.put(json.dumps({"v": 1, "seq": MARK + i, "t": 0.0, "q": FAR, "qd": [0.0, 0.0, 0.0]}))
        if i % 50 == 0:
            time.sleep(0.01)
    pub.undeclare()


def deviation_from_service(samples) -> float:
    """Mean |q_state - q of the latest service command| (inf-norm) over the recorded stream."""
    last, devs = None, []
    for key, payload in samples:
        msg = json.loads(payload)
        if key.endswith("/command") and msg["seq"] < MARK:
            last = msg["q"]
        elif key.endswith("/state") and last is not None:
            devs.append(np.abs(np.array(msg["q"]) - last).max())
    return float(np.mean(devs))


def test_no_credentials_no_fabric(fabric):
    stack = fabric[0]
    with pytest.raises(FabricAuthError, match=stack.zenoh_endpoint):
        open_session(stack.zenoh_endpoint)
    with pytest.raises(FabricAuthError, match="refused user 'robot'"):
        open_session(stack.zenoh_endpoint, user="robot", password="not-the-password")


def test_only_the_service_commands_the_robot(fabric):
    stack = fabric[0]
    watch = Recorder(stack.open_zenoh("observer"), keys.robot_command("r1"), keys.robot_state("r1"))
    wait_until(lambda: watch.count("/command") > 50 and watch.count("/state") > 50, 30, message="the streams")
    for identity in STRANGERS:  # each publishes commands, then leaves (its messages are flushed)
        z = stack.open_zenoh(identity)
        attack_commands(z)
        z.close()
    # the observer saw the service's commands go on, and none of the attackers'
    n = watch.count("/command")
    wait_until(lambda: watch.count("/command") > n + 100, 30, message="more service commands")
    watch.close()
    assert not [c for c in watch.of("/command") if c["seq"] >= MARK], "an attacker's command crossed the router"
    states = watch.of("/state")
    assert min(np.abs(np.array(s["q"]) - FAR).max() for s in states) > 0.5, "the robot went to the attackers' target"
    assert deviation_from_service(watch.samples) < 0.5, "the robot stopped following the service"


def test_a_session_that_is_not_a_running_service_does_not_reach_the_robot(fabric):
    """Defence in depth: even with the service's own credentials, a session that holds no
    service instance token (a second process, a replayed log) is ignored by the sim."""
    stack = fabric[0]
    watch = Recorder(stack.open_zenoh("observer"), keys.robot_command("r1"), keys.robot_state("r1"))
    wait_until(lambda: watch.count("/state") > 50, 30, message="the robot's states")
    intruder = stack.open_zenoh("service")
    attack_commands(intruder, 500)
    wait_until(
        lambda: any(c["seq"] >= MARK for c in watch.of("/command")),
        30,
        message="the intruder's commands on the fabric (the ACL lets the service identity through)",
    )
    n = watch.count("/state")
    wait_until(lambda: watch.count("/state") > n + 100, 30, message="more states")
    watch.close()
    intruder.close()
    assert min(np.abs(np.array(s["q"]) - FAR).max() for s in watch.of("/state")) > 0.5
    assert deviation_from_service(watch.samples) < 0.5
    log = (stack.log_dir / "sim-r1.log").read_text()
    assert "dropped a command (source)" in log and "not from a running coaching service" in log


def test_gestures_only_from_the_coach_identity(fabric):
    stack, sid, token, client = fabric
    before = client.get(f"/api/sessions/{sid}").json()["gestures_received"]
    for i, identity in enumerate(("robot", "observer", "api")):
        z = stack.open_zenoh(identity)
        for k in range(50):
            z.put(
                keys.robot_gesture("r1"),
                json.dumps({**GOOD, "seq": 5000 + 100 * i + k}),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        z.close()
    coach = stack.open_zenoh("coach")
    coach.put(
        keys.robot_gesture("r1"), json.dumps({**GOOD, "seq": 42}), congestion_control=zenoh.CongestionControl.BLOCK
    )
    state = wait_until(
        lambda: (s := client.get(f"/api/sessions/{sid}").json())["gesture_seq"] == 42 and s,
        30,
        message="the coach's gesture",
    )
    assert state["gestures_received"] == before + 1


def test_rpc_queries_reach_only_the_service(fabric):
    stack, sid, token, client = fabric
    received: list[bytes] = []
    rogues = []
    for identity in STRANGERS:
        z = stack.open_zenoh(identity)

        def on_query(query, who=identity):  # no zenoh API but the reply of this query
            received.append((who, query.payload.to_bytes() if query.payload else b""))
            query.reply(
                keys.service_rpc("main"), json.dumps({"v": 1, "ok": True, "status": 200, "result": {"accepted": 999}})
            )

        rogues.append(z.declare_queryable(keys.service_rpc("main"), on_query))
    for _ in range(5):
        r = client.post(f"/api/sessions/{sid}/gestures", json={"gestures": [GOOD]})
        assert r.status_code in (200, 202), r.text
        assert r.json()["accepted"] == 1
    assert received == [], f"a stranger's queryable got RPC queries (coach tokens): {received[:2]}"


def test_the_api_takes_answers_only_from_the_running_service(fabric):
    """Defence in depth: a queryable with the service's credentials but no instance token (not
    the running service) may receive a query; its forged answer never reaches the caller."""
    stack, sid, token, client = fabric
    z = stack.open_zenoh("service")
    forged = {"v": 1, "ok": True, "status": 200, "result": {"accepted": 999}}
    q = z.declare_queryable(
        keys.service_rpc("main"), lambda query: query.reply(keys.service_rpc("main"), json.dumps(forged))
    )
    try:
        for _ in range(10):
            r = client.post(f"/api/sessions/{sid}/gestures", json={"gestures": [GOOD]})
            assert r.status_code in (200, 202, 502), r.text
            assert r.json().get("accepted") != 999, "a forged RPC answer reached the REST caller"
            if r.status_code == 502:
                assert "did not come from coaching service main" in r.json()["detail"]
    finally:
        q.undeclare()


@pytest.mark.parametrize("identity", ["observer", "coach", "api"])
def test_no_session_for_a_robot_declared_by_a_non_robot(fabric, identity):
    stack, sid, token, client = fabric
    z = stack.open_zenoh(identity)
    rid = f"ghost-{identity}"
    tok = z.liveliness().declare_token(keys.alive_robot(rid))
    info = {
        "v": 1,
        "robot_id": rid,
        "model": "planar3",
        "n_joints": 3,
        "joint_names": ["a", "b", "c"],
        "lower": [-3.0] * 3,
        "upper": [3.0] * 3,
        "velocity_limit": [10.0] * 3,
    }
    q = z.declare_queryable(keys.robot_info(rid), lambda query: query.reply(keys.robot_info(rid), json.dumps(info)))
    try:
        # the service's list of live robots is the sync point: r1 is in it, the ghost is not
        robots = {r["robot_id"] for r in client.get("/api/robots").json()}
        assert "r1" in robots and rid not in robots
        r = client.post("/api/sessions", json={"robot_id": rid})
        assert r.status_code == 404, r.text
    finally:
        q.undeclare()
        tok.undeclare()


def test_only_the_observer_roles_read_the_robots(fabric):
    stack = fabric[0]
    # a robot reads commands (its own: the shared robot identity covers every robot id), never
    # the others' states or the telemetry; the API reads telemetry (for its watchers) only
    spies = {
        "robot": Recorder(stack.open_zenoh("robot"), keys.robot_state("r1"), keys.robot_telemetry("r1")),
        "api": Recorder(stack.open_zenoh("api"), keys.robot_state("r1"), keys.robot_command("r1")),
    }
    observer = Recorder(
        stack.open_zenoh("observer"), keys.robot_state("r1"), keys.robot_command("r1"), keys.robot_telemetry("r1")
    )
    wait_until(
        lambda: (
            observer.count("/state") > 200 and observer.count("/command") > 200 and observer.count("/telemetry") > 20
        ),
        30,
        message="the observer's streams",
    )
    assert {i: s.count() for i, s in spies.items()} == {"robot": 0, "api": 0}


def test_strict_inputs_on_every_door(fabric):
    stack, sid, token, client = fabric
    before = client.get(f"/api/sessions/{sid}").json()
    for body in (
        {"gestures": [{**GOOD, "force": 99}]},
        {"gestures": [{**GOOD, "o": ["1.8", -0.6]}]},
        {"gestures": [{**GOOD, "o": [True, -0.6]}]},
        {"gestures": [GOOD], "extra": 1},
    ):
        r = client.post(f"/api/sessions/{sid}/gestures", json=body)
        assert r.status_code == 422, (body, r.text)
    r = client.post("/api/sessions", json={"robot_id": "r1", "force": 99})
    assert r.status_code == 422 and "force" in r.json()["detail"]
    pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]
    r = client.post(
        f"/api/sessions/{sid}/calibration",
        json={"sensor_points": pts, "robot_points": [[1e6 * c for c in p] for p in pts]},
    )
    assert r.status_code == 422 and "RMS residual" in r.json()["detail"], r.text
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{stack.api_port}/api/sessions/{sid}/ws", open_timeout=10) as ws:
        ws.send(json.dumps({"token": token}))
        ws.send(json.dumps({"type": "gesture", "gesture": {**GOOD, "force": 99}}))
        while True:
            msg = json.loads(ws.recv(timeout=10))
            if msg["type"] == "error":
                break
        assert msg["status"] == 422 and "force" in msg["detail"]
    coach = stack.open_zenoh("coach")
    coach.put(
        keys.robot_gesture("r1"), json.dumps({**GOOD, "force": 99}), congestion_control=zenoh.CongestionControl.BLOCK
    )
    wait_until(
        lambda: (
            client.get(f"/api/sessions/{sid}").json()["drops"].get("zenoh_gesture_invalid", 0)
            > before["drops"].get("zenoh_gesture_invalid", 0)
        ),
        30,
        message="the zenoh gesture counted as dropped",
    )
    after = client.get(f"/api/sessions/{sid}").json()
    assert after["gestures_received"] == before["gestures_received"]
    assert after["calibration"] == before["calibration"]


# -- the command line: wrong or missing credentials -------------------------------------------------


def run(*args, timeout=120):
    return subprocess.run([DMP_COACH, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_wrong_or_missing_credentials_are_one_line_on_the_cli(fabric, tmp_path):
    stack = fabric[0]
    ep = stack.zenoh_endpoint
    wrong = tmp_path / "password"
    wrong.write_text("not-the-password\n")
    cases = [
        (["sim", "--robot", "planar3", "--id", "x1", "--connect", ep, "--data-dir", str(tmp_path / "none")], None),
        (
            [
                "sim",
                "--robot",
                "planar3",
                "--id",
                "x2",
                "--connect",
                ep,
                "--zenoh-user",
                "robot",
                "--zenoh-password",
                "wrong",
            ],
            "robot",
        ),
        (["api", "--connect", ep, "--port", "1", "--zenoh-user", "api", "--zenoh-password-file", str(wrong)], "api"),
        (["service", "--connect", ep, "--no-meshcat", "--data-dir", str(tmp_path / "none")], None),
    ]
    for args, user in cases:
        proc = run(*args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 1, (args, proc.stderr[-500:])
        assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-500:]
        assert ep in lines[0] and "refused" in lines[0], lines[0]
        assert (f"user {user!r}" in lines[0]) if user else "without credentials" in lines[0], lines[0]
    # the robot still follows its service
    assert stack.rpc("health")["result"]["robots_alive"] == ["r1"]
