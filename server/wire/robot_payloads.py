"""Robot <-> service payloads: the robot publishes its state and answers its info (model,
limits, how it is linked); the service commands it.

A check that needs a robot model (``len(q) == n_joints`` of a given robot) is the receiver's
(``server.wire.robot_io`` on the robot's side).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, StringConstraints, model_validator

from server.wire.schema import (
    MAX_ABS,
    MAX_JOINTS,
    Identifier,
    InputModel,
    JointVector,
    Name,
    Point3,
    SeqNo,
    Timestamp,
    version_field,
)


class StatePayload(InputModel):
    """``coach/robot/<rid>/state``: the robot's measured joint state, 500 Hz."""

    v: Literal[1] = version_field()
    seq: SeqNo
    t: Timestamp = Field(description="robot clock, seconds")
    q: JointVector = Field(description="joint positions, rad")
    qd: JointVector = Field(description="joint velocities, rad/s")
    x: Point3 = Field(description="end-effector position in the base frame, m")

    @model_validator(mode="after")
    def _same_length(self):
        if len(self.q) != len(self.qd):
            raise ValueError(f"q has {len(self.q)} entries but qd has {len(self.qd)}")
        return self


class CommandPayload(InputModel):
    """``coach/robot/<rid>/command``: the commanded joint state, 500 Hz.

    ``gesture_seq`` is the sequence number of the latest gesture the command reflects (the
    ``seq`` of the last gesture applied to the loop before this tick), or None; it lets a
    client measure gesture-to-command latency.
    """

    v: Literal[1] = version_field()
    seq: SeqNo
    t: Timestamp = Field(description="service clock (monotonic), seconds")
    q: JointVector
    qd: JointVector
    gesture_seq: SeqNo | None = None
    fence: SeqNo = Field(
        0,
        description="the sending service's fencing number for this session (docs/fleet.md): a robot drops "
        "commands of a number below the highest it has taken",
    )

    @model_validator(mode="after")
    def _same_length(self):
        if len(self.q) != len(self.qd):
            raise ValueError(f"q has {len(self.q)} entries but qd has {len(self.qd)}")
        return self


#: Why a ROS 2 robot's driver dropped a message (``RobotLink.dropped``; docs/ros2.md, "Faults").
LINK_DROP_CAUSES = (
    "cdr",
    "type_hash",
    "non_finite",
    "length",
    "missing_joint",
    "other_publisher",
    "attachment",
    "description",
    "command",
)


class RobotLink(InputModel):
    """How a robot that is not simulated reaches the fabric: a ROS 2 robot's driver (``dmp-coach
    ros2``, docs/ros2.md) reports its ROS 2 side and the link's figures at the time of the query."""

    kind: Literal["ros2"] = "ros2"
    domain: int = Field(0, ge=0, le=232)
    namespace: Annotated[str, StringConstraints(max_length=200)] = ""
    node: Annotated[str, StringConstraints(max_length=200)] = ""
    joint_states: Annotated[str, StringConstraints(max_length=400)] = Field(description="JointState topic")
    commands: Annotated[str, StringConstraints(max_length=400)] = Field(description="Float64MultiArray topic")
    description: Annotated[str, StringConstraints(max_length=400)] = Field(
        "", description="where the model came from: the robot_description topic or a URDF file"
    )
    state_rate_hz: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=MAX_ABS)] | None = None
    state_age_s: Annotated[float, Field(allow_inf_nan=False, ge=0.0)] | None = Field(
        None, description="seconds since the last valid joint state (None: none yet)"
    )
    states: SeqNo = 0
    commands_sent: SeqNo = 0
    dropped: dict[Annotated[str, StringConstraints(max_length=40)], SeqNo] = Field(
        default_factory=dict, max_length=32, description="dropped messages by cause (LINK_DROP_CAUSES)"
    )


class RobotInfo(InputModel):
    """``coach/robot/<rid>/info`` (queryable of the robot): its model and limits; ``link`` only
    for a robot reached through a driver (ROS 2), None for a simulated one."""

    v: Literal[1] = version_field()
    robot_id: Identifier
    model: Name = Field(description='robot model name, e.g. "planar3"')
    n_joints: int = Field(ge=1, le=MAX_JOINTS)
    joint_names: list[Name] = Field(max_length=MAX_JOINTS)
    lower: JointVector
    upper: JointVector
    velocity_limit: JointVector
    active_joints: list[Name] | None = Field(
        None,
        max_length=MAX_JOINTS,
        description=("the joints coaching moves (`sim --joints`); the others are held; null: every joint"),
    )
    link: RobotLink | None = None

    @model_validator(mode="after")
    def _dimensions(self):
        for name in ("joint_names", "lower", "upper", "velocity_limit"):
            if len(getattr(self, name)) != self.n_joints:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries, expected n_joints={self.n_joints}")
        unknown = sorted(set(self.active_joints or ()) - set(self.joint_names))
        if unknown:
            raise ValueError(f"active_joints names joints the robot does not have: {', '.join(unknown)}")
        return self


__all__ = ["StatePayload", "CommandPayload", "LINK_DROP_CAUSES", "RobotLink", "RobotInfo"]
