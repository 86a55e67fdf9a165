"""Open the store a :class:`~server.store.location.StoreLocation` names, of either backend.

``open_store`` gives a store (:class:`~server.store.sql.StoreInterface`: SQLite's ``Store`` or
``PostgresStore``); ``check_at_start`` refuses, before anything starts, what the store itself
would refuse. The backends are imported when asked for (a SQLite deployment never loads
psycopg).
"""

from __future__ import annotations

from server.store.location import StoreLocation


def open_store(location: StoreLocation, **kwargs):
    """The store at ``location`` (SQLite ``Store`` or ``PostgresStore``; ``close()`` when done).

    Raises ``StoreDamaged`` (damaged or emptied), ``SchemaTooNew`` (written by a newer
    dmp-coach) or ``StoreUnavailable`` (PostgreSQL cannot be reached).
    """
    if location.is_sqlite:
        from server.store.db import Store

        return Store(location.data_dir, **kwargs)
    from server.store.postgres import PostgresStore

    return PostgresStore(location.url, **kwargs)


def check_at_start(location: StoreLocation) -> None:
    """Raise what opening the store would (``StoreDamaged``, ``SchemaTooNew``,
    ``StoreUnavailable``), without changing it: a missing SQLite file or an empty PostgreSQL
    database is a first start and passes."""
    from server.store.migrations import SCHEMA_VERSION, SchemaTooNew

    if location.is_sqlite:
        from server.store.integrity import check_or_raise, summary

        if location.path.exists():
            check_or_raise(location.path)
            version = summary(location.path)["schema_version"]
            if version is not None and int(version) > SCHEMA_VERSION:
                raise SchemaTooNew(location.where, int(version), SCHEMA_VERSION)
        return
    from server.store.postgres import check_at_start as pg_check

    pg_check(location.url)
