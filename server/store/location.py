"""Where the store lives: ``--store`` / ``DMP_COACH_STORE`` (docs/store.md, "Two backends").

* unset, empty or ``sqlite``: the SQLite file ``DATA_DIR/dmp-coach.sqlite3`` (the embedded
  default, one host);
* ``postgresql://[user[:password]@][host][:port][/dbname][?param=value...]`` (or
  ``postgres://``): a PostgreSQL database shared by a fleet, any libpq connection URL. A
  password is better kept out of the URL (and so out of ``ps``): libpq's ``PGPASSWORD`` /
  ``PGPASSFILE`` / ``~/.pgpass`` apply.

:mod:`server.store.opening` opens the store a location names. Messages name the database by
``where``: the file, or the URL with its password replaced by ``***``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

SQLITE = "sqlite"
POSTGRESQL = "postgresql"
_PG_SCHEMES = ("postgresql://", "postgres://")


class StoreUnavailable(RuntimeError):
    """The store cannot be reached (a PostgreSQL server down, a login refused): one line naming
    it (without its password) and what the server or libpq said."""


def is_unreachable(exc: BaseException) -> bool:
    """Whether ``exc`` says the store cannot be used now (PostgreSQL down or its connection
    lost, SQLite locked or its disk failing): the operation was not stored, and the caller is
    told so with a 503 (service unavailable), not a 500."""
    import sqlite3

    if isinstance(exc, (StoreUnavailable, sqlite3.OperationalError)):
        return True
    try:
        import psycopg
    except ImportError:  # pragma: no cover - psycopg is a dependency
        return False
    return isinstance(exc, psycopg.OperationalError)


def redact(url: str) -> str:
    """``url`` with the password of its user part and any ``password=`` parameter as ``***``."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return "<an unparsable URL>"
    netloc = parts.netloc
    if "@" in netloc:
        user, host = netloc.rsplit("@", 1)
        if ":" in user:
            user = user.split(":", 1)[0] + ":***"
        netloc = f"{user}@{host}"
    query = parts.query
    if query:
        pairs = [(k, "***" if k.lower() == "password" else v) for k, v in parse_qsl(query, keep_blank_values=True)]
        query = urlencode(pairs, safe="*/:")
    return urlunsplit((parts.scheme, netloc, parts.path, query, parts.fragment))


@dataclass(frozen=True)
class StoreLocation:
    """A parsed ``--store``: the backend, and the SQLite file or the PostgreSQL URL."""

    backend: str
    data_dir: Path
    url: str | None = None

    @property
    def path(self) -> Path:
        """The SQLite file (SQLite only)."""
        from server.store.db import DB_NAME

        if self.backend != SQLITE:
            raise ValueError("a PostgreSQL store has no file")
        return self.data_dir / DB_NAME

    @property
    def where(self) -> str:
        return str(self.path) if self.backend == SQLITE else redact(self.url or "")

    @property
    def is_sqlite(self) -> bool:
        return self.backend == SQLITE


def parse(store: str | None, data_dir: str | Path) -> StoreLocation:
    """The location ``--store`` names (``None`` or ``""``: the SQLite file in ``data_dir``)."""
    text = (store or "").strip()
    data_dir = Path(data_dir).expanduser()
    if text in ("", SQLITE):
        return StoreLocation(SQLITE, data_dir)
    if text.lower().startswith(_PG_SCHEMES):
        return StoreLocation(POSTGRESQL, data_dir, text)
    raise ValueError(
        f"--store {redact(text)!r}: expected 'sqlite' (the file in the data dir) or a PostgreSQL "
        f"URL postgresql://[user@]host[:port]/dbname (docs/store.md)"
    )
