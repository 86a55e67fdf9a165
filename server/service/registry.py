"""The sessions of one service: those it runs, by id and by robot, and the stored ones it
could not restore (shown in health and by the API; their robot stays theirs until deleted).

Any thread reads them (the dicts are replaced entry by entry, never rebuilt); changes are made
under ``lock``, the lock the robot directory takes too when it tells a robot's session of its
robot.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Callable

from server.wire import keys
from server.wire.protocol import ProtocolError

if TYPE_CHECKING:  # pragma: no cover
    from server.service.session import Session


class SessionRegistry:
    """The running sessions (``running``, ``by_robot``) and the unrestored ones (``unrestored``)."""

    def __init__(self):
        self.running: dict[str, Session] = {}  # by session id
        self.by_robot: dict[str, Session] = {}
        #: stored sessions that could not be restored, by id: session_id, robot_id, model, token_hash, error
        self.unrestored: dict[str, dict] = {}
        self.lock = threading.RLock()

    def add(self, s: Session) -> None:
        with self.lock:
            self.running[s.id] = s
            self.by_robot[s.robot_id] = s

    def pop(self, session_id: str) -> Session | None:
        """Take a session out of the running ones (None when it does not run here)."""
        with self.lock:
            s = self.running.pop(session_id, None)
            if s is not None and self.by_robot.get(s.robot_id) is s:
                self.by_robot.pop(s.robot_id, None)
        return s

    def fences(self) -> dict[str, int]:
        """The running sessions, each with its fence."""
        with self.lock:
            return {sid: s.runtime.fence for sid, s in self.running.items()}

    def live_ids(self) -> set[str]:
        """Sessions that have not ended: running, or stored and waiting to be deleted."""
        return set(self.running) | set(self.unrestored)

    def token_hash_of(self, session_id: str) -> str | None:
        """The coach token hash of a running or unrestored session, None for another."""
        live = self.running.get(session_id)
        if live is not None:
            return live.token_hash
        return (self.unrestored.get(session_id) or {}).get("token_hash")

    def unrestored_public(self) -> list[dict]:
        """The unrestored sessions without their token hash."""
        return [{k: v for k, v in e.items() if k != "token_hash"} for e in list(self.unrestored.values())]

    def robot_taken(self, robot_id: str) -> str | None:
        """Why robot ``robot_id`` cannot have a new session here, None when it can."""
        s = self.by_robot.get(robot_id)
        if s is not None:
            return f"robot {robot_id} already has a session ({s.id})"
        for e in list(self.unrestored.values()):
            if e["robot_id"] == robot_id:
                return (
                    f"robot {robot_id} has a stored session ({e['session_id']}) that could not be "
                    f"restored ({e['error']}); delete it with its coach token, or restore the "
                    f"database (docs/store.md)"
                )
        return None

    def find(self, sid, ownership: Callable[[str], tuple | None]) -> Session:
        """The running session ``sid``; refused with 404, or with 409 (it could not be restored) or
        503 (``ownership(sid)`` names another service that did not answer for it) saying why."""
        if not isinstance(sid, str) or not keys.valid_id(sid):
            raise ProtocolError(f"unknown session {sid!r}", 404)
        s = self.running.get(sid)
        if s is not None:
            return s
        lost = self.unrestored.get(sid)
        if lost is not None:  # stored, not running: say why instead of "unknown"
            raise ProtocolError(
                f"session {sid} (robot {lost['robot_id']}) could not be restored at the service's "
                f"start: {lost['error']}; only deleting it is possible (docs/store.md)",
                409,
            )
        owner = ownership(sid)
        if owner is not None:  # stored, held by another service that did not answer for it
            raise ProtocolError(
                f"session {sid} is held by service {owner[0]}, which does not answer for it now (it may be "
                f"being taken over by another service): ask again (docs/fleet.md)",
                503,
            )
        raise ProtocolError(f"unknown session {sid}", 404)
