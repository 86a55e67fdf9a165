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
    Any fixed-base URDF, all of its joints, end-effector ``<frame>``, ``task_dim = 3``.

Parsed models are cached per process; every :class:`Robot` gets its own copy of the model
and its own ``data``, so robots never share mutable state. The geometry models (for a
Meshcat visualizer) are loaded on first access, since parsing Talos' meshes takes about a
second, and are shared read-only between robots of the same kind.
"""

from __future__ import annotations

import os
import site
import sys
import threading
import warnings
from functools import lru_cache
from typing import Callable

import numpy as np
import pinocchio as pin

__all__ = [
    "ROBOT_NAMES",
    "Robot",
    "RobotError",
    "example_robot_data_dir",
    "load_robot",
]

ROBOT_NAMES = ("planar3", "talos_left_arm")
"""Names of the built-in robots (``load_robot`` also takes ``urdf:<path>#<frame>``)."""

_URDF_PREFIX = "urdf:"
_PLANAR_EE = "ee"
_TALOS_URDF = "talos_data/robots/talos_reduced.urdf"
_TALOS_ARM_JOINTS = tuple(f"arm_left_{i}_joint" for i in range(1, 8))
_TALOS_EE_CANDIDATES = ("gripper_left_base_link", "wrist_left_ft_tool_link")
_ERD_SUFFIX = os.path.join("cmeel.prefix", "share", "example-robot-data", "robots")
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class RobotError(ValueError):
    """A robot cannot be loaded or was given bad input (one-line message)."""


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
    """

    def __init__(
        self,
        name: str,
        model: pin.Model,
        ee_frame: str,
        task_dim: int,
        geometry: Callable[[], tuple[pin.GeometryModel, pin.GeometryModel]],
    ) -> None:
        if model.nq != model.nv:
            raise RobotError(
                f"robot {name!r} has joints with nq != nv (continuous, spherical or free "
                "joints); only 1-DOF revolute and prismatic joints are supported"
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

    def __repr__(self) -> str:
        return (
            f"Robot(name={self.name!r}, n_joints={self.n_joints}, "
            f"task_dim={self.task_dim}, ee_frame={self.ee_frame!r})"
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
            raise RobotError(
                f"robot {self.name!r} expects {self.n_joints} joint positions, "
                f"got shape {q.shape}"
            )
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
                f"robot {self.name!r} expects positions of shape (T, {self.n_joints}), "
                f"got shape {Q.shape}"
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
        return np.clip(np.asarray(pin.neutral(self.model), dtype=float), self.lower_limits,
                       self.upper_limits)

    def within_limits(self, q, tol: float = 0.0) -> bool:
        """True if every joint of ``q`` is inside its position limits (up to ``tol``)."""
        q = self._check_q(q)
        return bool(np.all(q >= self.lower_limits - tol) and np.all(q <= self.upper_limits + tol))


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
    if not isinstance(name, str):
        raise RobotError(f"robot name must be a string, got {type(name).__name__}")
    if urdf is None and name.startswith(_URDF_PREFIX):
        urdf = name[len(_URDF_PREFIX):]
        if "#" in urdf:
            urdf, frame_in_name = urdf.rsplit("#", 1)
            ee_frame = ee_frame or frame_in_name or None
        if not urdf:
            raise RobotError(f"robot name {name!r} has no URDF path (expected urdf:<path>#<frame>)")
    elif urdf is None:
        base, _, frame_in_name = name.partition("#")
        if base not in ROBOT_NAMES:
            raise RobotError(
                f"unknown robot {name!r}; known: {', '.join(ROBOT_NAMES)}, or urdf:<path>#<frame>"
            )
        ee_frame = ee_frame or frame_in_name or None
        if base == "planar3":
            return _make(base, _planar3(), ee_frame, _PLANAR_EE, 2)
        model, geometry = _talos_left_arm()
        default = next((f for f in _TALOS_EE_CANDIDATES if model.existFrame(f)), None)
        if default is None:
            frames = ", ".join(_TALOS_EE_CANDIDATES)
            raise RobotError(f"Talos model has none of the frames {frames}")
        return _make(base, (model, geometry), ee_frame, default, 3)
    elif name.partition("#")[0] in ROBOT_NAMES:
        raise RobotError(f"robot {name!r} is built in; give another name with urdf=")

    path = os.path.abspath(os.path.expanduser(urdf))
    if not os.path.isfile(path):
        raise RobotError(f"URDF file not found: {path}")
    model, geometry = _urdf_model(path, os.path.getmtime(path))
    default = _last_body_frame(model)
    frame = ee_frame or default
    if not model.existFrame(frame):
        raise RobotError(f"URDF {path} has no frame {frame!r}")
    return Robot(f"{_URDF_PREFIX}{path}#{frame}", pin.Model(model), frame, 3, geometry)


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


class _LazyGeometry:
    """Builds (visual_model, collision_model) once, on first call, thread-safely."""

    def __init__(self, build: Callable[[], tuple[pin.GeometryModel, pin.GeometryModel]]):
        self._build = build
        self._value: tuple[pin.GeometryModel, pin.GeometryModel] | None = None
        self._lock = threading.Lock()

    def __call__(self) -> tuple[pin.GeometryModel, pin.GeometryModel]:
        if self._value is None:
            with self._lock:
                if self._value is None:
                    self._value = self._build()
        return self._value


# --------------------------------------------------------------------------------------
# planar3
# --------------------------------------------------------------------------------------

_LINK_LENGTH = 1.0


@lru_cache(maxsize=None)
def _planar3() -> tuple[pin.Model, _LazyGeometry]:
    """The paper's planar 3R robot: joints about z, 1 m links along x."""
    model = pin.Model()
    model.name = "planar3"
    n = 3
    parent, frame = 0, 0
    # A uniform 1 kg rod per link; the kinematics does not need it, a model does.
    rod = pin.Inertia.FromCylinder(1.0, 0.03, _LINK_LENGTH)
    rod_placement = pin.SE3(pin.utils.rotate("y", np.pi / 2), np.array([0.5 * _LINK_LENGTH, 0, 0]))
    link_frames = []
    for i in range(n):
        placement = pin.SE3(np.eye(3), np.array([_LINK_LENGTH if i else 0.0, 0.0, 0.0]))
        jid = model.addJoint(
            parent,
            pin.JointModelRZ(),
            placement,
            f"joint{i + 1}",
            np.array([50.0]),  # effort limit (N m), unused by the kinematics
            np.array([10.0]),  # velocity limit (rad/s)
            np.array([-np.pi]),
            np.array([np.pi]),
        )
        frame = model.addJointFrame(jid, frame)
        model.appendBodyToJoint(jid, rod, rod_placement)
        frame = model.addBodyFrame(f"link{i + 1}", jid, pin.SE3.Identity(), frame)
        link_frames.append(frame)
        parent = jid
    tip = pin.SE3(np.eye(3), np.array([_LINK_LENGTH, 0.0, 0.0]))
    model.addFrame(pin.Frame(_PLANAR_EE, parent, frame, tip, pin.FrameType.OP_FRAME))
    return model, _LazyGeometry(lambda: _planar3_geometry(model, link_frames))


def _planar3_geometry(model: pin.Model, link_frames: list[int]):
    import coal  # Pinocchio's collision library (hpp-fcl renamed)

    visual = pin.GeometryModel()
    along_x = pin.utils.rotate("y", np.pi / 2)  # capsule/cylinder axis z -> link axis x
    colors = (np.array([0.2, 0.4, 0.8, 1.0]), np.array([0.9, 0.5, 0.1, 1.0]))
    for i, frame_id in enumerate(link_frames):
        jid = i + 1
        link = pin.GeometryObject(
            f"link{jid}_capsule",
            jid,
            frame_id,
            pin.SE3(along_x, np.array([0.5 * _LINK_LENGTH, 0.0, 0.0])),
            coal.Capsule(0.04, _LINK_LENGTH),
        )
        link.meshColor = colors[0]
        visual.addGeometryObject(link)
        axis = pin.GeometryObject(
            f"joint{jid}_cylinder", jid, frame_id, pin.SE3.Identity(), coal.Cylinder(0.07, 0.12)
        )
        axis.meshColor = colors[1]
        visual.addGeometryObject(axis)
    ee_id = model.getFrameId(_PLANAR_EE)
    tip = pin.GeometryObject(
        "ee_sphere", len(link_frames), ee_id, model.frames[ee_id].placement, coal.Sphere(0.06)
    )
    tip.meshColor = np.array([0.8, 0.1, 0.1, 1.0])
    visual.addGeometryObject(tip)
    collision = visual.copy()
    return visual, collision


# --------------------------------------------------------------------------------------
# talos_left_arm
# --------------------------------------------------------------------------------------


def example_robot_data_dir() -> str:
    """Folder holding example-robot-data's robots (``.../example-robot-data/robots``).

    The PyPI package ships data files only (under ``<site-packages>/cmeel.prefix/share``),
    no importable module, so the folder is looked for on the site-packages and ``sys.path``.

    Raises
    ------
    RobotError
        If example-robot-data is not installed.
    """
    return _erd_dir()


@lru_cache(maxsize=1)
def _erd_dir() -> str:
    candidates = []
    try:
        candidates += site.getsitepackages()
    except AttributeError:  # some embedded interpreters have no getsitepackages
        pass
    try:
        candidates.append(site.getusersitepackages())
    except AttributeError:
        pass
    candidates += sys.path
    candidates.append(sys.prefix)
    for base in candidates:
        for sub in (_ERD_SUFFIX, os.path.join("share", "example-robot-data", "robots")):
            path = os.path.join(base or ".", sub)
            if os.path.isfile(os.path.join(path, _TALOS_URDF)):
                return os.path.abspath(path)
    raise RobotError("example-robot-data not found (pip install example-robot-data)")


def _package_dirs(robots_dir: str) -> list[str]:
    # The Talos URDF names its meshes package://example-robot-data/robots/talos_data/...,
    # other files use package://talos_data/...: offer both roots.
    return [os.path.dirname(os.path.dirname(robots_dir)), robots_dir]


@lru_cache(maxsize=None)
def _talos_left_arm() -> tuple[pin.Model, _LazyGeometry]:
    robots_dir = _erd_dir()
    urdf = os.path.join(robots_dir, _TALOS_URDF)
    full = pin.buildModelFromUrdf(urdf)
    missing = [j for j in _TALOS_ARM_JOINTS if not full.existJointName(j)]
    if missing:
        raise RobotError(f"Talos model lacks joints {', '.join(missing)}")
    locked = [
        jid for jid in range(1, full.njoints) if full.names[jid] not in _TALOS_ARM_JOINTS
    ]
    q_lock = pin.neutral(full)
    model = pin.buildReducedModel(full, locked, q_lock)
    model.name = "talos_left_arm"

    def geometry():
        # Same reduction as above, so joint and frame indices match the kinematic model.
        full_m, collision, visual = pin.buildModelsFromUrdf(
            urdf, package_dirs=_package_dirs(robots_dir)
        )
        _, (visual_r, collision_r) = pin.buildReducedModel(
            full_m, [visual, collision], locked, q_lock
        )
        return visual_r, collision_r

    return model, _LazyGeometry(geometry)


# --------------------------------------------------------------------------------------
# Any URDF
# --------------------------------------------------------------------------------------


@lru_cache(maxsize=16)
def _urdf_model(path: str, mtime: float) -> tuple[pin.Model, _LazyGeometry]:
    """Parse a URDF (cached per path and modification time)."""
    try:
        model = pin.buildModelFromUrdf(path)
    except Exception as exc:  # Pinocchio raises ValueError / RuntimeError on bad files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RobotError(f"cannot parse URDF {path}: {first}") from None
    if model.nq == 0:
        raise RobotError(f"URDF {path} has no movable joints")

    def geometry():
        dirs = [os.path.dirname(path)]
        try:
            dirs += _package_dirs(_erd_dir())
        except RobotError:
            pass
        try:
            _, collision, visual = pin.buildModelsFromUrdf(path, package_dirs=dirs)
        except Exception as exc:
            # Missing meshes should not stop the kinematics: draw nothing instead.
            warnings.warn(f"URDF {path}: geometry not loaded ({exc})", stacklevel=3)
            return pin.GeometryModel(), pin.GeometryModel()
        return visual, collision

    return model, _LazyGeometry(geometry)
