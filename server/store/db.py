"""SQLite persistence: sessions, finished coaching steps, saved behaviours.

One database file ``dmp-coach.sqlite3`` in the data directory, ``journal_mode=WAL`` and
``synchronous=FULL``: every write has reached the disk when the call returns, so a SIGKILL
of the service right after an acknowledged operation loses nothing.

Weights are stored as JSON arrays (``n_joints x n_kernels`` floats, small); every other
structured field is JSON text as well. The store is thread-safe (one connection, one lock).
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.store.integrity import check_or_raise

SCHEMA_VERSION = 1
DB_NAME = "dmp-coach.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    robot_id TEXT NOT NULL,
    model TEXT NOT NULL,
    params TEXT NOT NULL,
    token_hash TEXT NOT NULL,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    coached_weights TEXT NOT NULL,
    pattern TEXT NOT NULL DEFAULT 'coached',
    behaviour_id TEXT,
    calibration TEXT
);
CREATE TABLE IF NOT EXISTS steps (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    session_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    weights_before TEXT NOT NULL,
    weights_after TEXT NOT NULL,
    started_at REAL NOT NULL,
    finished_at REAL NOT NULL,
    summary TEXT NOT NULL,
    undone INTEGER NOT NULL DEFAULT 0,
    undone_at REAL
);
CREATE INDEX IF NOT EXISTS steps_session ON steps(session_id, id);
CREATE TABLE IF NOT EXISTS behaviours (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    robot_model TEXT NOT NULL,
    n_joints INTEGER NOT NULL,
    n_kernels INTEGER NOT NULL,
    weights TEXT NOT NULL,
    parameters TEXT NOT NULL,
    provenance TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS demonstrations (
    id TEXT PRIMARY KEY,
    robot_id TEXT NOT NULL,
    model TEXT NOT NULL,
    meta TEXT NOT NULL,
    time BLOB NOT NULL,
    positions BLOB NOT NULL,
    created_at REAL NOT NULL
);
"""


@dataclass
class SessionRow:
    id: str
    robot_id: str
    model: str
    params: dict
    token_hash: str
    created_at: float
    updated_at: float
    coached_weights: list
    pattern: str
    behaviour_id: str | None
    calibration: dict | None


@dataclass
class StepRow:
    id: int
    session_id: str
    kind: str
    weights_before: list
    weights_after: list
    started_at: float
    finished_at: float
    summary: dict
    undone: bool

    def public(self) -> dict[str, Any]:
        """The step without its weight matrices (for listings)."""
        return {
            "id": self.id,
            "session_id": self.session_id,
            "kind": self.kind,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "summary": self.summary,
            "undone": self.undone,
        }


@dataclass
class BehaviourRow:
    id: str
    name: str
    robot_model: str
    n_joints: int
    n_kernels: int
    weights: list
    parameters: dict
    provenance: dict
    created_at: float

    def summary(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "robot_model": self.robot_model,
            "n_joints": self.n_joints,
            "n_kernels": self.n_kernels,
            "created_at": self.created_at,
            "session_id": self.provenance.get("session_id"),
            "steps": len(self.provenance.get("steps", [])),
        }


def _j(obj) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def _create(path: Path) -> None:
    """A new database with the schema, made under another name and renamed into place: a file
    named ``path`` always holds the schema, so one without it was emptied (refused at start)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.new")
    tmp.unlink(missing_ok=True)
    db = sqlite3.connect(tmp, isolation_level=None)
    try:
        db.executescript(_SCHEMA)
        db.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
    finally:
        db.close()
    os.replace(tmp, path)


class Store:
    """The service's database (``Store(data_dir)``; ``close()`` when done)."""

    def __init__(self, data_dir: str | Path):
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / DB_NAME
        self._lock = threading.RLock()
        if self.path.exists():  # never start on a damaged or emptied database (docs/store.md)
            check_or_raise(self.path)
        else:
            _create(self.path)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30.0)
        self._db.row_factory = sqlite3.Row
        mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":  # pragma: no cover - e.g. a network file system
            raise RuntimeError(f"SQLite refused WAL mode on {self.path} (got {mode})")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        with self._lock:
            self._db.executescript(_SCHEMA)
            self._db.execute(
                "INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
            )
            # databases written before a session's deletion took its steps along
            self._db.execute("DELETE FROM steps WHERE session_id NOT IN (SELECT id FROM sessions)")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def pragma(self, name: str):
        with self._lock:
            return self._db.execute(f"PRAGMA {name}").fetchone()[0]

    def _tx(self, statements: list[tuple[str, tuple]]) -> int | None:
        """Run ``statements`` in one transaction; the ``lastrowid`` of the first one (an INSERT's id)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                rowid = None
                for i, (sql, args) in enumerate(statements):
                    cur = self._db.execute(sql, args)
                    if i == 0:
                        rowid = cur.lastrowid
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            return rowid

    # --- sessions -----------------------------------------------------------------------

    def save_session(self, row: SessionRow) -> None:
        self._tx(
            [
                (
                    "INSERT OR REPLACE INTO sessions(id, robot_id, model, params, token_hash, created_at, updated_at,"
                    " coached_weights, pattern, behaviour_id, calibration) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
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

    def update_session(self, session_id: str, **fields) -> None:
        self._tx([self._session_update(session_id, fields)])

    def delete_session(self, session_id: str) -> None:
        """Delete a session and its steps (one transaction)."""
        self._tx(
            [
                ("DELETE FROM sessions WHERE id = ?", (session_id,)),
                ("DELETE FROM steps WHERE session_id = ?", (session_id,)),
            ]
        )

    def sessions(self) -> list[SessionRow]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM sessions ORDER BY created_at").fetchall()
        return [self._session(r) for r in rows]

    def readable_sessions(self) -> tuple[list[SessionRow], list[dict]]:
        """The sessions whose row can be read, and for every other one what is known of it
        (``session_id``, ``robot_id``, ``model``, ``token_hash``, ``error``): the service
        restores the first and shows the second (health, API) instead of forgetting them."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM sessions ORDER BY created_at").fetchall()
        good, bad = [], []
        for r in rows:
            try:
                good.append(self._session(r))
            except (ValueError, TypeError, KeyError) as exc:
                bad.append({"session_id": str(r["id"]), "robot_id": str(r["robot_id"]), "model": str(r["model"]),
                            "token_hash": str(r["token_hash"]), "error": f"its stored row is unreadable: {exc}"})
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
        )

    # --- steps --------------------------------------------------------------------------

    def add_step(
        self,
        session_id: str,
        kind: str,
        weights_before,
        weights_after,
        started_at: float,
        finished_at: float,
        summary: dict,
        **session_fields,
    ) -> int:
        """Record a finished step and, in the same transaction, the session's new
        ``session_fields`` (``coached_weights``, ``pattern``, ``behaviour_id``); its id."""
        statements = [
            (
                "INSERT INTO steps(session_id, kind, weights_before, weights_after, started_at, finished_at, summary)"
                " VALUES (?,?,?,?,?,?,?)",
                (session_id, kind, _j(weights_before), _j(weights_after), started_at, finished_at, _j(summary)),
            )
        ]
        if session_fields:
            statements.append(self._session_update(session_id, session_fields))
        return int(self._tx(statements))

    def undo_step(self, step_id: int, session_id: str, coached_weights, **session_fields) -> None:
        """Mark a step undone and, in the same transaction, set the session's weights (and
        ``session_fields``, e.g. the ``behaviour_id`` an undone load returns to)."""
        self._flag_step(step_id, session_id, True, coached_weights, session_fields)

    def redo_step(self, step_id: int, session_id: str, coached_weights, **session_fields) -> None:
        """Mark an undone step done again (redo), with the session's weights it gives."""
        self._flag_step(step_id, session_id, False, coached_weights, session_fields)

    def _flag_step(self, step_id: int, session_id: str, undone: bool, coached_weights, session_fields) -> None:
        fields = {"coached_weights": coached_weights, **session_fields}
        self._tx(
            [
                ("UPDATE steps SET undone = ?, undone_at = ? WHERE id = ?",
                 (int(undone), time.time() if undone else None, step_id)),
                self._session_update(session_id, fields),
            ]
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
        sql = "SELECT * FROM steps WHERE session_id = ?" + ("" if include_undone else " AND undone = 0") + " ORDER BY id"
        with self._lock:
            rows = self._db.execute(sql, (session_id,)).fetchall()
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
            for r in rows
        ]

    # --- behaviours ---------------------------------------------------------------------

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
        with self._lock:
            r = self._db.execute("SELECT * FROM behaviours WHERE id = ?", (behaviour_id,)).fetchone()
        return None if r is None else self._behaviour(r)

    def behaviours(self) -> list[BehaviourRow]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM behaviours ORDER BY created_at").fetchall()
        return [self._behaviour(r) for r in rows]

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
