"""What every schema of the wire is built of: the version, the bounds, the field types, the bases.

Validation lives in the schemas, not in their callers:

* every float is finite (``allow_inf_nan=False``) and bounded in magnitude (``MAX_ABS``; time
  stamps are not capped);
* every list has bounded length (``MAX_JOINTS`` joints, 2-D or 3-D points, ...).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from server.wire.keys import ID_PATTERN

VERSION = 1

#: Largest raw payload accepted on any door (Zenoh sample, RPC query, REST body, WS message).
MAX_PAYLOAD_BYTES = 1 << 20  # 1 MiB
#: Largest number of joints of any robot.
MAX_JOINTS = 64
#: Largest number of gestures in one batch (REST / RPC).
MAX_GESTURES = 1000
#: Largest number of calibration point pairs.
MAX_CALIBRATION_POINTS = 1000
#: Largest magnitude of a coordinate or joint value accepted (time stamps are not capped).
MAX_ABS = 1.0e6

Finite = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_ABS, le=MAX_ABS)]
#: A clock reading in seconds: finite and non-negative, but not capped (a service runs for
#: months: 1e6 s is only 11.6 days).
Timestamp = Annotated[float, Field(allow_inf_nan=False, ge=0.0)]
Positive = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=MAX_ABS)]
Identifier = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
Name = Annotated[str, StringConstraints(min_length=1, max_length=200, strip_whitespace=True)]
Token = Annotated[str, StringConstraints(max_length=512)]
JointVector = Annotated[list[Finite], Field(min_length=1, max_length=MAX_JOINTS)]
Point = Annotated[list[Finite], Field(min_length=2, max_length=3)]  # x-y or x-y-z, metres
Point3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
SeqNo = Annotated[int, Field(ge=0, le=2**63 - 1)]
#: A gesture's lease: how long it holds without being renewed, milliseconds (default: the
#: service's stale-gesture timeout, 200 ms). A client whose sends may stall (a starved browser
#: page) asks for more, up to ``MAX_LEASE_MS``; a release ends it at once.
MIN_LEASE_MS, MAX_LEASE_MS = 10, 1000
LeaseMs = Annotated[
    int,
    Field(
        ge=MIN_LEASE_MS,
        le=MAX_LEASE_MS,
        description=(
            f"how long this gesture holds without a renewal, ms ({MIN_LEASE_MS}-{MAX_LEASE_MS}; default: the "
            "service's stale-gesture timeout, 200 ms); a release ends it at once"
        ),
    ),
]


class OutputModel(BaseModel):
    """Base of the schemas the service produces (telemetry, session state, RPC replies): finite
    floats; unknown fields are ignored, so a newer service does not break an older client."""

    model_config = ConfigDict(allow_inf_nan=False, extra="ignore", strict=False, frozen=False)


class InputModel(OutputModel):
    """Base of every schema received from a client or a robot (every door: REST, WebSocket,
    Zenoh): an unknown field is an error (422 / dropped and counted), and nothing is coerced:
    no string or boolean is taken for a number, no number for a string (pydantic strict mode;
    an integer is still a valid float: JSON ``1`` for ``1.0``)."""

    model_config = ConfigDict(allow_inf_nan=False, extra="forbid", strict=True)


class RequestModel(InputModel):
    """Base of request models (REST bodies == RPC args)."""


def version_field():
    """The ``v`` field of a payload: its schema version."""
    return Field(VERSION, description="schema version")


__all__ = [
    "VERSION",
    "MAX_PAYLOAD_BYTES",
    "MAX_JOINTS",
    "MAX_GESTURES",
    "MAX_CALIBRATION_POINTS",
    "MAX_ABS",
    "MIN_LEASE_MS",
    "MAX_LEASE_MS",
    "Finite",
    "Timestamp",
    "Positive",
    "Identifier",
    "Name",
    "Token",
    "JointVector",
    "Point",
    "Point3",
    "SeqNo",
    "LeaseMs",
    "OutputModel",
    "InputModel",
    "RequestModel",
    "version_field",
]
