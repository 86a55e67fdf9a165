"""The step state machine of a session: coaching, undo / redo, pattern switch, loading.

A *step* is a change of the coached weights that can be undone: a coaching run (start ... stop,
pause suspends learning inside it) or loading a behaviour. States and rules:

- ``coaching``: ``off`` -> ``on`` (start) <-> ``paused`` (pause / start) -> ``off`` (stop: the
  step is stored before the stop is acknowledged; if storing fails, the step goes on).
- ``pattern``: ``coached`` or ``original``; while the original plays, coaching, undo and redo
  are refused (409); switching needs coaching off.
- undo (coaching off, pattern coached) restores the weights before the last step and puts the
  step on the redo stack; redo re-applies the most recently undone step. A new step empties
  the redo stack. Undoing a load gives the session back the behaviour it came from.
- Every finished step, undo, redo, load and pattern switch increments ``behaviour_version``.
- Weight changes outside coaching blend over 0.5 s (``CoachingLoop.blend_weights``).

The machine drives its engine (a :class:`~server.coaching.session.CoachingLoop`) under the
session's ``lock`` (the lock the control tick holds) and writes the store without it;
``rpc_lock`` orders the operations. The store is anything with the four methods of
:class:`StepStore` (SQLite in the service, a dict in the unit tests).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from typing import Protocol

import numpy as np

from server.store import StepRow
from server.wire.protocol import ProtocolError


class StepStore(Protocol):
    def add_step(
        self,
        session_id: str,
        kind: str,
        weights_before,
        weights_after,
        started_at: float,
        finished_at: float,
        summary: dict,
        **session_fields,
    ) -> int: ...

    def undo_step(self, step_id: int, session_id: str, coached_weights, **session_fields) -> None: ...

    def redo_step(self, step_id: int, session_id: str, coached_weights, **session_fields) -> None: ...

    def update_session(self, session_id: str, **fields) -> None: ...


class StepMachine:
    """Coaching state, undo and redo stacks and the pattern of one session.

    Parameters
    ----------
    session_id : str
    loop : CoachingLoop
        The engine: ``coaching``, ``target_weights``, ``blend_weights``, ``original_weights``.
    store : StepStore
    lock : threading.RLock
        Held by the control tick; held here only for memory changes, never across the store.
    steps, undone : list of StepRow
        Finished steps (oldest first) and the redo stack (most recently undone last).
    coached_weights : ndarray
        The session's coached weights (what ``coached`` plays).
    pattern : "coached" or "original"
    behaviour_id : str or None
        The saved behaviour the session's weights come from.
    """

    def __init__(
        self,
        session_id: str,
        loop,
        store: StepStore,
        lock,
        *,
        steps=(),
        undone=(),
        coached_weights=None,
        pattern: str = "coached",
        behaviour_id: str | None = None,
        bound=None,
    ):
        self.session_id = session_id
        self.loop = loop
        self.store = store
        self.lock = lock
        self.rpc_lock = threading.Lock()
        self.steps: list[StepRow] = list(steps)
        self.undone: list[StepRow] = list(undone)
        self.coached_weights = np.array(loop.original_weights if coached_weights is None else coached_weights)
        self.pattern = pattern
        self.behaviour_id = behaviour_id
        self.bound = bound or (lambda w: w)  # the weight bound applied to loaded weights
        self.behaviour_version = 0
        #: the owning service's fencing number (docs/fleet.md): every write is refused
        #: (``StaleOwner``) once another service has claimed the session; None: unfenced
        self.fence: int | None = None
        self.coaching = "off"
        self.learned_ticks = 0  # counted by the control tick
        self.step_log: Counter = Counter()  # gestures by "source:hand" during the running step
        self._started_at: float | None = None
        self._weights_before: np.ndarray | None = None
        self._learned_at_start = 0

    # ------------------------------------------------------------------ queries
    @property
    def can_undo(self) -> bool:
        return bool(self.steps) and self.coaching == "off" and self.pattern == "coached"

    @property
    def can_redo(self) -> bool:
        return bool(self.undone) and self.coaching == "off" and self.pattern == "coached"

    def _require_off(self, what: str) -> None:
        if self.coaching != "off":
            raise ProtocolError(f"stop coaching before {what}", 409)

    def _require_coached(self, what: str) -> None:
        if self.pattern != "coached":
            raise ProtocolError(f'switch to the "coached" pattern before {what}', 409)

    # ------------------------------------------------------------------ coaching
    def start(self) -> None:
        with self.rpc_lock, self.lock:
            if self.pattern != "coached":
                raise ProtocolError('the original pattern is playing: switch to "coached" before coaching', 409)
            if self.coaching == "on":
                return
            if self.coaching == "off":
                self._weights_before = self.loop.target_weights.copy()
                self._started_at = time.time()
                self.step_log = Counter()
                self._learned_at_start = self.learned_ticks
            self.coaching = "on"
            self.loop.coaching = True

    def pause(self) -> None:
        with self.rpc_lock, self.lock:
            if self.coaching == "off":
                raise ProtocolError("coaching is not running", 409)
            self.coaching = "paused"
            self.loop.coaching = False

    def stop(self) -> dict:
        """End the running step and store it (before the stop is acknowledged)."""
        with self.rpc_lock:
            with self.lock:
                if self.coaching == "off":
                    raise ProtocolError("coaching is not running", 409)
                self.loop.coaching = False  # no more learning: the step ends with these weights
                before, after = self._weights_before, self.loop.target_weights.copy()
                started = self._started_at
                summary = {
                    "gestures": dict(self.step_log),
                    "gesture_count": int(sum(self.step_log.values())),
                    "learning_ticks": int(self.learned_ticks - self._learned_at_start),
                    "duration_s": time.time() - started,
                    "weight_change": float(np.linalg.norm(after - before)),
                }
            try:
                step = self._store_step("coaching", before, after, started, summary)
            except BaseException:
                with self.lock:  # not stored: the step goes on
                    self.loop.coaching = self.coaching == "on"
                raise
            with self.lock:
                self.coaching = "off"
                self._push(step, after)
            return step.public()

    def fenced(self, fields: dict) -> dict:
        """``fields`` of a store write, with this service's fence when it has one."""
        return fields if self.fence is None else {**fields, "fence": self.fence}

    def _store_step(self, kind: str, before, after, started: float, summary: dict, **session_fields) -> StepRow:
        before_l, after_l = np.asarray(before).tolist(), np.asarray(after).tolist()
        finished = time.time()
        step_id = self.store.add_step(
            self.session_id,
            kind,
            before_l,
            after_l,
            started,
            finished,
            summary,
            coached_weights=after_l,
            **self.fenced(session_fields),
        )
        return StepRow(
            id=step_id,
            session_id=self.session_id,
            kind=kind,
            weights_before=before_l,
            weights_after=after_l,
            started_at=started,
            finished_at=finished,
            summary=summary,
            undone=False,
        )

    def _push(self, step: StepRow, weights) -> None:
        """Under the lock: a new finished step (the redo stack is emptied)."""
        self.steps.append(step)
        self.undone.clear()
        self.coached_weights = np.array(weights)
        self.behaviour_version += 1

    # ------------------------------------------------------------------ undo / redo
    def undo(self) -> dict:
        with self.rpc_lock:
            with self.lock:
                self._require_off("undoing a step")
                self._require_coached("undoing a step")
                if not self.steps:
                    raise ProtocolError("there is no finished step to undo", 409)
                step = self.steps[-1]
            fields = self._behaviour_fields(step, undo=True)
            self.store.undo_step(step.id, self.session_id, step.weights_before, **self.fenced(fields))
            with self.lock:
                self.steps.pop()
                self.undone.append(step)
                self._apply(np.asarray(step.weights_before, dtype=float), fields)
            return step.public()

    def redo(self) -> dict:
        with self.rpc_lock:
            with self.lock:
                self._require_off("redoing a step")
                self._require_coached("redoing a step")
                if not self.undone:
                    raise ProtocolError("there is no undone step to redo", 409)
                step = self.undone[-1]
            fields = self._behaviour_fields(step, undo=False)
            self.store.redo_step(step.id, self.session_id, step.weights_after, **self.fenced(fields))
            with self.lock:
                self.undone.pop()
                self.steps.append(step)
                self._apply(np.asarray(step.weights_after, dtype=float), fields)
            return step.public()

    @staticmethod
    def _behaviour_fields(step: StepRow, *, undo: bool) -> dict:
        """The session's behaviour id after undoing (or redoing) ``step``: only a load changes it."""
        if step.kind != "load":
            return {}
        key = "previous_behaviour_id" if undo else "behaviour_id"
        return {"behaviour_id": step.summary.get(key)}

    def _apply(self, weights: np.ndarray, fields: dict) -> None:
        """Under the lock: play ``weights`` as the coached pattern (blended)."""
        self.coached_weights = weights
        self.loop.blend_weights(weights)
        if "behaviour_id" in fields:
            self.behaviour_id = fields["behaviour_id"]
        self.behaviour_version += 1

    # ------------------------------------------------------------------ pattern and loading
    def switch_pattern(self, pattern: str) -> None:
        with self.rpc_lock:
            with self.lock:
                if pattern == self.pattern:
                    return
                self._require_off("switching the pattern")
                coached = self.loop.target_weights.copy() if pattern == "original" else self.coached_weights
            self.store.update_session(
                self.session_id, **self.fenced({"pattern": pattern, "coached_weights": coached.tolist()})
            )
            with self.lock:
                self.coached_weights = coached
                self.loop.blend_weights(self.loop.original_weights if pattern == "original" else coached)
                self.pattern = pattern
                self.behaviour_version += 1

    def load(self, weights, behaviour_id: str) -> dict:
        """Play a saved behaviour's ``weights``: itself an undoable step."""
        with self.rpc_lock:
            with self.lock:
                self._require_off("loading a behaviour")
                before, previous = self.coached_weights.copy(), self.behaviour_id
            weights = self.bound(np.array(weights, dtype=float))
            summary = {"behaviour_id": behaviour_id, "previous_behaviour_id": previous}
            step = self._store_step(
                "load", before, weights, time.time(), summary, pattern="coached", behaviour_id=behaviour_id
            )
            with self.lock:
                self._push(step, weights)
                self.pattern = "coached"
                self.loop.blend_weights(weights)
                self.behaviour_id = behaviour_id
            return step.public()

    def playing_weights(self) -> np.ndarray:
        """Under the lock: the weights a saved behaviour takes (the coached pattern's)."""
        return (self.loop.target_weights if self.pattern == "coached" else self.coached_weights).copy()
