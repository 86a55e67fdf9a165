"""A throw-away PostgreSQL server for the fleet benchmark and the store tests: Debian's
``postgresql`` package, a cluster in a temporary directory, on a free port (its Unix socket in
that directory too), stopped and removed at the end.

``PostgresServer.start()`` runs ``initdb`` (as the ``postgres`` user when run as root, with
``runuser``) and ``pg_ctl start -w``, which returns once the server accepts connections; no
sleeps. ``database()`` makes a new, empty database and ``url()`` names it. With ``netns`` the
server runs on a namespaced host (``server.bench.hosts``), listening on its address; this
process still reaches it through the socket in its directory (``admin``).
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path

from server.bench.common import free_port


def binaries() -> Path | None:
    """The newest ``/usr/lib/postgresql/<version>/bin`` that has ``initdb`` and ``pg_ctl``."""
    found = [
        Path(p).parent for p in glob.glob("/usr/lib/postgresql/*/bin/initdb") if Path(p).with_name("pg_ctl").exists()
    ]
    return max(found, key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0) if found else None


class PostgresServer:
    """One throw-away PostgreSQL cluster (``start()``, ``stop()``; ``restart()`` for crash tests)."""

    def __init__(self, bin_dir: Path, *, netns: str | None = None, listen: str = "127.0.0.1"):
        self.bin = Path(bin_dir)
        self.netns, self.listen = netns, listen
        self.root = Path(tempfile.mkdtemp(prefix="dmp-coach-pg-"))
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.port = 0
        self._as_postgres = os.geteuid() == 0  # initdb refuses root
        if self._as_postgres:
            shutil.chown(self.root, "postgres", "postgres")

    def _run(self, *argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
        prefix = ["runuser", "-u", "postgres", "--"] if self._as_postgres else []
        if self.netns is not None:
            prefix = ["ip", "netns", "exec", self.netns, *prefix]
        result = subprocess.run(
            [*prefix, *argv], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, cwd=self.root
        )
        if result.returncode != 0:
            log = self.log.read_text(errors="replace")[-3000:] if self.log.exists() else ""
            raise RuntimeError(f"{' '.join(argv)} failed ({result.returncode}): {result.stderr.strip()}\n{log}")
        return result

    def start(self) -> "PostgresServer":
        self._run(
            str(self.bin / "initdb"),
            "-D",
            str(self.data),
            "-U",
            "postgres",
            "-A",
            "trust",
            "-E",
            "UTF8",
            "--locale=C",
            "--no-sync",
        )
        if self.listen != "127.0.0.1":  # the hosts of its network too (namespaced hosts, trusted)
            with open(self.data / "pg_hba.conf", "a") as hba:
                hba.write("host all all samenet trust\n")
        for attempt in range(3):  # a free port can be taken between the check and the start
            self.port = free_port()
            try:
                self._pg_ctl_start()
                return self
            except RuntimeError:
                if attempt == 2:
                    raise
        return self

    def _pg_ctl_start(self) -> None:
        options = (
            f"-c listen_addresses={self.listen} -c port={self.port} -c unix_socket_directories={self.root}"
            " -c max_connections=60"
        )
        self._run(
            str(self.bin / "pg_ctl"),
            "-D",
            str(self.data),
            "-l",
            str(self.log),
            "-o",
            options,
            "-w",
            "-t",
            "120",
            "start",
        )

    def restart(self, mode: str = "immediate") -> None:
        """Stop (``immediate``: no checkpoint, as a crash: the WAL is replayed at start) and start."""
        self.halt(mode)
        self._pg_ctl_start()

    def halt(self, mode: str = "immediate") -> None:
        """Stop the server, keeping its data (``resume`` starts it again on the same port)."""
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", mode, "-w", "stop")

    def resume(self) -> None:
        self._pg_ctl_start()

    def stop(self) -> None:
        try:
            if (self.data / "postmaster.pid").exists():
                self._run(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)

    def url(self, dbname: str = "postgres", user: str = "postgres") -> str:
        return f"postgresql://{user}@{self.listen}:{self.port}/{dbname}"

    def admin(self):
        """A connection for this process, through the server's Unix socket."""
        import psycopg

        return psycopg.connect(host=str(self.root), port=self.port, user="postgres", dbname="postgres", autocommit=True)

    def database(self) -> str:
        """A new empty database; its name."""
        name = f"t_{uuid.uuid4().hex[:12]}"
        with self.admin() as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return name

    def drop(self, name: str) -> None:
        with self.admin() as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
