"""A deleted session stays deleted, whenever the ownership check runs during the delete.

The ownership check (server/service/fleet.py) takes over every stored session nobody runs,
including those the store still gives to this service (a former run's). A delete that took the
session out of the running ones before the store deleted it let a check in between take it
back. The deleted session then ran again, and its robot refused new sessions (409) until the
service restarted. A repeat round of the browser tests hit this.

Here a real service host (SessionsHost, in this process, on the stack's router, with a SQLite
store) deletes a session of a simulated robot. One ownership check runs just before the store
deletes the session, and one just after. Creating and deleting a session, and the check's whole
review, hold the host's lifecycle lock; a last test witnesses that on every store call of theirs.
"""

from __future__ import annotations

import threading

import pytest

from server.service.host import SessionsHost
from server.wire.protocol import SessionCreate
from tests.support.stack import Stack, wait_until

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A router and a simulated planar3 ``r1``; the service is the test's own host."""
    with Stack(tmp_path_factory.mktemp("delete"), service=False, api=False) as st:
        st.start_sim("planar3", "r1")  # live on the fabric (no service to see it yet)
        yield st


@pytest.fixture
def host(stack, tmp_path):
    h = SessionsHost(
        stack.zenoh_endpoint, tmp_path, service_id="main", zsession=stack.open_zenoh("service"), record=False
    )
    h.start()
    try:
        wait_until(lambda: "r1" in h.robots.alive, 60, message="the host to see r1")
        yield h
    finally:
        h.close()


class CheckDuringDelete:
    """The host's store, with the ownership check run just ``before`` or ``after`` the store
    deletes a session (everything else passed through)."""

    def __init__(self, store, check, when: str):
        self._store, self._check, self._when = store, check, when

    def delete_session(self, session_id: str, **fenced) -> None:
        if self._when == "before":
            self._check()
        self._store.delete_session(session_id, **fenced)
        if self._when == "after":
            self._check()

    def __getattr__(self, name):
        return getattr(self._store, name)


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_deleted_session_stays_deleted_whenever_the_ownership_check_runs(host, when):
    sid = host.create_session(SessionCreate(robot_id="r1"))["session"]["session_id"]
    store = host.store
    host.store = CheckDuringDelete(store, host.fleet.check, when)
    try:
        host.delete_session(host.sessions[sid])
    finally:
        host.store = store
    assert host.held_fences() == {} and sid not in store.ownerships()
    host.fleet.check()
    assert host.held_fences() == {}, "the deleted session was taken over again"
    again = host.create_session(SessionCreate(robot_id="r1"))  # the robot has no session
    host.delete_session(host.sessions[again["session"]["session_id"]])


def _held_elsewhere(lock) -> bool:
    """Whether ``lock`` is held (by this thread or another): another thread cannot take it."""
    taken = []

    def try_take():
        if lock.acquire(blocking=False):
            lock.release()
            taken.append(True)

    thread = threading.Thread(target=try_take)
    thread.start()
    thread.join()
    return not taken


class LockWitness:
    """The host's store, noting for each call that changes or reviews the sessions whether the
    host's lifecycle lock was held."""

    CALLS = ("save_session", "delete_session", "ownerships", "claim_session")

    def __init__(self, store, lock):
        self._store, self._lock, self.calls = store, lock, []

    def __getattr__(self, name):
        found = getattr(self._store, name)
        if name not in self.CALLS:
            return found

        def witnessed(*args, **kwargs):
            self.calls.append((name, _held_elsewhere(self._lock)))
            return found(*args, **kwargs)

        return witnessed


def test_creating_deleting_and_the_ownership_check_hold_the_lifecycle_lock(host):
    store = host.store
    witness = host.store = LockWitness(store, host.lifecycle)
    try:
        sid = host.create_session(SessionCreate(robot_id="r1"))["session"]["session_id"]
        host.fleet.check()
        host.delete_session(host.sessions[sid])
        host.fleet.check()
    finally:
        host.store = store
    assert {name for name, _ in witness.calls} >= {"save_session", "delete_session", "ownerships"}
    assert [name for name, held in witness.calls if not held] == []
