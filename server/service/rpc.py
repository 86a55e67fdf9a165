"""The service's RPC operations: one handler per row of :data:`server.wire.operations.OPERATIONS`.

:func:`dispatch` looks the operation up in the table, finds its session when it addresses
one (404 otherwise), checks the coach token when the table says so (401 / 403), validates the
body against its schema (422) and calls the handler, which returns ``(status, result)``. An
operation that needs a token without addressing a live session (``kept_recording.delete``:
the session may have ended) checks it in its handler.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np
from pydantic import ValidationError

from server.service.steps import StepError
from server.wire import keys
from server.wire.operations import OPERATIONS
from server.wire.protocol import (
    BehaviourSave,
    CalibrationRequest,
    DemonstrationRecord,
    DemonstrationUpload,
    GestureBatch,
    PatternSwitch,
    SessionCreate,
    validation_message,
)

if TYPE_CHECKING:  # pragma: no cover
    from server.service.host import SessionsHost
    from server.service.session import Session

RpcError = StepError  # one error type for every refusal: HTTP-like status and a message


def _validated(model, body):
    if body is None:
        body = {}
    if not isinstance(body, dict):
        raise RpcError(422, "the request body must be a JSON object")
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        raise RpcError(422, validation_message(exc)) from None


def _session(host: SessionsHost, args: dict) -> Session:
    sid = args.get("session_id")
    if not isinstance(sid, str) or not keys.valid_id(sid):
        raise RpcError(404, f"unknown session {sid!r}")
    s = host.sessions.get(sid)
    if s is None:
        lost = host.unrestored.get(sid)
        if lost is not None:  # stored, not running: say why instead of "unknown"
            raise RpcError(
                409,
                f"session {sid} (robot {lost['robot_id']}) could not be restored at the service's "
                f"start: {lost['error']}; only deleting it is possible (docs/store.md)",
            )
        owner = host.store.ownership(sid)
        if owner is not None:  # stored, held by another service that did not answer for it
            raise RpcError(
                503,
                f"session {sid} is held by service {owner[0]}, which does not answer for it now (it may be "
                f"being taken over by another service): ask again (docs/fleet.md)",
            )
        raise RpcError(404, f"unknown session {sid}")
    return s


def _delete_unrestored(host: SessionsHost, args: dict, token: str | None) -> tuple[int, object]:
    """``session.delete`` of a session that could not be restored: its stored token decides."""
    import hmac

    from server.service.session import hash_token

    lost = host.unrestored[args["session_id"]]
    if not token:
        raise RpcError(401, "this operation needs the session's coach token (Authorization: Bearer <token>)")
    if not hmac.compare_digest(hash_token(token), lost["token_hash"]):
        raise RpcError(403, "wrong coach token for this session")
    host.delete_unrestored(lost["session_id"])
    return 200, {"deleted": lost["session_id"]}


# ----------------------------------------------------------------------- service-wide
def _health(host, args, token):
    return 200, host.health()


def _robots_list(host, args, token):
    return 200, host.robots_list()


def _session_create(host, args, token):
    return 201, host.create_session(_validated(SessionCreate, args.get("body")))


def _session_list(host, args, token):
    stats = host.scheduler.stats()
    return 200, [s.state(stats) for s in list(host.sessions.values())]


def _behaviour_list(host, args, token):
    return 200, [b.summary() for b in host.store.behaviours()]


def _behaviour_get(host, args, token):
    b = host.behaviours.get(args.get("behaviour_id"))
    return 200, {**b.summary(), "weights": b.weights, "parameters": b.parameters, "provenance": b.provenance}


def _behaviour_export(host, args, token):
    return 200, host.behaviours.document(host.behaviours.get(args.get("behaviour_id")))


def _behaviour_import(host, args, token):
    return 201, host.behaviours.import_document(args.get("body"))


# ----------------------------------------------------------------------- one session
def _session_get(host, s, args, token):
    return 200, s.state(host.scheduler.stats())


def _session_delete(host, s, args, token):
    host.delete_session(s)
    return 200, {"deleted": s.id}


def _auth(host, s, args, token):
    return 200, {"role": "coach", "session_id": s.id}


def _coaching(action: str) -> Callable:
    def handler(host, s, args, token):
        step = getattr(s.steps, action)()
        host.record_event(s, f"coaching_{action}", {"step": step})
        return 200, {"step": step, "session": s.state(host.scheduler.stats())}

    return handler


def _gestures(host, s, args, token):
    batch = _validated(GestureBatch, args.get("body"))
    source = args.get("source") if args.get("source") in ("rest", "ws") else "rest"
    return 200, {"accepted": s.runtime.submit_gestures(list(batch.gestures), source)}


def _pattern(host, s, args, token):
    sw = _validated(PatternSwitch, args.get("body"))
    s.steps.switch_pattern(sw.pattern)
    host.record_event(s, "pattern", {"pattern": sw.pattern})
    return 200, s.state(host.scheduler.stats())


def _undo_redo(action: str) -> Callable:
    def handler(host, s, args, token):
        step = getattr(s.steps, action)()
        host.record_event(s, action, {"step": step})
        return 200, {"undone" if action == "undo" else "redone": step, "session": s.state(host.scheduler.stats())}

    return handler


def _path(host, s, args, token):
    original, current = s.paths()
    return 200, {
        "session_id": s.id,
        "original": original.tolist(),
        "current": current.tolist(),
        "pattern": s.steps.pattern,
        "samples": original.shape[0],
    }


def _weights(host, s, args, token):
    return 200, s.weights_snapshot()


def _calibration(host, s, args, token):
    from server.coaching.calibration import CalibrationError, fit_rigid_transform
    from server.settings import get_settings

    req = _validated(CalibrationRequest, args.get("body"))
    try:
        cal = fit_rigid_transform(
            np.array(req.sensor_points),
            np.array(req.robot_points),
            max_rms_residual=get_settings().calibration_max_rms_m,
        )
    except CalibrationError as exc:
        raise RpcError(422, str(exc)) from None
    s.set_calibration(cal)
    host.record_event(s, "calibration", cal.to_dict())
    return 200, cal.to_dict()


def _behaviour_save(host, s, args, token):
    req = _validated(BehaviourSave, args.get("body"))
    return 201, host.behaviours.save(s, req.name)


def _behaviour_load(host, s, args, token):
    b = host.behaviours.get(args.get("behaviour_id"))
    step = s.steps.load(host.behaviours.weights_for(b, s.model, s.original_weights.shape), b.id)
    host.record_event(s, "load", {"behaviour_id": b.id, "step": step})
    return 200, {"step": step, "session": s.state(host.scheduler.stats())}


def _demonstration(action: str) -> Callable:
    """Handler of ``demonstration.<action>``: args ``robot_id``, ``demonstration_id``, ``body``."""
    from server.service import demonstrations

    def handler(host, args, token):
        rid, did = args.get("robot_id"), args.get("demonstration_id")
        if action == "create":
            return 201, demonstrations.create(
                host, rid, _validated(DemonstrationUpload, args.get("body")), decimated=int(args.get("decimated") or 1)
            )
        if action == "record":
            return 201, demonstrations.record(host, rid, _validated(DemonstrationRecord, args.get("body")))
        if action == "list":
            return 200, demonstrations.listing(host, rid)
        if action == "get":
            return 200, demonstrations.details(host, rid, did)
        return 200, demonstrations.delete(host, rid, did)

    return handler


def _recording_get(host, s, args, token):
    from server.recording.recorder import recording_chunk

    recorder = s.runtime.recorder
    if recorder is None:
        raise RpcError(404, f"session {s.id} is not recorded (recording is off in this service)")
    kwargs = {k: args[k] for k in ("offset", "length", "snapshot") if k in args}
    return 200, recording_chunk(recorder, **kwargs)


def _live_ids(host: SessionsHost) -> set[str]:
    """Sessions that have not ended: running, or stored and waiting to be deleted."""
    return set(host.sessions) | set(host.unrestored)


def _kept_recording_list(host, args, token):
    return 200, host.kept.listing(_live_ids(host))


def _kept_recording_get(host, args, token):
    kwargs = {k: args[k] for k in ("offset", "length", "snapshot") if k in args}
    return 200, host.kept.chunk(args.get("session_id"), **kwargs)


def _kept_recording_delete(host, args, token):
    """The token rule of ``session.delete``, with the token hash kept beside the recording (or
    the live session's, for a recording kept by an earlier version without one)."""
    import hmac

    from server.service.session import hash_token

    sid = args.get("session_id")
    host.kept.files_of(sid)  # 404 first, as for an unknown session
    expected = host.kept.owner(sid)
    if expected is None:
        live = host.sessions.get(sid)
        expected = live.token_hash if live is not None else (host.unrestored.get(sid) or {}).get("token_hash")
    if not token:
        raise RpcError(
            401, "this operation needs the coach token of the recording's session (Authorization: Bearer <token>)"
        )
    if expected is None:
        raise RpcError(
            403,
            f"no coach token is known for the kept recording of session {sid} (kept without "
            f"one): delete its files from the data dir's recordings/ by hand",
        )
    if not hmac.compare_digest(hash_token(token), expected):
        raise RpcError(403, "wrong coach token for this recording's session")
    return 200, host.kept.delete(sid)


#: handler of every operation of the table: ``(host, args, token)`` for service-wide ones,
#: ``(host, session, args, token)`` for those addressing a session
HANDLERS: dict[str, Callable] = {
    "health": _health,
    "robots.list": _robots_list,
    "session.create": _session_create,
    "session.list": _session_list,
    "behaviour.list": _behaviour_list,
    "behaviour.get": _behaviour_get,
    "behaviour.export": _behaviour_export,
    "behaviour.import": _behaviour_import,
    "session.get": _session_get,
    "session.delete": _session_delete,
    "auth": _auth,
    "coaching.start": _coaching("start"),
    "coaching.pause": _coaching("pause"),
    "coaching.stop": _coaching("stop"),
    "gestures": _gestures,
    "pattern": _pattern,
    "undo": _undo_redo("undo"),
    "redo": _undo_redo("redo"),
    "path": _path,
    "weights": _weights,
    "calibration": _calibration,
    "behaviour.save": _behaviour_save,
    "behaviour.load": _behaviour_load,
    "recording.get": _recording_get,
    "kept_recording.list": _kept_recording_list,
    "kept_recording.get": _kept_recording_get,
    "kept_recording.delete": _kept_recording_delete,
    **{f"demonstration.{a}": _demonstration(a) for a in ("create", "record", "list", "get", "delete")},
}


def dispatch(host: SessionsHost, op: str, args: dict, token: str | None) -> tuple[int, object]:
    """Carry out ``op`` (see the module docstring); raises ``RpcError`` / ``ProtocolError``."""
    operation = OPERATIONS.get(op)
    handler = HANDLERS.get(op)
    if operation is None or handler is None:
        raise RpcError(400, f"unknown operation {op!r}")
    if not operation.session:
        return handler(host, args, token)
    if op == "session.delete" and isinstance(args.get("session_id"), str) and args["session_id"] in host.unrestored:
        return _delete_unrestored(host, args, token)
    try:
        s = _session(host, args)
    except RpcError as exc:
        sid = args.get("session_id")
        if op == "recording.get" and exc.status == 404 and isinstance(sid, str) and host.kept.has(sid):
            raise RpcError(
                404, f"session {sid} has ended; its recording is kept: GET /api/recordings/{sid}/recording.mcap"
            ) from None
        raise
    if operation.token:
        s.check_token(token)
    return handler(host, s, args, token)
