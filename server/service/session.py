"""One robot's coaching session: engine, step machine, real-time runtime, paths and viewer.

A :class:`Session` is built from its stored :class:`~server.store.SessionRow` (at creation and
when the service restarts) and owns

- ``loop``: the :class:`~server.coaching.session.CoachingLoop` (imitation learned from the
  session's demonstration: :func:`~server.service.demonstrations.session_demonstration`), on
  the robot narrowed to the joints that take part, stepped by the scheduler in its model's batch;
- ``steps``: the :class:`~server.service.steps.StepMachine` (coaching, undo / redo, pattern,
  loading);
- ``runtime``: the :class:`~server.service.runtime.SessionRuntime` (gestures, robot link,
  command and telemetry), on the robot's zenoh entities the host declared for it;
- the end-effector paths (original and current) and, optionally, a Meshcat viewer thread
  (:mod:`server.service.session_view`).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import time
from dataclasses import asdict, replace

import numpy as np

from server.models.robots import load_robot
from server.coaching.calibration import Calibration
from server.coaching.limiter import JointLimits
from server.coaching.parameters import EngineParameters, GestureParameters, LearningParameters, coupling_defaults
from server.coaching.session import CoachingLoop
from server.service.demonstrations import narrowed, session_demonstration
from server.service.gesture_inbox import GestureInbox
from server.service.robot_link import RobotChannel
from server.service.runtime import SessionRuntime
from server.service.session_view import SessionPaths, ViewerThread
from server.service.steps import StepMachine
from server.store import SessionRow
from server.wire.protocol import ProtocolError, SessionState

log = logging.getLogger(__name__)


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
    link : RobotChannel
        The robot's publishers and state subscriber, declared by the host
        (``RobotChannel.unlinked()``: a session without zenoh).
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
        link: RobotChannel,
        undone: list = (),
        robot=None,
    ) -> None:
        self.id, self.robot_id, self.model = row.id, row.robot_id, row.model
        self.created_at, self.token_hash = row.created_at, row.token_hash
        self.lock, self.store = lock, store
        full = robot if robot is not None else load_robot(row.model)
        self.engine_parameters = engine_parameters(row.model, row.params, control_period, full.reach)
        #: every joint of the robot (states and commands); the engine's robot has the active ones
        self.joint_names, self.joint_units = list(full.joint_names), list(full.joint_units)
        self.robot = narrowed(full, row.params)  # the scheduler's
        self.active_joints = list(self.robot.joint_names) if row.params.get("joints") else None
        self.demonstration_id = row.params.get("demonstration_id")
        demo = session_demonstration(store, row.model, row.params, self.robot)
        self.loop = CoachingLoop.from_demonstration(self.robot, demo, self.engine_parameters)
        self.original_weights = self.loop.original_weights.copy()
        self.limits = JointLimits.from_robot(self.robot, self.dt, self.engine_parameters.limits)
        w_lo, w_hi = self.limits.weight_bounds(self.loop.dmp.goal, self.engine_parameters.dmp)
        self.steps = self._step_machine(row, steps, undone, lambda w: np.clip(w, w_lo[:, None], w_hi[:, None]))
        gestures = GestureInbox(
            self.robot.task_dim,
            gesture_timeout,
            self.engine_parameters.gesture,
            Calibration.from_dict(row.calibration) if row.calibration else None,
        )
        self.runtime = SessionRuntime(
            self.id,
            self.robot_id,
            self.robot,
            self.loop,
            self.steps,
            lock,
            link=link,
            gestures=gestures,
            limits=self.limits,
            weight_bounds=(w_lo, w_hi),
        )
        path_robot = narrowed(load_robot(row.model), row.params)  # own Pinocchio data (RPC, viewer)
        self._paths = SessionPaths(self.loop, self.steps, lock, path_robot, self.original_weights)
        self.viewer = ViewerThread(self.id)

    def _step_machine(self, row: SessionRow, steps: list, undone: list, bound) -> StepMachine:
        """The step machine from the stored steps and weights (the imitation's when they are
        unusable); loaded weights are bounded before they play, so what is reported and saved is
        what plays. The loop plays the stored pattern."""
        coached = np.asarray(row.coached_weights if row.coached_weights else self.original_weights, dtype=float)
        if coached.shape != self.original_weights.shape or not np.all(np.isfinite(coached)):
            log.warning("session %s: stored weights unusable, starting from the imitation", self.id)
            coached = self.original_weights.copy()
        pattern = row.pattern if row.pattern in ("original", "coached") else "coached"
        machine = StepMachine(
            self.id,
            self.loop,
            self.store,
            self.lock,
            steps=steps,
            undone=undone,
            coached_weights=bound(coached),
            pattern=pattern,
            behaviour_id=row.behaviour_id,
            bound=bound,
        )
        self.loop.weights = machine.coached_weights if pattern == "coached" else self.original_weights
        return machine

    @property
    def n_joints(self) -> int:
        """The engine's joints (the active ones)."""
        return self.robot.n_joints

    @property
    def task_dim(self) -> int:
        return self.robot.task_dim

    @property
    def dt(self) -> float:
        return float(self.engine_parameters.control_period)

    @property
    def meshcat_url(self) -> str | None:
        return self.viewer.url

    @property
    def meshcat_port(self) -> int | None:
        return self.viewer.port

    # ------------------------------------------------------------------ viewer
    def open_viewer(self, host: str, port: int | None) -> None:
        """Start a Meshcat viewer for this session (never fatal: the session goes on without)."""
        self.viewer.open(self.robot, host, port, self._drawing())

    def _drawing(self):
        """What the viewer thread draws each period: the robot at its last command, the gesture
        in force, and the paths every 0.5 s."""
        r_m = self.engine_parameters.coupling.r_m
        rt, paths_at = self.runtime, [0.0]

        def draw(viewer) -> None:
            now = time.monotonic()
            original = current = None
            if now - paths_at[0] > 0.5:
                original, current = self.paths()
                paths_at[0] = now
            with self.lock:
                q, g = rt.last_q, rt.gestures  # q: a new array each time
                o = g.o if g.active else None
                d = g.d if g.active else None
            viewer.update(q, original, current, o, d, r_m if o else None)

        return draw

    def close(self) -> None:
        self.viewer.close()

    # ------------------------------------------------------------------ paths
    def paths(self) -> tuple[np.ndarray, np.ndarray]:
        """The original and the current path (concurrent callers, RPC and viewer, share one
        computation)."""
        return self._paths.get()

    # ------------------------------------------------------------------ state
    def state(self, scheduler_stats: dict | None = None) -> dict:
        rt, steps, g = self.runtime, self.steps, self.runtime.gestures
        with self.lock:
            fields = dict(
                robot=rt.feed.status,
                commanding=rt.feed.commanding,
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
                gesture_active=g.active,
                active_hand=g.hand if g.active else None,
                gesture_seq=g.seq,
                gesture_o=g.o,
                gesture_d=g.d,
                gestures_received=rt.counters["gestures"],
                gesture_rate_hz=g.rate(time.monotonic()),
                gesture_latency_ms=g.latency_ms(),
                drops=dict(rt.drops),
                counters={k: int(v) for k, v in rt.counters.items()},
                limiter_hits=rt.limiter_hits(),
            )
            cal = g.calibration
        stats = scheduler_stats or {}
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
            parameters=self._parameters(),
            meshcat_url=self.meshcat_url,
            recording=rt.recorder.stats() if rt.recorder is not None else None,
            **fields,
        )
        return st.model_dump()

    def _parameters(self) -> dict:
        """The ``parameters`` of the session state: what the engine and its limiter run with."""
        p, lm = self.engine_parameters, self.limits
        return {
            "coupling": asdict(p.coupling),
            "gesture": asdict(p.gesture),
            "learner": p.learning.learner,
            "control_period": self.dt,
            "gesture_timeout": self.runtime.gestures.timeout,
            "limits": {
                "lower": lm.lower.tolist(),
                "upper": lm.upper.tolist(),
                "velocity": lm.velocity.tolist(),
                "acceleration": lm.acceleration.tolist(),
                "jerk": lm.jerk.tolist(),
            },
        }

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
                self.runtime.gestures.calibration = cal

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
