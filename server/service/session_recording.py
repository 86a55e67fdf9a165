"""A session's MCAP recording, as the host runs it: started when the session is attached,
its events and weight changes written as the RPCs change them, kept when it ends.

The recorder itself (:class:`~server.recording.recorder.SessionRecorder`) writes on its own
thread; the scheduler hands it the session's ticks and encodes in its slack (scheduler.py).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from server.service.session import Session

log = logging.getLogger(__name__)

#: Recorded events after which the weights in force differ (their configuration is recorded too).
WEIGHT_CHANGES = frozenset({"coaching_stop", "undo", "redo", "load"})


def start(s: Session, directory: Path) -> None:
    """Record session ``s`` in ``directory`` (never fatal: the session goes on without)."""
    try:
        from server.recording.recorder import SessionRecorder

        s.runtime.recorder = SessionRecorder(
            directory,
            s.id,
            robot={
                "robot_id": s.robot_id,
                "model": s.model,
                "n_joints": len(s.joint_names),
                "joint_names": list(s.joint_names),
                "active_joints": s.active_joints,
                "task_dim": s.task_dim,
            },
            encode_in_writer=False,  # the scheduler encodes in its slack (scheduler.py)
            configuration=s.recording_configuration("start"),
        )
    except Exception as exc:
        log.warning("session %s: recording unavailable, going on without it: %s", s.id, exc)


def event(s: Session, kind: str, detail: dict) -> None:
    """Record an event of session ``s`` (and the weights in force, when it changed them)."""
    recorder = s.runtime.recorder
    if recorder is not None:
        now = time.time()
        recorder.event(now, kind, detail)
        if kind in WEIGHT_CHANGES:  # the weights in force changed: the recording keeps them
            recorder.configuration(now, s.recording_configuration(kind, detail.get("step")))


def stop(s: Session) -> None:
    """Close session ``s``'s recording; a kept one gets the session's token hash beside it
    (deleting a kept recording needs the session's coach token)."""
    if s.runtime.recorder is not None:
        kept = s.runtime.recorder.close()
        if kept is not None:
            from server.recording.kept import write_owner

            write_owner(kept.parent, s.id, s.token_hash)
