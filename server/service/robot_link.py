"""A session's link to its robot: the zenoh entities, what comes in, what goes out.

- :class:`RobotChannel`: the command and telemetry publishers, the state subscriber (a
  ``RingChannel``: states wait in zenoh until the scheduler takes them) and the ``SourceInfo``
  put with every command; declared by the host before the session is built
  (:meth:`RobotChannel.declare`), :meth:`RobotChannel.unlinked` for a session without zenoh;
- :class:`RobotFeed`: what the session knows of its robot (waiting, alive or gone, the zenoh id
  whose states count, the states taken, the latest one) and whether it commands it;
- :class:`CommandStream`: what went out (sequence number, the last command, the end-effector
  position) and how the engine's joints map to the robot's.

The scheduler reads and writes their fields directly in its ticks (no method call per tick).
"""

from __future__ import annotations

import math

import orjson

from server.rmw_zenoh.node import undeclare
from server.wire import keys
from server.wire.fabric import source_info_of
from server.wire.protocol import MAX_PAYLOAD_BYTES, ProtocolError, RobotStatus, StatePayload, decode

#: States a session's subscriber keeps between two ticks (zenoh RingChannel: the oldest go first).
STATE_RING = 16


class _Nowhere:
    """A publisher and subscriber of no fabric (``RobotChannel.unlinked``)."""

    def put(self, payload, **options) -> None:
        pass

    def try_recv(self):
        return None

    def undeclare(self) -> None:
        pass


class RobotChannel:
    """The zenoh entities of one session's robot (``cmd_pub``, ``tel_pub``, ``state_sub``) and
    the ``cmd_source`` (``zenoh.SourceInfo``) every command carries."""

    __slots__ = ("cmd_pub", "tel_pub", "state_sub", "cmd_source")

    def __init__(self, cmd_pub, tel_pub, state_sub, cmd_source) -> None:
        self.cmd_pub, self.tel_pub, self.state_sub, self.cmd_source = cmd_pub, tel_pub, state_sub, cmd_source

    @classmethod
    def declare(cls, zsession, robot_id: str) -> RobotChannel:
        """Declare robot ``robot_id``'s publishers and state subscriber on ``zsession``."""
        import zenoh

        # not express: an express put is a synchronous send (about 25 us of the scheduler thread
        # per command, measured); zenoh's transmit task sends queued commands as fast (docs/architecture.md)
        cmd_pub = zsession.declare_publisher(keys.robot_command(robot_id), express=False)
        tel_pub = state_sub = None
        try:
            tel_pub = zsession.declare_publisher(keys.robot_telemetry(robot_id))
            state_sub = zsession.declare_subscriber(keys.robot_state(robot_id), zenoh.handlers.RingChannel(STATE_RING))
            return cls(cmd_pub, tel_pub, state_sub, source_info_of(cmd_pub))
        except BaseException:
            undeclare(cmd_pub, tel_pub, state_sub)
            raise

    @classmethod
    def unlinked(cls) -> RobotChannel:
        """No fabric: commands and telemetry go nowhere, no state comes (tests, benches)."""
        nowhere = _Nowhere()
        return cls(nowhere, nowhere, nowhere, None)

    def close(self) -> None:
        """Undeclare the entities (errors only logged)."""
        undeclare(self.cmd_pub, self.tel_pub, self.state_sub)


def state_problem(data: bytes, n_joints: int) -> str | None:
    """Why a state payload is unusable (a drop reason), None when its q and qd look right."""
    if len(data) > MAX_PAYLOAD_BYTES:
        return "state_invalid"
    try:
        msg = orjson.loads(data)  # refuses NaN / Infinity literals and non-UTF-8 (ValueError)
        q, qd = msg["q"], msg["qd"]
        if len(q) != n_joints or len(qd) != n_joints:
            return "state_dimension"
        if not math.isfinite(math.fsum(q) + math.fsum(qd)):  # NaN, inf; a string raises TypeError
            return "state_invalid"
    except (ValueError, TypeError, KeyError, UnicodeDecodeError):
        return "state_invalid"
    return None


class RobotFeed:
    """What one session knows of its robot (under the engine lock).

    ``status``: a :class:`RobotStatus`; ``robot_zid``: the zenoh id of the session that answered
    the robot's info query, only its states count (None until it answered); ``n_joints``: the
    robot's joints (of its states); ``count``: the valid states taken, ``count_at_wait`` their
    number when the robot came back (a newer one makes it alive); ``latest``: the newest valid
    state's payload (its full schema checked when it is used, :meth:`decoded`); ``need_reset``:
    the next command starts from the robot's state; ``commanding``: commands go out.
    """

    __slots__ = ("status", "robot_zid", "n_joints", "count", "count_at_wait", "latest", "need_reset", "commanding")

    def __init__(self, n_joints: int) -> None:
        self.status = RobotStatus.WAITING
        self.robot_zid: str | None = None
        self.n_joints = int(n_joints)
        self.count = 0
        self.count_at_wait = 0
        self.latest: bytes | None = None
        self.need_reset = True
        self.commanding = False

    def came_back(self) -> bool:
        """The robot's token appeared: a robot that was gone waits for a new state (True then)."""
        if self.status != RobotStatus.GONE:
            return False
        self.status = RobotStatus.WAITING
        self.count_at_wait = self.count
        self.need_reset = True
        return True

    def went(self) -> bool:
        """The robot's token went away: no more commands (True when it was not gone already)."""
        was_there = self.status != RobotStatus.GONE
        self.status = RobotStatus.GONE
        self.commanding = False
        self.need_reset = True
        return was_there

    def decoded(self, drops) -> StatePayload | None:
        """The latest state, decoded and checked (None, counted in ``drops``, when it is unusable)."""
        data = self.latest
        if data is None:
            return None
        try:
            state = decode(StatePayload, data)
        except ProtocolError:
            drops["state_invalid"] += 1
            self.latest = None
            return None
        if len(state.q) != self.n_joints or len(state.qd) != self.n_joints:
            drops["state_dimension"] += 1
            self.latest = None
            return None
        return state


class CommandStream:
    """What one session sent its robot, and how the engine's joints map to the robot's.

    ``t0``: the stream's time origin (monotonic; commands and telemetry carry ``t - t0``);
    ``seq``: the last command's sequence number; ``last_q``: its q (a list of the engine's
    joints, replaced); ``last_x``: the end-effector position (3,), replaced (never changed in
    place: other threads read it). ``active``: where the engine's joints are among the robot's,
    ``hold``: the robot's held joints' positions (``with_active_joints``); both None when
    every joint moves.
    """

    __slots__ = ("t0", "seq", "last_q", "last_x", "active", "hold")

    def __init__(self, t0: float, last_q: list, last_x, active: list | None, hold: list | None) -> None:
        self.t0 = t0
        self.seq = 0
        self.last_q = last_q
        self.last_x = last_x
        self.active = active
        self.hold = hold

    def expand(self, q: list, qd: list) -> tuple[list, list]:
        """The robot's full command from the engine's joints: the held joints at rest where held."""
        q_full, qd_full = list(self.hold), [0.0] * len(self.hold)
        for k, i in enumerate(self.active):
            q_full[i] = q[k]
            qd_full[i] = qd[k]
        return q_full, qd_full
