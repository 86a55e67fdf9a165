"""What a session shows: its end-effector paths and its Meshcat viewer.

- :class:`SessionPaths`: the original path (of the imitation) and the current one (of the
  weights in force), computed on a robot of their own (Pinocchio data not shared with the
  scheduler) and shared by concurrent callers (the RPC threads and the viewer);
- :class:`ViewerThread`: a session's Meshcat viewer and the thread that draws the robot, the
  paths and the gesture in force every ``VIEWER_PERIOD_S``.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

log = logging.getLogger(__name__)

#: Samples of one period in the path answers and drawings.
PATH_SAMPLES = 200
#: Rate of the Meshcat drawing thread.
VIEWER_PERIOD_S = 0.05


class SessionPaths:
    """The original and the current end-effector path of one session.

    Parameters
    ----------
    loop : CoachingLoop
    steps : StepMachine
        Its pattern, behaviour version and learned ticks say when the current path is stale.
    lock : threading.RLock
        The engine lock (the weights are read under it).
    robot : Robot
        An instance of the session's (narrowed) model for these paths only.
    original_weights : array
    """

    def __init__(self, loop, steps, lock, robot, original_weights) -> None:
        self.loop, self.steps, self.lock, self.robot = loop, steps, lock, robot
        self._lock = threading.Lock()  # the robot's Pinocchio data is shared by the RPC and viewer threads
        self.original = self._compute(original_weights)
        self._current = None
        self._current_key = None
        self._current_at = -math.inf  # monotonic time of the snapshot it was computed from

    def _compute(self, weights) -> np.ndarray:
        return self.loop.path(PATH_SAMPLES, np.array(weights), robot=self.robot)

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        """The original and the current path. Concurrent callers share one computation: a path
        computed from a snapshot taken after a caller asked is reused."""
        asked = time.monotonic()
        with self._lock:
            if self._current is not None and self._current_at >= asked:
                return self.original, self._current
            with self.lock:
                steps = self.steps
                key = (steps.pattern, steps.behaviour_version, steps.learned_ticks)
                snapshot_at = time.monotonic()
                fresh = self._current is not None and key == self._current_key
                weights = None if fresh else self.loop.target_weights.copy()
            if weights is not None:
                self._current = self._compute(weights)
                self._current_key = key
            self._current_at = snapshot_at
            return self.original, self._current


class ViewerThread:
    """One session's Meshcat viewer (optional: the session goes on without one).

    ``url`` and ``port`` (the pool's port it was asked to use, None for a free one) are set once
    the viewer runs.
    """

    def __init__(self, session_id: str) -> None:
        self.session_id = session_id
        self.url: str | None = None
        self.port: int | None = None
        self._viewer = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def open(self, robot, host: str, port: int | None, draw) -> None:
        """Start a Meshcat viewer of ``robot`` and the thread that calls ``draw(viewer)`` every
        ``VIEWER_PERIOD_S`` (never fatal: without a viewer, nothing runs)."""
        try:
            from server.viz.viewer import SessionViewer

            try:
                self._viewer = SessionViewer(robot, host=host, port=port)
            except Exception as exc:
                if port is None:
                    raise
                log.warning("session %s: meshcat port %s unusable (%s), using a free port", self.session_id, port, exc)
                self._viewer = SessionViewer(robot, host=host, port=None)
            self.port = port
            self.url = self._viewer.url
            log.info("session %s: meshcat viewer at %s", self.session_id, self.url)
        except Exception as exc:
            log.warning("session %s: meshcat viewer unavailable, going on without it: %s", self.session_id, exc)
            self._viewer = None
            return
        self._thread = threading.Thread(target=self._run, args=(draw,), name=f"viewer-{self.session_id}", daemon=True)
        self._thread.start()

    def _run(self, draw) -> None:
        while not self._stop.wait(VIEWER_PERIOD_S):
            try:
                draw(self._viewer)
            except Exception as exc:
                log.debug("session %s: viewer update failed: %s", self.session_id, exc)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._viewer is not None:
            try:
                self._viewer.close()
            except Exception:
                pass
