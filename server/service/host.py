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
:meth:`Session.submit_gestures`: validated against the robot (dimensions, interpretable) and
converted to the task frame once, then queued as one batch; at the start of its next tick the
control thread takes every queued batch, counts all its gestures and applies only the latest
one (each gesture replaces the one before it, so the earlier ones would not act anyway).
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
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import ValidationError
from pydantic_core import to_json

from robot_sim.demos import default_demonstration
from robot_sim.robots import RobotError, load_robot
from server.coaching.calibration import Calibration
from server.coaching.gestures import GestureError, Hand, interpret_skeleton, point_gesture, to_task_space
from server.coaching.gestures import SkeletonGesture as SG
from server.coaching.session import CoachingLoop, compile_kernels
from server.wire import keys
from server.wire.fabric import payload_bytes
from server.wire.protocol import (
    MAX_PAYLOAD_BYTES,
    BehaviourSave,
    CalibrationRequest,
    GestureBatch,
    PatternSwitch,
    PointGesture,
    ProtocolError,
    RobotInfo,
    RpcReply,
    RpcRequest,
    SessionCreate,
    SessionState,
    SkeletonGesture,
    StatePayload,
    TelemetryPayload,
    check_task_vector,
    decode,
    decode_gesture,
    encode,
    validation_message,
)
from server.store import BehaviourRow, SessionRow, StepRow, Store

log = logging.getLogger(__name__)

#: Samples of one period in the path answers and drawings.
PATH_SAMPLES = 200
#: A lag beyond this many periods is not caught up tick by tick: the schedule is re-based.
MAX_CATCH_UP_TICKS = 25
#: Rate of the Meshcat drawing thread.
VIEWER_PERIOD_S = 0.05
#: Longest gesture inbox per session, in accepted batches (the oldest are dropped and counted).
INBOX_LIMIT = 4096
#: Meshcat ports per service: session viewers get ``meshcat_port + i``, i < MESHCAT_PORTS.
MESHCAT_PORTS = 10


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


# =============================================================================================
# Session
# =============================================================================================


def _skeleton(g: SkeletonGesture) -> SG:
    """The engine's skeleton gesture of a protocol ``SkeletonGesture``."""
    return SG(
        left=None if g.left is None else Hand(g.left.wrist, g.left.elbow),
        right=None if g.right is None else Hand(g.right.wrist, g.right.elbow),
    )


@dataclass(slots=True)
class _Queued:
    """One accepted batch of gestures in a session's inbox, converted once when it arrived.

    Only its last gesture (``pg``, None for a release) is applied; ``hands`` counts every
    gesture of the batch by ``source:hand`` (for the step log), ``n`` how many it held.
    """

    pg: object | None
    hand: str | None
    o: list | None
    d: list | None
    seq: int | None
    received: float
    source: str
    n: int
    hands: Counter


class Session:
    """One robot's coaching session (created by the host; thread-safe public methods).

    Locks: ``lock`` guards what the 500 Hz control tick shares with other threads and is
    never held across a disk write; ``rpc_lock`` orders the operations that change the session
    (each copies what it needs under ``lock``, writes the store without it, then updates
    memory under ``lock`` again).
    """

    def __init__(self, host: "SessionsHost", row: SessionRow, steps: list, robot=None):
        self.host = host
        self.id = row.id
        self.robot_id = row.robot_id
        self.model = row.model
        self.created_at = row.created_at
        self.token_hash = row.token_hash
        self.engine_parameters = engine_parameters(row.model, row.params, host.control_period)
        self.robot = robot if robot is not None else load_robot(row.model)  # the control thread's
        self.path_robot = load_robot(row.model)  # own Pinocchio data for the RPC / viewer threads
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
        self.rpc_lock = threading.Lock()
        self.inbox: deque[_Queued] = deque(maxlen=INBOX_LIMIT)
        self.drops: Counter = Counter()
        self.counts: Counter = Counter()
        self.coaching = "off"
        self.step_started_at: float | None = None
        self.step_weights_before: np.ndarray | None = None
        self.step_log: Counter = Counter()
        self.behaviour_version = 0
        self.learned_ticks = 0
        self.learned_ticks_at_start = 0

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
        #: end-effector position (3,), replaced (never changed in place) by the control thread
        self.last_x = np.asarray(self.robot.ee_position(self.loop.dmp.y), dtype=float)
        self.last_q = self.loop.dmp.y.copy()

        # paths
        self._path_lock = threading.Lock()
        self._original_path = self._compute_path(self.original_weights)
        self._current_path = None
        self._current_path_key = None
        self._current_path_at = -math.inf  # monotonic time of the snapshot it was computed from

        self._stop = threading.Event()
        self._cmd_pub = host.zsession.declare_publisher(keys.robot_command(self.robot_id), express=True)
        self._tel_pub = host.zsession.declare_publisher(keys.robot_telemetry(self.robot_id))
        self._thread = threading.Thread(target=self._run, name=f"session-{self.id}", daemon=True)
        self._viewer = None
        self.meshcat_url: str | None = None
        self.meshcat_port: int | None = None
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
        self.host.release_meshcat_port(self.meshcat_port)
        self.meshcat_port = None

    def count_drop(self, reason: str, n: int = 1) -> None:
        """Count a dropped input (any thread)."""
        with self.lock:
            self.drops[reason] += n

    # ------------------------------------------------------------------ robot link (callbacks)
    def on_state(self, state: StatePayload) -> None:
        """Zenoh thread: keep the latest valid state."""
        if len(state.q) != self.n_joints:
            self.count_drop("state_dimension")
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
    def convert_gesture(self, g):
        """The task-space point gesture of ``g`` and its hand, ``(None, None)`` for a release.

        Raises ``ProtocolError`` when ``g`` cannot be applied to this robot (dimensions, not
        interpretable). A skeleton is interpreted at the latest end-effector position.
        """
        try:
            if isinstance(g, PointGesture):
                check_task_vector("o and d", g.o, self.task_dim)
                return to_task_space(point_gesture(g.o, g.d), self.task_dim), "point"
            if isinstance(g, SkeletonGesture):
                ig = interpret_skeleton(_skeleton(g), self.last_x, self.engine_parameters.gesture, self.calibration)
                return to_task_space(ig, self.task_dim), ig.active_hand
        except GestureError as exc:
            raise ProtocolError(str(exc)) from None
        return None, None  # ReleaseGesture

    def submit_gestures(self, gestures: list, source: str) -> int:
        """Validate and convert every gesture, then queue them all as one batch (none if one is
        invalid). The control tick applies the batch's last gesture. Returns the count."""
        last = None
        hands: Counter = Counter()
        seq = None
        for i, g in enumerate(gestures):
            try:
                pg, hand = self.convert_gesture(g)
            except ProtocolError as exc:
                raise ProtocolError(f"gesture {i}: {exc}" if len(gestures) > 1 else str(exc)) from None
            if hand is not None:
                hands[f"{source}:{hand}"] += 1
            if g.seq is not None:
                seq = int(g.seq)
            last = (pg, hand)
        pg, hand = last
        item = _Queued(
            pg=pg,
            hand=hand,
            o=None if pg is None else [float(v) for v in pg.origin],
            d=None if pg is None else [float(v) for v in pg.direction],
            seq=seq,
            received=time.monotonic(),
            source=source,
            n=len(gestures),
            hands=hands,
        )
        with self.lock:
            if len(self.inbox) == self.inbox.maxlen:  # the oldest batch makes room (dropped)
                old = self.inbox[0]
                self.drops[f"{old.source}_gesture_overflow"] += old.n
            self.inbox.append(item)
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
            self.count_drop("zenoh_gesture_invalid")
            self.host.log_drop(f"session {self.id}: dropped a zenoh gesture: {exc}")
        except Exception as exc:  # never let a hostile payload escape into zenoh
            self.count_drop("zenoh_gesture_error")
            self.host.log_drop(f"session {self.id}: dropped a zenoh gesture ({type(exc).__name__}): {exc}")

    def _apply_inbox(self) -> None:
        """Control thread, under the lock: take every queued batch, apply only the last gesture."""
        inbox = self.inbox
        last = None
        n = 0
        coaching = self.coaching != "off"
        while inbox:
            item = inbox.popleft()
            n += item.n
            if coaching and item.hands:
                self.step_log.update(item.hands)
            if item.seq is not None:
                self.gesture_seq = item.seq
            last = item
        if last is None:
            return
        self.counts["gestures_applied"] += n
        self._pending_latency = last.received
        try:
            self.loop.set_gesture(last.pg)
        except Exception as exc:  # validated when queued: not expected
            self.drops[f"{last.source}_gesture_unusable"] += 1
            self.host.log_drop(f"session {self.id}: gesture not applied: {exc}")
            return
        if last.pg is None:
            self.gesture_active = False
            self.active_hand = None
            self.gesture_o = self.gesture_d = None
        else:
            self.gesture_active = True
            self.gesture_time = last.received
            self.active_hand = last.hand
            self.gesture_o = last.o
            self.gesture_d = last.d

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
        """One control period: gestures, loop tick, command out; telemetry every 10th command."""
        now = time.monotonic()
        telemetry = None
        command = None
        with self.lock:
            if self.inbox:
                self._apply_inbox()
            if self.gesture_active and now - self.gesture_time > self.gesture_timeout:
                self.loop.set_gesture(None)
                self.gesture_active = False
                self.active_hand = None
                self.counts["gestures_stale"] += 1
            self.ticks += 1
            if self.robot_status == "waiting" and self.latest_state is not None \
                    and self.state_count > self.state_count_at_wait:
                self.robot_status = "alive"
            if self.robot_status != "alive":
                self.commanding = False
                if self.ticks % 25 == 0:  # keep watchers informed (robot gone / waiting), 20 Hz
                    telemetry = self._telemetry_fields(now)
            else:
                ticked = not self.need_reset
                if self.need_reset:
                    state = self.latest_state
                    q_cmd = np.asarray(state.q, dtype=float)
                    qd_cmd = np.asarray(state.qd, dtype=float)
                    self.loop.reset_state(q_cmd, qd_cmd)
                    self.need_reset = False
                    self.commanding = True
                else:
                    st = self.loop.tick()
                    if st.learned:
                        self.learned_ticks += 1
                    q_cmd, qd_cmd = st.q, st.qd
                if not math.isfinite(float(q_cmd.sum() + qd_cmd.sum())):
                    # cannot happen (the engine keeps everything finite); never publish it
                    self.counts["nonfinite_command"] += 1
                    return
                self.cmd_seq += 1
                q_list = q_cmd.tolist()
                # the fields of CommandPayload, in its order
                command = {"v": 1, "seq": self.cmd_seq, "t": now - self.t_start, "q": q_list,
                           "qd": qd_cmd.tolist(), "gesture_seq": self.gesture_seq}
                self.last_q[:] = q_cmd
                if self.cmd_seq % 10 == 1:
                    telemetry = self._telemetry_fields(now)
                    telemetry["q"] = q_list
                    # the loop computed x this tick while a gesture is active
                    if ticked and self.loop.gesture is not None:
                        telemetry["x_task"] = self.loop.state.x.copy()
        try:
            if command is not None:
                self._cmd_pub.put(to_json(command))
                if self._pending_latency is not None:
                    # receipt of the gesture -> publication of the first command reflecting it
                    self.gesture_latencies.append(time.monotonic() - self._pending_latency)
                    self._pending_latency = None
            if telemetry is not None:
                self._tel_pub.put(self._telemetry(telemetry, command is not None))
        except Exception as exc:
            self.counts["publish_errors"] += 1
            if self.counts["publish_errors"] in (1, 1000):
                log.warning("session %s: publish failed: %s", self.id, exc)

    def _telemetry_fields(self, now: float) -> dict:
        """Control thread, under the lock: what the telemetry needs of the shared state."""
        st = self.loop.state
        active = self.gesture_active
        return {
            "session_id": self.id,
            "t": now - self.t_start,
            "tick": self.ticks,
            "phase": float(st.phase),
            "omega": float(st.omega),
            "c_y": _finite_list(st.coupling) if active else [0.0] * self.task_dim,
            "s": float(st.gate) if active and math.isfinite(st.gate) else 0.0,
            "active_hand": self.active_hand if active else None,
            "gesture_active": active,
            "gesture_o": self.gesture_o if active else None,
            "gesture_d": self.gesture_d if active else None,
            "gesture_seq": self.gesture_seq,
            "behaviour_version": self.behaviour_version,
            "q": None,
            "x_task": None,
            "coaching": self.coaching,
            "pattern": self.pattern,
            "robot": self.robot_status,
            "late_ticks": self.late_ticks,
        }

    def _telemetry(self, fields: dict, commanded: bool) -> bytes:
        """Control thread, without the lock: the encoded TelemetryPayload of ``fields``."""
        x_task = fields.pop("x_task")
        if commanded:
            if x_task is not None:  # the loop's x (task_dim entries): the rest does not move
                x = np.concatenate([x_task, self.last_x[len(x_task):]])
            else:
                x = np.asarray(self.robot.ee_position(self.last_q), dtype=float)
            self.last_x = x  # replaced, never changed in place: other threads read it
        else:
            x = self.last_x
        fields["x"] = _finite_list(x)
        fields["q"] = _finite_list(self.last_q if fields["q"] is None else fields["q"])
        return encode(TelemetryPayload(**fields))

    # ------------------------------------------------------------------ paths and viewer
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
                key = (self.pattern, self.behaviour_version, self.learned_ticks)
                snapshot_at = time.monotonic()
                fresh = self._current_path is not None and key == self._current_path_key
                weights = None if fresh else self.loop.target_weights.copy()
            if weights is not None:
                self._current_path = self._compute_path(weights)
                self._current_path_key = key
            self._current_path_at = snapshot_at
            return self._original_path, self._current_path

    def _open_viewer(self) -> None:
        host = self.host
        try:
            from server.viz.viewer import SessionViewer

            port = host.claim_meshcat_port()
            self.meshcat_port = port
            # the viewer copies the model and keeps its own data: the robot is only read
            try:
                self._viewer = SessionViewer(self.robot, host=host.meshcat_host, port=port)
            except Exception as exc:
                if port is None:
                    raise
                log.warning("session %s: meshcat port %s unusable (%s), using a free port", self.id, port, exc)
                host.release_meshcat_port(port)
                self.meshcat_port = None
                self._viewer = SessionViewer(self.robot, host=host.meshcat_host, port=None)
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

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        with self.lock:
            fields = dict(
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
                calibration=self.calibration,
            )
        cal = fields.pop("calibration")
        st = SessionState(
            session_id=self.id,
            robot_id=self.robot_id,
            model=self.model,
            n_joints=self.n_joints,
            joint_names=list(self.robot.joint_names),
            task_dim=self.task_dim,
            created_at=self.created_at,
            late_tick_share=fields["late_ticks"] / max(fields["ticks"], 1),
            calibration=None if cal is None else cal.to_dict(),
            parameters={
                "coupling": asdict(self.engine_parameters.coupling),
                "gesture": asdict(self.engine_parameters.gesture),
                "learner": self.engine_parameters.learning.learner,
                "control_period": self.dt,
                "gesture_timeout": self.gesture_timeout,
            },
            meshcat_url=self.meshcat_url,
            **fields,
        )
        return st.model_dump()

    # ------------------------------------------------------------------ operations
    def check_token(self, token: str | None) -> None:
        if not token:
            raise RpcError(401, "this operation needs the session's coach token (Authorization: Bearer <token>)")
        if not hmac.compare_digest(hash_token(token), self.token_hash):
            raise RpcError(403, "wrong coach token for this session")

    def coaching_start(self) -> None:
        with self.rpc_lock, self.lock:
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
        with self.rpc_lock, self.lock:
            if self.coaching == "off":
                raise RpcError(409, "coaching is not running")
            self.coaching = "paused"
            self.loop.coaching = False

    def _new_step(self, kind: str, before: np.ndarray, after: np.ndarray, started: float, finished: float,
                  summary: dict, **session_fields) -> StepRow:
        """Persist a finished step (and the session's new fields, one transaction): its row."""
        before_l, after_l = before.tolist(), after.tolist()
        step_id = self.host.store.add_step(self.id, kind, before_l, after_l, started, finished, summary,
                                           coached_weights=after_l, **session_fields)
        return StepRow(id=step_id, session_id=self.id, kind=kind, weights_before=before_l, weights_after=after_l,
                       started_at=started, finished_at=finished, summary=summary, undone=False)

    def coaching_stop(self) -> dict:
        with self.rpc_lock:
            with self.lock:
                if self.coaching == "off":
                    raise RpcError(409, "coaching is not running")
                self.loop.coaching = False  # no more learning: the step ends with these weights
                before = self.step_weights_before
                after = self.loop.target_weights.copy()
                started = self.step_started_at
                summary = {
                    "gestures": dict(self.step_log),
                    "gesture_count": int(sum(self.step_log.values())),
                    "learning_ticks": int(self.learned_ticks - self.learned_ticks_at_start),
                    "duration_s": time.time() - started,
                    "weight_change": float(np.linalg.norm(after - before)),
                }
            try:
                step = self._new_step("coaching", before, after, started, time.time(), summary)
            except BaseException:
                with self.lock:  # not saved: the step goes on
                    self.loop.coaching = self.coaching == "on"
                raise
            with self.lock:
                self.coaching = "off"
                self.coached_weights = after
                self.steps.append(step)
            return step.public()

    def undo(self) -> dict:
        with self.rpc_lock:
            with self.lock:
                if self.coaching != "off":
                    raise RpcError(409, "stop coaching before undoing a step")
                if self.pattern != "coached":
                    raise RpcError(409, 'switch to the "coached" pattern before undoing a step')
                if not self.steps:
                    raise RpcError(409, "there is no finished coaching step to undo")
                step = self.steps[-1]
            self.host.store.undo_step(step.id, self.id, step.weights_before)
            before = np.asarray(step.weights_before, dtype=float)
            with self.lock:
                self.steps.pop()
                self.coached_weights = before
                self.loop.blend_weights(before)
                self.behaviour_version += 1
            return step.public()

    def switch_pattern(self, pattern: str) -> None:
        with self.rpc_lock:
            with self.lock:
                if pattern == self.pattern:
                    return
                if self.coaching != "off":
                    raise RpcError(409, "stop coaching before switching the pattern")
                coached = self.loop.target_weights.copy() if pattern == "original" else self.coached_weights
            self.host.store.update_session(self.id, pattern=pattern, coached_weights=coached.tolist())
            with self.lock:
                self.coached_weights = coached
                self.loop.blend_weights(self.original_weights if pattern == "original" else coached)
                self.pattern = pattern
                self.behaviour_version += 1

    def load_weights(self, weights: np.ndarray, behaviour_id: str) -> dict:
        with self.rpc_lock:
            with self.lock:
                if self.coaching != "off":
                    raise RpcError(409, "stop coaching before loading a behaviour")
                before = self.coached_weights.copy()
            now = time.time()
            weights = np.array(weights, dtype=float)
            step = self._new_step("load", before, weights, now, now, {"behaviour_id": behaviour_id},
                                  pattern="coached", behaviour_id=behaviour_id)
            with self.lock:
                self.steps.append(step)
                self.coached_weights = weights
                self.pattern = "coached"
                self.loop.blend_weights(weights)
                self.behaviour_id = behaviour_id
                self.behaviour_version += 1
            return step.public()

    def set_calibration(self, cal) -> None:
        with self.rpc_lock:
            self.host.store.update_session(self.id, calibration=cal.to_dict())
            with self.lock:
                self.calibration = cal

    def weights_snapshot(self) -> dict:
        with self.lock:
            weights = self.loop.target_weights.copy()
            coached = self.coached_weights.copy()
            pattern, coaching = self.pattern, self.coaching
        return {
            "weights": weights.tolist(),
            "original": self.original_weights.tolist(),
            "coached": coached.tolist(),
            "pattern": pattern,
            "coaching": coaching,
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
        from server.wire.fabric import open_session

        self.service_id = keys.check_id(service_id)
        self.connect = connect
        self.data_dir = Path(data_dir)
        self.meshcat = bool(meshcat)
        self.meshcat_host = meshcat_host
        self.meshcat_port = meshcat_port
        self._meshcat_ports_claimed: set[int] = set()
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
        # robot info queries (a hung robot can take seconds): never on the events or RPC threads
        self._info_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="info")
        self._info_pending: set[str] = set()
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
        """The lowest free port of ``meshcat_port + i`` (i < MESHCAT_PORTS), None when there is
        no base port or all are taken (Meshcat then searches a free one itself)."""
        if not self.meshcat_port:
            return None
        with self._lock:
            for i in range(MESHCAT_PORTS):
                port = int(self.meshcat_port) + i
                if port not in self._meshcat_ports_claimed:
                    self._meshcat_ports_claimed.add(port)
                    return port
        log.warning("all %d meshcat ports from %s are taken: the viewer picks a free port", MESHCAT_PORTS,
                    self.meshcat_port)
        return None

    def release_meshcat_port(self, port: int | None) -> None:
        """A closed session's port can be claimed again."""
        if port is not None:
            with self._lock:
                self._meshcat_ports_claimed.discard(port)

    def count_drop(self, reason: str) -> None:
        """Count a service-wide dropped input (any thread)."""
        with self._lock:
            self.drops[reason] += 1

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
                data = payload_bytes(sample)
                if data is None:
                    raise ProtocolError("empty state")
                if len(data) > MAX_PAYLOAD_BYTES:
                    raise ProtocolError("oversize state")
                s.on_state(decode(StatePayload, data))
            except ProtocolError as exc:
                s.count_drop("state_invalid")
                self.log_drop(f"robot {rid}: dropped a state: {exc}")
            except Exception as exc:
                s.count_drop("state_error")
                self.log_drop(f"robot {rid}: dropped a state ({type(exc).__name__}): {exc}")

        def on_gesture(sample) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            s = self.by_robot.get(rid) if rid else None
            if s is None:
                self.count_drop("gesture_no_session")
                self.log_drop(f"dropped a gesture on {sample.key_expr}: no session for this robot")
                return
            try:
                data = payload_bytes(sample)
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
        self._info_pool.shutdown(wait=False, cancel_futures=True)
        if self._own_zsession:
            try:
                self.zsession.close()
            except Exception:
                pass
        self.store.close()

    def _restore(self) -> None:
        for row in self.store.sessions():
            try:
                s = Session(self, row, self.store.steps(row.id))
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
                self._refresh_info(rid)

    def _refresh_info(self, rid: str) -> None:
        """Query a robot's info on the info pool (one query per robot at a time)."""
        with self._lock:
            if rid in self._info_pending or self._stop.is_set():
                return
            self._info_pending.add(rid)

        def run() -> None:
            try:
                self.robot_info(rid, refresh=True)
            except RpcError as exc:
                log.debug("%s", exc)
            finally:
                with self._lock:
                    self._info_pending.discard(rid)

        try:
            self._info_pool.submit(run)
        except RuntimeError:  # shut down
            with self._lock:
                self._info_pending.discard(rid)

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
                        info = decode(RobotInfo, payload_bytes(reply.ok))
                    except ProtocolError as exc:
                        self.count_drop("info_invalid")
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
            if rid in self.alive:  # not gone meanwhile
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
            data = payload_bytes(query)
            if data is None:
                raise ProtocolError("empty RPC request")
            req = decode(RpcRequest, data)
        except ProtocolError as exc:
            self.count_drop("rpc_invalid")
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
            reply = RpcReply(ok=False, status=exc.status, error=str(exc))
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

    def _behaviour(self, bid) -> BehaviourRow:
        b = self.store.behaviour(bid) if isinstance(bid, str) and keys.valid_id(bid) else None
        if b is None:
            raise RpcError(404, f"unknown behaviour {bid!r}")
        return b

    def _body(self, args: dict) -> dict:
        body = args.get("body")
        if body is None:
            body = {}
        if not isinstance(body, dict):
            raise RpcError(422, "the request body must be a JSON object")
        return body

    def dispatch(self, op: str, args: dict, token: str | None):
        """``op`` is an ``RpcOp`` (validated by ``RpcRequest``); every one is handled below."""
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
            b = self._behaviour(args.get("behaviour_id"))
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
            b = self._behaviour(args.get("behaviour_id"))
            step = s.load_weights(_behaviour_weights(b, s.model, s.original_weights.shape), b.id)
            return 200, {"step": step, "session": s.state()}

    # ------------------------------------------------------------------ operations
    def robots_list(self) -> list[dict]:
        """The live robots with their cached info (never waits for a robot: a robot whose info
        is not known yet is listed with what its session knows, and its info is asked for)."""
        from server.coaching.parameters import paper_coupling

        with self._lock:
            alive = sorted(self.alive)
            infos = {rid: self.infos.get(rid) for rid in alive}
        out = []
        for rid in alive:
            info = infos[rid]
            s = self.by_robot.get(rid)
            entry = {"robot_id": rid, "alive": True, "session_id": s.id if s is not None else None}
            if info is None:
                self._refresh_info(rid)
                if s is not None:
                    entry.update(model=s.model, n_joints=s.n_joints, joint_names=list(s.robot.joint_names),
                                 paper_coupling=asdict(paper_coupling(s.model)))
                out.append(entry)
                continue
            entry.update(
                model=info.model,
                n_joints=info.n_joints,
                joint_names=info.joint_names,
                lower=info.lower,
                upper=info.upper,
                velocity_limit=info.velocity_limit,
                paper_coupling=asdict(paper_coupling(info.model)),
            )
            out.append(entry)
        return out

    def create_session(self, req: SessionCreate) -> dict:
        rid = req.robot_id
        with self._create_lock:
            if rid in self.by_robot:
                raise RpcError(409, f"robot {rid} already has a session ({self.by_robot[rid].id})")
            if rid not in self.alive:
                raise RpcError(404, f"robot {rid} is not on the fabric (no liveliness token)")
            info = self.robot_info(rid)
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
            coached, behaviour_id = [], None
            if req.behaviour_id is not None:
                b = self._behaviour(req.behaviour_id)
                n_kernels = engine_parameters(info.model, params, self.control_period).dmp.n_kernels
                coached = _behaviour_weights(b, info.model, (robot.n_joints, n_kernels)).tolist()
                behaviour_id = b.id
            token = secrets.token_urlsafe(24)
            now = time.time()
            row = SessionRow(
                id=_new_id("s"),
                robot_id=rid,
                model=info.model,
                params=params,
                token_hash=hash_token(token),
                created_at=now,
                updated_at=now,
                coached_weights=coached,
                pattern="coached",
                behaviour_id=behaviour_id,
                calibration=None,
            )
            s = Session(self, row, [], robot=robot)
            row.coached_weights = s.coached_weights.tolist()
            try:
                self.store.save_session(row)
            except BaseException:
                s.close()
                raise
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
            counts = dict(s.counts)
            in_progress = s.coaching != "off"
        counts = {k: v for k, v in counts.items() if k.startswith("gestures")}
        gesture_log = {"counts": counts, "steps": len(steps)}
        by_source_hand: Counter = Counter()
        for st in steps:
            by_source_hand.update(st["summary"].get("gestures") or {})
        if by_source_hand:
            gesture_log["by_source_hand"] = dict(by_source_hand)
        row = BehaviourRow(
            id=_new_id("b"),
            name=name,
            robot_model=s.model,
            n_joints=s.n_joints,
            n_kernels=int(weights.shape[1]),
            weights=weights.tolist(),
            parameters=asdict(s.engine_parameters),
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


def _behaviour_weights(b: BehaviourRow, model: str, shape: tuple) -> np.ndarray:
    """A behaviour's weights for a session of robot ``model`` with weights of ``shape`` (409 if
    they do not fit: another model, another shape, not finite)."""
    if b.robot_model != model:
        raise RpcError(409, f"behaviour {b.id} is for robot model {b.robot_model}, the session's is {model}")
    w = np.asarray(b.weights, dtype=float)
    if w.shape != tuple(shape) or not np.all(np.isfinite(w)):
        raise RpcError(409, f"behaviour {b.id} has weights of shape {w.shape} (finite {bool(np.all(np.isfinite(w)))}),"
                            f" expected finite weights of shape {tuple(shape)}")
    return w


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
