"""The robot's side of the coach fabric, shared by every robot process (the simulator,
``robot_sim.sim``, and the ROS 2 driver, ``server.ros2``): the check of a received
``CommandPayload`` and the encoding of a ``StatePayload``, both without a schema object, since
they run for every sample of every robot (moved here from ``robot_sim/sim.py``, which
re-exports them).
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import orjson

from server.wire.envelope import ProtocolError
from server.wire.schema import MAX_ABS

#: Commands are small (two vectors of at most 64 numbers); anything bigger is refused unparsed.
MAX_COMMAND_BYTES = 16 * 1024
#: Speed used for joints whose model has no (or a non-positive) velocity limit.
FALLBACK_VELOCITY_LIMIT = 2.0 * np.pi
#: Why a command was dropped (the keys of ``stats()["dropped"]``).
DROP_REASONS = ("size", "schema", "non_finite", "n_joints", "error", "source", "fence")
#: The fields of a ``CommandPayload`` (any other one is refused: strict inputs).
COMMAND_FIELDS = frozenset(("v", "seq", "t", "q", "qd", "gesture_seq", "fence"))


def active_joints(robot, names) -> list[str] | None:
    """The joints a robot announces as coached (``--joints`` of ``sim`` and ``ros2``), in the
    model's order; None for all. ``ValueError`` naming the joints the model lacks."""
    if not names:
        return None
    unknown = [j for j in names if j not in robot.joint_names]
    if unknown:  # announced in the info: the joints a session moves, the others it holds
        raise ValueError(
            f"--joints: robot {robot.name} has no joint {', '.join(map(repr, unknown))}; its "
            f"joints: {', '.join(robot.joint_names)}"
        )
    return [j for j in robot.joint_names if j in names]


def parse_joint_names(text: str | None) -> list[str] | None:
    """``--joints`` as a list of names (comma or space separated), None when not given."""
    names = [j for j in re.split(r"[,\s]+", text.strip()) if j] if text else []
    return names or None


class CommandRejected(ProtocolError):
    """A command that is not accepted; ``reason`` is one of ``DROP_REASONS``."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _non_finite_literal(name: str):
    raise CommandRejected("non_finite", f"{name} is not a finite number")


# The decoder that says why orjson refused a command: json.loads(..., parse_constant=...)
# would build one per call.
_DECODE = json.JSONDecoder(parse_constant=_non_finite_literal).decode
_NUMBER_TYPES = frozenset((int, float))


def _check_numbers(name: str, values: list) -> None:
    if not _NUMBER_TYPES.issuperset(map(type, values)):  # no strings, booleans, lists, null
        raise CommandRejected("schema", f"{name} must be a list of numbers")
    # NaN cannot occur (its literal is refused by the decoder); inf comes from e.g. 1e400.
    if max(map(abs, values)) > MAX_ABS:
        if any(type(v) is float and math.isinf(v) for v in values):
            raise CommandRejected("non_finite", f"{name} has a non-finite value")
        raise CommandRejected("schema", f"{name} has a value beyond {MAX_ABS:g} in magnitude")


def parse_command(data, n_joints: int) -> tuple[list, list, int, int]:
    """Check one raw ``CommandPayload``; return ``(q, qd, seq, fence)`` or raise ``CommandRejected``.

    The rules of the schema (version 1, ``seq`` a non-negative integer, ``t`` a finite
    non-negative number, ``q`` and ``qd`` lists of finite numbers of magnitude at most
    ``MAX_ABS``; a little stricter: no string or boolean is taken for a number), plus the
    robot's joint count, checked with plain ``json`` and built-ins (no schema object: this
    runs for every command of every robot). ``q`` and ``qd`` are returned as lists; ``fence``
    is the command's fencing number, 0 when it has none (``CommandFence``).
    """
    if data is None or len(data) == 0:
        raise CommandRejected("size", "empty payload")
    if len(data) > MAX_COMMAND_BYTES:
        raise CommandRejected("size", f"payload of {len(data)} bytes exceeds {MAX_COMMAND_BYTES}")
    try:
        obj = orjson.loads(data)  # fast; refuses NaN / Infinity literals and non-UTF-8
    except (ValueError, TypeError):
        try:  # a refused payload: the plain decoder says why (a non-finite literal, or malformed)
            obj = _DECODE(data if isinstance(data, str) else bytes(data).decode("utf-8"))
        except CommandRejected:
            raise
        except (ValueError, RecursionError, TypeError) as exc:  # UnicodeDecodeError is a ValueError
            raise CommandRejected("schema", f"malformed JSON: {str(exc)[:100]}") from None
    if type(obj) is not dict:
        raise CommandRejected("schema", f"expected a JSON object, got {type(obj).__name__}")
    if not COMMAND_FIELDS.issuperset(obj):
        raise CommandRejected("schema", f"unknown field(s) {sorted(set(obj) - COMMAND_FIELDS)[:5]}")
    v = obj.get("v", 1)
    if type(v) is not int or v != 1:
        raise CommandRejected("schema", f"unsupported version v={v!r} (expected 1)")
    seq = obj.get("seq")
    if type(seq) is not int or not 0 <= seq < 2**63:
        raise CommandRejected("schema", f"seq must be a non-negative integer, got {seq!r}")
    t = obj.get("t")
    if type(t) is not float and type(t) is not int:
        raise CommandRejected("schema", f"t must be a number, got {t!r}")
    if not math.isfinite(t):
        raise CommandRejected("non_finite", "t is not finite")
    if t < 0:
        raise CommandRejected("schema", "t must not be negative")
    q, qd = obj.get("q"), obj.get("qd")
    if type(q) is not list or type(qd) is not list:
        raise CommandRejected("schema", "q and qd must be lists of numbers")
    if len(q) != n_joints or len(qd) != n_joints:
        raise CommandRejected("n_joints", f"q/qd have {len(q)}/{len(qd)} entries, the robot has {n_joints} joints")
    fence = obj.get("fence", 0)
    if type(fence) is not int or not 0 <= fence < 2**63:
        raise CommandRejected("schema", f"fence must be a non-negative integer, got {fence!r}")
    _check_numbers("q", q)
    _check_numbers("qd", qd)
    return q, qd, seq, fence


class CommandFence:
    """The robot's half of session ownership (docs/fleet.md, "Fencing"): the highest fencing
    number its commands have carried. A service that takes a session over claims it in the
    store with the next number, and every command it sends carries that number; a command
    with a lower one comes from a service whose ownership has ended (a stale service, across
    a partition) and is dropped (reason ``fence``). Commands without a number count as 0 (a
    single service that never hands over).

    Invariant: once a command of fence ``f`` has been admitted, no command of a fence below
    ``f`` is admitted again (until the robot process restarts).
    """

    __slots__ = ("highest",)

    def __init__(self) -> None:
        self.highest = 0

    def admit(self, fence: int) -> bool:
        """True when a command of ``fence`` may be followed (and ``fence`` is then the highest)."""
        if fence < self.highest:
            return False
        self.highest = fence
        return True


def state_format(n_joints: int) -> str:
    """``%``-template of a ``StatePayload`` of ``n_joints`` joints, filled by ``encode_state``.

    Values have 12 significant digits (a relative error below 5e-13, far below the tracking
    model's own): ``%.12g`` costs under half of ``%.17g`` and a third of ``repr``, and this runs
    for every state of every robot.
    """

    def floats(k: int) -> str:
        return ",".join(["%.12g"] * k)

    return (
        '{"v":1,"seq":%d,"t":%.17g,"q":['
        + floats(n_joints)
        + '],"qd":['
        + floats(n_joints)
        + '],"x":['
        + floats(3)
        + "]}"
    )


def encode_state(seq: int, t: float, q, qd, x, fmt: str | None = None) -> bytes:
    """JSON bytes of a ``StatePayload`` from sequences of finite floats (no schema object)."""
    fmt = fmt or state_format(len(q))
    return (fmt % (seq, t, *q, *qd, *x)).encode()


def effective_velocity_limits(robot) -> np.ndarray:
    """The model's velocity limits, ``FALLBACK_VELOCITY_LIMIT`` where it has none (or 0)."""
    v = np.asarray(robot.velocity_limits, dtype=float).copy()
    bad = ~np.isfinite(v) | (v <= 0)
    v[bad] = FALLBACK_VELOCITY_LIMIT
    return v
