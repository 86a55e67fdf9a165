"""Persistence of sessions, coaching steps, behaviours and demonstrations: SQLite (``Store``,
the embedded default) or PostgreSQL (``server.store.postgres.PostgresStore``, a fleet's), one
interface (``StoreInterface``); ``server.store.location`` picks one from ``--store``."""

from server.store.db import DB_NAME, BehaviourRow, SessionRow, StepRow, Store
from server.store.sql import StaleOwner, StoreInterface

__all__ = ["DB_NAME", "BehaviourRow", "SessionRow", "StaleOwner", "StepRow", "Store", "StoreInterface"]
