"""The simulated robot process (``dmp-coach sim``).

One ``RobotSimulator`` per robot id. On the Zenoh fabric it

- subscribes ``coach/robot/<rid>/command`` (``CommandPayload``) and follows the latest valid
  command with a velocity-saturated tracking model that keeps every joint inside its position
  limits and every joint speed within its velocity limit;
- publishes ``coach/robot/<rid>/state`` (``StatePayload``: seq, t, q, qd and the end-effector
  position x from Pinocchio) at ``rate`` Hz on a monotonic clock with absolute deadlines (no
  drift; a tick that is more than a period late is counted and the schedule re-based instead of
  bursting);
- answers the queryable ``coach/robot/<rid>/info`` (``RobotInfo``; ``model`` is the robot's
  canonical name, so ``load_robot(info.model)`` rebuilds it), polled about every
  ``INFO_POLL_S`` (50 ms, every 25th tick at 500 Hz);
- declares the liveliness token ``coach/alive/robot/<rid>`` while it runs.

Input safety: a command is accepted only if it is valid JSON of the ``CommandPayload`` schema,
at most ``MAX_COMMAND_BYTES`` long, with ``n_joints`` finite values in ``q`` (and ``qd``); its
``q`` is clamped to the position limits and its ``qd`` to the velocity limits. Anything else is
dropped, counted per reason (``stats()``) and logged at a limited rate. Whatever arrives, the
state stays finite and inside the limits: the initial position, every accepted command, the
gain and the velocity limits are finite (checked once, on receipt or at construction), so the
control tick itself needs no check.

When no valid command has arrived for ``hold_after_s`` (100 ms), the robot holds: the target
becomes the position at that moment, with zero feed-forward velocity.

Zenoh callbacks never call the Zenoh API: the command callback only parses and stores the
latest command under a lock; info queries are taken from a channel and answered by the
simulation thread.

Tracking model (per joint, period dt): the position error decays exactly as the first-order
system e' = -kp e over one period (not an Euler step of it, which oscillates once kp dt > 2,
i.e. below 25 Hz with kp = 50), then the speed is saturated and the position clipped::

    qd_des = clip(qd_cmd + (q_cmd - q) * (1 - exp(-kp dt)) / dt, -v_max, v_max)
    q'     = clip(q + qd_des * dt, lower, upper)
    qd     = (q' - q) / dt                 # what is published, |qd| <= v_max

With qd_cmd = 0 the error shrinks by the factor exp(-kp dt) in (0, 1) per tick (less when
saturated), so a step converges monotonically, without overshoot, at any rate.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from server.wire import keys
from server.wire.protocol import (
    CommandPayload,
    ProtocolError,
    RobotInfo,
    decode,
    dumps,
    encode,
)

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 500.0
DEFAULT_KP = 50.0  # 1/s: 20 ms time constant of the position error
HOLD_AFTER_S = 0.1
#: Commands are small (two vectors of at most 64 numbers); anything bigger is refused unparsed.
MAX_COMMAND_BYTES = 16 * 1024
#: Speed used for joints whose model has no (or a non-positive) velocity limit.
FALLBACK_VELOCITY_LIMIT = 2.0 * np.pi
DROP_LOG_PERIOD_S = 5.0
#: How often the info queryable is polled (the simulation thread answers it between ticks).
INFO_POLL_S = 0.05


@dataclass
class _Command:
    q: np.ndarray
    qd: np.ndarray
    seq: int
    received: float  # monotonic


def effective_velocity_limits(robot) -> np.ndarray:
    v = np.asarray(robot.velocity_limits, dtype=float).copy()
    bad = ~np.isfinite(v) | (v <= 0)
    v[bad] = FALLBACK_VELOCITY_LIMIT
    return v


def tracking_gain(kp: float, dt: float) -> float:
    """The gain that makes one period of ``track`` the exact first-order decay exp(-kp dt)."""
    return float(-np.expm1(-kp * dt) / dt)


def track(q, q_cmd, qd_cmd, dt, kp, lower, upper, vmax, gain=None):
    """One step of the tracking model; returns (q_next, qd). Pure, vectorised.

    ``gain`` is ``tracking_gain(kp, dt)`` (computed when not given): below 1/dt at any rate,
    so the error never changes sign within a period.
    """
    if gain is None:
        gain = tracking_gain(kp, dt)
    qd_des = np.clip(qd_cmd + gain * (q_cmd - q), -vmax, vmax)
    q_next = np.clip(q + qd_des * dt, lower, upper)
    # Clipping q can only shrink |qd|, so |qd| <= vmax.
    return q_next, (q_next - q) / dt


def default_q0(robot) -> np.ndarray:
    """First sample of the robot's default demonstration, else ``robot.neutral()``, in limits."""
    q0 = None
    try:
        from robot_sim.demos import default_demonstration

        demo = default_demonstration(robot)
        q0 = np.asarray(demo.positions[0], dtype=float)
        if q0.shape != (robot.n_joints,) or not np.all(np.isfinite(q0)):
            q0 = None
    except Exception as exc:  # demos not available for this robot (e.g. a URDF)
        log.debug("no default demonstration for %s: %s", robot.name, exc)
    if q0 is None:
        return robot.neutral()
    return robot.clamp(q0)


class RobotSimulator:
    """A simulated robot on the fabric (``session=None``: no Zenoh, for tests and benches)."""

    def __init__(self, robot, robot_id: str, session=None, *, rate: float = DEFAULT_RATE_HZ,
                 q0=None, kp: float = DEFAULT_KP, hold_after_s: float = HOLD_AFTER_S,
                 clock=time.monotonic):
        keys.check_id(robot_id)
        if not (np.isfinite(rate) and 1.0 <= rate <= 10_000.0):
            raise ValueError(f"rate must be within [1, 10000] Hz, got {rate}")
        if not (np.isfinite(kp) and kp > 0):
            raise ValueError(f"kp must be a positive number, got {kp}")
        self.robot = robot
        self.robot_id = robot_id
        self.session = session
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.kp = float(kp)
        self._gain = tracking_gain(self.kp, self.period)
        self.hold_after_s = float(hold_after_s)
        self._clock = clock
        n = robot.n_joints
        self.n_joints = n
        self.lower = np.asarray(robot.lower_limits, dtype=float).copy()
        self.upper = np.asarray(robot.upper_limits, dtype=float).copy()
        self.vmax = effective_velocity_limits(robot)
        if q0 is None:
            q = default_q0(robot)
        else:
            q = np.asarray(q0, dtype=float).ravel()
            if q.shape != (n,) or not np.all(np.isfinite(q)):
                raise ValueError(f"q0 must be {n} finite joint positions, got {np.asarray(q0).tolist()}")
            q = robot.clamp(q)
        self.q = q
        self.qd = np.zeros(n)
        self.x = robot.ee_position(self.q)
        self.seq = 0
        self.t0 = clock()
        self.t = 0.0
        self.holding = True
        self._hold_q = self.q.copy()
        self._cmd: _Command | None = None
        self._cmd_lock = threading.Lock()
        self._counts: Counter = Counter()
        self._drops: Counter = Counter()
        self._drop_log_at = 0.0
        self._drop_log_pending = 0
        self.late_ticks = 0
        self.max_lateness_s = 0.0
        self._stop = threading.Event()
        self._declared = False
        self._pub = self._sub = self._queryable = self._token = None
        self.info = RobotInfo(
            robot_id=robot_id,
            model=robot.name,
            n_joints=n,
            joint_names=list(robot.joint_names),
            lower=[float(v) for v in np.clip(self.lower, -1e6, 1e6)],
            upper=[float(v) for v in np.clip(self.upper, -1e6, 1e6)],
            velocity_limit=[float(v) for v in self.vmax],
        )
        self._info_bytes = encode(self.info)

    # -- commands (called from Zenoh's thread: no Zenoh API here) -----------------------------
    def on_command(self, data: bytes | bytearray | memoryview | str | None, now: float | None = None) -> bool:
        """Validate one raw command; keep it as the latest if valid. Never raises."""
        try:
            if data is None:
                raise ProtocolError("empty payload")
            if len(data) > MAX_COMMAND_BYTES:
                raise ProtocolError(f"payload of {len(data)} bytes exceeds {MAX_COMMAND_BYTES}")
            cmd = decode(CommandPayload, data)
            n = self.n_joints
            if len(cmd.q) != n or len(cmd.qd) != n:
                raise ProtocolError(f"q/qd have {len(cmd.q)}/{len(cmd.qd)} entries, the robot has {n} joints")
            q = np.asarray(cmd.q, dtype=float)
            qd = np.asarray(cmd.qd, dtype=float)
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
                raise ProtocolError("non-finite value")
        except ProtocolError as exc:
            self._drop("invalid", exc)
            return False
        except Exception as exc:  # anything unexpected from a hostile payload
            self._drop("error", exc)
            return False
        q = np.clip(q, self.lower, self.upper)
        qd = np.clip(qd, -self.vmax, self.vmax)
        stamp = self._clock() if now is None else now
        with self._cmd_lock:
            self._cmd = _Command(q, qd, int(cmd.seq), stamp)
            self._counts["accepted"] += 1
        return True

    def _drop(self, reason: str, exc: Exception) -> None:
        with self._cmd_lock:
            self._drops[reason] += 1
            now = time.monotonic()
            if now - self._drop_log_at >= DROP_LOG_PERIOD_S:
                more = f" (+{self._drop_log_pending} more since the last report)" if self._drop_log_pending else ""
                self._drop_log_at = now
                self._drop_log_pending = 0
                emit = True
            else:
                self._drop_log_pending += 1
                emit = False
        if emit:
            log.warning("robot %s: dropped a command (%s): %s%s", self.robot_id, reason,
                        str(exc)[:200], more)

    # -- simulation --------------------------------------------------------------------------
    def step(self, now: float | None = None) -> dict:
        """Advance one period; returns the state payload (a dict of the StatePayload schema)."""
        now = self._clock() if now is None else now
        with self._cmd_lock:
            cmd = self._cmd
        if cmd is not None and now - cmd.received <= self.hold_after_s:
            target, ff = cmd.q, cmd.qd
            self.holding = False
        else:
            if not self.holding:
                self._hold_q = self.q.copy()
                self.holding = True
            target, ff = self._hold_q, 0.0
        # Every input is finite (validated on receipt / at construction): no per-tick check.
        q, qd = track(self.q, target, ff, self.period, self.kp, self.lower, self.upper, self.vmax,
                      self._gain)
        self.q, self.qd = q, qd
        self.x = self.robot.ee_position_unchecked(q)
        self.seq += 1
        self.t = now - self.t0
        return {"v": 1, "seq": self.seq, "t": self.t, "q": q.tolist(), "qd": qd.tolist(),
                "x": self.x.tolist()}

    def stats(self) -> dict:
        with self._cmd_lock:
            return {
                "seq": self.seq,
                "accepted": self._counts["accepted"],
                "dropped": dict(self._drops),
                "dropped_total": sum(self._drops.values()),
                "late_ticks": self.late_ticks,
                "max_lateness_ms": 1000.0 * self.max_lateness_s,
                "holding": self.holding,
            }

    # -- fabric ------------------------------------------------------------------------------
    def declare(self) -> None:
        """Declare publisher, subscriber, queryable and liveliness token on the session."""
        if self.session is None or self._declared:
            return
        import zenoh

        s = self.session
        rid = self.robot_id
        self._pub = s.declare_publisher(keys.robot_state(rid), express=True,
                                        congestion_control=zenoh.CongestionControl.DROP)

        def on_sample(sample) -> None:  # Zenoh thread: parse and store only
            try:
                data = sample.payload.to_bytes()
            except Exception as exc:
                self._drop("error", exc)
                return
            self.on_command(data)

        self._sub = s.declare_subscriber(keys.robot_command(rid), on_sample)
        self._queryable = s.declare_queryable(keys.robot_info(rid), zenoh.handlers.FifoChannel(64))
        self._token = s.liveliness().declare_token(keys.alive_robot(rid))
        self._declared = True
        log.info("robot %s (%s) on the fabric, %d joints, %.0f Hz", rid, self.robot.name,
                 self.n_joints, self.rate)

    def _answer_queries(self, budget: int = 64) -> None:
        if self._queryable is None:
            return
        for _ in range(budget):
            try:
                query = self._queryable.try_recv()
            except Exception:
                return
            if query is None:
                return
            try:
                with query:  # leaving the block finalises the query (the querier stops waiting)
                    query.reply(keys.robot_info(self.robot_id), self._info_bytes)
            except Exception as exc:
                log.debug("info reply failed: %s", exc)

    def _publish(self, state: dict) -> None:
        if self._pub is None:
            return
        try:
            self._pub.put(dumps(state))
        except Exception as exc:  # a closed session during shutdown
            self._counts["publish_errors"] += 1
            if self._counts["publish_errors"] == 1 or self._counts["publish_errors"] % 5000 == 0:
                log.warning("robot %s: publishing state failed: %s", self.robot_id, exc)

    def stop(self) -> None:
        """Ask ``run`` to return (thread- and signal-safe)."""
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Step and publish at ``rate`` Hz until ``stop()`` (or ``duration`` seconds)."""
        self.declare()
        period = self.period
        clock = self._clock
        start = clock()
        end = None if duration is None else start + duration
        k = 0
        info_every = max(1, int(round(self.rate * INFO_POLL_S)))
        ticks = 0
        try:
            while not self._stop.is_set():
                deadline = start + k * period
                now = clock()
                if deadline > now:
                    # Sleep to the absolute deadline; wake at it even on a signal.
                    if self._stop.wait(deadline - now):
                        break
                    now = clock()
                lateness = now - deadline
                if lateness > period:
                    self.late_ticks += 1
                    self.max_lateness_s = max(self.max_lateness_s, lateness)
                    # Re-base the schedule: no burst of catch-up ticks.
                    start = now
                    k = 0
                state = self.step(now)
                self._publish(state)
                if ticks % info_every == 0:
                    self._answer_queries()
                ticks += 1
                k += 1
                if end is not None and now >= end:
                    break
        finally:
            self.close()

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        if not self._declared:
            return
        self._declared = False
        for ent in (self._token, self._queryable, self._sub, self._pub):
            if ent is None:
                continue
            try:
                ent.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %s", exc)
        self._token = self._queryable = self._sub = self._pub = None
        log.info("robot %s stopped: %s", self.robot_id, self.stats())
