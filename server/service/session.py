"""One robot's coaching session: engine, step machine, real-time runtime, paths and viewer.

A :class:`Session` is built from its stored :class:`~server.store.SessionRow` (at creation and
when the service restarts) and owns

- ``loop``: the :class:`~server.coaching.session.CoachingLoop` (imitation learned from the
  session's demonstration: :func:`~server.service.demonstrations.session_demonstration`), on
  the robot narrowed to the joints that take part, stepped by the scheduler in its model's batch;
- ``steps``: the :class:`~server.service.steps.StepMachine` (coaching, undo / redo, pattern,
  loading);
- ``runtime``: the :class:`~server.service.runtime.SessionRuntime` (gestures, robot link,
  command and telemetry);
- the end-effector paths (original and current) and, optionally, a Meshcat viewer thread.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import threading
import time
from dataclasses import asdict, replace

import numpy as np

from server.models.robots import load_robot
from server.coaching.calibration import Calibration
from server.coaching.limiter import JointLimits
from server.coaching.parameters import EngineParameters, GestureParameters, LearningParameters, coupling_defaults
from server.coaching.session import CoachingLoop
from server.service.demonstrations import narrowed, session_demonstration
from server.service.runtime import SessionRuntime
from server.service.steps import StepMachine
from server.store import SessionRow
from server.wire.protocol import ProtocolError, SessionState

log = logging.getLogger(__name__)

#: Samples of one period in the path answers and drawings.
PATH_SAMPLES = 200
#: Rate of the Meshcat drawing thread.
VIEWER_PERIOD_S = 0.05


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def engine_parameters(model: str, params: dict, control_period: float, reach: float | None = None) -> EngineParameters:
    """EngineParameters for a robot ``model`` (of ``reach`` metres) from a session's stored ``params``
    dict; the coupling parameters not given are ``coupling_defaults(model, reach)``."""
    coupling = coupling_defaults(model, reach)
    c = {k: v for k, v in (params.get("coupling") or {}).items() if v is not None}
    if c:
        coupling = replace(coupling, **c)
    g = {k: v for k, v in (params.get("gesture") or {}).items() if v is not None}
    learning = LearningParameters()
    if params.get("learner"):
        learning = replace(learning, learner=params["learner"])
    return EngineParameters(
        coupling=coupling, gesture=replace(GestureParameters(), **g), learning=learning, control_period=control_period
    )


class Session:
    """One robot's coaching session (built by the host; thread-safe public methods).

    Parameters
    ----------
    row : SessionRow
        What the store keeps of the session.
    steps : list of StepRow
        Its finished (not undone) steps, oldest first; ``undone`` its redo stack.
    store : Store
    lock : threading.RLock
        The scheduler's engine lock.
    robot : Robot, optional
        An already loaded instance of the session's model (the scheduler thread's).
    """

    def __init__(
        self,
        row: SessionRow,
        steps: list,
        store,
        lock,
        *,
        control_period: float,
        gesture_timeout: float,
        undone: list = (),
        robot=None,
    ) -> None:
        self.id = row.id
        self.robot_id = row.robot_id
        self.model = row.model
        self.created_at = row.created_at
        self.token_hash = row.token_hash
        self.lock = lock
        full = robot if robot is not None else load_robot(row.model)
        self.engine_parameters = engine_parameters(row.model, row.params, control_period, full.reach)
        #: every joint of the robot (states and commands); the engine's robot has the active ones
        self.joint_names, self.joint_units = list(full.joint_names), list(full.joint_units)
        self.robot = narrowed(full, row.params)  # the scheduler's
        self.path_robot = narrowed(load_robot(row.model), row.params)  # own Pinocchio data (RPC, viewer)
        self.active_joints = list(self.robot.joint_names) if row.params.get("joints") else None
        self.demonstration_id = row.params.get("demonstration_id")
        demo = session_demonstration(store, row.model, row.params, self.robot)
        self.loop = CoachingLoop.from_demonstration(self.robot, demo, self.engine_parameters)
        self.n_joints, self.task_dim = self.robot.n_joints, self.robot.task_dim
        self.dt = float(self.engine_parameters.control_period)
        self.original_weights = self.loop.original_weights.copy()
        self.limits = JointLimits.from_robot(self.robot, self.dt, self.engine_parameters.limits)
        w_lo, w_hi = self.limits.weight_bounds(self.loop.dmp.goal, self.engine_parameters.dmp)
        coached = np.asarray(row.coached_weights if row.coached_weights else self.original_weights, dtype=float)
        if coached.shape != self.original_weights.shape or not np.all(np.isfinite(coached)):
            log.warning("session %s: stored weights unusable, starting from the imitation", self.id)
            coached = self.original_weights.copy()
        pattern = row.pattern if row.pattern in ("original", "coached") else "coached"
        # loaded weights are bounded before they play, so what is reported and saved is what plays
        self.steps = StepMachine(
            self.id,
            self.loop,
            store,
            lock,
            steps=steps,
            undone=undone,
            coached_weights=np.clip(coached, w_lo[:, None], w_hi[:, None]),
            pattern=pattern,
            behaviour_id=row.behaviour_id,
            bound=lambda w: np.clip(w, w_lo[:, None], w_hi[:, None]),
        )
        self.loop.weights = self.steps.coached_weights if pattern == "coached" else self.original_weights
        self.runtime = SessionRuntime(
            self.id,
            self.robot_id,
            self.robot,
            self.loop,
            self.steps,
            lock,
            gesture_timeout=gesture_timeout,
            gesture_parameters=self.engine_parameters.gesture,
            calibration=Calibration.from_dict(row.calibration) if row.calibration else None,
        )
        self.runtime.limits = self.limits
        self.runtime.weight_bounds = (w_lo, w_hi)
        self.store = store

        self._path_lock = threading.Lock()
        self._original_path = self._compute_path(self.original_weights)
        self._current_path = None
        self._current_path_key = None
        self._current_path_at = -math.inf  # monotonic time of the snapshot it was computed from
        self._stop = threading.Event()
        self._viewer = None
        self._viewer_thread: threading.Thread | None = None
        self.meshcat_url: str | None = None
        self.meshcat_port: int | None = None

    # ------------------------------------------------------------------ viewer
    def open_viewer(self, host: str, port: int | None) -> None:
        """Start a Meshcat viewer for this session (never fatal: the session goes on without)."""
        try:
            from server.viz.viewer import SessionViewer

            try:
                self._viewer = SessionViewer(self.robot, host=host, port=port)
            except Exception as exc:
                if port is None:
                    raise
                log.warning("session %s: meshcat port %s unusable (%s), using a free port", self.id, port, exc)
                self._viewer = SessionViewer(self.robot, host=host, port=None)
            self.meshcat_port = port
            self.meshcat_url = self._viewer.url
            log.info("session %s: meshcat viewer at %s", self.id, self.meshcat_url)
        except Exception as exc:
            log.warning("session %s: meshcat viewer unavailable, going on without it: %s", self.id, exc)
            self._viewer = None
            return
        self._viewer_thread = threading.Thread(target=self._viewer_run, name=f"viewer-{self.id}", daemon=True)
        self._viewer_thread.start()

    def _viewer_run(self) -> None:
        last_path_at = 0.0
        r_m = self.engine_parameters.coupling.r_m
        rt = self.runtime
        while not self._stop.wait(VIEWER_PERIOD_S):
            try:
                now = time.monotonic()
                original = current = None
                if now - last_path_at > 0.5:
                    original, current = self.paths()
                    last_path_at = now
                with self.lock:
                    q = rt.last_q  # a new array each time
                    o = rt.gesture_o if rt.gesture_active else None
                    d = rt.gesture_d if rt.gesture_active else None
                self._viewer.update(q, original, current, o, d, r_m if o else None)
            except Exception as exc:
                log.debug("session %s: viewer update failed: %s", self.id, exc)

    def close(self) -> None:
        self._stop.set()
        if self._viewer_thread is not None:
            self._viewer_thread.join(timeout=2.0)
        if self._viewer is not None:
            try:
                self._viewer.close()
            except Exception:
                pass

    # ------------------------------------------------------------------ paths
    def _compute_path(self, weights) -> np.ndarray:
        return self.loop.path(PATH_SAMPLES, np.array(weights), robot=self.path_robot)

    def paths(self) -> tuple[np.ndarray, np.ndarray]:
        """The original and the current path. Concurrent callers (RPC, viewer) share one
        computation: a path computed from a snapshot taken after a caller asked is reused."""
        asked = time.monotonic()
        with self._path_lock:  # path_robot's Pinocchio data is shared by the RPC and viewer threads
            if self._current_path is not None and self._current_path_at >= asked:
                return self._original_path, self._current_path
            with self.lock:
                key = (self.steps.pattern, self.steps.behaviour_version, self.steps.learned_ticks)
                snapshot_at = time.monotonic()
                fresh = self._current_path is not None and key == self._current_path_key
                weights = None if fresh else self.loop.target_weights.copy()
            if weights is not None:
                self._current_path = self._compute_path(weights)
                self._current_path_key = key
            self._current_path_at = snapshot_at
            return self._original_path, self._current_path

    # ------------------------------------------------------------------ state
    def state(self, scheduler_stats: dict | None = None) -> dict:
        rt, steps = self.runtime, self.steps
        with self.lock:
            fields = dict(
                robot=rt.robot_status,
                commanding=rt.commanding,
                coaching=steps.coaching,
                pattern=steps.pattern,
                behaviour_version=steps.behaviour_version,
                behaviour_id=steps.behaviour_id,
                steps=len(steps.steps),
                can_undo=steps.can_undo,
                can_redo=steps.can_redo,
                ticks=rt.ticks,
                late_ticks=rt.late_ticks,
                omega=float(self.loop.phase_source.omega),
                phase=float(self.loop.phase_source.phase),
                gesture_active=rt.gesture_active,
                active_hand=rt.active_hand if rt.gesture_active else None,
                gesture_seq=rt.gesture_seq,
                gesture_o=rt.gesture_o,
                gesture_d=rt.gesture_d,
                gestures_received=rt.counters["gestures"],
                gesture_rate_hz=rt.gesture_rate(),
                gesture_latency_ms=rt.gesture_latency_ms(),
                drops=dict(rt.drops),
                counters={k: int(v) for k, v in rt.counters.items()},
                limiter_hits=rt.limiter_hits(),
                calibration=rt.calibration,
            )
        cal = fields.pop("calibration")
        stats = scheduler_stats or {}
        recording = rt.recorder.stats() if rt.recorder is not None else None
        st = SessionState(
            session_id=self.id,
            robot_id=self.robot_id,
            model=self.model,
            n_joints=len(self.joint_names),
            joint_names=list(self.joint_names),
            active_joints=self.active_joints,
            joint_units=self.joint_units,
            demonstration_id=self.demonstration_id,
            task_dim=self.task_dim,
            created_at=self.created_at,
            late_tick_share=fields["late_ticks"] / max(fields["ticks"], 1),
            max_lateness_ms=1000.0 * float(stats.get("max_lateness_s", 0.0)),
            lateness_p99_ms=1000.0 * float(stats.get("lateness_p99_s", 0.0)),
            calibration=None if cal is None else cal.to_dict(),
            parameters={
                "coupling": asdict(self.engine_parameters.coupling),
                "gesture": asdict(self.engine_parameters.gesture),
                "learner": self.engine_parameters.learning.learner,
                "control_period": self.dt,
                "gesture_timeout": rt.gesture_timeout,
                "limits": {
                    "lower": self.limits.lower.tolist(),
                    "upper": self.limits.upper.tolist(),
                    "velocity": self.limits.velocity.tolist(),
                    "acceleration": self.limits.acceleration.tolist(),
                    "jerk": self.limits.jerk.tolist(),
                },
            },
            meshcat_url=self.meshcat_url,
            recording=recording,
            **fields,
        )
        return st.model_dump()

    # ------------------------------------------------------------------ operations
    def check_token(self, token: str | None) -> None:
        if not token:
            raise ProtocolError("this operation needs the session's coach token (Authorization: Bearer <token>)", 401)
        if not hmac.compare_digest(hash_token(token), self.token_hash):
            raise ProtocolError("wrong coach token for this session", 403)

    def own(self, fence: int) -> None:
        """Hold the session under fencing number ``fence`` (docs/fleet.md): every command and
        every store write from now on carries it."""
        with self.lock:
            self.steps.fence = int(fence)
            self.runtime.fence = int(fence)

    def set_calibration(self, cal) -> None:
        with self.steps.rpc_lock:
            self.store.update_session(self.id, **self.steps.fenced({"calibration": cal.to_dict()}))
            with self.lock:
                self.runtime.calibration = cal

    def recording_configuration(self, reason: str, step=None) -> dict:
        """What a recording needs to reproduce the session from here: the coaching parameters,
        the learner, the weights in force and the behaviour version (``reason``: start, or the
        operation that changed the weights)."""
        snapshot = self.weights_snapshot()
        return {
            "reason": reason,
            "step": step,
            "learner": self.engine_parameters.learning.learner,
            "coupling": asdict(self.engine_parameters.coupling),
            "gesture": asdict(self.engine_parameters.gesture),
            "behaviour_version": self.steps.behaviour_version,
            "weights": snapshot["weights"],
            "original_weights": snapshot["original"],
            "pattern": snapshot["pattern"],
        }

    def weights_snapshot(self) -> dict:
        with self.lock:
            weights = self.loop.target_weights.copy()
            coached = self.steps.coached_weights.copy()
            pattern, coaching = self.steps.pattern, self.steps.coaching
        return {
            "weights": weights.tolist(),
            "original": self.original_weights.tolist(),
            "coached": coached.tolist(),
            "pattern": pattern,
            "coaching": coaching,
        }
