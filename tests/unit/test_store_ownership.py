"""Ownership of sessions by the services sharing one store (migration 2, docs/store.md
"Ownership and fencing"), on both backends (the ``backend`` fixture of tests/unit/conftest.py):
the claim is a compare-and-set on the session's fence, and a write given a fence that is no
longer the stored one writes nothing and raises ``StaleOwner``. Several services are several
store objects on one database (for SQLite: on one file)."""

from __future__ import annotations

import threading
import time

import pytest

from server.store import SessionRow, StaleOwner
from tests.support.rows import session_row


def _row(sid: str = "s-1", robot_id: str = "r1", **kw) -> SessionRow:
    return session_row(sid, robot_id=robot_id, **kw)


def _state(store, sid: str = "s-1"):
    """What a write could have changed: every step (undone ones too) and the session's row
    without ``updated_at``."""
    steps = [(st.id, st.kind, st.weights_after, st.summary, st.undone) for st in store.steps(sid, include_undone=True)]
    row = next(r for r in store.sessions() if r.id == sid)
    return steps, (row.coached_weights, row.pattern, row.behaviour_id, row.calibration, row.owner, row.fence)


def test_a_claim_sets_the_owner_and_raises_the_fence_only_from_the_stored_fence(backend):
    store = backend.open()
    store.save_session(_row("s-1"))
    store.save_session(_row("s-2", robot_id="r2"))
    assert store.ownership("s-1") == (None, 0) and store.ownership("no-such-session") is None
    assert store.claim_session("s-1", "svc-a", 0) == 1
    assert store.ownership("s-1") == ("svc-a", 1)
    assert store.claim_session("s-1", "svc-b", 0) is None  # svc-a claimed it first: nothing changes
    assert store.claim_session("s-1", "svc-b", 5) is None
    assert store.ownership("s-1") == ("svc-a", 1)
    assert store.claim_session("s-1", "svc-b", 1) == 2  # a takeover
    assert store.claim_session("s-1", "svc-b", 2) == 3  # the owner claiming again also raises it
    assert store.claim_session("no-such-session", "svc-a", 0) is None
    assert store.ownerships() == {"s-1": ("svc-b", 3), "s-2": (None, 0)}
    store.close()
    store = backend.open()
    rows = {r.id: r for r in store.sessions()}
    assert (rows["s-1"].owner, rows["s-1"].fence, rows["s-2"].owner, rows["s-2"].fence) == ("svc-b", 3, None, 0)
    good, bad = store.readable_sessions()
    assert [(r.id, r.owner, r.fence) for r in good] == [("s-1", "svc-b", 3), ("s-2", None, 0)] and bad == []


def test_save_session_writes_the_owner_and_fence_it_is_given(backend):
    store = backend.open()
    store.save_session(_row(owner="svc-a", fence=7))
    assert store.ownership("s-1") == ("svc-a", 7)
    store.save_session(_row())  # a row made without them: unclaimed, as before migration 2
    assert store.ownership("s-1") == (None, 0)
    assert (store.sessions()[0].owner, store.sessions()[0].fence) == (None, 0)


def test_the_session_of_a_robot_whichever_service_owns_it(backend):
    a, b = backend.open(), backend.open()
    a.save_session(_row("s-1", robot_id="r1"))
    a.claim_session("s-1", "svc-a", 0)
    assert b.session_of_robot("r1") == "s-1" and b.session_of_robot("r2") is None
    b.delete_session("s-1")
    assert a.session_of_robot("r1") is None and a.ownerships() == {}


def test_services_claiming_with_the_same_fence_exactly_one_wins(backend):
    """Two stores on one database (two services), two threads each: in every round all four
    claim the session with the fence they read, and exactly one of them gets the new fence."""
    stores = [backend.open(), backend.open()]
    stores[0].save_session(_row())
    claimants = [(stores[i % 2], f"svc-{i}") for i in range(4)]
    fence = 0
    for _ in range(25):
        start = threading.Barrier(len(claimants))
        results: dict[str, int | None] = {}

        def claim(store, service_id: str, seen: int) -> None:
            start.wait(timeout=60)
            results[service_id] = store.claim_session("s-1", service_id, seen)

        threads = [threading.Thread(target=claim, args=(s, sid, fence)) for s, sid in claimants]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        winners = [sid for sid, got in results.items() if got is not None]
        assert len(results) == len(claimants) and len(winners) == 1, results
        assert results[winners[0]] == fence + 1
        assert stores[1].ownership("s-1") == (winners[0], fence + 1)
        fence += 1


def test_a_fenced_write_of_a_service_that_lost_the_session_writes_nothing(backend):
    a, b = backend.open(), backend.open()  # two services
    a.save_session(_row())
    fa = a.claim_session("s-1", "svc-a", 0)
    first = a.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {"n": 1}, fence=fa, coached_weights=[[1.0]])
    second = a.add_step("s-1", "coaching", [[1.0]], [[2.0]], 3.0, 4.0, {"n": 2}, fence=fa, coached_weights=[[2.0]])
    a.undo_step(second, "s-1", [[1.0]], fence=fa)
    a.update_session("s-1", pattern="original", fence=fa)
    assert a.ownership("s-1") == ("svc-a", 1)  # the owner's writes do not change the fence
    fb = b.claim_session("s-1", "svc-b", fa)
    assert fb == 2
    before = _state(a)
    with pytest.raises(StaleOwner) as stale:
        a.add_step("s-1", "coaching", [[1.0]], [[9.0]], 5.0, 6.0, {"n": 3}, fence=fa, coached_weights=[[9.0]])
    message = str(stale.value)
    assert "\n" not in message and "s-1 was taken over by another service, svc-b (fence 2 > 1)" in message
    assert (stale.value.session_id, stale.value.fence, stale.value.stored_fence, stale.value.owner) == (
        "s-1",
        1,
        2,
        "svc-b",
    )
    with pytest.raises(StaleOwner):  # a step alone, without session fields, is refused as well
        a.add_step("s-1", "coaching", [[1.0]], [[9.0]], 5.0, 6.0, {"n": 4}, fence=fa)
    with pytest.raises(StaleOwner):
        a.redo_step(second, "s-1", [[2.0]], fence=fa)
    with pytest.raises(StaleOwner):
        a.undo_step(first, "s-1", [[0.0]], behaviour_id="b-9", fence=fa)
    with pytest.raises(StaleOwner):
        a.update_session("s-1", coached_weights=[[9.0]], pattern="coached", fence=fa)
    assert _state(a) == _state(b) == before  # not a step, flag or weight of them
    assert before[1][0] == [[1.0]] and [st.id for st in b.steps("s-1")] == [first]
    # the new owner goes on, and its next step's id follows the stored ones
    third = b.add_step("s-1", "coaching", [[1.0]], [[3.0]], 7.0, 8.0, {"n": 5}, fence=fb, coached_weights=[[3.0]])
    assert third > second and [st.id for st in a.steps("s-1")] == [first, third]
    assert a.sessions()[0].coached_weights == [[3.0]]


def test_unfenced_writes_are_as_before_migration_2(backend):
    a, b = backend.open(), backend.open()
    a.save_session(_row())
    b.claim_session("s-1", "svc-b", 0)
    b.claim_session("s-1", "svc-c", 1)
    # without a fence a write does not look at the owner (a single service, tools)
    step = a.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {}, coached_weights=[[1.0]])
    a.undo_step(step, "s-1", [[0.0]])
    a.redo_step(step, "s-1", [[1.0]], pattern="original")
    a.update_session("s-1", behaviour_id="b-1")
    a.update_session("no-such-session", pattern="original")  # nothing to update: no error
    assert [(st.id, st.undone) for st in b.steps("s-1", include_undone=True)] == [(step, False)]
    row = b.sessions()[0]
    assert (row.coached_weights, row.pattern, row.behaviour_id) == ([[1.0]], "original", "b-1")
    assert b.ownership("s-1") == ("svc-c", 2)


def test_a_fenced_write_on_a_deleted_session_or_a_fence_the_store_never_gave(backend):
    a, b = backend.open(), backend.open()
    a.save_session(_row())
    fa = a.claim_session("s-1", "svc-a", 0)
    with pytest.raises(StaleOwner, match=r"has fence 1, not this service's 5 \(was the store restored"):
        a.update_session("s-1", pattern="original", fence=5)
    b.delete_session("s-1")
    with pytest.raises(StaleOwner, match="s-1 is no longer in the store") as gone:
        a.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {}, fence=fa, coached_weights=[[1.0]])
    assert gone.value.stored_fence is None and "nothing was written" in str(gone.value)
    with pytest.raises(StaleOwner):
        a.update_session("s-1", pattern="original", fence=fa)
    assert a.steps("s-1", include_undone=True) == [] and a.sessions() == []


def test_a_fenced_delete_deletes_only_while_the_fence_holds(backend):
    a, b = backend.open(), backend.open()
    a.save_session(_row())
    fa = a.claim_session("s-1", "svc-a", 0)
    step = a.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {}, fence=fa, coached_weights=[[1.0]])
    fb = b.claim_session("s-1", "svc-b", fa)  # svc-a, paused, lost it
    with pytest.raises(StaleOwner, match="svc-b"):
        a.delete_session("s-1", fence=fa)
    assert b.ownership("s-1") == ("svc-b", fb) and [s.id for s in b.steps("s-1")] == [step]
    b.delete_session("s-1", fence=fb)
    assert b.sessions() == [] and b.steps("s-1", include_undone=True) == []


def _hold_a_claim(backend):
    """A connection of another service in the middle of claiming s-1 from fence 1 (its UPDATE
    done, not committed): ``commit()`` ends it."""
    if backend.name == "sqlite":
        import sqlite3

        conn = sqlite3.connect(backend.path, isolation_level=None)
        conn.execute("BEGIN IMMEDIATE")
        conn.execute("UPDATE sessions SET owner = 'svc-b', fence = fence + 1 WHERE id = 's-1' AND fence = 1")
    else:
        import psycopg

        conn = psycopg.connect(backend.store, autocommit=True)
        conn.execute("BEGIN")
        conn.execute("UPDATE sessions SET owner = 'svc-b', fence = fence + 1 WHERE id = 's-1' AND fence = 1")

    def commit() -> None:
        conn.execute("COMMIT")
        conn.close()

    return commit


def _waits_for_a_lock(backend, pid: int | None) -> bool:
    """True once the server process ``pid`` waits for a lock (PostgreSQL, up to 30 s, polling
    the server's own view). SQLite's busy handler cannot be seen from outside: there the write
    may wait for the claim's lock or start after its commit, and either way it must be refused."""
    if pid is None:
        return True
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        rows = backend.sql("SELECT wait_event_type FROM pg_stat_activity WHERE pid = ?", (pid,))
        if rows and rows[0][0] == "Lock":
            return True
        time.sleep(0.02)
    return False


def test_a_fenced_write_that_waits_for_a_claim_in_progress_is_refused_when_the_claim_commits(backend):
    """The write's fence check is not decided on what the database held before the claim's
    commit: under PostgreSQL's READ COMMITTED the guard UPDATE waits for the claim's row lock
    and then sees the new fence; SQLite's write waits for the claim's write lock."""
    a = backend.open()
    a.save_session(_row())
    fa = a.claim_session("s-1", "svc-a", 0)
    pid = a.backend_pid() if backend.name == "postgresql" else None  # before the write takes the store's lock
    commit = _hold_a_claim(backend)
    outcome: list = []

    def write() -> None:
        try:
            outcome.append(
                a.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {}, fence=fa, coached_weights=[[1.0]])
            )
        except Exception as exc:
            outcome.append(exc)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        assert _waits_for_a_lock(backend, pid), "the fenced write never waited for the claim's lock"
        assert writer.is_alive() and outcome == []
    finally:
        commit()
        writer.join(timeout=60)
    assert len(outcome) == 1 and isinstance(outcome[0], StaleOwner), outcome
    assert "fence 2 > 1" in str(outcome[0])
    assert a.steps("s-1", include_undone=True) == [] and a.sessions()[0].coached_weights == [[0.0]]
    assert a.ownership("s-1") == ("svc-b", 2)
