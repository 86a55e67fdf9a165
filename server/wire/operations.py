"""The table of the service's RPC operations (``coach/service/<sid>/rpc``, and
``coach/session/<session_id>/rpc`` for the operations of one session).

One row per operation: its name (the request's ``op``), whether it addresses one session
(``args.session_id``), whether it needs that session's coach token, how long the caller
waits for it, where the API sends it in a fleet of services (``route``, docs/fleet.md), and
the REST route the API serves it at. From this table come

- the service's dispatch and token rule (:mod:`server.service.rpc` binds a handler to every
  name and checks the token before calling it),
- the API gateway's timeouts and routing (:mod:`server.api.gateway`),
- the REST routes: ``tests/unit/test_operations.py`` checks that the API serves every route
  of the table, and that the service handles every operation.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Caller's wait for an operation without its own timeout, seconds.
DEFAULT_TIMEOUT_S = 10.0

#: Where the API sends an operation when several services are up (docs/fleet.md, "Routing"):
#: ``session`` to the owner of ``args.session_id`` (``coach/session/<id>/rpc``); ``one`` to one
#: live service (any answers alike: the store is shared); ``every`` to each, the answers merged;
#: ``find`` to each in turn until one answers other than 404 (what lives on one host's disk);
#: ``place`` to the service the placement rule picks (a new session).
ROUTES = ("session", "one", "every", "find", "place")


@dataclass(frozen=True)
class Operation:
    """One RPC operation (see the module docstring)."""

    name: str
    method: str | None = None  # REST method and path in the API, None when it has no route
    path: str | None = None
    session: bool = True  # addresses the session ``args.session_id``
    token: bool = False  # needs that session's coach token (the handler checks it when not ``session``)
    timeout_s: float = DEFAULT_TIMEOUT_S
    summary: str = ""
    route: str = ""  # one of ROUTES; "" means "session" for a session operation, else "one"

    def __post_init__(self):
        if not self.route:
            object.__setattr__(self, "route", "session" if self.session else "one")
        if self.route not in ROUTES or (self.route == "session") != self.session:
            raise ValueError(f"operation {self.name}: route {self.route!r} does not fit session={self.session}")


_S = "/api/sessions/{sid}"
_D = "/api/robots/{rid}/demonstrations"
_K = "/api/recordings"

OPERATIONS: dict[str, Operation] = {
    op.name: op
    for op in (
        Operation("health", "GET", "/api/health", session=False, route="every", summary="service status and counters"),
        Operation("robots.list", "GET", "/api/robots", session=False, route="every", summary="live robots"),
        Operation(
            "session.create",
            "POST",
            "/api/sessions",
            session=False,
            route="place",
            timeout_s=60.0,
            summary="create a session for a live robot (learns its demonstration first)",
        ),
        Operation(
            "session.list", "GET", "/api/sessions", session=False, route="every", summary="every session's state"
        ),
        Operation("session.get", "GET", _S, summary="one session's state"),
        Operation("session.delete", "DELETE", _S, token=True, summary="end a session"),
        Operation("auth", "GET", f"{_S}/role", token=True, summary="check a coach token"),
        Operation("coaching.start", "POST", f"{_S}/coaching/{{action}}", token=True, summary="start coaching"),
        Operation("coaching.pause", "POST", f"{_S}/coaching/{{action}}", token=True, summary="pause coaching"),
        Operation(
            "coaching.stop",
            "POST",
            f"{_S}/coaching/{{action}}",
            token=True,
            summary="stop coaching: the step is stored",
        ),
        Operation("gestures", "POST", f"{_S}/gestures", token=True, summary="a batch of gestures"),
        Operation("pattern", "POST", f"{_S}/pattern", token=True, summary="play the original or the coached pattern"),
        Operation("undo", "POST", f"{_S}/undo", token=True, summary="undo the last step"),
        Operation("redo", "POST", f"{_S}/redo", token=True, summary="redo the last undone step"),
        Operation("path", "GET", f"{_S}/path", timeout_s=20.0, summary="original and current end-effector path"),
        Operation("weights", "GET", f"{_S}/weights", summary="the DMP weights"),
        Operation("calibration", "POST", f"{_S}/calibration", token=True, summary="sensor-to-robot calibration"),
        Operation("behaviour.save", "POST", f"{_S}/behaviours", token=True, summary="save the current behaviour"),
        Operation(
            "behaviour.load",
            "POST",
            f"{_S}/behaviours/{{bid}}/load",
            token=True,
            timeout_s=20.0,
            summary="load a saved behaviour (an undoable step)",
        ),
        Operation("behaviour.list", "GET", "/api/behaviours", session=False, summary="saved behaviours"),
        Operation("behaviour.get", "GET", "/api/behaviours/{bid}", session=False, summary="one saved behaviour"),
        Operation(
            "behaviour.export",
            "GET",
            "/api/behaviours/{bid}/export",
            session=False,
            summary="a behaviour as a self-contained document",
        ),
        Operation(
            "behaviour.import",
            "POST",
            "/api/behaviours",
            session=False,
            timeout_s=20.0,
            summary="save an exported behaviour document",
        ),
        Operation(
            "recording.get",
            "GET",
            f"{_S}/recording.mcap",
            timeout_s=20.0,
            summary="a chunk of the session's MCAP recording",
        ),
        # kept recordings outlive their session: args.session_id names one that may have ended
        # (so not a ``session`` operation); deleting one checks the coach token its session had
        Operation(
            "kept_recording.list",
            "GET",
            _K,
            session=False,
            route="every",
            summary="the recordings kept on disk (of ended sessions too), newest first",
        ),
        Operation(
            "kept_recording.get",
            "GET",
            f"{_K}/{{sid}}/recording.mcap",
            session=False,
            route="find",
            timeout_s=20.0,
            summary="a chunk of a session's kept recording, one MCAP file",
        ),
        Operation(
            "kept_recording.delete",
            "DELETE",
            f"{_K}/{{sid}}",
            session=False,
            route="find",
            token=True,
            summary="delete a session's kept recording (its coach token)",
        ),
        Operation(
            "demonstration.create",
            "POST",
            _D,
            session=False,
            timeout_s=60.0,
            summary="store a demonstration (samples) for a robot, its frequency and periods extracted",
        ),
        # the recording itself lasts up to MAX_RECORD_S (120 s), then the extraction
        Operation(
            "demonstration.record",
            "POST",
            f"{_D}/record",
            session=False,
            timeout_s=200.0,
            summary="record the live robot's joint states and store them as a demonstration",
        ),
        Operation("demonstration.list", "GET", _D, session=False, summary="the demonstrations for a robot"),
        Operation(
            "demonstration.get",
            "GET",
            f"{_D}/{{did}}",
            session=False,
            summary="one demonstration with its samples (decimated for plotting)",
        ),
        Operation(
            "demonstration.delete",
            "DELETE",
            f"{_D}/{{did}}",
            session=False,
            summary="delete a demonstration no session learns from",
        ),
    )
}

#: Every operation name, for the request schema's ``op`` field.
OPERATION_NAMES: tuple[str, ...] = tuple(OPERATIONS)


def timeout_of(op: str) -> float:
    """How long a caller waits for ``op`` (seconds)."""
    operation = OPERATIONS.get(op)
    return operation.timeout_s if operation is not None else DEFAULT_TIMEOUT_S
