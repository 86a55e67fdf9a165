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


def test_every_operation_has_a_fleet_route_that_fits_it():
    """docs/fleet.md, "Routing": a session's operations go to its owner, the others to a service."""
    from server.wire.operations import ROUTES

    for op in OPERATIONS.values():
        assert op.route in ROUTES, op
        assert (op.route == "session") == op.session, op
    assert OPERATIONS["session.create"].route == "place"
    assert {n for n, op in OPERATIONS.items() if op.route == "every"} == {
        "health",
        "robots.list",
        "session.list",
        "kept_recording.list",
    }


def test_the_answers_of_every_service_are_merged():
    from server.api.gateway import merged
    from server.wire.protocol import RpcReply

    def ok(result):
        return RpcReply(ok=True, status=200, result=result)

    down = RpcReply(ok=False, status=503, error="coaching service b did not answer")
    health = merged("health", {"a": ok({"status": "ok", "sessions": 2, "x": 1}), "b": down})
    assert health.ok and health.result["x"] == 1 and health.result["sessions"] == 2
    assert health.result["status"] == "degraded"
    assert [s["service_id"] for s in health.result["services"]] == ["a", "b"]
    assert health.result["services"][1]["status"] == "unreachable"
    robots = merged(
        "robots.list",
        {
            "a": ok([{"robot_id": "r2", "session_id": None}, {"robot_id": "r1", "session_id": None}]),
            "b": ok([{"robot_id": "r1", "session_id": "s-1"}]),
        },
    )
    assert robots.result == [{"robot_id": "r1", "session_id": "s-1"}, {"robot_id": "r2", "session_id": None}]
    sessions = merged("session.list", {"a": ok([{"session_id": "s-1"}]), "b": ok([{"session_id": "s-2"}])})
    assert [s["session_id"] for s in sessions.result] == ["s-1", "s-2"]
    kept = merged(
        "kept_recording.list",
        {"a": ok([{"session_id": "s-1", "ended_at": 1.0}]), "b": ok([{"session_id": "s-2", "ended_at": 2.0}])},
    )
    assert [k["session_id"] for k in kept.result] == ["s-2", "s-1"]  # newest first across services
    assert merged("session.list", {"a": down}) is down  # nobody answered: the refusal
