"""Fixtures of the integration tests: ``postgres_server``, one real PostgreSQL cluster for the
run (tests/support/postgres.py), for the fleet's shared store."""

from tests.support.postgres import postgres_server  # noqa: F401 (a fixture)
