"""The table of RPC operations (server/wire/operations.py) is what the service and the API do."""

from __future__ import annotations

import pytest
from server.service.rpc import HANDLERS
from server.wire.operations import OPERATIONS, timeout_of
from server.wire.protocol import RpcRequest


def _api_routes() -> set[tuple[str, str]]:
    from server.api.main import create_app
    from server.settings import Settings

    paths = create_app(Settings()).openapi()["paths"]  # the API's contract
    return {(method.upper(), path) for path, ops in paths.items() for method in ops}


def test_every_operation_has_a_handler_and_every_handler_an_operation():
    assert set(HANDLERS) == set(OPERATIONS)


def test_the_api_serves_every_route_of_the_table():
    routes = _api_routes()
    missing = [
        (op.name, op.method, op.path)
        for op in OPERATIONS.values()
        if op.path is not None and (op.method, op.path) not in routes
    ]
    assert not missing


def test_the_request_schema_takes_exactly_the_table_operations():
    for name in OPERATIONS:
        assert RpcRequest.model_validate({"op": name}).op == name
    with pytest.raises(ValueError):
        RpcRequest.model_validate({"op": "session.drop_tables"})


def test_timeouts_come_from_the_table():
    assert timeout_of("session.create") == OPERATIONS["session.create"].timeout_s > timeout_of("session.get")
