"""One store, two backends (docs/store.md): every test here with the ``backend`` fixture runs on a
real SQLite file and on a real PostgreSQL server (tests/unit/conftest.py); the rest are one
backend's own: SQLite files made before migrations open unchanged, PostgreSQL's concurrent
migrations, crash and lost-connection behaviour, and ``dmp-coach store check``."""

from __future__ import annotations

import socket
import threading

import pytest
from typer.testing import CliRunner

from server.store import BehaviourRow, SessionRow, StoreInterface
from server.store.integrity import StoreDamaged
from server.store.location import StoreUnavailable, parse, redact
from server.store.migrations import MIGRATIONS, SCHEMA_VERSION, Migration, SchemaTooNew
from tests.support.rows import session_row

#: a migration after the last one (what a newer dmp-coach would add)
NEXT = SCHEMA_VERSION + 1
EXTRA = Migration(
    NEXT, "a test table", sqlite=("CREATE TABLE extra (x INTEGER)",), postgresql=("CREATE TABLE extra (x INTEGER)",)
)
FAILING = Migration(
    NEXT,
    "fails half-way",
    sqlite=("CREATE TABLE extra (x INTEGER)", "INSERT INTO no_such_table VALUES (1)"),
    postgresql=("CREATE TABLE extra (x INTEGER)", "INSERT INTO no_such_table VALUES (1)"),
)


def _row(sid: str = "s-1", **kw) -> SessionRow:
    return session_row(sid, **{"params": {"n_kernels": 25}, **kw})


def _tables(backend) -> set[str]:
    if backend.name == "sqlite":
        return {r[0] for r in backend.sql("SELECT name FROM sqlite_master WHERE type = 'table'")}
    return {r[0] for r in backend.sql("SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'")}


def _check(*args: str):
    from server.store.commands import store_app

    return CliRunner().invoke(store_app, list(args))


@pytest.fixture(autouse=True)
def _no_store_from_the_environment(monkeypatch):
    monkeypatch.delenv("DMP_COACH_STORE", raising=False)


# --- the same interface and behaviour on both ------------------------------------------------


def test_both_backends_are_one_interface_at_the_current_schema(backend):
    store = backend.open()
    assert isinstance(store, StoreInterface) and store.backend == backend.name
    assert store.schema_version() == SCHEMA_VERSION
    assert _tables(backend) >= {"meta", "sessions", "steps", "behaviours", "demonstrations"}


def test_undo_redo_and_the_redo_stack_survive_a_reopen(backend):
    store = backend.open()
    store.save_session(_row())
    a = store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {"n": 1}, coached_weights=[[1.0]])
    b = store.add_step("s-1", "coaching", [[1.0]], [[2.0]], 3.0, 4.0, {"n": 2}, coached_weights=[[2.0]])
    c = store.add_step(
        "s-1",
        "load",
        [[2.0]],
        [[3.0]],
        5.0,
        5.0,
        {"previous_behaviour_id": None},
        coached_weights=[[3.0]],
        behaviour_id="b-1",
    )
    store.undo_step(c, "s-1", [[2.0]], behaviour_id=None)
    store.undo_step(b, "s-1", [[1.0]])
    assert [st.id for st in store.steps("s-1")] == [a]
    assert [st.id for st in store.redo_stack("s-1")] == [c, b]  # the most recently undone last
    store.redo_step(b, "s-1", [[2.0]])
    store.close()
    store = backend.open()
    assert [st.id for st in store.steps("s-1")] == [a, b]
    assert [(st.id, st.undone) for st in store.steps("s-1", include_undone=True)] == [(a, False), (b, False), (c, True)]
    assert [st.id for st in store.redo_stack("s-1")] == [c]
    row = store.sessions()[0]
    assert row.coached_weights == [[2.0]] and row.behaviour_id is None
    d = store.add_step("s-1", "coaching", [[2.0]], [[4.0]], 6.0, 7.0, {}, coached_weights=[[4.0]])
    assert d > c and store.redo_stack("s-1") == []  # a new step discards the undone ones for redo
    step = store.steps("s-1")[-1]
    assert (step.kind, step.weights_before, step.weights_after, step.started_at, step.finished_at) == (
        "coaching",
        [[2.0]],
        [[4.0]],
        6.0,
        7.0,
    )


def test_sessions_are_replaced_updated_and_read_back_exactly(backend):
    store = backend.open()
    weights = [[0.1, -0.0, 1e-300, 2.5e17], [1 / 3, -7.0, 0.0, 123456.789]]
    first = _row(coached_weights=weights)
    store.save_session(first)
    store.save_session(_row("s-2"))
    store.save_session(
        _row(robot_id="r9", calibration={"rotation": [[1, 0], [0, 1]], "rms_m": 0.001}, created_at=first.created_at)
    )  # the same id again: replaced, not added
    rows = {r.id: r for r in store.sessions()}
    assert sorted(rows) == ["s-1", "s-2"] and rows["s-1"].robot_id == "r9"
    assert rows["s-1"].calibration == {"rotation": [[1, 0], [0, 1]], "rms_m": 0.001}
    assert rows["s-1"].created_at == first.created_at and rows["s-1"].params == {"n_kernels": 25}
    store.update_session("s-2", coached_weights=weights, pattern="original", behaviour_id="b-7", calibration=None)
    with pytest.raises(KeyError):
        store.update_session("s-2", token_hash="x")
    store.update_session("no-such-session", pattern="original")  # nothing to update: no error, no row
    store.close()
    store = backend.open()
    rows = {r.id: r for r in store.sessions()}
    assert sorted(rows) == ["s-1", "s-2"]
    assert rows["s-2"].coached_weights == weights and str(rows["s-2"].coached_weights[0][1]) == "-0.0"
    assert (rows["s-2"].pattern, rows["s-2"].behaviour_id, rows["s-2"].calibration) == ("original", "b-7", None)
    assert rows["s-2"].updated_at >= rows["s-2"].created_at


def test_behaviours_round_trip(backend):
    store = backend.open()
    w = [[0.01 * i for i in range(5)] for _ in range(3)]
    for i, name in enumerate(["second", "first"]):
        store.add_behaviour(
            BehaviourRow(
                id=f"b-{i}",
                name=name,
                robot_model="planar3",
                n_joints=3,
                n_kernels=5,
                weights=w,
                parameters={"alpha": 8.0},
                created_at=10.0 - i,
                provenance={"session_id": "s-1", "steps": [1, 2]},
            )
        )
    with pytest.raises(Exception):  # the id is the primary key
        store.add_behaviour(store.behaviour("b-0"))
    assert [b.name for b in store.behaviours()] == ["first", "second"]  # oldest first
    b = store.behaviour("b-0")
    assert b.weights == w and b.parameters == {"alpha": 8.0} and b.summary()["steps"] == 2
    assert store.behaviour("b-9") is None


def _refuse_pattern(backend, pattern: str) -> None:
    """A database-side refusal of one session update (the second statement of a transaction)."""
    if backend.name == "sqlite":
        backend.sql(
            f"CREATE TRIGGER refuse BEFORE UPDATE ON sessions WHEN NEW.pattern = '{pattern}'"
            " BEGIN SELECT RAISE(ABORT, 'refused by the test'); END"
        )
    else:
        backend.sql(f"ALTER TABLE sessions ADD CONSTRAINT refuse CHECK (pattern <> '{pattern}')")


def test_a_transaction_the_database_refuses_half_way_writes_nothing(backend):
    store = backend.open()
    store.save_session(_row())
    a = store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {}, coached_weights=[[1.0]])
    _refuse_pattern(backend, "refused")
    with pytest.raises(Exception, match="refuse"):  # the step's INSERT ran, then its session UPDATE failed
        store.add_step("s-1", "coaching", [[1.0]], [[2.0]], 3.0, 4.0, {}, coached_weights=[[2.0]], pattern="refused")
    with pytest.raises(Exception, match="refuse"):
        store.undo_step(a, "s-1", [[0.0]], pattern="refused")
    assert [(st.id, st.undone) for st in store.steps("s-1", include_undone=True)] == [(a, False)]
    assert store.sessions()[0].coached_weights == [[1.0]]
    b = store.add_step("s-1", "coaching", [[1.0]], [[2.0]], 3.0, 4.0, {}, coached_weights=[[2.0]])  # still usable
    assert b > a and [st.id for st in store.steps("s-1")] == [a, b]


# --- migrations ------------------------------------------------------------------------------


def test_a_new_migration_is_applied_once_at_open_and_an_older_dmp_coach_refuses_the_result(backend):
    store = backend.open()
    store.save_session(_row())
    store.close()
    store = backend.open(migrations=MIGRATIONS + (EXTRA,))
    assert store.schema_version() == NEXT and "extra" in _tables(backend)
    assert [r.id for r in store.sessions()] == ["s-1"]
    store.close()
    backend.open(migrations=MIGRATIONS + (EXTRA,)).close()  # not applied twice (CREATE TABLE would fail)
    with pytest.raises(SchemaTooNew, match=f"schema version {NEXT}, newer than this dmp-coach knows"):
        backend.open()
    result = _check(
        "check", "--data-dir", str(backend.data_dir), *(["--store", backend.store] if backend.store else [])
    )
    assert result.exit_code == 1 and "newer than this dmp-coach" in result.output


def test_a_failing_migration_leaves_the_version_it_had(backend):
    store = backend.open()
    store.save_session(_row())
    store.close()
    with pytest.raises(Exception, match="no_such_table"):
        backend.open(migrations=MIGRATIONS + (FAILING,))
    assert "extra" not in _tables(backend)  # its first statement was rolled back with it
    store = backend.open()
    assert store.schema_version() == SCHEMA_VERSION and [r.id for r in store.sessions()] == ["s-1"]


def test_a_new_database_is_made_by_all_the_migrations(backend):
    store = backend.open(migrations=MIGRATIONS + (EXTRA,))
    assert store.schema_version() == NEXT and "extra" in _tables(backend)


def _columns(backend, table: str) -> list[str]:
    if backend.name == "sqlite":
        return [r[1] for r in backend.sql(f"PRAGMA table_info({table})")]
    return [
        r[0]
        for r in backend.sql(
            "SELECT column_name FROM information_schema.columns WHERE table_schema = current_schema()"
            " AND table_name = ? ORDER BY ordinal_position",
            (table,),
        )
    ]


def test_a_version_1_database_is_migrated_to_session_ownership_keeping_its_rows(backend):
    """Migration 2: every session of a version-1 store is kept, unclaimed (owner NULL, fence 0);
    a dmp-coach that knows only version 1 then refuses the store."""
    backend.open(migrations=MIGRATIONS[:1]).close()
    assert "owner" not in _columns(backend, "sessions")
    for sid, robot in (("s-1", "r1"), ("s-2", "r2")):  # as version 1 wrote them (no owner, fence)
        backend.sql(
            "INSERT INTO sessions(id, robot_id, model, params, token_hash, created_at, updated_at, coached_weights,"
            " pattern, behaviour_id, calibration) VALUES (?, ?, 'planar3', '{}', 'h', 1.0, 2.0, '[[0.5]]',"
            " 'coached', 'b-1', '{\"rms_m\": 0.001}')",
            (sid, robot),
        )
    backend.sql(
        "INSERT INTO steps(session_id, kind, weights_before, weights_after, started_at, finished_at, summary)"
        " VALUES ('s-1', 'coaching', '[[0.0]]', '[[0.5]]', 1.0, 2.0, '{\"n\": 1}')"
    )
    store = backend.open()
    assert store.schema_version() == SCHEMA_VERSION == 2
    assert _columns(backend, "sessions")[-2:] == ["owner", "fence"]
    rows = store.sessions()
    assert [(r.id, r.robot_id, r.owner, r.fence) for r in rows] == [("s-1", "r1", None, 0), ("s-2", "r2", None, 0)]
    assert (rows[0].coached_weights, rows[0].behaviour_id, rows[0].calibration) == ([[0.5]], "b-1", {"rms_m": 0.001})
    assert [st.summary for st in store.steps("s-1")] == [{"n": 1}]
    assert store.ownerships() == {"s-1": (None, 0), "s-2": (None, 0)}
    assert store.claim_session("s-1", "svc-a", 0) == 1  # unclaimed sessions are claimed from fence 0
    store.close()
    store = backend.open()  # migrated once: the claim is still there
    assert store.schema_version() == 2 and store.ownership("s-1") == ("svc-a", 1)
    store.close()
    with pytest.raises(SchemaTooNew, match="schema version 2, newer than this dmp-coach knows \\(1\\)"):
        backend.open(migrations=MIGRATIONS[:1])


#: version 1 as dmp-coach wrote it before there were migrations (its _SCHEMA), frozen here
_V1_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (id TEXT PRIMARY KEY, robot_id TEXT NOT NULL, model TEXT NOT NULL,
    params TEXT NOT NULL, token_hash TEXT NOT NULL, created_at REAL NOT NULL, updated_at REAL NOT NULL,
    coached_weights TEXT NOT NULL, pattern TEXT NOT NULL DEFAULT 'coached', behaviour_id TEXT, calibration TEXT);
CREATE TABLE IF NOT EXISTS steps (id INTEGER PRIMARY KEY AUTOINCREMENT, session_id TEXT NOT NULL, kind TEXT NOT NULL,
    weights_before TEXT NOT NULL, weights_after TEXT NOT NULL, started_at REAL NOT NULL, finished_at REAL NOT NULL,
    summary TEXT NOT NULL, undone INTEGER NOT NULL DEFAULT 0, undone_at REAL);
CREATE INDEX IF NOT EXISTS steps_session ON steps(session_id, id);
CREATE TABLE IF NOT EXISTS behaviours (id TEXT PRIMARY KEY, name TEXT NOT NULL, robot_model TEXT NOT NULL,
    n_joints INTEGER NOT NULL, n_kernels INTEGER NOT NULL, weights TEXT NOT NULL, parameters TEXT NOT NULL,
    provenance TEXT NOT NULL, created_at REAL NOT NULL);
CREATE TABLE IF NOT EXISTS demonstrations (id TEXT PRIMARY KEY, robot_id TEXT NOT NULL, model TEXT NOT NULL,
    meta TEXT NOT NULL, time BLOB NOT NULL, positions BLOB NOT NULL, created_at REAL NOT NULL);
INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', '1');
INSERT INTO sessions VALUES ('s-1', 'r1', 'planar3', '{}', 'h', 1.0, 2.0, '[[0.5]]', 'coached', NULL, NULL);
INSERT INTO steps(session_id, kind, weights_before, weights_after, started_at, finished_at, summary, undone)
    VALUES ('s-1', 'coaching', '[[0.0]]', '[[0.5]]', 1.0, 2.0, '{}', 0);
INSERT INTO behaviours VALUES ('b-1', 'b', 'planar3', 1, 1, '[[0.5]]', '{}', '{}', 3.0);
"""


def _snapshot(path) -> dict:
    import sqlite3

    db = sqlite3.connect(path)
    try:
        tables = [r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        return {
            "schema": db.execute("SELECT type, name, sql FROM sqlite_master ORDER BY name").fetchall(),
            "cookie": db.execute("PRAGMA schema_version").fetchone()[0],
            "user_version": db.execute("PRAGMA user_version").fetchone()[0],
            "rows": {t: db.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall() for t in tables},
        }
    finally:
        db.close()


def _v1_file(data_dir):
    import sqlite3

    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / "dmp-coach.sqlite3"
    db = sqlite3.connect(path, isolation_level=None)
    db.executescript(_V1_SCHEMA)
    db.execute("PRAGMA journal_mode=WAL")
    db.close()
    return path


def test_a_sqlite_database_made_before_migrations_is_migrated_keeping_every_row(tmp_path):
    import sqlite3

    from server.store import Store

    path = _v1_file(tmp_path)
    before = _snapshot(path)
    store = Store(tmp_path)
    assert store.schema_version() == SCHEMA_VERSION and [s.id for s in store.steps("s-1")] == [1]
    assert [(r.id, r.owner, r.fence) for r in store.sessions()] == [("s-1", None, 0)]
    store.close()
    after = _snapshot(path)
    # every row kept as it was, the sessions' with migration 2's two columns (unclaimed)
    assert after["rows"]["sessions"] == [(*row, None, 0) for row in before["rows"]["sessions"]]
    assert {t: r for t, r in after["rows"].items() if t not in ("sessions", "meta")} == {
        t: r for t, r in before["rows"].items() if t not in ("sessions", "meta")
    }
    assert after["rows"]["meta"] == [("schema_version", str(SCHEMA_VERSION))]
    # not a table or index but the sessions table changed, nor is anything changed at the next open
    assert [e for e in after["schema"] if e[1] != "sessions"] == [e for e in before["schema"] if e[1] != "sessions"]
    Store(tmp_path).close()
    assert _snapshot(path) == after
    # older still: version 1 before its demonstrations table, which the code then added at open
    older = _v1_file(tmp_path / "older")
    sqlite3.connect(older, isolation_level=None).execute("DROP TABLE demonstrations").connection.close()
    Store(older.parent).close()
    assert _snapshot(older)["rows"]["demonstrations"] == [] and _snapshot(older)["rows"]["meta"] == [
        ("schema_version", str(SCHEMA_VERSION))
    ]


# --- choosing the store ----------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_store_url_chooses_the_backend_and_never_shows_a_password(tmp_path, monkeypatch):
    from server.settings import get_settings

    assert parse(None, tmp_path).path == tmp_path / "dmp-coach.sqlite3"
    assert parse("sqlite", tmp_path).is_sqlite and parse("  ", tmp_path).is_sqlite
    pg = parse("postgresql://coach:sekret@db.example:5433/dmp?sslmode=require", tmp_path)
    assert pg.backend == "postgresql" and pg.url.endswith("sslmode=require")
    assert pg.where == "postgresql://coach:***@db.example:5433/dmp?sslmode=require"
    assert parse("postgres://h/db", tmp_path).backend == "postgresql"
    assert redact("postgresql://h/db?user=u&password=sekret") == "postgresql://h/db?user=u&password=***"
    with pytest.raises(ValueError, match="expected 'sqlite'"):
        parse("mysql://u:sekret@h/db", tmp_path)
    with pytest.raises(ValueError) as bad:
        parse("mysql://u:sekret@h/db", tmp_path)
    assert "sekret" not in str(bad.value)
    monkeypatch.setenv("DMP_COACH_STORE", "postgresql://h/db")
    assert get_settings().store == "postgresql://h/db" and get_settings(store="sqlite").store == "sqlite"
    # nothing listens there: one line naming the store, without its password
    from server.store.postgres import PostgresStore

    with pytest.raises(StoreUnavailable) as down:
        PostgresStore(f"postgresql://coach:sekret@127.0.0.1:{_free_port()}/dmp")
    assert "cannot reach the PostgreSQL store postgresql://coach:***@127.0.0.1" in str(down.value)
    assert "sekret" not in str(down.value) and "\n" not in str(down.value)


def test_up_hands_the_store_to_the_service_in_its_environment(tmp_path):
    from server.stack.commands import build_plan

    url = "postgresql://coach:sekret@db/dmp"
    plan = {
        s.name: s
        for s in build_plan(
            data_dir=tmp_path, api_port=1, zenoh_port=2, robots=["planar3"], meshcat=False, meshcat_port=3, store=url
        )
    }
    assert plan["service"].env["DMP_COACH_STORE"] == url
    assert all("sekret" not in " ".join(s.argv) for s in plan.values())
    default = build_plan(data_dir=tmp_path, api_port=1, zenoh_port=2, robots=["planar3"], meshcat=False, meshcat_port=3)
    assert [s.env.get("DMP_COACH_STORE") for s in default if s.name == "service"] == [""]


def test_backup_and_restore_send_a_postgresql_store_to_pg_dump(tmp_path):
    for args in (["backup", str(tmp_path / "b.sqlite3")], ["restore", str(tmp_path / "b.sqlite3")]):
        result = _check(*args, "--data-dir", str(tmp_path), "--store", "postgresql://127.0.0.1/dmp")
        assert result.exit_code == 2 and "pg_dump" in result.output
    result = _check("check", "--data-dir", str(tmp_path), "--store", "redis://x")
    assert result.exit_code == 2 and "expected 'sqlite'" in result.output


# --- PostgreSQL's own ------------------------------------------------------------------------


@pytest.fixture
def pg_url(postgres_server):
    name = postgres_server.database()
    yield postgres_server.url(name)
    postgres_server.drop(name)


def test_services_starting_at_once_on_an_empty_database_migrate_one_after_the_other(pg_url):
    from server.store.postgres import PostgresStore

    start = threading.Barrier(4)
    stores, errors = [], []

    def open_one() -> None:
        start.wait(timeout=60)
        try:
            stores.append(PostgresStore(pg_url))
        except Exception as exc:  # pragma: no cover - the failure this test looks for
            errors.append(exc)

    threads = [threading.Thread(target=open_one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    try:
        assert errors == [] and len(stores) == 4
        assert {s.schema_version() for s in stores} == {SCHEMA_VERSION}
        stores[0].save_session(_row())
        assert [r.id for r in stores[3].sessions()] == ["s-1"]  # one database, seen by every service
    finally:
        for s in stores:
            s.close()


def test_an_acknowledged_step_survives_a_server_crash_and_the_store_reconnects(postgres_server, pg_url):
    from server.store.postgres import PostgresStore

    store = PostgresStore(pg_url)
    try:
        store.save_session(_row())
        a = store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {"n": 1}, coached_weights=[[1.0]])
        postgres_server.restart("immediate")  # as a crash: no checkpoint, the WAL is replayed at start
        # the old connection is gone: the write fails on it before its COMMIT, and runs once on a new one
        b = store.add_step("s-1", "coaching", [[1.0]], [[2.0]], 3.0, 4.0, {"n": 2}, coached_weights=[[2.0]])
        assert [st.id for st in store.steps("s-1")] == [a, b]
    finally:
        store.close()
    again = PostgresStore(pg_url)
    try:
        assert [st.summary for st in again.steps("s-1")] == [{"n": 1}, {"n": 2}]
        assert again.sessions()[0].coached_weights == [[2.0]]
    finally:
        again.close()


def test_a_connection_cut_between_operations_costs_no_operation_and_doubles_none(postgres_server, pg_url):
    from server.store.postgres import PostgresStore

    store = PostgresStore(pg_url)
    try:
        store.save_session(_row())
        for i in range(3):
            pid = store.backend_pid()
            with postgres_server.admin() as admin:  # returns once the backend is gone (up to 30 s)
                assert admin.execute("SELECT pg_terminate_backend(%s, 30000)", (pid,)).fetchone()[0]
            if i == 1:
                assert [r.id for r in store.sessions()] == ["s-1"]  # a read on a cut connection
            store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {"i": i})
        assert [st.summary for st in store.steps("s-1")] == [{"i": 0}, {"i": 1}, {"i": 2}]
    finally:
        store.close()


def test_store_check_of_a_postgresql_store(postgres_server, pg_url):
    from server.store.opening import check_at_start
    from server.store.postgres import PostgresStore

    down = _check("check", "--store", f"postgresql://coach:sekret@127.0.0.1:{_free_port()}/dmp")
    assert down.exit_code == 1 and "cannot reach" in down.output and "sekret" not in down.output
    empty = _check("check", "--store", pg_url)
    assert empty.exit_code == 1 and "no dmp-coach schema" in empty.output
    check_at_start(parse(pg_url, "."))  # an empty database is a first start
    store = PostgresStore(pg_url)
    store.save_session(_row())
    for i in range(3):
        store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {})
    store.close()
    with_password = pg_url.replace("postgres@", "postgres:sekret@")  # trust authentication ignores it
    ok = _check("check", "--store", with_password)
    assert ok.exit_code == 0, ok.output
    assert "(PostgreSQL 1" in ok.output
    assert f"schema {SCHEMA_VERSION}; 1 session(s), 3 step(s), 0 behaviour(s)" in ok.output
    assert "sekret" not in ok.output and "postgres:***@" in ok.output
    # a restore that left the step id sequence behind its steps: the next step would be refused
    import psycopg

    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("SELECT setval(pg_get_serial_sequence('steps', 'id'), 1)")
    behind = _check("check", "--store", pg_url)
    assert behind.exit_code == 1 and "is behind the largest step id (3)" in behind.output
    with pytest.raises(StoreDamaged, match="refusing to start on it.*pg_dump"):
        PostgresStore(pg_url)
    with pytest.raises(StoreDamaged):
        check_at_start(parse(pg_url, "."))
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("SELECT setval(pg_get_serial_sequence('steps', 'id'), 3)")
        conn.execute("UPDATE steps SET undone = 1 WHERE id = 2")  # undone without undone_at
        conn.execute("DELETE FROM sessions")  # its steps are left without a session
    odd = _check("check", "--store", pg_url)
    assert odd.exit_code == 1 and "1 step(s) whose undone flag and undone_at disagree" in odd.output
    assert "note: 3 step(s) of no session (removed at the next start)" in odd.output
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("DROP TABLE behaviours")
    gone = _check("check", "--store", pg_url)
    assert gone.exit_code == 1 and "tables missing: behaviours" in gone.output
    with pytest.raises(StoreDamaged, match="tables missing: behaviours"):
        PostgresStore(pg_url)


def test_a_postgresql_database_of_another_program_is_refused(pg_url):
    import psycopg

    from server.store.postgres import PostgresStore

    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("CREATE TABLE sessions (x INTEGER)")
    with pytest.raises(StoreDamaged, match="no meta table"):
        PostgresStore(pg_url)
    with psycopg.connect(pg_url, autocommit=True) as conn:  # refused before anything was created
        tables = {
            r[0] for r in conn.execute("SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'")
        }
    assert tables == {"sessions"}


def test_two_stores_in_one_database_each_in_its_own_schema(pg_url):
    """What docs/store.md says for services that must not share sessions: one schema each,
    chosen in the URL (``options=-csearch_path=NAME``)."""
    import psycopg

    from server.store.postgres import PostgresStore

    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute("CREATE SCHEMA coach_a")
        conn.execute("CREATE SCHEMA coach_b")
    a = PostgresStore(f"{pg_url}?options=-csearch_path%3Dcoach_a")
    b = PostgresStore(f"{pg_url}?options=-csearch_path%3Dcoach_b")
    try:
        a.save_session(_row("s-a"))
        b.save_session(_row("s-b"))
        assert [r.id for r in a.sessions()] == ["s-a"] and [r.id for r in b.sessions()] == ["s-b"]
        with psycopg.connect(pg_url, autocommit=True) as conn:
            schemas = {
                r[0]
                for r in conn.execute("SELECT table_schema FROM information_schema.tables WHERE table_name = 'steps'")
            }
        assert schemas == {"coach_a", "coach_b"}
    finally:
        a.close()
        b.close()


def test_a_pg_dump_of_a_running_store_restores_into_one_that_checks_ok_and_goes_on(postgres_server, pg_url, tmp_path):
    """docs/store.md's PostgreSQL backup: pg_dump while the store is open, pg_restore into an
    empty database, store check, and the next step's id follows the restored ones."""
    import subprocess

    from server.store.postgres import PostgresStore

    store = PostgresStore(pg_url)
    store.save_session(_row())
    ids = [store.add_step("s-1", "coaching", [[0.0]], [[float(i)]], 1.0, 2.0, {"i": i}) for i in range(3)]
    dump = tmp_path / "dmp-coach.dump"
    subprocess.run(
        [str(postgres_server.bin / "pg_dump"), "--format=custom", f"--file={dump}", pg_url],
        check=True,
        capture_output=True,
        timeout=120,
    )
    store.close()
    restored = postgres_server.database()
    try:
        url = postgres_server.url(restored)
        subprocess.run(
            [str(postgres_server.bin / "pg_restore"), "--no-owner", f"--dbname={url}", str(dump)],
            check=True,
            capture_output=True,
            timeout=120,
        )
        ok = _check("check", "--store", url)
        assert ok.exit_code == 0 and "1 session(s), 3 step(s)" in ok.output, ok.output
        again = PostgresStore(url)
        try:
            assert [st.id for st in again.steps("s-1")] == ids
            assert again.add_step("s-1", "coaching", [[0.0]], [[9.0]], 3.0, 4.0, {}) > ids[-1]
        finally:
            again.close()
    finally:
        postgres_server.drop(restored)
