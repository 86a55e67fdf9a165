"""Fixtures of the integration tests.

``postgres_server``
    one real PostgreSQL cluster for the run (tests/support/postgres.py), for the fleet's
    shared store.
``planar3_stack``
    a stack (router, service, API; tests/support/stack.py) with one simulated planar3 robot
    ``r1``: one per test module, so modules never share a service's state.
``planar3_session``
    the module's ``planar3_stack`` with a session commanding ``r1``: a ``CoachedStack``
    ``(stack, session_id, token, client)``, the client an httpx client on the API carrying the
    coach token.
"""

from __future__ import annotations

from typing import Iterator, NamedTuple

import httpx
import pytest

from tests.support.postgres import postgres_server  # noqa: F401 (a fixture)
from tests.support.stack import Stack, commanding_session


class CoachedStack(NamedTuple):
    """A stack and a session commanding its robot ``r1``."""

    stack: Stack
    session_id: str
    token: str
    client: httpx.Client


@pytest.fixture(scope="module")
def planar3_stack(tmp_path_factory, request) -> Iterator[Stack]:
    """Router, service, API and a simulated planar3 robot ``r1`` (waited for until live)."""
    with Stack(tmp_path_factory.mktemp(request.module.__name__.rpartition(".")[2])) as stack:
        stack.start_sim("planar3", "r1")
        yield stack


@pytest.fixture(scope="module")
def planar3_session(planar3_stack) -> Iterator[CoachedStack]:
    """A session on ``r1``, waited for until it commands the robot."""
    session_id, token, client = commanding_session(planar3_stack, "r1")
    try:
        yield CoachedStack(planar3_stack, session_id, token, client)
    finally:
        client.close()
