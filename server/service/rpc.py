"""The service's RPC operations: one handler per row of :data:`server.wire.operations.OPERATIONS`.

:func:`dispatch` looks the operation up in the table, finds its session when it addresses
one (404 otherwise), checks the coach token when the table says so (401 / 403), validates the
body against its schema (422) and calls the handler, which returns ``(status, result)``. An
operation that needs a token without addressing a live session (``kept_recording.delete``:
the session may have ended) checks it in its handler.
"""

from __future__ import annotations

import hmac
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np
from pydantic import ValidationError

from server.service import demonstrations
from server.wire.operations import OPERATIONS
from server.wire.protocol import (
    BehaviourSave,
    CalibrationRequest,
    DemonstrationRecord,
    DemonstrationUpload,
    GestureBatch,
    PatternSwitch,
    ProtocolError,
    SessionCreate,
    validation_message,
)

if TYPE_CHECKING:  # pragma: no cover
    from server.recording.kept import KeptRecordings
    from server.service.behaviours import Behaviours
    from server.service.session import Session


class Service(Protocol):
    """What the handlers ask of the service (:class:`~server.service.host.SessionsHost` is one).

    The demonstration operations hand it on to :mod:`server.service.demonstrations`, which works
    on the host's robots and store itself.
    """

    @property
    def behaviours(self) -> Behaviours:
        """The saved behaviours (``get``, ``save``, ``document``, ``import_document``, ``weights_for``)."""

    @property
    def kept(self) -> KeptRecordings:
        """The recordings ended sessions left."""

    def health(self) -> dict: ...

    def robots_list(self) -> list[dict]: ...

    def create_session(self, req: SessionCreate) -> dict: ...

    def delete_session(self, s: Session) -> None: ...

    def find_session(self, sid) -> Session:
        """The running session ``sid``; refused (404, or 409 / 503 saying why it does not run here)."""

    def unrestored_entry(self, sid) -> dict | None:
        """The stored session ``sid`` that could not be restored (``token_hash``, ...), or None."""

    def delete_unrestored(self, sid: str) -> None: ...

    def live_session_ids(self) -> set[str]:
        """Sessions that have not ended: running, or stored and waiting to be deleted."""

    def token_hash_of(self, sid) -> str | None:
        """The coach token hash of a running or unrestored session."""

    def state(self, s: Session) -> dict: ...

    def states(self) -> list[dict]:
        """Every running session's state."""

    def behaviour_summaries(self) -> list[dict]: ...

    def record_event(self, s: Session, kind: str, detail: dict) -> None: ...


def _validated(model, body):
    if body is None:
        body = {}
    if not isinstance(body, dict):
        raise ProtocolError("the request body must be a JSON object", 422)
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        raise ProtocolError(validation_message(exc), 422) from None


def _check_token(token: str | None, expected: str, missing: str, wrong: str) -> None:
    """The coach token rule of an operation whose session may not run (401 / 403)."""
    from server.service.session import hash_token

    if not token:
        raise ProtocolError(f"this operation needs {missing} (Authorization: Bearer <token>)", 401)
    if not hmac.compare_digest(hash_token(token), expected):
        raise ProtocolError(wrong, 403)


def _delete_unrestored(service: Service, lost: dict, token: str | None) -> tuple[int, object]:
    """``session.delete`` of a session that could not be restored: its stored token decides."""
    _check_token(token, lost["token_hash"], "the session's coach token", "wrong coach token for this session")
    service.delete_unrestored(lost["session_id"])
    return 200, {"deleted": lost["session_id"]}


# ----------------------------------------------------------------------- service-wide
def _health(service, args, token):
    return 200, service.health()


def _robots_list(service, args, token):
    return 200, service.robots_list()


def _session_create(service, args, token):
    return 201, service.create_session(_validated(SessionCreate, args.get("body")))


def _session_list(service, args, token):
    return 200, service.states()


def _behaviour_list(service, args, token):
    return 200, service.behaviour_summaries()


def _behaviour_get(service, args, token):
    b = service.behaviours.get(args.get("behaviour_id"))
    return 200, {**b.summary(), "weights": b.weights, "parameters": b.parameters, "provenance": b.provenance}


def _behaviour_export(service, args, token):
    return 200, service.behaviours.document(service.behaviours.get(args.get("behaviour_id")))


def _behaviour_import(service, args, token):
    return 201, service.behaviours.import_document(args.get("body"))


# ----------------------------------------------------------------------- one session
def _session_get(service, s, args, token):
    return 200, service.state(s)


def _session_delete(service, s, args, token):
    service.delete_session(s)
    return 200, {"deleted": s.id}


def _auth(service, s, args, token):
    return 200, {"role": "coach", "session_id": s.id}


def _coaching(action: str) -> Callable:
    def handler(service, s, args, token):
        step = getattr(s.steps, action)()
        service.record_event(s, f"coaching_{action}", {"step": step})
        return 200, {"step": step, "session": service.state(s)}

    return handler


def _gestures(service, s, args, token):
    batch = _validated(GestureBatch, args.get("body"))
    source = args.get("source") if args.get("source") in ("rest", "ws") else "rest"
    return 200, {"accepted": s.runtime.submit_gestures(list(batch.gestures), source)}


def _pattern(service, s, args, token):
    sw = _validated(PatternSwitch, args.get("body"))
    s.steps.switch_pattern(sw.pattern)
    service.record_event(s, "pattern", {"pattern": sw.pattern})
    return 200, service.state(s)


def _undo_redo(action: str) -> Callable:
    def handler(service, s, args, token):
        step = getattr(s.steps, action)()
        service.record_event(s, action, {"step": step})
        return 200, {"undone" if action == "undo" else "redone": step, "session": service.state(s)}

    return handler


def _path(service, s, args, token):
    original, current = s.paths()
    return 200, {
        "session_id": s.id,
        "original": original.tolist(),
        "current": current.tolist(),
        "pattern": s.steps.pattern,
        "samples": original.shape[0],
    }


def _weights(service, s, args, token):
    return 200, s.weights_snapshot()


def _calibration(service, s, args, token):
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
        raise ProtocolError(str(exc), 422) from None
    s.set_calibration(cal)
    service.record_event(s, "calibration", cal.to_dict())
    return 200, cal.to_dict()


def _behaviour_save(service, s, args, token):
    req = _validated(BehaviourSave, args.get("body"))
    return 201, service.behaviours.save(s, req.name)


def _behaviour_load(service, s, args, token):
    b = service.behaviours.get(args.get("behaviour_id"))
    step = s.steps.load(service.behaviours.weights_for(b, s.model, s.original_weights.shape), b.id)
    service.record_event(s, "load", {"behaviour_id": b.id, "step": step})
    return 200, {"step": step, "session": service.state(s)}


def _demonstration(action: str) -> Callable:
    """Handler of ``demonstration.<action>``: args ``robot_id``, ``demonstration_id``, ``body``."""

    def handler(service, args, token):
        rid, did = args.get("robot_id"), args.get("demonstration_id")
        if action == "create":
            return 201, demonstrations.create(
                service,
                rid,
                _validated(DemonstrationUpload, args.get("body")),
                decimated=int(args.get("decimated") or 1),
            )
        if action == "record":
            return 201, demonstrations.record(service, rid, _validated(DemonstrationRecord, args.get("body")))
        if action == "list":
            return 200, demonstrations.listing(service, rid)
        if action == "get":
            return 200, demonstrations.details(service, rid, did)
        return 200, demonstrations.delete(service, rid, did)

    return handler


def _recording_get(service, s, args, token):
    from server.recording.recorder import recording_chunk

    recorder = s.runtime.recorder
    if recorder is None:
        raise ProtocolError(f"session {s.id} is not recorded (recording is off in this service)", 404)
    kwargs = {k: args[k] for k in ("offset", "length", "snapshot") if k in args}
    return 200, recording_chunk(recorder, **kwargs)


def _kept_recording_list(service, args, token):
    return 200, service.kept.listing(service.live_session_ids())


def _kept_recording_get(service, args, token):
    kwargs = {k: args[k] for k in ("offset", "length", "snapshot") if k in args}
    return 200, service.kept.chunk(args.get("session_id"), **kwargs)


def _kept_recording_delete(service, args, token):
    """The token rule of ``session.delete``, with the token hash kept beside the recording (or
    the live session's, for a recording kept by an earlier version without one)."""
    sid = args.get("session_id")
    service.kept.files_of(sid)  # 404 first, as for an unknown session
    expected = service.kept.owner(sid)
    if expected is None:
        expected = service.token_hash_of(sid)
    if expected is None and token:
        raise ProtocolError(
            f"no coach token is known for the kept recording of session {sid} (kept without "
            f"one): delete its files from the data dir's recordings/ by hand",
            403,
        )
    _check_token(
        token,
        expected or "",
        "the coach token of the recording's session",
        "wrong coach token for this recording's session",
    )
    return 200, service.kept.delete(sid)


#: handler of every operation of the table: ``(service, args, token)`` for service-wide ones,
#: ``(service, session, args, token)`` for those addressing a session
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


def dispatch(service: Service, op: str, args: dict, token: str | None) -> tuple[int, object]:
    """Carry out ``op`` (see the module docstring); raises ``ProtocolError`` with the reply's status."""
    operation = OPERATIONS.get(op)
    handler = HANDLERS.get(op)
    if operation is None or handler is None:
        raise ProtocolError(f"unknown operation {op!r}", 400)
    if not operation.session:
        return handler(service, args, token)
    sid = args.get("session_id")
    if op == "session.delete" and (lost := service.unrestored_entry(sid)) is not None:
        return _delete_unrestored(service, lost, token)
    try:
        s = service.find_session(sid)
    except ProtocolError as exc:
        if op == "recording.get" and exc.status == 404 and isinstance(sid, str) and service.kept.has(sid):
            raise ProtocolError(
                f"session {sid} has ended; its recording is kept: GET /api/recordings/{sid}/recording.mcap", 404
            ) from None
        raise
    if operation.token:
        s.check_token(token)
    return handler(service, s, args, token)
