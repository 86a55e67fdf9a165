"""A real PostgreSQL server for the store tests (``server.bench.postgres``, which the fleet
benchmark uses too), and the ``postgres_server`` fixture the conftests import."""

from __future__ import annotations

import os
import pwd
import shutil

import pytest

from server.bench.postgres import PostgresServer, binaries  # noqa: F401 (the tests' names for them)


IN_CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def unavailable(message: str):
    """A missing prerequisite: skip locally, fail in CI."""
    if IN_CI:
        pytest.fail(f"{message} (CI=true: a missing store test prerequisite is a failure)", pytrace=False)
    pytest.skip(message)


@pytest.fixture(scope="session")
def postgres_server():
    """One PostgreSQL cluster for the session, removed at the end (conftests import this)."""
    bin_dir = binaries()
    if bin_dir is None:
        unavailable("no PostgreSQL server binaries (/usr/lib/postgresql/*/bin/initdb): apt-get install postgresql")
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            unavailable("running as root, but there is no postgres user for initdb (apt-get install postgresql)")
        if shutil.which("runuser") is None:
            unavailable("running as root, but runuser (util-linux) is missing to run initdb as postgres")
    server = PostgresServer(bin_dir)
    try:
        server.start()
    except BaseException:
        server.stop()
        raise
    yield server
    server.stop()
