"""Gestures: Zenoh ``coach/robot/<rid>/gesture``, REST batches, WebSocket messages.

The task dimension of a point gesture needs the robot's model: the receiver checks it
(``check_task_vector``).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

from pydantic import Field, TypeAdapter, model_validator

from server.wire.envelope import ProtocolError, decode
from server.wire.schema import InputModel, LeaseMs, Point, Point3, SeqNo, version_field


class PointGesture(InputModel):
    """A gesture already given as a field origin ``o`` and direction ``d`` in the robot base frame.

    ``o`` and ``d`` have 2 (x-y, planar robots) or 3 entries; ``d`` must not be zero and is
    normalised by the service (the field strength is gamma).
    """

    v: Literal[1] = version_field()
    kind: Literal["point"] = "point"
    o: Point
    d: Point
    seq: SeqNo | None = Field(None, description="client sequence number, echoed in commands / telemetry")
    lease_ms: LeaseMs | None = None

    @model_validator(mode="after")
    def _check(self):
        if len(self.o) != len(self.d):
            raise ValueError(f"o has {len(self.o)} entries but d has {len(self.d)}")
        if math.sqrt(sum(c * c for c in self.d)) < 1e-9:
            raise ValueError("d must not be the zero vector")
        return self


class Hand(InputModel):
    """Wrist and elbow of one hand in the sensor frame, metres."""

    wrist: Point3
    elbow: Point3


class SkeletonGesture(InputModel):
    """Wrist and elbow of the left and/or right hand, in the sensor frame (mapped through the
    session's calibration; the hand whose wrist is nearer the end-effector is active:
    right pushes, left pulls)."""

    v: Literal[1] = version_field()
    kind: Literal["skeleton"] = "skeleton"
    left: Hand | None = None
    right: Hand | None = None
    seq: SeqNo | None = None
    lease_ms: LeaseMs | None = None

    @model_validator(mode="after")
    def _one_hand(self):
        if self.left is None and self.right is None:
            raise ValueError("a skeleton gesture needs at least one hand (left or right)")
        return self


class ReleaseGesture(InputModel):
    """The coach lets go: the field is switched off at once."""

    v: Literal[1] = version_field()
    kind: Literal["release"] = "release"
    seq: SeqNo | None = None


Gesture = Annotated[Union[PointGesture, SkeletonGesture, ReleaseGesture], Field(discriminator="kind")]
GestureAdapter: TypeAdapter = TypeAdapter(Gesture)


def decode_gesture(data) -> PointGesture | SkeletonGesture | ReleaseGesture:
    """Parse one gesture (any kind)."""
    return decode(GestureAdapter, data)


def check_task_vector(name: str, values, task_dim: int) -> None:
    """Accept a task-frame point of the robot's task dimension (or 3-D for a 2-D robot, z ignored)."""
    if len(values) == task_dim or (task_dim == 2 and len(values) == 3):
        return
    raise ProtocolError(f"{name}: {len(values)} entries, this robot's task space has {task_dim}")


__all__ = [
    "PointGesture",
    "Hand",
    "SkeletonGesture",
    "ReleaseGesture",
    "Gesture",
    "GestureAdapter",
    "decode_gesture",
    "check_task_vector",
]
