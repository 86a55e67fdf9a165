"""SQLite persistence of sessions, coaching steps and behaviours (``Store``)."""

from server.store.db import DB_NAME, BehaviourRow, SessionRow, StepRow, Store

__all__ = ["DB_NAME", "BehaviourRow", "SessionRow", "StepRow", "Store"]
