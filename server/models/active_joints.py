"""Robots narrowed to the joints that take part in a movement (:func:`with_active_joints`).

A gripper's fingers, a humanoid's other limbs: joints the coaching does not move are locked
where they are held (``pinocchio.buildReducedModel``), so learning, the Jacobian mapping and
the limiter's checks see only the active joints; :meth:`ActiveJointsRobot.expand` and
:meth:`~ActiveJointsRobot.restrict` convert to and from the full configuration the robot
itself publishes and takes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Callable

import numpy as np
import pinocchio as pin

from server.models.builders import LazyGeometry, RobotError
from server.models.robots import Robot, trailing_axis

__all__ = ["ActiveJointsRobot", "with_active_joints"]


def _active_names(names, joints: list[str], robot: str) -> list[str]:
    if isinstance(names, str) or not isinstance(names, Sequence) or not all(isinstance(n, str) for n in names):
        raise RobotError(f"active joints must be a list of joint names, got {names!r}")
    if not names:
        raise RobotError(f"robot {robot!r}: name at least one active joint")
    duplicates = sorted({n for n in names if list(names).count(n) > 1})
    if duplicates:
        raise RobotError(f"robot {robot!r}: active joints named twice: {', '.join(duplicates)}")
    unknown = [n for n in names if n not in joints]
    if unknown:
        raise RobotError(
            f"robot {robot!r} has no joint {', '.join(map(repr, unknown))}; its joints: {', '.join(joints)}"
        )
    return [j for j in joints if j in names]  # the model's order


class ActiveJointsRobot(Robot):
    """A robot narrowed to the joints that take part; the others are locked at ``q_hold``.

    Built by :func:`with_active_joints`. Everything of :class:`Robot` concerns the active
    joints; :meth:`expand` and :meth:`restrict` convert to and from the parent's configuration.

    Attributes
    ----------
    parent : Robot
        The robot with every joint.
    parent_joint_names : list of str
    active_indices : numpy.ndarray of int
        Indices of the active joints among the parent's.
    q_hold : numpy.ndarray
        Full-length configuration; the held joints' entries are where they are locked.
    """

    def __init__(self, parent: Robot, names: Sequence[str], q_hold=None) -> None:
        if isinstance(parent, ActiveJointsRobot):
            parent = parent.parent  # narrowing again starts from every joint
        active = _active_names(names, parent.joint_names, parent.name)
        hold = parent.neutral() if q_hold is None else trailing_axis(q_hold, parent.n_joints, parent.name)
        if hold.ndim != 1 or not np.all(np.isfinite(hold)):
            raise RobotError(f"robot {parent.name!r}: q_hold must be {parent.n_joints} finite numbers")
        hold = np.clip(hold, parent.lower_limits, parent.upper_limits)
        locked = [parent.model.getJointId(j) for j in parent.joint_names if j not in active]
        model = pin.buildReducedModel(parent.model, locked, hold)
        held = [f"{hold[i]:.6g}" for i, j in enumerate(parent.joint_names) if j not in active]
        name = f"{parent.name}[{','.join(active)}{'; held ' + ','.join(held) if held else ''}]"
        continuous = [j for j, kind in zip(parent.joint_names, parent.joint_kinds) if kind == "continuous"]
        super().__init__(
            name, model, parent.ee_frame, parent.task_dim, _reduced_geometry(parent, locked, hold), continuous
        )
        self.parent = parent
        self._active = np.array([parent.joint_names.index(j) for j in active], dtype=int)
        self._hold = hold

    @property
    def parent_joint_names(self) -> list[str]:
        return list(self.parent.joint_names)

    @property
    def active_indices(self) -> np.ndarray:
        return self._active.copy()

    @property
    def q_hold(self) -> np.ndarray:
        return self._hold.copy()

    def expand(self, q_active) -> np.ndarray:
        """Full configuration(s) ``(..., n_parent)``: the held joints at ``q_hold``."""
        q = trailing_axis(q_active, self.n_joints, self.name)
        full = np.broadcast_to(self._hold, q.shape[:-1] + self._hold.shape).copy()
        full[..., self._active] = q
        return full

    def restrict(self, q_full) -> np.ndarray:
        """The active joints of full configuration(s) ``(..., n_parent)``."""
        return trailing_axis(q_full, self.parent.n_joints, self.name)[..., self._active].copy()


def with_active_joints(robot: Robot, names: Sequence[str], q_hold=None) -> ActiveJointsRobot:
    """``robot`` over only the joints ``names``, the others locked at ``q_hold``.

    The kinematic model is reduced with ``pinocchio.buildReducedModel`` (the locked
    joints become fixed placements), so the Jacobian, the limits and every check of the
    result concern the active joints only. The active joints keep the model's order,
    whatever the order of ``names``.

    Parameters
    ----------
    robot : Robot
        The robot with every joint, or one already narrowed (narrowing again starts from
        every joint of its parent).
    names : sequence of str
        Joints that take part (at least one, no duplicates, all of the robot's).
    q_hold : array_like, shape (n_joints,), optional
        Full configuration the other joints are held at (their values only are used;
        clipped into the limits). Default: the robot's
        :meth:`~server.models.robots.Robot.neutral`, or a narrowed robot's own ``q_hold``.

    Returns
    -------
    ActiveJointsRobot
        Named ``"<robot name>[<active joints, comma-separated>]"``, with ``; held
        <values>`` before the ``]`` when joints are held, so robots held differently
        never share a name. ``load_robot`` does not rebuild it (the held values are the
        caller's): load the parent and narrow it again.

    Raises
    ------
    RobotError
        Not a list of names, empty, duplicates, unknown joints, a ``q_hold`` of the
        wrong length or not finite.
    """
    if isinstance(robot, ActiveJointsRobot) and q_hold is None:
        q_hold = robot.q_hold
    return ActiveJointsRobot(robot, names, q_hold)


def _reduced_geometry(parent: Robot, locked: list[int], hold: np.ndarray) -> Callable:
    """The parent's geometry reduced like its model (lazily, on first access)."""

    def build():
        visual, collision = parent.visual_model, parent.collision_model
        try:
            _, (visual_r, collision_r) = pin.buildReducedModel(parent.model, [visual, collision], locked, hold)
        except Exception:  # a geometry that does not fit the model: draw nothing
            return pin.GeometryModel(), pin.GeometryModel()
        return visual_r, collision_r

    return LazyGeometry(build)
