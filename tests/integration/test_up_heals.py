"""`dmp-coach up` heals: each child SIGKILLed in turn is restarted, health shows it, coaching goes on.

One real `up` (router, service, one simulated robot, API) on free loopback ports, driven by
one round of ``bench heal``'s own kill loop (:func:`server.bench.heal.kill_rounds`): a coached
step is kept first; then the service, the robot, the API and the router are each killed with
SIGKILL. After each kill it waits (on the supervisor's status and the API's health, no fixed
sleeps) until that child runs again with one more restart and its last exit named, and then
coaches one more step. Here: every step is kept, the session is the same one, the supervisor
logged each exit, and Ctrl-C then stops everything with exit code 0.
"""

from __future__ import annotations

import signal

import pytest

from server.bench.heal import CHILDREN, UpProcess, kill_rounds

pytestmark = pytest.mark.integration


@pytest.fixture
def up(tmp_path):
    u = UpProcess(tmp_path)
    try:
        yield u
    finally:
        u.close()


def test_every_child_killed_is_restarted_and_coaching_goes_on(up):
    result = kill_rounds(up, 1)
    assert result["same_session"], result
    assert result["steps_acknowledged"] == 1 + len(CHILDREN), result
    assert result["steps_kept"] == result["steps_acknowledged"] and result["steps_lost"] == 0, result
    for name in CHILDREN:
        assert result["children"][name]["restarts_in_health"] == 1, (name, result)
        assert f"{name} exited (signal SIGKILL)" in up.tail(400), up.tail(400)
    up.proc.send_signal(signal.SIGINT)
    assert up.proc.wait(timeout=90) == 0, up.tail()
