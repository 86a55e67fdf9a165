"""The Zenoh key space of dmp-coach (docs/protocol.md, docs/architecture.md).

Every key expression used on the fabric is built here, so the layout lives in one place.
Identifiers (robot ids, service ids) are restricted to ``[A-Za-z0-9_-]{1,64}`` so they can
never contain key-expression syntax (``/``, ``*``, ``$``, ``?``, ``#``).
"""

from __future__ import annotations

import re

PREFIX = "coach"

#: Allowed robot / service identifiers (no key-expression syntax characters).
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_ID_RE = re.compile(ID_PATTERN)


def valid_id(ident: str) -> bool:
    """True when ``ident`` is a usable robot or service id."""
    return isinstance(ident, str) and bool(_ID_RE.match(ident))


#: Robots of one simulator process at most (``dmp-coach sim --count``).
MAX_ROBOTS = 100


def robot_ids(base: str, count: int) -> list[str]:
    """The ids of ``count`` robots of one process: ``base`` alone, or ``base-1 ... base-count``.

    Raises ``ValueError`` for a count outside [1, ``MAX_ROBOTS``] or an id that is not a
    valid robot id.
    """
    if type(count) is not int or not 1 <= count <= MAX_ROBOTS:
        raise ValueError(f"count must be within [1, {MAX_ROBOTS}], got {count!r}")
    if not valid_id(base):
        raise ValueError(f"invalid robot id {base!r}: expected 1-64 characters of [A-Za-z0-9_-]")
    if count == 1:
        return [base]
    ids = [f"{base}-{i}" for i in range(1, count + 1)]
    if not valid_id(ids[-1]):
        raise ValueError(
            f"invalid robot id {ids[-1]!r}: with --count {count} the id {base!r} is too long "
            "(ids are at most 64 characters)"
        )
    return ids


def check_id(ident: str) -> str:
    """Return ``ident`` or raise ``ValueError`` when it is not a valid id."""
    if not valid_id(ident):
        raise ValueError(f"invalid id {ident!r}: expected 1-64 characters of [A-Za-z0-9_-]")
    return ident


# --- robots ---------------------------------------------------------------------------------


def robot_state(rid: str) -> str:
    """Joint state published by the robot (sim), 500 Hz: ``StatePayload``."""
    return f"{PREFIX}/robot/{check_id(rid)}/state"


def robot_command(rid: str) -> str:
    """Joint command published by the service, 500 Hz: ``CommandPayload``."""
    return f"{PREFIX}/robot/{check_id(rid)}/command"


def robot_gesture(rid: str) -> str:
    """Gestures from any coach client: ``GesturePayload`` (point / skeleton / release)."""
    return f"{PREFIX}/robot/{check_id(rid)}/gesture"


def robot_telemetry(rid: str) -> str:
    """Telemetry published by the service, ~50 Hz: ``TelemetryPayload``."""
    return f"{PREFIX}/robot/{check_id(rid)}/telemetry"


def robot_session(rid: str) -> str:
    """Queryable of the service: the robot's session state (``SessionState``)."""
    return f"{PREFIX}/robot/{check_id(rid)}/session"


def robot_info(rid: str) -> str:
    """Queryable of the robot (sim): ``RobotInfo``."""
    return f"{PREFIX}/robot/{check_id(rid)}/info"


# --- service --------------------------------------------------------------------------------


def service_rpc(sid: str) -> str:
    """Queryable of the service: ``RpcRequest`` in, ``RpcReply`` out."""
    return f"{PREFIX}/service/{check_id(sid)}/rpc"


# --- sessions -------------------------------------------------------------------------------


def session_rpc(session_id: str) -> str:
    """Queryable of the service that owns the session now (docs/fleet.md): the same RPC as
    ``service_rpc``, so a caller reaches a session without knowing which service holds it."""
    return f"{PREFIX}/session/{check_id(session_id)}/rpc"


# --- liveliness -----------------------------------------------------------------------------

ALIVE_PREFIX = f"{PREFIX}/alive"
ALIVE_ROBOTS = f"{ALIVE_PREFIX}/robot/*"
#: every service's own token (``alive_service``; not the per-instance ones, a level deeper)
ALIVE_SERVICES = f"{ALIVE_PREFIX}/service/*"


def alive_robot(rid: str) -> str:
    """Liveliness token a robot declares while it is up."""
    return f"{ALIVE_PREFIX}/robot/{check_id(rid)}"


def alive_service(sid: str) -> str:
    """Liveliness token a service declares while it is up."""
    return f"{ALIVE_PREFIX}/service/{check_id(sid)}"


def alive_service_instance(sid: str, zid: str) -> str:
    """Liveliness token naming the zenoh id of a running service (``*`` for any): robots take
    commands, the API takes RPC answers only from a session holding one (docs/security.md)."""
    return f"{ALIVE_PREFIX}/service/{sid if sid == '*' else check_id(sid)}/{zid if zid == '*' else check_id(zid)}"


# --- wildcards and parsing ------------------------------------------------------------------

ALL_STATES = f"{PREFIX}/robot/*/state"
ALL_GESTURES = f"{PREFIX}/robot/*/gesture"
ALL_SESSIONS = f"{PREFIX}/robot/*/session"


def service_id_of(key: str) -> str | None:
    """The service id in ``coach/alive/service/<sid>``, else None."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == PREFIX and parts[1] == "alive" and parts[2] == "service":
        return parts[3] if valid_id(parts[3]) else None
    return None


def robot_id_of(key: str) -> str | None:
    """The robot id in ``coach/robot/<rid>/...`` or ``coach/alive/robot/<rid>``, else None."""
    parts = str(key).split("/")
    if len(parts) >= 3 and parts[0] == PREFIX and parts[1] == "robot":
        rid = parts[2]
    elif len(parts) == 4 and parts[0] == PREFIX and parts[1] == "alive" and parts[2] == "robot":
        rid = parts[3]
    else:
        return None
    return rid if valid_id(rid) else None
