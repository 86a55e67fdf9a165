"""Demonstrations in the service: uploaded or recorded, stored, and what a session learns from.

- :func:`create` stores a demonstration given as samples (an upload, through the API);
- :func:`record` records a live robot's joint states for a while (kinesthetic teaching: the
  user moves the arm, or a simulated robot follows its own replay) and stores them;
- :func:`session_demonstration` is what a session learns: a stored demonstration, the
  built-in one of planar3 and talos_left_arm, or a small circle around the robot's measured
  pose (``default_movement``), restricted to the joints that take part.

A demonstration is checked and its pattern extracted when it is stored (``DemonstrationError``
becomes a 422 naming the problem), so a session never starts on one that cannot be learned.
Joint positions are in the robot's units: rad for revolute joints, m for prismatic ones.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import asdict
from functools import lru_cache

import numpy as np
import orjson

from server.coaching.imitation import fit_pattern
from server.coaching.parameters import coupling_defaults
from server.models.active_joints import with_active_joints
from server.models.demos import (
    MAX_GAP,
    STILL_JOINT,
    Demonstration,
    DemonstrationError,
    default_demonstration,
    default_movement,
    demonstration_from_samples,
)
from server.models.robots import ROBOT_NAMES, RobotError, load_robot
from server.rmw_zenoh.node import undeclare
from server.service.behaviours import new_id
from server.store.demonstrations import (
    DemonstrationRow,
    add_demonstration,
    delete_demonstration,
    demonstration,
    demonstrations,
)
from server.wire import keys
from server.wire.fabric import source_zid
from server.wire.protocol import MAX_PAYLOAD_BYTES, DemonstrationRecord, DemonstrationUpload, ProtocolError

log = logging.getLogger(__name__)

#: Samples of a demonstration's ``time`` and ``positions`` in a ``demonstration.get`` answer.
PLOT_SAMPLES = 2000
#: States a recording's subscriber keeps between two reads (zenoh RingChannel).
TAP_RING = 4096
#: How often a recording reads its states and checks that the robot is still there, seconds.
TAP_POLL_S = 0.05
#: Recordings running at once in one service (each holds an RPC worker for its duration).
MAX_RECORDINGS = 2
#: Longest step without a state in a live recording that is jitter, not a gap, seconds.
LIVE_GAP_S = 0.1
#: How long to wait for a robot's joint state (to hold joints, or to centre the default movement).
STATE_WAIT_S = 2.0


# ----------------------------------------------------------------------- robot facts
@lru_cache(maxsize=64)
def robot_facts(model: str) -> dict:
    """Joint kinds and units, reach and kind of robot ``model`` (a model loaded once per process)."""
    robot = load_robot(model)
    return {
        "kind": "builtin" if model.partition("#")[0] in ROBOT_NAMES else "urdf",
        "joint_kinds": list(robot.joint_kinds),
        "joint_units": list(robot.joint_units),
        "reach": float(robot.reach),
    }


def robot_entry(model: str) -> dict:
    """What ``robots.list`` tells of a model: joint kinds and units, reach, kind and the coupling
    defaults (``coupling_defaults``: the paper's for its robots, scaled by reach otherwise)."""
    try:
        facts = robot_facts(model)
    except RobotError as exc:  # a model this service cannot load: no facts, the paper's humanoid values
        log.debug("robot model %s: %s", model, exc)
        return {
            "paper_coupling": asdict(coupling_defaults(model)),
            "coupling_defaults": asdict(coupling_defaults(model)),
        }
    coupling = asdict(coupling_defaults(model, facts["reach"]))
    return {**facts, "paper_coupling": coupling, "coupling_defaults": coupling}


def active_joints(joint_names: list[str], joints) -> list[str] | None:
    """The joints that take part, in the robot's order (None: all); 422 for an unknown or repeated name."""
    if not joints:
        return None
    unknown = [j for j in joints if j not in joint_names]
    if unknown:
        raise ProtocolError(
            f"the robot has no joint {', '.join(map(repr, unknown))}; its joints: {', '.join(joint_names)}", 422
        )
    if len(set(joints)) != len(joints):
        raise ProtocolError(f"joints named twice in {list(joints)}", 422)
    chosen = [j for j in joint_names if j in joints]
    return None if len(chosen) == len(joint_names) else chosen


# ----------------------------------------------------------------------- robot states
class StateTap:
    """A robot's joint states as they arrive, from the zenoh session that answered its info only.

    A ``RingChannel`` subscriber (no Python callback per sample), read with :meth:`take`.
    """

    def __init__(self, zsession, robot_id: str, robot_zid: str | None, n_joints: int):
        import zenoh

        self.robot_zid = robot_zid
        self.n_joints = n_joints
        self.dropped = 0
        self._sub = zsession.declare_subscriber(keys.robot_state(robot_id), zenoh.handlers.RingChannel(TAP_RING))

    def take(self) -> list[tuple[float, list, list, int]]:
        """``(t, q, qd, seq)`` of every state since the last call (invalid ones or from another source dropped)."""
        out = []
        while (sample := self._sub.try_recv()) is not None:
            data = sample.payload.to_bytes()
            try:
                if len(data) > MAX_PAYLOAD_BYTES or (self.robot_zid and source_zid(sample) != self.robot_zid):
                    raise ValueError("not the robot's")
                msg = orjson.loads(data)
                t, q, qd, seq = float(msg["t"]), msg["q"], msg["qd"], int(msg["seq"])
                if (
                    len(q) != self.n_joints
                    or len(qd) != self.n_joints
                    or not math.isfinite(t + math.fsum(q) + math.fsum(qd))
                ):
                    raise ValueError("bad state")
            except (ValueError, TypeError, KeyError):
                self.dropped += 1
                continue
            out.append((t, q, qd, seq))
        return out

    def close(self) -> None:
        undeclare(self._sub)


def measured_q(host, rid: str, info, timeout: float = STATE_WAIT_S) -> np.ndarray:
    """The robot's joint positions now (its next state); 409 when none comes within ``timeout``."""
    tap = StateTap(host.zsession, rid, host.robot_zids.get(rid), info.n_joints)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            states = tap.take()
            if states:
                return np.asarray(states[-1][1], dtype=float)
            time.sleep(0.01)
    finally:
        tap.close()
    raise ProtocolError(f"robot {rid} sends no joint states (none in {timeout:g} s): is it running?", 409)


_recording_lock = threading.Lock()
_recording: set[str] = set()


def recording_now() -> list[str]:
    """The robots being recorded now (``health``)."""
    with _recording_lock:
        return sorted(_recording)


def record_states(host, rid: str, info, duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Record robot ``rid``'s states for ``duration_s``: its clock, q and sequence numbers."""
    with _recording_lock:
        if rid in _recording:
            raise ProtocolError(f"robot {rid} is being recorded already: wait for that recording to end", 409)
        if len(_recording) >= MAX_RECORDINGS:
            raise ProtocolError(f"{MAX_RECORDINGS} recordings are running: try again when one has ended", 409)
        _recording.add(rid)
    tap = StateTap(host.zsession, rid, host.robot_zids.get(rid), info.n_joints)
    states: list = []
    try:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            time.sleep(TAP_POLL_S)
            states += tap.take()
            if rid not in host.alive:
                raise ProtocolError(
                    f"robot {rid} left the fabric during the recording (after {len(states)} "
                    f"states): nothing was stored; record again once it is back",
                    409,
                )
        states += tap.take()
    finally:
        tap.close()
        with _recording_lock:
            _recording.discard(rid)
    if len(states) < 2:
        raise ProtocolError(f"robot {rid} sent {len(states)} joint states in {duration_s:g} s: is it publishing?", 409)
    states.sort(key=lambda s: s[3])  # by the robot's sequence number
    return (
        np.array([s[0] for s in states]),
        np.array([s[1] for s in states], dtype=float),
        np.array([s[3] for s in states]),
    )


def _require_motion(q: np.ndarray, joint_names: list[str], active: list[str] | None) -> None:
    """422 when no joint that takes part moved during the recording (a frozen robot)."""
    cols = [joint_names.index(j) for j in active] if active else list(range(len(joint_names)))
    span = np.ptp(q[:, cols], axis=0)
    if np.all(span <= STILL_JOINT * np.maximum(1.0, np.abs(q[:, cols]).max(axis=0))):
        raise ProtocolError(
            f"the robot never moves (no joint that takes part changed: "
            f"{', '.join(joint_names[c] for c in cols[:4])}{', ...' if len(cols) > 4 else ''}): "
            f"move the arm while it records, or check that its joint states arrive",
            422,
        )


def _regular(t: np.ndarray, q: np.ndarray, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A live recording on a uniform grid of its median step (time from 0), or a 422 for a gap.

    A live robot's time stamps jitter (a state published late, then two close together) and
    a loaded network loses a few states (their sequence numbers skip): neither is an
    interruption as long as no step is longer than ``LIVE_GAP_S`` (or ``MAX_GAP`` median
    steps, for a slow robot); such a step is interpolated over. The samples are then put on a
    uniform grid by linear interpolation on the robot's own clock."""
    step = float(np.median(np.diff(t)))
    lost = np.diff(seq) - 1
    long = np.diff(t) > max(MAX_GAP * step, LIVE_GAP_S)
    if np.any(long) or np.any(np.diff(t) <= 0):
        i = int(np.argmax(long | (np.diff(t) <= 0)))
        raise ProtocolError(
            f"the recording has a gap at t = {t[i] - t[0]:.3f} s ({int(lost[i])} states lost, "
            f"{t[i + 1] - t[i]:.3f} s without a state; the robot's step is {step:.4f} s): the robot "
            f"or the network stalled; record again",
            422,
        )
    grid = t[0] + step * np.arange(int((t[-1] - t[0]) / step) + 1)
    return grid - t[0], np.column_stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])])


# ----------------------------------------------------------------------- storing
def _extract(
    time_s, positions, joint_names: list[str], active: list[str] | None, frequency_hz: float | None
) -> tuple[Demonstration, float, float]:
    """The checked demonstration, its frequency (Hz) and whole periods; 422 naming the problem."""
    cols = list(range(len(joint_names))) if active is None else [joint_names.index(j) for j in active]
    try:
        demo = demonstration_from_samples(
            time_s, positions, frequency_hz=frequency_hz, joint_names=joint_names, active=cols
        )
        pattern = fit_pattern(Demonstration(demo.time, demo.positions[:, cols], frequency_hz), 12)
    except DemonstrationError as exc:
        raise ProtocolError(str(exc), 422) from None
    return demo, pattern.omega / (2.0 * math.pi), pattern.periods


def _store(host, rid: str, info, demo: Demonstration, meta: dict) -> dict:
    facts = robot_facts(info.model)
    row = DemonstrationRow(
        id=new_id("d"),
        robot_id=rid,
        model=info.model,
        time=demo.time,
        positions=demo.positions,
        created_at=time.time(),
        meta={"joint_names": list(info.joint_names), "joint_units": facts["joint_units"], **meta},
    )
    add_demonstration(host.store, row)
    log.info(
        "demonstration %s stored for robot %s: %d samples, %.3g Hz, %.2f periods (%s)",
        row.id,
        rid,
        demo.n_samples,
        meta["frequency_hz"],
        meta["periods"],
        meta["source"],
    )
    return row.summary()


def _live_info(host, rid):
    if not isinstance(rid, str) or not keys.valid_id(rid):
        raise ProtocolError(f"unknown robot {rid!r}", 404)
    if rid not in host.alive:
        raise ProtocolError(f"robot {rid} is not on the fabric (no liveliness token)", 404)
    return host.robot_info(rid)


def create(host, rid: str, body: DemonstrationUpload, decimated: int = 1) -> dict:
    """Store the uploaded samples as a demonstration of live robot ``rid``."""
    info = _live_info(host, rid)
    positions = body.positions
    if len(body.time) != len(positions):
        raise ProtocolError(f"time has {len(body.time)} samples but positions has {len(positions)} rows", 422)
    bad = next((i for i, row in enumerate(positions) if len(row) != info.n_joints), None)
    if bad is not None:
        raise ProtocolError(
            f"positions row {bad} has {len(positions[bad])} joints; robot {rid} ({info.model}) has "
            f"{info.n_joints}: {', '.join(info.joint_names)}",
            422,
        )
    active = active_joints(info.joint_names, body.joints or info.active_joints)
    demo, frequency, periods = _extract(
        np.array(body.time), np.array(positions), info.joint_names, active, body.frequency_hz
    )
    return _store(
        host,
        rid,
        info,
        demo,
        {
            "name": body.name or "upload",
            "active_joints": active,
            "frequency_hz": frequency,
            "frequency_given": body.frequency_hz is not None,
            "periods": periods,
            "source": "upload",
            "decimated": int(decimated),
        },
    )


def record(host, rid: str, body: DemonstrationRecord) -> dict:
    """Record live robot ``rid`` for ``body.duration_s`` and store what it did as a demonstration."""
    info = _live_info(host, rid)
    active = active_joints(info.joint_names, body.joints or info.active_joints)
    t, q, seq = record_states(host, rid, info, body.duration_s)  # a frozen robot is said before a gap
    _require_motion(q, info.joint_names, active)
    t, q = _regular(t, q, seq)
    demo, frequency, periods = _extract(t, q, info.joint_names, active, body.frequency_hz)
    return _store(
        host,
        rid,
        info,
        demo,
        {
            "name": body.name or f"recorded {time.strftime('%Y-%m-%d %H:%M:%S')}",
            "active_joints": active,
            "frequency_hz": frequency,
            "frequency_given": body.frequency_hz is not None,
            "periods": periods,
            "source": "recorded",
        },
    )


def _get(host, rid, did) -> DemonstrationRow:
    row = demonstration(host.store, did) if isinstance(did, str) and keys.valid_id(did) else None
    if row is None:
        raise ProtocolError(f"unknown demonstration {did!r}", 404)
    return row


def listing(host, rid: str) -> list[dict]:
    """Demonstrations made on robot ``rid`` or for its model (when it is live)."""
    info = host.infos.get(rid) if isinstance(rid, str) else None
    return [r.summary() for r in demonstrations(host.store, model=info.model if info else None, robot_id=rid)]


def details(host, rid: str, did: str) -> dict:
    """One demonstration with its samples, at most ``PLOT_SAMPLES`` of them (every k-th)."""
    row = _get(host, rid, did)
    step = max(1, -(-row.time.shape[0] // PLOT_SAMPLES))
    return {
        **row.summary(),
        "plot_step": step,
        "time": row.time[::step].tolist(),
        "positions": row.positions[::step].tolist(),
    }


def delete(host, rid: str, did: str) -> dict:
    """Delete a demonstration; 409 while a session learns from it (its restart needs it)."""
    row = _get(host, rid, did)
    users = [s.id for s in list(host.sessions.values()) if s.demonstration_id == row.id]
    if users:
        raise ProtocolError(f"demonstration {row.id} is what session {users[0]} learned: delete the session first", 409)
    delete_demonstration(host.store, row.id)
    return {"deleted": row.id}


# ----------------------------------------------------------------------- what a session learns
def narrowed(robot, params: dict):
    """The robot a session's engine runs on: ``robot`` narrowed to ``params["joints"]`` (held at
    ``params["q_hold"]``), or ``robot`` itself when every joint takes part."""
    joints = params.get("joints")
    if not joints:
        return robot
    return with_active_joints(robot, joints, np.asarray(params["q_hold"], dtype=float))


def session_demonstration(store, model: str, params: dict, robot) -> Demonstration:
    """What a session of ``model`` with ``params`` learns, for its engine's ``robot`` (narrowed)."""
    did = params.get("demonstration_id")
    if did:
        row = demonstration(store, did)
        if row is None:
            raise ProtocolError(f"unknown demonstration {did!r}", 404)
        if row.model != model:
            raise ProtocolError(f"demonstration {did} is for robot model {row.model}, this robot is {model}", 409)
        names = list(row.meta.get("joint_names", []))
        cols = [names.index(j) for j in robot.joint_names]
        # the service's batched engine runs fixed-frequency phase sources only: the stored
        # frequency, given or extracted (the adaptive oscillator is `simulate --demo`'s)
        frequency = float(row.meta["frequency_hz"])
        try:
            return Demonstration(row.time, row.positions[:, cols], frequency, False, did)
        except DemonstrationError as exc:
            raise ProtocolError(f"demonstration {did}: {exc}", 422) from None
    if model.partition("#")[0] in ROBOT_NAMES and not params.get("joints"):
        return default_demonstration(robot)
    q_start = params.get("q_start")
    try:
        return default_movement(robot, None if q_start is None else np.asarray(q_start, dtype=float))
    except (DemonstrationError, RobotError) as exc:
        raise ProtocolError(f"no default movement for robot model {model}: {exc}", 422) from None


def session_plan(host, rid: str, info, robot, req) -> dict:
    """The ``params`` a new session adds for its joints and demonstration (validated: 4xx)."""
    plan: dict = {}
    joints = active_joints(info.joint_names, req.joints or info.active_joints)
    builtin = info.model.partition("#")[0] in ROBOT_NAMES
    q = None
    if joints or (req.demonstration_id is None and not builtin):
        q = robot.clamp(measured_q(host, rid, info))
    if joints:
        plan.update(joints=joints, q_hold=[float(v) for v in q])
    if req.demonstration_id is not None:
        row = _get(host, rid, req.demonstration_id)
        if row.model != info.model:
            raise ProtocolError(
                f"demonstration {row.id} was made for robot model {row.model}; robot {rid} is {info.model}", 409
            )
        if list(row.meta.get("joint_names", [])) != list(info.joint_names):
            raise ProtocolError(
                f"demonstration {row.id} has joints {row.meta.get('joint_names')}; robot {rid} has {info.joint_names}",
                409,
            )
        plan["demonstration_id"] = row.id
    elif q is not None:
        idx = [info.joint_names.index(j) for j in joints] if joints else list(range(info.n_joints))
        plan["q_start"] = [float(q[i]) for i in idx]
    return plan
