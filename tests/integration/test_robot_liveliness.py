"""Kill the sim: the session reports the robot gone (liveliness) and stops commanding;
restart it: the session resumes from the robot's current state, without a jump."""

from __future__ import annotations

import signal
import time

import httpx
import numpy as np
import pytest

from tests.support.stack import Stack, StateRecorder, create_session, wait_until

pytestmark = pytest.mark.integration

#: How long each step may take: events waited for, so a loaded CI machine only makes it slower
WAIT_S = 90


def test_robot_gone_and_back(tmp_path):
    with Stack(tmp_path) as st:
        st.start_sim("planar3", "r1")
        sid, token = create_session(st, "r1")
        api = st.api_url

        def state():
            return httpx.get(f"{api}/api/sessions/{sid}", timeout=10).json()

        wait_until(lambda: state()["commanding"], WAIT_S, message="commanding")
        cmds = StateRecorder(st, "r1", key="coach/robot/r1/command")
        telemetry = StateRecorder(st, "r1", key="coach/robot/r1/telemetry")
        try:
            wait_until(lambda: len(cmds.samples) > 100, WAIT_S, message="commands before the kill")
            st.kill_sim("r1", signal.SIGKILL)
            s = wait_until(lambda: (s := state())["robot"] == "gone" and s, WAIT_S, message="robot reported gone")
            assert not s["commanding"]
            robots = httpx.get(f"{api}/api/robots").json()
            assert "r1" not in [r["robot_id"] for r in robots]
            # the service goes on ticking (its telemetry says "gone", 20 per second) but commands nothing:
            # wait for 20 such telemetry samples after the last command seen
            gone_at = time.monotonic()
            n = len(cmds.samples)
            wait_until(
                lambda: sum(1 for x in telemetry.since(gone_at) if x[3].get("robot") == "gone") >= 20,
                WAIT_S,
                message="telemetry of the gone robot",
            )
            assert len(cmds.samples) == n, "the service kept commanding a robot that is gone"

            # back: a fresh sim starts at its default pose; the session continues from there
            t_back = time.monotonic()
            states = StateRecorder(st, "r1")
            st.start_sim("planar3", "r1")
            s = wait_until(lambda: (s := state())["commanding"] and s, WAIT_S, message="commanding again")
            assert s["robot"] == "alive"
            wait_until(lambda: len(cmds.since(t_back)) > 200, WAIT_S, message="commands after the restart")
            resumed = cmds.since(t_back)
            first_q = np.array(resumed[0][1])
            before = [x for x in states.samples if x[0] <= resumed[0][0]]
            assert before, "no state of the restarted robot before its first command"
            # the first command is a state the service measured of the restarted robot: one of
            # those received so far (not always the last: the test may have received a newer
            # state than the one the service's tick read)
            matches = [x for x in states.samples if np.allclose(first_q, x[1], rtol=0, atol=1e-9)]
            assert matches, (first_q, [x[1] for x in before[-5:]])
            # no jump: per command period (seq), no joint moves faster than its velocity limit
            # (zenoh may drop a command under load: the seq says how many periods lie between two)
            q = np.array([x[1] for x in resumed[:200]])
            periods = np.diff([x[3]["seq"] for x in resumed[:200]])
            assert np.all(periods >= 1)
            per_period = np.abs(np.diff(q, axis=0)) / periods[:, None]
            velocity_limit, dt = 10.0, s["parameters"]["control_period"]  # planar3: 10 rad/s
            assert per_period.max() <= velocity_limit * dt * (1 + 1e-6)
            states.close()
        finally:
            cmds.close()
            telemetry.close()
