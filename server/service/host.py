"""The sessions host: one coaching session per robot on the Zenoh fabric.

``SessionsHost`` owns one zenoh session and, per robot, a :class:`Session` whose control thread
steps a :class:`~server.coaching.session.CoachingLoop` at 500 Hz on a monotonic clock with
absolute deadlines (``deadline_k = t0 + k dt``: no drift; a tick that completes after the next
deadline is counted late, small lags are caught up tick by tick, large ones re-based and
counted).

Threads and the zenoh API
-------------------------
Zenoh callbacks never call the zenoh API: the state callback stores the latest valid state,
the gesture callback validates and appends to the session's inbox, the liveliness callback
appends to the host's event queue. Queries (RPC, session state) arrive through FIFO channels
and are answered by worker threads. Each control thread publishes its robot's commands and
telemetry with its own publishers.

One gesture path
----------------
Zenoh gestures, REST batches and WebSocket gestures all go through
:meth:`Session.submit_gestures`: validated against the robot (dimensions, interpretable), then
queued; the control thread applies queued gestures in order at the start of its next tick.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import queue
import secrets
import sys
import threading
import time
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import ValidationError

from robot_sim.demos import default_demonstration
from robot_sim.robots import load_robot
from server.coaching.calibration import Calibration
from server.coaching.gestures import GestureError, Hand, interpret_skeleton, point_gesture, to_task_space
from server.coaching.gestures import SkeletonGesture as SG
from server.coaching.session import CoachingLoop, compile_kernels
from server.service import keys
from server.service.protocol import (
    MAX_PAYLOAD_BYTES,
    BehaviourSave,
    CalibrationRequest,
    CommandPayload,
    GestureBatch,
    PatternSwitch,
    PointGesture,
    ProtocolError,
    ReleaseGesture,
    RobotInfo,
    RpcReply,
    RpcRequest,
    SessionCreate,
    SessionState,
    SkeletonGesture,
    StatePayload,
    TelemetryPayload,
    decode,
    decode_gesture,
    encode,
    validation_message,
)
from server.store import BehaviourRow, SessionRow, Store

log = logging.getLogger(__name__)

#: Samples of one period in the path answers and drawings.
PATH_SAMPLES = 200
#: A lag beyond this many periods is not caught up tick by tick: the schedule is re-based.
MAX_CATCH_UP_TICKS = 25
#: Rate of the Meshcat drawing thread.
VIEWER_PERIOD_S = 0.05
#: Longest gesture inbox per session (older entries are dropped and counted).
INBOX_LIMIT = 4096


class RpcError(Exception):
    """An RPC that cannot be carried out: HTTP-like ``status`` and a message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = int(status)
        self.message = message


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def _new_id(prefix: str) -> str:
    return f"{prefix}-{secrets.token_hex(5)}"


def _finite_list(a) -> list[float]:
    return [float(v) if math.isfinite(v) else 0.0 for v in np.asarray(a, dtype=float).ravel()]


def _validation(model, args: dict):
    try:
        return model.model_validate(args)
    except ValidationError as exc:
        raise RpcError(422, validation_message(exc)) from None


# =============================================================================================
# Engine construction
# =============================================================================================


def engine_parameters(model: str, params: dict, control_period: float):
    """EngineParameters for a robot ``model`` from a session's stored ``params`` dict."""
    from server.coaching.parameters import (
        EngineParameters,
        GestureParameters,
        LearningParameters,
        paper_coupling,
    )

    coupling = paper_coupling(model)
    c = {k: v for k, v in (params.get("coupling") or {}).items() if v is not None}
    if c:
        coupling = replace(coupling, **c)
    g = {k: v for k, v in (params.get("gesture") or {}).items() if v is not None}
    gesture = replace(GestureParameters(), **g)
    learning = LearningParameters()
    if params.get("learner"):
        learning = replace(learning, learner=params["learner"])
    return EngineParameters(coupling=coupling, gesture=gesture, learning=learning, control_period=control_period)


def parameters_dict(p) -> dict:
    """JSON form of EngineParameters."""
    return asdict(p)


# =============================================================================================
# Session
# =============================================================================================


class Session:
    """One robot's coaching session (created by the host; thread-safe public methods)."""

    def __init__(self, host: "SessionsHost", row: SessionRow, steps: list, *, restored: bool = False):

        self.host = host
        self.id = row.id
        self.robot_id = row.robot_id
        self.model = row.model
        self.row = row
        self.created_at = row.created_at
        self.token_hash = row.token_hash
        self.params = row.params
        self.engine_parameters = engine_parameters(row.model, row.params, host.control_period)
        self.robot = load_robot(row.model)
        self.path_robot = load_robot(row.model)  # own Pinocchio data for other threads
        demo = default_demonstration(self.robot)
        self.loop = CoachingLoop.from_demonstration(self.robot, demo, self.engine_parameters)
        self.n_joints = self.robot.n_joints
        self.task_dim = self.robot.task_dim
        self.dt = float(self.engine_parameters.control_period)
        self.original_weights = self.loop.original_weights.copy()
        coached = np.asarray(row.coached_weights if row.coached_weights else self.original_weights, dtype=float)
        if coached.shape != self.original_weights.shape or not np.all(np.isfinite(coached)):
            log.warning("session %s: stored weights unusable, starting from the imitation", self.id)
            coached = self.original_weights.copy()
        self.coached_weights = coached.copy()
        self.pattern = row.pattern if row.pattern in ("original", "coached") else "coached"
        self.loop.weights = self.coached_weights if self.pattern == "coached" else self.original_weights
        self.behaviour_id = row.behaviour_id
        self.calibration = Calibration.from_dict(row.calibration) if row.calibration else None
        self.steps = list(steps)  # finished, not undone StepRow, oldest first

        self.lock = threading.RLock()
        self.inbox: deque = deque()
        self.drops: Counter = Counter()
        self.counts: Counter = Counter()
        self.coaching = "off"
        self.step_started_at: float | None = None
        self.step_weights_before: np.ndarray | None = None
        self.step_log: Counter = Counter()
        self.behaviour_version = 0
        self.learned_ticks = 0

        # robot link
        self.robot_status = "waiting"  # waiting (for a state), alive, gone
        self.latest_state: StatePayload | None = None
        self.state_count = 0
        self.state_count_at_wait = 0
        self.need_reset = True
        self.commanding = False

        # gesture
        self.gesture_active = False
        self.gesture_time = 0.0
        self.gesture_seq: int | None = None
        self.applied_seq: int | None = None
        self.active_hand: str | None = None
        self.gesture_o: list[float] | None = None
        self.gesture_d: list[float] | None = None
        self.gesture_timeout = host.gesture_timeout
        #: seconds from a gesture's receipt to the publication of the first command that
        #: reflects it (the service's own share of the latency), the latest 10000
        self.gesture_latencies: deque = deque(maxlen=10000)
        self._pending_latency: float | None = None

        # clock
        self.ticks = 0
        self.late_ticks = 0
        self.max_lateness = 0.0
        self.cmd_seq = 0
        self.t_start = time.monotonic()
        self.last_x = np.asarray(self.robot.ee_position(self.loop.dmp.y), dtype=float)
        self.last_q = self.loop.dmp.y.copy()
        self._last_tel = None

        # paths
        self._path_lock = threading.Lock()
        self._original_path = self._compute_path(self.original_weights)
        self._current_path = None
        self._current_path_key = None

        self._stop = threading.Event()
        self._cmd_pub = host.zsession.declare_publisher(keys.robot_command(self.robot_id), express=True)
        self._tel_pub = host.zsession.declare_publisher(keys.robot_telemetry(self.robot_id))
        self._thread = threading.Thread(target=self._run, name=f"session-{self.id}", daemon=True)
        self._viewer = None
        self.meshcat_url: str | None = None
        self._viewer_thread = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self.host.meshcat:
            # built before this session's control thread runs: loading meshes holds the GIL
            self._open_viewer()
        self._thread.start()
        if self._viewer is not None:
            self._viewer_thread = threading.Thread(target=self._viewer_run, name=f"viewer-{self.id}", daemon=True)
            self._viewer_thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        if self._viewer_thread is not None:
            self._viewer_thread.join(timeout=2.0)
        for pub in (self._cmd_pub, self._tel_pub):
            try:
                pub.undeclare()
            except Exception:
                pass
        if self._viewer is not None:
            try:
                self._viewer.close()
            except Exception:
                pass

    # ------------------------------------------------------------------ robot link (callbacks)
    def on_state(self, state: StatePayload) -> None:
        """Zenoh thread: keep the latest valid state."""
        if len(state.q) != self.n_joints:
            self.drops["state_dimension"] += 1
            return
        self.latest_state = state
        self.state_count += 1

    def robot_alive(self, alive: bool) -> None:
        with self.lock:
            if alive:
                if self.robot_status == "gone":
                    log.info("session %s: robot %s is back, waiting for its state", self.id, self.robot_id)
                    self.robot_status = "waiting"
                    self.state_count_at_wait = self.state_count
                    self.need_reset = True
            else:
                if self.robot_status != "gone":
                    log.info("session %s: robot %s is gone, commands stopped", self.id, self.robot_id)
                self.robot_status = "gone"
                self.commanding = False
                self.need_reset = True

    # ------------------------------------------------------------------ gestures (one path)
    def validate_gesture(self, g) -> None:
        """Raise ``ProtocolError`` when ``g`` cannot be applied to this robot."""

        try:
            if isinstance(g, PointGesture):
                if not (len(g.o) == self.task_dim or (self.task_dim == 2 and len(g.o) == 3)):
                    raise ProtocolError(
                        f"o and d have {len(g.o)} entries, this robot's task space has {self.task_dim}"
                    )
                to_task_space(point_gesture(g.o, g.d), self.task_dim)
            elif isinstance(g, SkeletonGesture):
                sk = SG(
                    left=None if g.left is None else Hand(g.left.wrist, g.left.elbow),
                    right=None if g.right is None else Hand(g.right.wrist, g.right.elbow),
                )
                ig = interpret_skeleton(sk, self.last_x, self.engine_parameters.gesture, self.calibration)
                to_task_space(ig, self.task_dim)
        except GestureError as exc:
            raise ProtocolError(str(exc)) from None

    def submit_gestures(self, gestures: list, source: str) -> int:
        """Validate every gesture, then queue them all (none if one is invalid). Returns count."""
        for i, g in enumerate(gestures):
            try:
                self.validate_gesture(g)
            except ProtocolError as exc:
                raise ProtocolError(f"gesture {i}: {exc}" if len(gestures) > 1 else str(exc)) from None
        now = time.monotonic()
        for g in gestures:
            if len(self.inbox) >= INBOX_LIMIT:
                self.inbox.popleft()
                self.drops[f"{source}_gesture_overflow"] += 1
            self.inbox.append((g, now, source))
        self.counts["gestures"] += len(gestures)
        self.counts[f"gestures_{source}"] += len(gestures)
        return len(gestures)

    def on_zenoh_gesture(self, data: bytes | None) -> None:
        """Zenoh thread: parse, validate and queue one gesture, or count and log a drop."""
        try:
            if data is None:
                raise ProtocolError("empty payload")
            g = decode_gesture(data)
            self.submit_gestures([g], "zenoh")
        except ProtocolError as exc:
            self.drops["zenoh_gesture_invalid"] += 1
            self.host.log_drop(f"session {self.id}: dropped a zenoh gesture: {exc}")
        except Exception as exc:  # never let a hostile payload escape into zenoh
            self.drops["zenoh_gesture_error"] += 1
            self.host.log_drop(f"session {self.id}: dropped a zenoh gesture ({type(exc).__name__}): {exc}")

    def _apply_gesture(self, g, received: float, source: str) -> None:
        """Control thread, under the lock."""

        if isinstance(g, ReleaseGesture):
            self.loop.set_gesture(None)
            self.gesture_active = False
            self.active_hand = None
            self.gesture_o = self.gesture_d = None
        else:
            if isinstance(g, PointGesture):
                pg = to_task_space(point_gesture(g.o, g.d), self.task_dim)
                hand = "point"
            else:
                sk = SG(
                    left=None if g.left is None else Hand(g.left.wrist, g.left.elbow),
                    right=None if g.right is None else Hand(g.right.wrist, g.right.elbow),
                )
                x = self.robot.ee_position(self.loop.dmp.y)
                ig = interpret_skeleton(sk, x, self.engine_parameters.gesture, self.calibration)
                hand = ig.active_hand
                pg = to_task_space(ig, self.task_dim)
            self.loop.set_gesture(pg)
            self.gesture_active = True
            self.gesture_time = received
            self.active_hand = hand
            self.gesture_o = [float(v) for v in pg.origin]
            self.gesture_d = [float(v) for v in pg.direction]
            if self.coaching != "off":
                self.step_log[f"{source}:{hand}"] += 1
        if g.seq is not None:
            self.gesture_seq = int(g.seq)
        self._pending_latency = received
        self.counts["gestures_applied"] += 1

    # ------------------------------------------------------------------ control thread
    def _run(self) -> None:
        dt = self.dt
        t0 = time.monotonic()
        k = 0
        wait = self._stop.wait
        clock = time.monotonic
        while not self._stop.is_set():
            deadline = t0 + k * dt
            now = clock()
            if deadline > now:
                if wait(deadline - now):
                    break
            try:
                self._tick()
            except Exception:
                self.counts["tick_errors"] += 1
                if self.counts["tick_errors"] <= 5 or self.counts["tick_errors"] % 1000 == 0:
                    log.exception("session %s: tick failed", self.id)
            done = clock()
            lateness = done - deadline
            if lateness > dt:  # this period's command went out after the next deadline
                self.late_ticks += 1
                if lateness > self.max_lateness:
                    self.max_lateness = lateness
            k += 1
            behind = int((done - (t0 + k * dt)) / dt)
            if behind > MAX_CATCH_UP_TICKS:
                # far behind (suspended, swapped...): skip the missed periods, count them late
                self.late_ticks += behind
                self.counts["skipped_ticks"] += behind
                k += behind

    def _tick(self) -> None:
        now = time.monotonic()
        command = None
        with self.lock:
            while self.inbox:
                g, received, source = self.inbox.popleft()
                try:
                    self._apply_gesture(g, received, source)
                except Exception as exc:
                    self.drops[f"{source}_gesture_unusable"] += 1
                    self.host.log_drop(f"session {self.id}: gesture not applied: {exc}")
            if self.gesture_active and now - self.gesture_time > self.gesture_timeout:
                self.loop.set_gesture(None)
                self.gesture_active = False
                self.active_hand = None
                self.counts["gestures_stale"] += 1
            self.ticks += 1
            if self.robot_status == "waiting":
                state = self.latest_state
                if state is not None and self.state_count > self.state_count_at_wait:
                    self.robot_status = "alive"
            if self.robot_status != "alive":
                self.commanding = False
                telemetry = None
                if self.ticks % 25 == 0:  # keep watchers informed (robot gone / waiting), 20 Hz
                    telemetry = self._telemetry(now, self.last_x, self.loop.state)
                idle = True
            else:
                idle = False
        if idle:
            if telemetry is not None:
                try:
                    self._tel_pub.put(telemetry)
                except Exception:
                    self.counts["publish_errors"] += 1
            return
        with self.lock:
            if self.robot_status != "alive":
                return
            if self.need_reset:
                state = self.latest_state
                q = np.asarray(state.q, dtype=float)
                qd = np.asarray(state.qd, dtype=float)
                self.loop.reset_state(q, qd)
                self.need_reset = False
                self.commanding = True
                q_cmd, qd_cmd = q, qd
            else:
                st = self.loop.tick()
                if st.learned:
                    self.learned_ticks += 1
                q_cmd, qd_cmd = st.q, st.qd
            if not (np.all(np.isfinite(q_cmd)) and np.all(np.isfinite(qd_cmd))):
                # cannot happen (the engine keeps everything finite); never publish it
                self.counts["nonfinite_command"] += 1
                return
            self.cmd_seq += 1
            self.applied_seq = self.gesture_seq
            command = CommandPayload(
                seq=self.cmd_seq,
                t=now - self.t_start,
                q=q_cmd.tolist(),
                qd=qd_cmd.tolist(),
                gesture_seq=self.gesture_seq,
            )
            self.last_q = q_cmd.copy()
            telemetry = None
            if self.cmd_seq % 10 == 1:
                st = self.loop.state
                x = self.robot.ee_position(q_cmd)
                self.last_x = np.asarray(x, dtype=float)
                telemetry = self._telemetry(now, x, st)
        try:
            self._cmd_pub.put(command.model_dump_json())
            if self._pending_latency is not None:
                # receipt of the gesture -> publication of the first command reflecting it
                self.gesture_latencies.append(time.monotonic() - self._pending_latency)
                self._pending_latency = None
            if telemetry is not None:
                self._tel_pub.put(telemetry)
        except Exception as exc:
            self.counts["publish_errors"] += 1
            if self.counts["publish_errors"] in (1, 1000):
                log.warning("session %s: publish failed: %s", self.id, exc)

    def _telemetry(self, now: float, x, st) -> bytes:
        c = _finite_list(st.coupling) if self.gesture_active else [0.0] * self.task_dim
        tel = TelemetryPayload(
            session_id=self.id,
            t=now - self.t_start,
            tick=self.ticks,
            phase=float(st.phase),
            omega=float(st.omega),
            c_y=c,
            s=float(st.gate) if self.gesture_active and math.isfinite(st.gate) else 0.0,
            active_hand=self.active_hand if self.gesture_active else None,
            gesture_active=self.gesture_active,
            gesture_o=self.gesture_o if self.gesture_active else None,
            gesture_d=self.gesture_d if self.gesture_active else None,
            gesture_seq=self.gesture_seq,
            behaviour_version=self.behaviour_version,
            q=_finite_list(self.last_q),
            x=_finite_list(x),
            coaching=self.coaching,
            pattern=self.pattern,
            robot=self.robot_status,
            late_ticks=self.late_ticks,
        )
        return encode(tel)

    # ------------------------------------------------------------------ paths and viewer
    def _compute_path(self, weights) -> np.ndarray:
        cycle = self.loop.dmp.limit_cycle(self.loop.phase_source.omega, self.dt, PATH_SAMPLES, np.array(weights))
        return np.array([self.path_robot.ee_position(q) for q in cycle])

    def paths(self) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            key = (self.pattern, self.behaviour_version, self.learned_ticks)
            weights = self.loop.target_weights.copy()
        with self._path_lock:  # path_robot's Pinocchio data is shared by the RPC and viewer threads
            if self._current_path is None or self._current_path_key != key:
                self._current_path = self._compute_path(weights)
                self._current_path_key = key
            return self._original_path, self._current_path

    def _open_viewer(self) -> None:
        host = self.host
        try:
            from server.viz.viewer import SessionViewer

            port = host.claim_meshcat_port()
            robot = self.path_robot_viz()
            try:
                self._viewer = SessionViewer(robot, host=host.meshcat_host, port=port)
            except Exception as exc:
                if port is None:
                    raise
                log.warning("session %s: meshcat port %s unusable (%s), using a free port", self.id, port, exc)
                self._viewer = SessionViewer(robot, host=host.meshcat_host, port=None)
            self.meshcat_url = self._viewer.url
            log.info("session %s: meshcat viewer at %s", self.id, self.meshcat_url)
        except Exception as exc:
            log.warning("session %s: meshcat viewer unavailable, going on without it: %s", self.id, exc)
            self._viewer = None

    def _viewer_run(self) -> None:
        host = self.host
        last_path_at = 0.0
        while not self._stop.wait(VIEWER_PERIOD_S):
            try:
                now = time.monotonic()
                current = None
                if now - last_path_at > 0.5:
                    original, current = self.paths()
                    last_path_at = now
                else:
                    original = None
                with self.lock:
                    q = self.last_q.copy()
                    o = self.gesture_o if self.gesture_active else None
                    d = self.gesture_d if self.gesture_active else None
                self._viewer.update(q, original, current, o, d, self.engine_parameters.coupling.r_m if o else None)
            except Exception as exc:
                host.log_drop(f"session {self.id}: viewer update failed: {exc}")

    def path_robot_viz(self):

        return load_robot(self.model)

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        with self.lock:
            cal = None
            if self.calibration is not None:
                cal = self.calibration.to_dict()
            ticks = max(self.ticks, 1)
            st = SessionState(
                session_id=self.id,
                robot_id=self.robot_id,
                model=self.model,
                n_joints=self.n_joints,
                joint_names=list(self.robot.joint_names),
                task_dim=self.task_dim,
                created_at=self.created_at,
                robot=self.robot_status,
                commanding=self.commanding,
                coaching=self.coaching,
                pattern=self.pattern,
                behaviour_version=self.behaviour_version,
                behaviour_id=self.behaviour_id,
                steps=len(self.steps),
                can_undo=bool(self.steps) and self.coaching == "off" and self.pattern == "coached",
                ticks=self.ticks,
                late_ticks=self.late_ticks,
                late_tick_share=self.late_ticks / ticks,
                max_lateness_ms=1000.0 * self.max_lateness,
                omega=float(self.loop.phase_source.omega),
                phase=float(self.loop.phase_source.phase),
                gesture_active=self.gesture_active,
                active_hand=self.active_hand if self.gesture_active else None,
                gesture_seq=self.gesture_seq,
                gesture_o=self.gesture_o,
                gesture_d=self.gesture_d,
                gestures_received=self.counts["gestures"],
                drops=dict(self.drops),
                calibration=cal,
                parameters={
                    "coupling": asdict(self.engine_parameters.coupling),
                    "gesture": asdict(self.engine_parameters.gesture),
                    "learner": self.engine_parameters.learning.learner,
                    "control_period": self.dt,
                    "gesture_timeout": self.gesture_timeout,
                },
                meshcat_url=self.meshcat_url,
            )
        return st.model_dump()

    # ------------------------------------------------------------------ operations
    def check_token(self, token: str | None) -> None:
        if not token:
            raise RpcError(401, "this operation needs the session's coach token (Authorization: Bearer <token>)")
        if not hmac.compare_digest(hash_token(token), self.token_hash):
            raise RpcError(403, "wrong coach token for this session")

    def coaching_start(self) -> None:
        with self.lock:
            if self.pattern != "coached":
                raise RpcError(409, 'the original pattern is playing: switch to "coached" before coaching')
            if self.coaching == "on":
                return
            if self.coaching == "off":
                self.step_weights_before = self.loop.target_weights.copy()
                self.step_started_at = time.time()
                self.step_log = Counter()
                self.learned_ticks_at_start = self.learned_ticks
            self.coaching = "on"
            self.loop.coaching = True

    def coaching_pause(self) -> None:
        with self.lock:
            if self.coaching == "off":
                raise RpcError(409, "coaching is not running")
            self.coaching = "paused"
            self.loop.coaching = False

    def coaching_stop(self) -> dict:
        with self.lock:
            if self.coaching == "off":
                raise RpcError(409, "coaching is not running")
            self.loop.coaching = False
            self.coaching = "off"
            before = self.step_weights_before
            after = self.loop.target_weights.copy()
            started = self.step_started_at
            summary = {
                "gestures": dict(self.step_log),
                "gesture_count": int(sum(self.step_log.values())),
                "learning_ticks": int(self.learned_ticks - getattr(self, "learned_ticks_at_start", 0)),
                "duration_s": time.time() - started,
                "weight_change": float(np.linalg.norm(after - before)),
            }
            self.coached_weights = after.copy()
            step_id = self.host.store.add_step(
                self.id, "coaching", before.tolist(), after.tolist(), started, time.time(), summary,
                coached_weights=after.tolist(),
            )
            step = next(st for st in self.host.store.steps(self.id) if st.id == step_id)
            self.steps.append(step)
            return step.public()

    def undo(self) -> dict:
        with self.lock:
            if self.coaching != "off":
                raise RpcError(409, "stop coaching before undoing a step")
            if self.pattern != "coached":
                raise RpcError(409, 'switch to the "coached" pattern before undoing a step')
            if not self.steps:
                raise RpcError(409, "there is no finished coaching step to undo")
            step = self.steps[-1]
            before = np.asarray(step.weights_before, dtype=float)
            self.host.store.undo_step(step.id, self.id, before.tolist())
            self.steps.pop()
            self.coached_weights = before.copy()
            self.loop.blend_weights(before)
            self.behaviour_version += 1
            return step.public()

    def switch_pattern(self, pattern: str) -> None:
        with self.lock:
            if pattern == self.pattern:
                return
            if self.coaching != "off":
                raise RpcError(409, "stop coaching before switching the pattern")
            if pattern == "original":
                self.coached_weights = self.loop.target_weights.copy()
                self.loop.blend_weights(self.original_weights)
            else:
                self.loop.blend_weights(self.coached_weights)
            self.pattern = pattern
            self.behaviour_version += 1
            self.host.store.update_session(self.id, pattern=pattern, coached_weights=self.coached_weights.tolist())

    def load_weights(self, weights: np.ndarray, behaviour_id: str) -> dict:
        with self.lock:
            if self.coaching != "off":
                raise RpcError(409, "stop coaching before loading a behaviour")
            before = self.coached_weights.copy() if self.pattern == "coached" else self.coached_weights.copy()
            now = time.time()
            self.host.store.add_step(
                self.id, "load", before.tolist(), weights.tolist(), now, now,
                {"behaviour_id": behaviour_id}, coached_weights=weights.tolist(),
            )
            self.host.store.update_session(self.id, pattern="coached", behaviour_id=behaviour_id)
            self.steps = self.host.store.steps(self.id)
            self.coached_weights = weights.copy()
            self.pattern = "coached"
            self.loop.blend_weights(weights)
            self.behaviour_id = behaviour_id
            self.behaviour_version += 1
            return self.steps[-1].public()

    def set_calibration(self, cal) -> None:
        with self.lock:
            self.calibration = cal
        self.host.store.update_session(self.id, calibration=cal.to_dict())

    def weights_snapshot(self) -> dict:
        with self.lock:
            return {
                "weights": self.loop.target_weights.tolist(),
                "original": self.original_weights.tolist(),
                "coached": self.coached_weights.tolist(),
                "pattern": self.pattern,
                "coaching": self.coaching,
            }


# =============================================================================================
# Host
# =============================================================================================


class SessionsHost:
    """All sessions of one service on one zenoh session.

    Parameters
    ----------
    connect : endpoints of the fabric (the router)
    data_dir : where the SQLite database lives
    service_id : id on the fabric (``coach/service/<sid>/rpc``)
    meshcat : start a Meshcat viewer per session (never fatal if it fails)
    """

    def __init__(
        self,
        connect,
        data_dir,
        *,
        service_id: str = "main",
        meshcat: bool = False,
        meshcat_host: str = "127.0.0.1",
        meshcat_port: int | None = None,
        user: str | None = None,
        password: str | None = None,
        control_period: float = 0.002,
        gesture_timeout: float = 0.2,
        mode: str = "client",
        zsession=None,
    ):
        from server.service.fabric import open_session

        self.service_id = keys.check_id(service_id)
        self.connect = connect
        self.data_dir = Path(data_dir)
        self.meshcat = bool(meshcat)
        self.meshcat_host = meshcat_host
        self.meshcat_port = meshcat_port
        self._meshcat_port_claimed = False
        self.control_period = float(control_period)
        self.gesture_timeout = float(gesture_timeout)
        self.store = Store(self.data_dir)
        self._own_zsession = zsession is None
        self.zsession = zsession if zsession is not None else open_session(connect, mode=mode, user=user, password=password)
        self.sessions: dict[str, Session] = {}  # by session id
        self.by_robot: dict[str, Session] = {}
        self.alive: set[str] = set()
        self.infos: dict[str, RobotInfo] = {}
        self.drops: Counter = Counter()
        self._lock = threading.RLock()
        self._create_lock = threading.Lock()
        self._events: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._drop_log_at = 0.0
        self._drop_log_suppressed = 0
        self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="rpc")
        self._threads: list[threading.Thread] = []
        self._entities: list = []
        self.started_at = time.time()

    # ------------------------------------------------------------------ helpers
    def log_drop(self, message: str) -> None:
        now = time.monotonic()
        if now - self._drop_log_at >= 2.0:
            extra = f" (+{self._drop_log_suppressed} more dropped since)" if self._drop_log_suppressed else ""
            log.warning("%s%s", message[:300], extra)
            self._drop_log_at = now
            self._drop_log_suppressed = 0
        else:
            self._drop_log_suppressed += 1

    def claim_meshcat_port(self) -> int | None:
        with self._lock:
            if self.meshcat_port and not self._meshcat_port_claimed:
                self._meshcat_port_claimed = True
                return int(self.meshcat_port)
        return None

    # ------------------------------------------------------------------ start / stop
    def start(self) -> None:
        # a finer GIL switch interval keeps the control threads on time while another thread
        # computes (paths, JSON)
        sys.setswitchinterval(0.0005)
        compile_kernels()  # before anything is announced: the first session must not wait for numba
        z = self.zsession
        import zenoh

        self._restore()

        def on_state(sample) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            s = self.by_robot.get(rid) if rid else None
            if s is None:
                return
            try:
                data = sample.payload.to_bytes()
                if len(data) > MAX_PAYLOAD_BYTES:
                    raise ProtocolError("oversize state")
                s.on_state(decode(StatePayload, data))
            except ProtocolError as exc:
                s.drops["state_invalid"] += 1
                self.log_drop(f"robot {rid}: dropped a state: {exc}")
            except Exception as exc:
                s.drops["state_error"] += 1
                self.log_drop(f"robot {rid}: dropped a state ({type(exc).__name__}): {exc}")

        def on_gesture(sample) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            s = self.by_robot.get(rid) if rid else None
            if s is None:
                self.drops["gesture_no_session"] += 1
                self.log_drop(f"dropped a gesture on {sample.key_expr}: no session for this robot")
                return
            try:
                data = sample.payload.to_bytes()
            except Exception:
                data = None
            s.on_zenoh_gesture(data)

        def on_alive(sample) -> None:
            self._events.put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        self._entities.append(z.declare_subscriber(keys.ALL_STATES, on_state))
        self._entities.append(z.declare_subscriber(keys.ALL_GESTURES, on_gesture))
        self._rpc_q = z.declare_queryable(keys.service_rpc(self.service_id), zenoh.handlers.FifoChannel(256))
        self._session_q = z.declare_queryable(keys.ALL_SESSIONS, zenoh.handlers.FifoChannel(256))
        self._entities += [self._rpc_q, self._session_q]
        self._entities.append(z.liveliness().declare_subscriber(keys.ALIVE_ROBOTS, on_alive, history=True))
        for name, target in (
            ("rpc", lambda: self._serve(self._rpc_q, self._handle_rpc)),
            ("session-q", lambda: self._serve(self._session_q, self._handle_session_query)),
            ("events", self._events_run),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._token = z.liveliness().declare_token(keys.alive_service(self.service_id))
        log.info("service %s up: %d session(s) restored, data in %s", self.service_id, len(self.sessions), self.data_dir)

    def close(self) -> None:
        self._stop.set()
        try:
            self._token.undeclare()
        except Exception:
            pass
        for s in list(self.sessions.values()):
            s.close()
        for e in self._entities:
            try:
                e.undeclare()
            except Exception:
                pass
        self._events.put(None)
        for t in self._threads:
            t.join(timeout=2.0)
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self._own_zsession:
            try:
                self.zsession.close()
            except Exception:
                pass
        self.store.close()

    def _restore(self) -> None:
        for row in self.store.sessions():
            try:
                s = Session(self, row, self.store.steps(row.id), restored=True)
            except Exception as exc:
                log.error("session %s (robot %s) could not be restored: %s", row.id, row.robot_id, exc)
                continue
            s.robot_status = "gone"  # until its liveliness token is seen
            self.sessions[s.id] = s
            self.by_robot[s.robot_id] = s
            s.start()

    # ------------------------------------------------------------------ events
    def _events_run(self) -> None:
        while not self._stop.is_set():
            ev = self._events.get()
            if ev is None:
                return
            kind, key, alive = ev
            rid = keys.robot_id_of(key)
            if rid is None:
                continue
            with self._lock:
                if alive:
                    self.alive.add(rid)
                else:
                    self.alive.discard(rid)
                    self.infos.pop(rid, None)
                s = self.by_robot.get(rid)
            if s is not None:
                s.robot_alive(alive)
            if alive:
                try:
                    self.robot_info(rid, refresh=True)
                except RpcError:
                    pass

    def robot_info(self, rid: str, *, refresh: bool = False, timeout: float = 2.0) -> RobotInfo:
        if not refresh and rid in self.infos:
            return self.infos[rid]
        info = None
        for attempt in range(3):
            try:
                for reply in self.zsession.get(keys.robot_info(rid), timeout=timeout):
                    if reply.ok is None:
                        continue
                    try:
                        info = decode(RobotInfo, reply.ok.payload.to_bytes())
                    except ProtocolError as exc:
                        self.drops["info_invalid"] += 1
                        self.log_drop(f"robot {rid}: invalid info: {exc}")
                        continue
                    break
            except Exception as exc:
                log.debug("info query for %s failed: %s", rid, exc)
            if info is not None:
                break
            time.sleep(0.1)
        if info is None:
            raise RpcError(503, f"robot {rid} does not answer its info query")
        with self._lock:
            self.infos[rid] = info
        return info

    # ------------------------------------------------------------------ queries
    def _serve(self, queryable, handler: Callable) -> None:
        while not self._stop.is_set():
            try:
                query = queryable.recv()
            except Exception:
                return  # channel closed
            self._pool.submit(self._answer, query, handler)

    def _answer(self, query, handler: Callable) -> None:
        try:
            with query:
                try:
                    payload = handler(query)
                except Exception as exc:  # handler bug: still answer
                    log.exception("query handler failed")
                    payload = encode(RpcReply(ok=False, status=500, error=f"internal error: {type(exc).__name__}"))
                query.reply(query.key_expr, payload)
        except Exception as exc:
            log.debug("reply failed: %s", exc)

    def _handle_session_query(self, query) -> bytes:
        rid = keys.robot_id_of(str(query.key_expr))
        s = self.by_robot.get(rid) if rid else None
        if s is None:
            return encode(RpcReply(ok=False, status=404, error=f"no session for robot {rid}"))
        return encode(RpcReply(ok=True, status=200, result=s.state()))

    def _handle_rpc(self, query) -> bytes:
        try:
            data = query.payload.to_bytes() if query.payload is not None else None
            if data is None:
                raise ProtocolError("empty RPC request")
            req = decode(RpcRequest, data)
        except ProtocolError as exc:
            self.drops["rpc_invalid"] += 1
            self.log_drop(f"dropped an RPC request: {exc}")
            return encode(RpcReply(ok=False, status=400, error=str(exc)))
        return self.call(req.op, req.args, req.token)

    def call(self, op: str, args: dict, token: str | None = None) -> bytes:
        """Carry out one RPC; returns the encoded ``RpcReply``."""
        try:
            status, result = self.dispatch(op, args or {}, token)
            reply = RpcReply(ok=True, status=status, result=result)
        except RpcError as exc:
            reply = RpcReply(ok=False, status=exc.status, error=exc.message)
        except ProtocolError as exc:
            reply = RpcReply(ok=False, status=422, error=str(exc))
        except Exception as exc:
            log.exception("rpc %s failed", op)
            reply = RpcReply(ok=False, status=500, error=f"internal error in {op}: {type(exc).__name__}: {exc}")
        try:
            return encode(reply)
        except Exception as exc:  # e.g. a NaN in a result: never expected
            log.exception("rpc %s: reply not encodable", op)
            return encode(RpcReply(ok=False, status=500, error=f"reply of {op} not encodable: {exc}"))

    def _session(self, args: dict) -> Session:
        sid = args.get("session_id")
        if not isinstance(sid, str) or not keys.valid_id(sid):
            raise RpcError(404, f"unknown session {sid!r}")
        s = self.sessions.get(sid)
        if s is None:
            raise RpcError(404, f"unknown session {sid}")
        return s

    def _body(self, args: dict) -> dict:
        body = args.get("body")
        if body is None:
            body = {}
        if not isinstance(body, dict):
            raise RpcError(422, "the request body must be a JSON object")
        return body

    def dispatch(self, op: str, args: dict, token: str | None):
        if op == "health":
            return 200, {
                "status": "ok",
                "service_id": self.service_id,
                "sessions": len(self.sessions),
                "robots_alive": sorted(self.alive),
                "meshcat": {"enabled": self.meshcat, "host": self.meshcat_host, "port": self.meshcat_port},
                "control_period": self.control_period,
                "gesture_timeout": self.gesture_timeout,
                "drops": dict(self.drops),
                "uptime_s": time.time() - self.started_at,
            }
        if op == "robots.list":
            return 200, self.robots_list()
        if op == "session.create":
            return 201, self.create_session(_validation(SessionCreate, self._body(args)))
        if op == "session.list":
            return 200, [s.state() for s in list(self.sessions.values())]
        if op == "behaviour.list":
            return 200, [b.summary() for b in self.store.behaviours()]
        if op in ("behaviour.get", "behaviour.export"):
            bid = args.get("behaviour_id")
            b = self.store.behaviour(bid) if isinstance(bid, str) and keys.valid_id(bid) else None
            if b is None:
                raise RpcError(404, f"unknown behaviour {bid!r}")
            return 200, (behaviour_document(b) if op == "behaviour.export" else {**b.summary(), "weights": b.weights,
                                                                                   "parameters": b.parameters,
                                                                                   "provenance": b.provenance})
        s = self._session(args)
        if op == "session.get":
            return 200, s.state()
        if op == "auth":
            s.check_token(token)
            return 200, {"role": "coach", "session_id": s.id}
        if op == "path":
            original, current = s.paths()
            return 200, {"session_id": s.id, "original": original.tolist(), "current": current.tolist(),
                         "pattern": s.pattern, "samples": PATH_SAMPLES}
        if op == "weights":
            return 200, s.weights_snapshot()
        # --- everything below changes the session: coach token required
        s.check_token(token)
        body = self._body(args)
        if op == "session.delete":
            self.delete_session(s)
            return 200, {"deleted": s.id}
        if op == "coaching.start":
            s.coaching_start()
            return 200, {"step": None, "session": s.state()}
        if op == "coaching.pause":
            s.coaching_pause()
            return 200, {"step": None, "session": s.state()}
        if op == "coaching.stop":
            step = s.coaching_stop()
            return 200, {"step": step, "session": s.state()}
        if op == "gestures":
            batch = _validation(GestureBatch, body)
            n = s.submit_gestures(list(batch.gestures), args.get("source") if args.get("source") in ("rest", "ws") else "rest")
            return 200, {"accepted": n}
        if op == "pattern":
            sw = _validation(PatternSwitch, body)
            s.switch_pattern(sw.pattern)
            return 200, s.state()
        if op == "undo":
            step = s.undo()
            return 200, {"undone": step, "session": s.state()}
        if op == "calibration":
            req = _validation(CalibrationRequest, body)
            from server.coaching.calibration import CalibrationError, fit_rigid_transform

            try:
                cal = fit_rigid_transform(np.array(req.sensor_points), np.array(req.robot_points))
            except CalibrationError as exc:
                raise RpcError(422, str(exc)) from None
            s.set_calibration(cal)
            return 200, cal.to_dict()
        if op == "behaviour.save":
            req = _validation(BehaviourSave, body)
            return 201, self.save_behaviour(s, req.name)
        if op == "behaviour.load":
            bid = args.get("behaviour_id")
            b = self.store.behaviour(bid) if isinstance(bid, str) and keys.valid_id(bid) else None
            if b is None:
                raise RpcError(404, f"unknown behaviour {bid!r}")
            if b.robot_model != s.model:
                raise RpcError(409, f"behaviour {b.id} is for robot model {b.robot_model}, the session's is {s.model}")
            w = np.asarray(b.weights, dtype=float)
            if w.shape != s.original_weights.shape or not np.all(np.isfinite(w)):
                raise RpcError(409, f"behaviour {b.id} has weights of shape {w.shape}, expected {s.original_weights.shape}")
            step = s.load_weights(w, b.id)
            return 200, {"step": step, "session": s.state()}
        raise RpcError(400, f"unknown operation {op}")

    # ------------------------------------------------------------------ operations
    def robots_list(self) -> list[dict]:
        from server.coaching.parameters import paper_coupling

        with self._lock:
            alive = sorted(self.alive)
        out = []
        for rid in alive:
            try:
                info = self.robot_info(rid, timeout=1.0)
            except RpcError:
                out.append({"robot_id": rid, "alive": True, "info": None, "session_id": None})
                continue
            s = self.by_robot.get(rid)
            out.append(
                {
                    "robot_id": rid,
                    "alive": True,
                    "model": info.model,
                    "n_joints": info.n_joints,
                    "joint_names": info.joint_names,
                    "lower": info.lower,
                    "upper": info.upper,
                    "velocity_limit": info.velocity_limit,
                    "paper_coupling": asdict(paper_coupling(info.model)),
                    "session_id": s.id if s is not None else None,
                }
            )
        return out

    def create_session(self, req: SessionCreate) -> dict:
        rid = req.robot_id
        with self._create_lock:
            if rid in self.by_robot:
                raise RpcError(409, f"robot {rid} already has a session ({self.by_robot[rid].id})")
            if rid not in self.alive:
                raise RpcError(404, f"robot {rid} is not on the fabric (no liveliness token)")
            info = self.robot_info(rid)
            from robot_sim.robots import RobotError, load_robot

            try:
                robot = load_robot(info.model)
            except RobotError as exc:
                raise RpcError(422, f"robot model {info.model!r} cannot be loaded here: {exc}") from None
            if robot.n_joints != info.n_joints:
                raise RpcError(409, f"robot {rid} reports {info.n_joints} joints, model {info.model} has {robot.n_joints}")
            params = {
                "learner": req.learner,
                "coupling": req.coupling.model_dump(exclude_none=True) if req.coupling else {},
                "gesture": req.gesture.model_dump(exclude_none=True) if req.gesture else {},
            }
            behaviour = None
            if req.behaviour_id is not None:
                behaviour = self.store.behaviour(req.behaviour_id)
                if behaviour is None:
                    raise RpcError(404, f"unknown behaviour {req.behaviour_id}")
                if behaviour.robot_model != info.model:
                    raise RpcError(409, f"behaviour {behaviour.id} is for {behaviour.robot_model}, robot {rid} is {info.model}")
            token = secrets.token_urlsafe(24)
            row = SessionRow(
                id=_new_id("s"),
                robot_id=rid,
                model=info.model,
                params=params,
                token_hash=hash_token(token),
                created_at=time.time(),
                updated_at=time.time(),
                coached_weights=[],
                pattern="coached",
                behaviour_id=None,
                calibration=None,
            )
            s = Session(self, row, [])
            if behaviour is not None:
                w = np.asarray(behaviour.weights, dtype=float)
                if w.shape != s.original_weights.shape:
                    s.close()
                    raise RpcError(409, f"behaviour {behaviour.id} has weights of shape {w.shape}")
                s.coached_weights = w.copy()
                s.loop.weights = w
                s.behaviour_id = behaviour.id
            row.coached_weights = s.coached_weights.tolist()
            row.behaviour_id = s.behaviour_id
            self.store.save_session(row)
            if s.behaviour_id is not None:
                self.store.update_session(row.id, behaviour_id=s.behaviour_id)
            s.robot_status = "waiting" if rid in self.alive else "gone"
            with self._lock:
                self.sessions[s.id] = s
                self.by_robot[rid] = s
            s.start()
        log.info("session %s created for robot %s (%s)", s.id, rid, info.model)
        return {"session": s.state(), "coach_token": token}

    def delete_session(self, s: Session) -> None:
        with self._lock:
            self.sessions.pop(s.id, None)
            if self.by_robot.get(s.robot_id) is s:
                self.by_robot.pop(s.robot_id, None)
        s.close()
        self.store.delete_session(s.id)
        log.info("session %s deleted", s.id)

    def save_behaviour(self, s: Session, name: str) -> dict:
        with s.lock:
            weights = (s.loop.target_weights if s.pattern == "coached" else s.coached_weights).copy()
            steps = [st.public() for st in s.steps]
            counts = {k: v for k, v in s.counts.items() if k.startswith("gestures")}
            parameters = parameters_dict(s.engine_parameters)
            in_progress = s.coaching != "off"
        gesture_log = {"counts": counts, "steps": len(steps)}
        for st in steps:
            for k, v in (st["summary"].get("gestures") or {}).items():
                gesture_log.setdefault("by_source_hand", {}).setdefault(k, 0)
                gesture_log["by_source_hand"][k] += v
        row = BehaviourRow(
            id=_new_id("b"),
            name=name,
            robot_model=s.model,
            n_joints=s.n_joints,
            n_kernels=int(weights.shape[1]),
            weights=weights.tolist(),
            parameters=parameters,
            provenance={
                "session_id": s.id,
                "robot_id": s.robot_id,
                "robot_model": s.model,
                "service_id": self.service_id,
                "base_behaviour_id": s.behaviour_id,
                "saved_during_coaching": in_progress,
                "steps": steps,
                "gesture_log": gesture_log,
            },
            created_at=time.time(),
        )
        self.store.add_behaviour(row)
        return {**row.summary(), "provenance": row.provenance}


def behaviour_document(b: BehaviourRow) -> dict:
    """The export format of a behaviour (self-contained JSON)."""
    return {
        "format": "dmp-coach.behaviour",
        "v": 1,
        "id": b.id,
        "name": b.name,
        "created_at": b.created_at,
        "robot": {"model": b.robot_model, "n_joints": b.n_joints},
        "n_kernels": b.n_kernels,
        "weights": b.weights,
        "parameters": b.parameters,
        "provenance": b.provenance,
    }
