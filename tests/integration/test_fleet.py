"""A fleet of two coaching services on one router and one PostgreSQL store (docs/fleet.md).

One API, two services (``a`` and ``b``), one simulated robot. The session is placed on the
service holding fewer sessions (``a`` among equals) and reached through
``coach/session/<id>/rpc`` wherever it lives. When its service is killed (SIGKILL), the other
takes it over from the store with everything acknowledged (the coached step, the coach token),
commands the robot under the next fencing number, and its first command is a state it measured
of the robot (no jump). The killed service, started again, finds the session held by a live
peer and leaves it alone. A service paused past its zenoh lease (SIGSTOP, then SIGCONT) comes
back stale: it gives the session up (its fence is old), and coaching goes on.
"""

from __future__ import annotations

import signal

import httpx
import numpy as np
import pytest

from tests.support.postgres import PostgresServer, binaries, unavailable
from tests.support.stack import Stack, StateRecorder, create_session, get_json, wait_until

pytestmark = pytest.mark.integration

#: How long each step may take: events waited for, so a loaded machine only makes it slower
WAIT_S = 90


@pytest.fixture
def pg_url(postgres_server):
    name = postgres_server.database()
    yield postgres_server.url(name)
    postgres_server.drop(name)


def _held_by(st: Stack, service_id: str) -> list[str]:
    reply = st.rpc("session.list", timeout=2.0, service_id=service_id)
    return [s["session_id"] for s in reply.get("result") or []]


def _coach_one_step(api: str, sid: str, token: str) -> dict:
    auth = {"Authorization": f"Bearer {token}"}
    assert httpx.post(f"{api}/api/sessions/{sid}/coaching/start", headers=auth, timeout=30).status_code == 200
    path = get_json(f"{api}/api/sessions/{sid}/path")
    target = path["current"][0]
    gesture = {"kind": "point", "o": [target[0] + 0.3, target[1], target[2] + 0.3], "d": [-0.7, 0.0, -0.7]}
    r = httpx.post(f"{api}/api/sessions/{sid}/gestures", json={"gestures": [gesture]}, headers=auth, timeout=30)
    assert r.status_code == 200, r.text
    r = httpx.post(f"{api}/api/sessions/{sid}/coaching/stop", headers=auth, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def test_a_session_survives_its_service_and_a_stale_service_is_fenced_off(tmp_path, pg_url):
    store = ["--store", pg_url]
    with Stack(tmp_path, service=False) as st:
        st.start_service(store, service_id="a", name="service-a")
        st.start_service(store, service_id="b", name="service-b")
        st.start_sim("planar3", "r1")
        wait_until(
            lambda: any(r["robot_id"] == "r1" for r in get_json(f"{st.api_url}/api/robots")),
            WAIT_S,
            message="the API to list the robot",
        )
        sid, token = create_session(st, "r1")
        api = st.api_url
        assert _held_by(st, "a") == [sid] and _held_by(st, "b") == []  # placement: fewest, then by id
        cmds = StateRecorder(st, "r1", key="coach/robot/r1/command")
        states = StateRecorder(st, "r1")
        try:
            wait_until(lambda: get_json(f"{api}/api/sessions/{sid}")["commanding"], WAIT_S, message="commanding")
            _coach_one_step(api, sid, token)
            weights = get_json(f"{api}/api/sessions/{sid}/weights")
            assert {c[3].get("fence") for c in cmds.samples} == {1}

            # the owner dies: b takes the session over from the store
            st.stop("service-a", signal.SIGKILL)
            wait_until(lambda: _held_by(st, "b") == [sid], WAIT_S, message="service b to take the session over")
            wait_until(lambda: any(c[3].get("fence") == 2 for c in cmds.samples), WAIT_S, message="commands of fence 2")
            taken = [c for c in cmds.samples if c[3].get("fence") == 2]
            first_q = np.array(taken[0][1])
            assert any(np.allclose(first_q, x[1], rtol=0, atol=1e-9) for x in states.samples), (
                "the new owner's first command is not a state of the robot"
            )
            # everything acknowledged is there, reached through the API without a service id
            s = get_json(f"{api}/api/sessions/{sid}")
            assert s["steps"] == 1 and s["can_undo"], s
            assert get_json(f"{api}/api/sessions/{sid}/weights") == weights
            auth = {"Authorization": f"Bearer {token}"}
            assert httpx.get(f"{api}/api/sessions/{sid}/role", headers=auth, timeout=30).json()["role"] == "coach"
            _coach_one_step(api, sid, token)  # coaching goes on with the next gesture
            health = get_json(f"{api}/api/health")["service"]
            assert {x["service_id"] for x in health["services"]} == {"b"}

            # a, started again, finds the session held by a live b and leaves it alone
            st.start_service(store, service_id="a", name="service-a")
            assert _held_by(st, "a") == [] and _held_by(st, "b") == [sid]
            health = get_json(f"{api}/api/health")["service"]
            assert {x["service_id"] for x in health["services"]} == {"a", "b"}
            assert health["sessions"] == 1

            # b paused past its zenoh lease: a takes over (fence 3); b, resumed, is fenced off
            st.procs["service-b"].popen.send_signal(signal.SIGSTOP)
            try:
                wait_until(lambda: _held_by(st, "a") == [sid], WAIT_S, message="service a to take over from b")
                wait_until(
                    lambda: any(c[3].get("fence") == 3 for c in cmds.samples), WAIT_S, message="commands of fence 3"
                )
            finally:
                st.procs["service-b"].popen.send_signal(signal.SIGCONT)
            wait_until(
                lambda: f"session {sid} given up: service a holds it now" in st.procs["service-b"].tail(400),
                WAIT_S,
                message="the stale service b to give the session up",
            )
            assert get_json(f"{api}/api/sessions/{sid}")["steps"] == 2
            # coaching goes on through the API, whichever service holds the session now (b, back
            # on the fabric, may take it over again: docs/fleet.md, "Known limits"); one holds it
            wait_until(lambda: st.rpc("health", timeout=2.0, service_id="b").get("ok"), WAIT_S, message="b back")
            _coach_one_step(api, sid, token)
            assert get_json(f"{api}/api/sessions/{sid}")["steps"] == 3
            wait_until(lambda: sorted(_held_by(st, "a") + _held_by(st, "b")) == [sid], WAIT_S, message="one holder")
        finally:
            cmds.close()
            states.close()


def test_a_store_that_goes_away_fails_new_steps_with_503_and_coaching_goes_on(tmp_path):
    """PostgreSQL stopped during coaching: the step of that moment is refused with 503 (not
    stored, nothing acknowledged lost), the robot is commanded all along, and once the store is
    back the next step is stored beside the first."""
    if binaries() is None:
        unavailable("no PostgreSQL server binaries (/usr/lib/postgresql/*/bin/initdb): apt-get install postgresql")
    pg = PostgresServer(binaries()).start()  # its own server: this test stops it
    try:
        with Stack(tmp_path, service=False) as st:
            st.start_service(["--store", pg.url(pg.database())])
            st.start_sim("planar3", "r1")
            sid, token = create_session(st, "r1")
            api, auth = st.api_url, {"Authorization": f"Bearer {token}"}
            cmds = StateRecorder(st, "r1", key="coach/robot/r1/command")
            try:
                wait_until(lambda: get_json(f"{api}/api/sessions/{sid}")["commanding"], WAIT_S, message="commanding")
                _coach_one_step(api, sid, token)
                pg.halt()
                assert (
                    httpx.post(f"{api}/api/sessions/{sid}/coaching/start", headers=auth, timeout=30).status_code == 200
                )
                r = httpx.post(f"{api}/api/sessions/{sid}/coaching/stop", headers=auth, timeout=30)
                assert r.status_code == 503 and "was not stored" in r.json()["detail"], r.text
                n = len(cmds.samples)
                wait_until(lambda: len(cmds.samples) > n + 500, WAIT_S, message="commands while the store is away")
                s = get_json(f"{api}/api/sessions/{sid}")
                assert s["commanding"] and s["steps"] == 1, s
                pg.resume()
                r = wait_until(
                    lambda: (
                        (
                            r := httpx.post(f"{api}/api/sessions/{sid}/coaching/stop", headers=auth, timeout=30)
                        ).status_code
                        != 503
                        and r
                    ),
                    WAIT_S,
                    message="the step stored once the store is back",
                )
                assert r.status_code == 200, r.text
                assert get_json(f"{api}/api/sessions/{sid}")["steps"] == 2
            finally:
                cmds.close()
    finally:
        pg.stop()
