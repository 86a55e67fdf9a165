"""Robot models: one interface over Pinocchio models.

Three kinds of robot share the :class:`Robot` interface (``docs/architecture.md``,
"Robot interface"):

``planar3``
    The paper's planar robot (Sec. III), built in code: three revolute
    joints about z, links of 1 m along x, limits +-pi rad and 10 rad/s, end-effector frame
    ``ee`` at the tip of link 3; the task space is the x-y plane (``task_dim = 2``).
``talos_left_arm``
    The 7-DOF humanoid arm (Sec. IV): the full Talos model
    (``talos_data/robots/talos_reduced.urdf`` from example-robot-data) reduced with
    ``pinocchio.buildReducedModel`` to ``arm_left_1_joint`` .. ``arm_left_7_joint``, every
    other joint locked at the neutral configuration (all zeros). End-effector frame
    ``gripper_left_base_link``, past the wrist, so all seven joints move it.
``urdf:<path>#<frame>``
    Any fixed-base URDF, all of its joints, end-effector ``<frame>``, ``task_dim = 3``;
    ``continuous`` joints become revolute joints limited to one turn either way.

Any of them can be narrowed to the joints that take part in a movement
(:func:`server.models.active_joints.with_active_joints`, e.g. a Panda without its two finger
joints): the others
are locked where they are held.

Parsed models are cached per process (``server/models/builders.py``); every :class:`Robot`
gets its own copy of the model and its own ``data``, so robots never share mutable state.
The geometry models (for a Meshcat visualizer) are loaded on first access, since parsing
Talos' meshes takes about a second, and are shared read-only between robots of the same kind.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Callable

import numpy as np
import pinocchio as pin

from server.models.builders import (
    PLANAR_EE,
    TALOS_EE_CANDIDATES,
    RobotError,
    example_robot_data_dir,
    planar3_model,
    talos_left_arm_model,
    urdf_model,
)

__all__ = [
    "JOINT_UNITS",
    "ROBOT_NAMES",
    "Robot",
    "RobotError",
    "example_robot_data_dir",
    "joint_kind",
    "load_robot",
]

ROBOT_NAMES = ("planar3", "talos_left_arm")
"""Names of the built-in robots (``load_robot`` also takes ``urdf:<path>#<frame>``)."""

JOINT_UNITS = {"revolute": "rad", "continuous": "rad", "prismatic": "m"}
"""Unit of a joint's position per kind (velocities: the same per second)."""

_URDF_PREFIX = "urdf:"
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


# --------------------------------------------------------------------------------------
# Stateless helpers
# --------------------------------------------------------------------------------------


def joint_kind(joint: pin.JointModel) -> str:
    """``"revolute"`` or ``"prismatic"`` for a 1-DOF Pinocchio joint model.

    Raises
    ------
    RobotError
        Any other joint (helical, universal, ...): the engine moves revolute and prismatic
        joints only. (A URDF ``continuous`` joint is made revolute when the URDF is loaded,
        ``builders.revolute_continuous_joints``; :class:`Robot` reports it ``"continuous"``.)
    """
    short = joint.shortname()
    if short.startswith("JointModelR") and joint.nq == 1:  # RX, RY, RZ, RevoluteUnaligned
        return "revolute"
    if short.startswith("JointModelP") and joint.nq == 1:  # PX, PY, PZ, PrismaticUnaligned
        return "prismatic"
    raise RobotError(f"joint type {short} is not supported (only revolute and prismatic joints)")


def chain_reach(model: pin.Model, frame_id: int) -> float:
    """Upper bound of the distance from the first joint of the frame's chain to the frame.

    The sum of the link lengths along the chain: the norm of every joint placement after the
    first (each relative to its parent joint), of the frame's placement in its joint, and the
    largest travel of each prismatic joint on the chain. By the triangle inequality no
    configuration puts the frame farther from the first joint's origin.
    """
    frame = model.frames[frame_id]
    total = float(np.linalg.norm(frame.placement.translation))
    joint = int(frame.parentJoint)
    while joint > 0:
        if model.parents[joint] > 0:
            total += float(np.linalg.norm(model.jointPlacements[joint].translation))
        if model.joints[joint].nq == 1 and joint_kind(model.joints[joint]) == "prismatic":
            i = model.joints[joint].idx_q
            travel = max(abs(model.lowerPositionLimit[i]), abs(model.upperPositionLimit[i]))
            total += float(travel) if np.isfinite(travel) else 0.0
        joint = int(model.parents[joint])
    return total


# --------------------------------------------------------------------------------------
# The Robot interface
# --------------------------------------------------------------------------------------


class Robot:
    """One robot: a Pinocchio model, its limits and its end-effector kinematics.

    Not built directly: use :func:`load_robot`.

    Attributes
    ----------
    name : str
        ``"planar3"``, ``"talos_left_arm"`` or ``"urdf:<path>#<frame>"``;
        ``load_robot(robot.name)`` rebuilds the same robot in another process.
    n_joints : int
        Number of joints (= ``model.nq`` = ``model.nv``).
    joint_names : list of str
    lower_limits, upper_limits, velocity_limits : numpy.ndarray
        ``(n_joints,)`` position limits (rad or m) and velocity limits (rad/s or m/s).
    task_dim : int
        Dimension of the task space: 2 for ``planar3`` (x-y), 3 otherwise.
    model, data : pinocchio.Model, pinocchio.Data
        The kinematic model (this robot's own copy) and its work data.
    visual_model, collision_model : pinocchio.GeometryModel
        Geometry for drawing and collision checks, loaded on first access and shared
        read-only between robots of the same kind.
    ee_frame : str
        Name of the end-effector frame; ``ee_frame_id`` is its index in ``model.frames``.
    joint_kinds : tuple of str
        ``"revolute"``, ``"continuous"`` (a URDF continuous joint, limited to one turn either
        way, ``builders.CONTINUOUS_LIMIT``) or ``"prismatic"`` per joint (model order).
    joint_units : tuple of str
        ``"rad"`` (revolute, continuous) or ``"m"`` (prismatic) per joint.
    reach : float
        Metres: an upper bound of the end-effector's distance from the first joint, the sum
        of the link lengths along its chain (:func:`chain_reach`). planar3: 3.0.
    parent_joint_names, active_indices, q_hold
        For a robot narrowed by :func:`~server.models.active_joints.with_active_joints`; here
        every joint takes part: ``parent_joint_names == joint_names``, ``active_indices ==
        arange(n_joints)``, ``q_hold == neutral()``, and :meth:`expand` / :meth:`restrict`
        only check the shape.
    """

    def __init__(
        self,
        name: str,
        model: pin.Model,
        ee_frame: str,
        task_dim: int,
        geometry: Callable[[], tuple[pin.GeometryModel, pin.GeometryModel]],
        continuous: Sequence[str] = (),
    ) -> None:
        if model.nq != model.nv:
            raise RobotError(
                f"robot {name!r} has joints with nq != nv (spherical, planar or free "
                "joints); only 1-DOF revolute, continuous and prismatic joints are supported"
            )
        if not model.existFrame(ee_frame):
            raise RobotError(f"robot {name!r} has no frame {ee_frame!r}")
        self.name = name
        self.model = model
        self.data = model.createData()
        self.n_joints = int(model.nq)
        self.joint_names = [str(n) for n in list(model.names)[1:]]
        self.lower_limits = np.array(model.lowerPositionLimit, dtype=float)
        self.upper_limits = np.array(model.upperPositionLimit, dtype=float)
        self.velocity_limits = np.array(model.velocityLimit, dtype=float)
        self.task_dim = int(task_dim)
        self.ee_frame = ee_frame
        self.ee_frame_id = int(model.getFrameId(ee_frame))
        self._geometry = geometry
        self.joint_kinds = tuple(
            "continuous" if model.names[j] in continuous else joint_kind(model.joints[j])
            for j in range(1, model.njoints)
        )
        self.joint_units = tuple(JOINT_UNITS[kind] for kind in self.joint_kinds)
        self.reach = chain_reach(model, self.ee_frame_id)

    def __repr__(self) -> str:
        return (
            f"Robot(name={self.name!r}, n_joints={self.n_joints}, task_dim={self.task_dim}, ee_frame={self.ee_frame!r})"
        )

    # Geometry is loaded lazily (Talos' meshes take about a second to parse).
    @property
    def visual_model(self) -> pin.GeometryModel:
        """Visual geometry model (loaded on first access, shared read-only)."""
        return self._geometry()[0]

    @property
    def collision_model(self) -> pin.GeometryModel:
        """Collision geometry model (loaded on first access, shared read-only)."""
        return self._geometry()[1]

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise RobotError(f"robot {self.name!r} expects {self.n_joints} joint positions, got shape {q.shape}")
        return q

    def ee_position(self, q) -> np.ndarray:
        """End-effector position in the base frame.

        Parameters
        ----------
        q : array_like, shape (n_joints,)

        Returns
        -------
        numpy.ndarray, shape (3,)
            A fresh array.
        """
        q = self._check_q(q)
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.ee_frame_id).translation.copy()

    def ee_position_unchecked(self, q: np.ndarray) -> np.ndarray:
        """``ee_position`` without the input check, for hot loops (the robot simulator).

        ``q`` must already be a float64 array of shape ``(n_joints,)``: nothing is checked
        or converted. Returns a fresh ``(3,)`` array.
        """
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.ee_frame_id).translation.copy()

    def kinematics(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Task-space position and position Jacobian of the end-effector, one FK pass.

        Called every control tick, so it is kept lean (about 3 us for the 7-DOF arm).

        Parameters
        ----------
        q : array_like, shape (n_joints,)

        Returns
        -------
        x_task : numpy.ndarray, shape (task_dim,)
            The first ``task_dim`` Cartesian coordinates of the end-effector frame.
        J_task : numpy.ndarray, shape (task_dim, n_joints)
            The matching rows of the frame's linear Jacobian, expressed in the
            LOCAL_WORLD_ALIGNED frame (origin at the end-effector, axes of the base), so
            ``x_task' = J_task q'``.

        Both arrays are fresh (never reused buffers) and C-contiguous.
        """
        q = self._check_q(q)
        model, data, fid, m = self.model, self.data, self.ee_frame_id, self.task_dim
        # computeFrameJacobian runs forward kinematics itself; updateFramePlacement then
        # only composes the parent joint placement with the frame's (no second FK pass).
        J = pin.computeFrameJacobian(model, data, q, fid, _LWA)
        # .translation is a view into data.oMf[fid]: copy it, the next call overwrites it.
        x = pin.updateFramePlacement(model, data, fid).translation[:m].copy()
        return x, np.ascontiguousarray(J[:m])

    def ee_path(self, positions) -> np.ndarray:
        """End-effector positions of a sequence of joint configurations.

        Parameters
        ----------
        positions : array_like, shape (T, n_joints)

        Returns
        -------
        numpy.ndarray, shape (T, 3)
        """
        Q = np.asarray(positions, dtype=float)
        if Q.ndim != 2 or Q.shape[1] != self.n_joints:
            raise RobotError(
                f"robot {self.name!r} expects positions of shape (T, {self.n_joints}), got shape {Q.shape}"
            )
        model, data, fid = self.model, self.data, self.ee_frame_id
        out = np.empty((Q.shape[0], 3))
        for k, q in enumerate(Q):
            pin.forwardKinematics(model, data, q)
            out[k] = pin.updateFramePlacement(model, data, fid).translation
        return out

    def clamp(self, q) -> np.ndarray:
        """Joint positions clipped to ``[lower_limits, upper_limits]`` (a fresh array)."""
        q = self._check_q(q)
        return np.clip(q, self.lower_limits, self.upper_limits)

    def neutral(self) -> np.ndarray:
        """Pinocchio's neutral configuration clipped into the position limits (a fresh array)."""
        return np.clip(np.asarray(pin.neutral(self.model), dtype=float), self.lower_limits, self.upper_limits)

    def within_limits(self, q, tol: float = 0.0) -> bool:
        """True if every joint of ``q`` is inside its position limits (up to ``tol``)."""
        q = self._check_q(q)
        return bool(np.all(q >= self.lower_limits - tol) and np.all(q <= self.upper_limits + tol))

    # ---------------------------------------------------------------- active joints
    @property
    def parent_joint_names(self) -> list[str]:
        """Every joint of the robot this one was narrowed from (here: its own joints)."""
        return list(self.joint_names)

    @property
    def active_indices(self) -> np.ndarray:
        """Indices of this robot's joints among ``parent_joint_names`` (here: all)."""
        return np.arange(self.n_joints)

    @property
    def q_hold(self) -> np.ndarray:
        """Full-length configuration the held joints are locked at (here: ``neutral()``)."""
        return self.neutral()

    def expand(self, q_active) -> np.ndarray:
        """Full configuration(s) of the parent from this robot's joints (here: a checked copy).

        ``q_active`` may have leading axes, ``(..., n_joints)``.
        """
        return trailing_axis(q_active, self.n_joints, self.name).copy()

    def restrict(self, q_full) -> np.ndarray:
        """This robot's joints of full configuration(s) ``(..., n_parent)`` (here: a copy)."""
        return trailing_axis(q_full, len(self.parent_joint_names), self.name).copy()


def trailing_axis(q, n: int, name: str) -> np.ndarray:
    """``q`` as floats, checked to have ``n`` entries on its last axis."""
    try:
        q = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        raise RobotError(f"robot {name!r} expects {n} joint positions (numbers), got {type(q).__name__}") from None
    if q.ndim == 0 or q.shape[-1] != n:
        raise RobotError(f"robot {name!r} expects {n} joint positions (last axis), got shape {q.shape}")
    return q


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------


def load_robot(name: str, *, urdf: str | None = None, ee_frame: str | None = None) -> Robot:
    """Load a robot by name.

    Parameters
    ----------
    name : str
        ``"planar3"``, ``"talos_left_arm"``, ``"urdf:<path>#<frame>"`` (``#<frame>``
        optional), or any label (e.g. ``"custom"``) together with ``urdf=``. A built-in
        name may also carry a frame, ``"talos_left_arm#wrist_left_ft_tool_link"``.
    urdf : str, optional
        Path of a URDF file; all its joints are used and ``task_dim`` is 3.
    ee_frame : str, optional
        End-effector frame; overrides a frame given in ``name``. Defaults: ``ee``
        (planar3), ``gripper_left_base_link`` (talos_left_arm, or
        ``wrist_left_ft_tool_link`` if absent), the last body frame of the model (URDF).

    Returns
    -------
    Robot
        A new robot with its own model copy and data. Its ``name`` is canonical: the
        built-in name (with ``#frame`` only for a non-default frame) or
        ``"urdf:<absolute path>#<frame>"``.

    Raises
    ------
    RobotError
        Unknown robot name, missing or unparsable URDF file, unknown frame.
    """
    _check_loadable_name(name)
    if urdf is None and name.startswith(_URDF_PREFIX):
        urdf, ee_frame = _urdf_in_name(name, ee_frame)
    elif urdf is None:
        return _built_in_robot(name, ee_frame)
    elif name.partition("#")[0] in ROBOT_NAMES:
        raise RobotError(f"robot {name!r} is built in; give another name with urdf=")
    return _urdf_robot(urdf, ee_frame)


def _check_loadable_name(name) -> None:
    """Refuse a name that is not a string, and the name of a narrowed robot."""
    if not isinstance(name, str):
        raise RobotError(f"robot name must be a string, got {type(name).__name__}")
    if name.endswith("]") and "[" in name:
        raise RobotError(
            f"robot {name!r} is narrowed to some of its joints (with_active_joints): "
            "load the robot it was narrowed from and name its active joints again"
        )


def _urdf_in_name(name: str, ee_frame: str | None) -> tuple[str, str | None]:
    """The URDF path and the end-effector frame of ``urdf:<path>#<frame>`` (``ee_frame`` first)."""
    urdf = name[len(_URDF_PREFIX) :]
    if "#" in urdf:
        urdf, frame_in_name = urdf.rsplit("#", 1)
        ee_frame = ee_frame or frame_in_name or None
    if not urdf:
        raise RobotError(f"robot name {name!r} has no URDF path (expected urdf:<path>#<frame>)")
    return urdf, ee_frame


def _built_in_robot(name: str, ee_frame: str | None) -> Robot:
    """A built-in robot by ``name`` (``<base>`` or ``<base>#<frame>``; ``ee_frame`` first)."""
    base, _, frame_in_name = name.partition("#")
    if base not in ROBOT_NAMES:
        raise RobotError(f"unknown robot {name!r}; known: {', '.join(ROBOT_NAMES)}, or urdf:<path>#<frame>")
    ee_frame = ee_frame or frame_in_name or None
    if base == "planar3":
        return _make(base, planar3_model(), ee_frame, PLANAR_EE, 2)
    model, geometry = talos_left_arm_model()
    default = next((f for f in TALOS_EE_CANDIDATES if model.existFrame(f)), None)
    if default is None:
        frames = ", ".join(TALOS_EE_CANDIDATES)
        raise RobotError(f"Talos model has none of the frames {frames}")
    return _make(base, (model, geometry), ee_frame, default, 3)


def _urdf_robot(urdf: str, ee_frame: str | None) -> Robot:
    """The robot of a URDF file, all its joints; end-effector ``ee_frame`` or the last body frame."""
    path = os.path.abspath(os.path.expanduser(urdf))
    if not os.path.isfile(path):
        raise RobotError(f"URDF file not found: {path}")
    model, geometry, continuous = urdf_model(path, os.path.getmtime(path))
    default = _last_body_frame(model)
    frame = ee_frame or default
    if not model.existFrame(frame):
        raise RobotError(f"URDF {path} has no frame {frame!r}")
    return Robot(f"{_URDF_PREFIX}{path}#{frame}", pin.Model(model), frame, 3, geometry, continuous)


def _make(base: str, built, ee_frame: str | None, default: str, task_dim: int) -> Robot:
    model, geometry = built
    frame = ee_frame or default
    if not model.existFrame(frame):
        raise RobotError(f"robot {base!r} has no frame {frame!r}")
    name = base if frame == default else f"{base}#{frame}"
    return Robot(name, pin.Model(model), frame, task_dim, geometry)


def _last_body_frame(model: pin.Model) -> str:
    for frame in reversed(list(model.frames)):
        if frame.type == pin.FrameType.BODY:
            return str(frame.name)
    return str(model.frames[len(model.frames) - 1].name)
