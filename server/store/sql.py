"""The store's interface (``StoreInterface``) and what its two backends share (``SqlStore``).

``server.store.db.Store`` (SQLite, the embedded default) and ``server.store.postgres.
PostgresStore`` (a fleet's shared database) are both a ``SqlStore``: the same tables
(:mod:`server.store.migrations`), the same SQL for every operation, written with ``?``
placeholders, and the same decoding of rows into :mod:`server.store.rows`. A backend supplies
the connection: ``_in_transaction`` (work in one transaction, on which ``_tx`` runs its
statements), ``_fetchall`` / ``_fetchone`` and ``_execute`` (one statement on its own), plus the
few statements the two dialects spell differently (``_UPSERT_SESSION``).

Every write that belongs together is one transaction: a finished step and the session's new
weights, an undo and the weights it gives back, a session and its steps deleted. When the call
returns the transaction is committed and durable (SQLite ``synchronous=FULL``, PostgreSQL
``synchronous_commit=on``); when it raises nothing of it was written, except where PostgreSQL
lost the connection during ``COMMIT`` itself (then the outcome is unknown and the call raises:
the step is not acknowledged).

Ownership (migration 2, docs/store.md "Ownership and fencing"): services sharing one store each
own some of its sessions. ``claim_session`` is a compare-and-set on the session's fencing number
(``fence``), raised by one at every claim, as the leases of Chubby or etcd; a write given the
``fence`` its service's claim returned happens only while the stored one is still that,
otherwise it writes nothing and raises ``StaleOwner``: a service that lost a session (paused,
cut off) cannot overwrite what the new owner wrote.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from server.store.rows import BehaviourRow, SessionRow, StepRow, to_json

_j = to_json

#: One statement of a transaction: ``run(sql, args, returning_id=False)`` -> (rows it changed,
#: the id of the row an INSERT made when ``returning_id``).
Run = Callable[..., tuple[int, int | None]]


class StaleOwner(RuntimeError):
    """A fenced write refused: the session's stored fence is no longer the writer's.

    Another service claimed the session since (``stored_fence > fence``), or deleted it
    (``stored_fence`` None); nothing of the write was stored. ``str()`` is one line.
    """

    def __init__(self, session_id: str, fence: int, stored_fence: int | None, *, owner: str | None = None):
        self.session_id, self.fence, self.stored_fence, self.owner = session_id, fence, stored_fence, owner
        if stored_fence is None:
            what = "is no longer in the store (another service deleted it)"
        elif stored_fence > fence:
            by = f", {owner}" if owner else ""
            what = f"was taken over by another service{by} (fence {stored_fence} > {fence})"
        else:  # fences only grow: a store restored from a backup older than the claim
            what = f"has fence {stored_fence}, not this service's {fence} (was the store restored from a backup?)"
        super().__init__(f"the session {session_id} {what}: this service no longer owns it; nothing was written")


class _NoRowChanged(Exception):
    """A transaction's guard statement changed no row (the transaction is rolled back)."""


@runtime_checkable
class StoreInterface(Protocol):
    """What the service uses of a store, whichever backend it is (``open_store`` makes one).

    The demonstration functions of :mod:`server.store.demonstrations` take any of them too.
    """

    #: ``"sqlite"`` or ``"postgresql"``
    backend: str
    #: what messages name: the SQLite file, or the PostgreSQL URL without its password
    where: str

    def close(self) -> None: ...

    def schema_version(self) -> int: ...

    def save_session(self, row: SessionRow) -> None: ...

    def update_session(self, session_id: str, *, fence: int | None = None, **fields) -> None: ...

    def delete_session(self, session_id: str, *, fence: int | None = None) -> None: ...

    def sessions(self) -> list[SessionRow]: ...

    def readable_sessions(self) -> tuple[list[SessionRow], list[dict]]: ...

    def add_step(
        self,
        session_id: str,
        kind: str,
        weights_before,
        weights_after,
        started_at: float,
        finished_at: float,
        summary: dict,
        *,
        fence: int | None = None,
        **session_fields,
    ) -> int: ...

    def undo_step(
        self, step_id: int, session_id: str, coached_weights, *, fence: int | None = None, **session_fields
    ) -> None: ...

    def redo_step(
        self, step_id: int, session_id: str, coached_weights, *, fence: int | None = None, **session_fields
    ) -> None: ...

    def redo_stack(self, session_id: str) -> list[StepRow]: ...

    def steps(self, session_id: str, *, include_undone: bool = False) -> list[StepRow]: ...

    def claim_session(self, session_id: str, service_id: str, fence: int) -> int | None: ...

    def ownership(self, session_id: str) -> tuple[str | None, int] | None: ...

    def ownerships(self) -> dict[str, tuple[str | None, int]]: ...

    def session_of_robot(self, robot_id: str) -> str | None: ...

    def add_behaviour(self, row: BehaviourRow) -> None: ...

    def behaviour(self, behaviour_id: str) -> BehaviourRow | None: ...

    def behaviours(self) -> list[BehaviourRow]: ...


class SqlStore:
    """The operations of the store on the connection a subclass provides (see the module doc)."""

    backend = "sql"
    where = ""

    #: ``INSERT`` a whole session row, replacing one with the same id (13 placeholders)
    _UPSERT_SESSION = ""

    # --- what a backend provides -----------------------------------------------------------

    def close(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _in_transaction(self, work: Callable[[Run], object]):
        """``work(run)`` in one transaction, committed when it returns, rolled back when it
        raises; what it returns. ``run`` executes one statement in it (see ``Run``)."""
        raise NotImplementedError  # pragma: no cover - abstract

    def _fetchall(self, sql: str, args: tuple = ()) -> list:
        """The rows of one query (each indexable by column name)."""
        raise NotImplementedError  # pragma: no cover - abstract

    def _fetchone(self, sql: str, args: tuple = ()):
        rows = self._fetchall(sql, args)
        return rows[0] if rows else None

    def _execute(self, sql: str, args: tuple = ()) -> int:
        """Run one statement as its own transaction; the number of rows it changed."""
        raise NotImplementedError  # pragma: no cover - abstract

    def _tx(
        self,
        statements: list[tuple[str, tuple]],
        *,
        returning_id: bool = False,
        guard: tuple[str, tuple] | None = None,
    ) -> int | None:
        """Run ``statements`` in one transaction; with ``returning_id`` the id of the row the
        first one (an INSERT) made.

        ``guard``: a statement run first that must change exactly one row; when it changes
        none, nothing is written and ``_NoRowChanged`` is raised.
        """

        def work(run: Run) -> int | None:
            if guard is not None and run(*guard)[0] != 1:
                raise _NoRowChanged
            rowid = None
            for i, (sql, args) in enumerate(statements):
                _, new_id = run(sql, args, returning_id=returning_id and i == 0)
                if i == 0:
                    rowid = new_id
            return rowid

        return self._in_transaction(work)

    def _fenced_tx(
        self, session_id: str, fence: int | None, statements: list[tuple[str, tuple]], *, returning_id: bool = False
    ) -> int | None:
        """``_tx``, and with a ``fence`` only while the session's stored fence is that one:
        ``StaleOwner`` otherwise, nothing written."""
        if fence is None:
            return self._tx(statements, returning_id=returning_id)
        # a no-op UPDATE rather than a SELECT: it locks the row (PostgreSQL) until the
        # transaction ends, so a claim made meanwhile waits for it, or it sees the claim
        guard = ("UPDATE sessions SET fence = fence WHERE id = ? AND fence = ?", (session_id, int(fence)))
        try:
            return self._tx(statements, returning_id=returning_id, guard=guard)
        except _NoRowChanged:
            stored = self.ownership(session_id)
            owner, stored_fence = (None, None) if stored is None else stored
            raise StaleOwner(session_id, int(fence), stored_fence, owner=owner) from None

    # --- schema ----------------------------------------------------------------------------

    def schema_version(self) -> int:
        """The schema version recorded in the database (``meta``)."""
        r = self._fetchone("SELECT value FROM meta WHERE key = 'schema_version'")
        return int(r["value"])

    # --- sessions --------------------------------------------------------------------------

    def save_session(self, row: SessionRow) -> None:
        self._tx(
            [
                (
                    self._UPSERT_SESSION,
                    (
                        row.id,
                        row.robot_id,
                        row.model,
                        _j(row.params),
                        row.token_hash,
                        row.created_at,
                        time.time(),
                        _j(row.coached_weights),
                        row.pattern,
                        row.behaviour_id,
                        None if row.calibration is None else _j(row.calibration),
                        row.owner,
                        int(row.fence),
                    ),
                )
            ]
        )

    _SESSION_FIELDS = ("coached_weights", "pattern", "behaviour_id", "calibration")

    @classmethod
    def _session_update(cls, session_id: str, fields: dict) -> tuple[str, tuple]:
        """The UPDATE statement setting ``fields`` (and ``updated_at``) of one session."""
        sets, args = [], []
        for k, v in fields.items():
            if k not in cls._SESSION_FIELDS:
                raise KeyError(k)
            sets.append(f"{k} = ?")
            args.append(v if k in ("pattern", "behaviour_id") else (None if v is None else _j(v)))
        sets.append("updated_at = ?")
        args.append(time.time())
        return f"UPDATE sessions SET {', '.join(sets)} WHERE id = ?", (*args, session_id)

    def update_session(self, session_id: str, *, fence: int | None = None, **fields) -> None:
        """Set ``fields`` of a session (none there: nothing happens, unless ``fence`` is given:
        then ``StaleOwner``, as when its stored fence is another)."""
        self._fenced_tx(session_id, fence, [self._session_update(session_id, fields)])

    def delete_session(self, session_id: str, *, fence: int | None = None) -> None:
        """Delete a session and its steps (one transaction); with a ``fence``, only while the
        session's stored fence is that one (``StaleOwner`` otherwise, nothing deleted)."""
        self._fenced_tx(
            session_id,
            fence,
            [
                ("DELETE FROM sessions WHERE id = ?", (session_id,)),
                ("DELETE FROM steps WHERE session_id = ?", (session_id,)),
            ],
        )

    def sessions(self) -> list[SessionRow]:
        return [self._session(r) for r in self._fetchall("SELECT * FROM sessions ORDER BY created_at")]

    def readable_sessions(self) -> tuple[list[SessionRow], list[dict]]:
        """The sessions whose row can be read, and for every other one what is known of it
        (``session_id``, ``robot_id``, ``model``, ``token_hash``, ``error``): the service
        restores the first and shows the second (health, API) instead of forgetting them."""
        good, bad = [], []
        for r in self._fetchall("SELECT * FROM sessions ORDER BY created_at"):
            try:
                good.append(self._session(r))
            except (ValueError, TypeError, KeyError) as exc:
                bad.append(
                    {
                        "session_id": str(r["id"]),
                        "robot_id": str(r["robot_id"]),
                        "model": str(r["model"]),
                        "token_hash": str(r["token_hash"]),
                        "error": f"its stored row is unreadable: {exc}",
                    }
                )
        return good, bad

    @staticmethod
    def _session(r) -> SessionRow:
        return SessionRow(
            id=r["id"],
            robot_id=r["robot_id"],
            model=r["model"],
            params=json.loads(r["params"]),
            token_hash=r["token_hash"],
            created_at=r["created_at"],
            updated_at=r["updated_at"],
            coached_weights=json.loads(r["coached_weights"]),
            pattern=r["pattern"],
            behaviour_id=r["behaviour_id"],
            calibration=None if r["calibration"] is None else json.loads(r["calibration"]),
            owner=r["owner"],
            fence=int(r["fence"]),
        )

    # --- ownership -------------------------------------------------------------------------

    def claim_session(self, session_id: str, service_id: str, fence: int) -> int | None:
        """Make ``service_id`` the session's owner if its stored fence is still ``fence``.

        One statement, a compare-and-set: of services claiming with the same ``fence`` exactly
        one succeeds. Returns the session's new fence (``fence + 1``), which the owner's fenced
        writes pass; None when the stored fence is another (someone claimed it first) or the
        session is gone, nothing changed.
        """
        changed = self._execute(
            "UPDATE sessions SET owner = ?, fence = fence + 1 WHERE id = ? AND fence = ?",
            (service_id, session_id, int(fence)),
        )
        return int(fence) + 1 if changed == 1 else None

    def ownership(self, session_id: str) -> tuple[str | None, int] | None:
        """The session's (owner, fence); None if there is no such session."""
        r = self._fetchone("SELECT owner, fence FROM sessions WHERE id = ?", (session_id,))
        return None if r is None else (r["owner"], int(r["fence"]))

    def ownerships(self) -> dict[str, tuple[str | None, int]]:
        """Every session's (owner, fence) by its id, in one query (a service's check, every
        second, that it still owns its sessions)."""
        return {r["id"]: (r["owner"], int(r["fence"])) for r in self._fetchall("SELECT id, owner, fence FROM sessions")}

    def session_of_robot(self, robot_id: str) -> str | None:
        """The id of a stored session of that robot (the oldest), whichever service owns it;
        None if there is none (one session per robot, across the services of a store)."""
        r = self._fetchone("SELECT id FROM sessions WHERE robot_id = ? ORDER BY created_at, id LIMIT 1", (robot_id,))
        return None if r is None else r["id"]

    # --- steps -----------------------------------------------------------------------------

    def add_step(
        self,
        session_id: str,
        kind: str,
        weights_before,
        weights_after,
        started_at: float,
        finished_at: float,
        summary: dict,
        *,
        fence: int | None = None,
        **session_fields,
    ) -> int:
        """Record a finished step and, in the same transaction, the session's new
        ``session_fields`` (``coached_weights``, ``pattern``, ``behaviour_id``); its id.

        ``fence``: only while the session's stored fence is that one; otherwise ``StaleOwner``
        and neither the step nor the session's fields are written.
        """
        statements = [
            (
                "INSERT INTO steps(session_id, kind, weights_before, weights_after, started_at, finished_at, summary)"
                " VALUES (?,?,?,?,?,?,?)",
                (session_id, kind, _j(weights_before), _j(weights_after), started_at, finished_at, _j(summary)),
            )
        ]
        if session_fields:
            statements.append(self._session_update(session_id, session_fields))
        return int(self._fenced_tx(session_id, fence, statements, returning_id=True))

    def undo_step(
        self, step_id: int, session_id: str, coached_weights, *, fence: int | None = None, **session_fields
    ) -> None:
        """Mark a step undone and, in the same transaction, set the session's weights (and
        ``session_fields``, e.g. the ``behaviour_id`` an undone load returns to); ``fence`` as
        for ``add_step``."""
        self._flag_step(step_id, session_id, True, coached_weights, session_fields, fence)

    def redo_step(
        self, step_id: int, session_id: str, coached_weights, *, fence: int | None = None, **session_fields
    ) -> None:
        """Mark an undone step done again (redo), with the session's weights it gives; ``fence``
        as for ``add_step``."""
        self._flag_step(step_id, session_id, False, coached_weights, session_fields, fence)

    def _flag_step(
        self, step_id: int, session_id: str, undone: bool, coached_weights, session_fields, fence: int | None
    ) -> None:
        fields = {"coached_weights": coached_weights, **session_fields}
        self._fenced_tx(
            session_id,
            fence,
            [
                (
                    "UPDATE steps SET undone = ?, undone_at = ? WHERE id = ?",
                    (int(undone), time.time() if undone else None, step_id),
                ),
                self._session_update(session_id, fields),
            ],
        )

    def redo_stack(self, session_id: str) -> list[StepRow]:
        """The undone steps that redo can bring back: those after the last live step, the most
        recently undone last (a new step after an undo discards the undone ones for redo)."""
        steps = self.steps(session_id, include_undone=True)
        live = [st.id for st in steps if not st.undone]
        after = max(live) if live else -1
        undone = [st for st in steps if st.undone and st.id > after]
        return sorted(undone, key=lambda st: st.id, reverse=True)

    def steps(self, session_id: str, *, include_undone: bool = False) -> list[StepRow]:
        sql = (
            "SELECT * FROM steps WHERE session_id = ?" + ("" if include_undone else " AND undone = 0") + " ORDER BY id"
        )
        return [
            StepRow(
                id=r["id"],
                session_id=r["session_id"],
                kind=r["kind"],
                weights_before=json.loads(r["weights_before"]),
                weights_after=json.loads(r["weights_after"]),
                started_at=r["started_at"],
                finished_at=r["finished_at"],
                summary=json.loads(r["summary"]),
                undone=bool(r["undone"]),
            )
            for r in self._fetchall(sql, (session_id,))
        ]

    # --- behaviours ------------------------------------------------------------------------

    def add_behaviour(self, row: BehaviourRow) -> None:
        self._tx(
            [
                (
                    "INSERT INTO behaviours(id, name, robot_model, n_joints, n_kernels, weights, parameters, provenance,"
                    " created_at) VALUES (?,?,?,?,?,?,?,?,?)",
                    (
                        row.id,
                        row.name,
                        row.robot_model,
                        row.n_joints,
                        row.n_kernels,
                        _j(row.weights),
                        _j(row.parameters),
                        _j(row.provenance),
                        row.created_at,
                    ),
                )
            ]
        )

    def behaviour(self, behaviour_id: str) -> BehaviourRow | None:
        r = self._fetchone("SELECT * FROM behaviours WHERE id = ?", (behaviour_id,))
        return None if r is None else self._behaviour(r)

    def behaviours(self) -> list[BehaviourRow]:
        return [self._behaviour(r) for r in self._fetchall("SELECT * FROM behaviours ORDER BY created_at")]

    @staticmethod
    def _behaviour(r) -> BehaviourRow:
        return BehaviourRow(
            id=r["id"],
            name=r["name"],
            robot_model=r["robot_model"],
            n_joints=r["n_joints"],
            n_kernels=r["n_kernels"],
            weights=json.loads(r["weights"]),
            parameters=json.loads(r["parameters"]),
            provenance=json.loads(r["provenance"]),
            created_at=r["created_at"],
        )

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.where}>"
