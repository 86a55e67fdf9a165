"""Pinocchio models of the robots: built in code (planar3), reduced from Talos, parsed from URDF.

The :class:`~server.models.robots.Robot` interface and ``load_robot`` are in
``server/models/robots.py``; this module only builds and caches the models (and their
geometry, loaded lazily).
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

PLANAR_EE = "ee"
TALOS_URDF = "talos_data/robots/talos_reduced.urdf"
TALOS_ARM_JOINTS = tuple(f"arm_left_{i}_joint" for i in range(1, 8))
TALOS_EE_CANDIDATES = ("gripper_left_base_link", "wrist_left_ft_tool_link")
_ERD_SUFFIX = os.path.join("cmeel.prefix", "share", "example-robot-data", "robots")


class RobotError(ValueError):
    """A robot cannot be loaded or was given bad input (one-line message)."""


class LazyGeometry:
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
def planar3_model() -> tuple[pin.Model, LazyGeometry]:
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
    model.addFrame(pin.Frame(PLANAR_EE, parent, frame, tip, pin.FrameType.OP_FRAME))
    return model, LazyGeometry(lambda: _planar3_geometry(model, link_frames))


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
        axis = pin.GeometryObject(f"joint{jid}_cylinder", jid, frame_id, pin.SE3.Identity(), coal.Cylinder(0.07, 0.12))
        axis.meshColor = colors[1]
        visual.addGeometryObject(axis)
    ee_id = model.getFrameId(PLANAR_EE)
    tip = pin.GeometryObject("ee_sphere", len(link_frames), ee_id, model.frames[ee_id].placement, coal.Sphere(0.06))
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
    return erd_dir()


@lru_cache(maxsize=1)
def erd_dir() -> str:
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
            if os.path.isfile(os.path.join(path, TALOS_URDF)):
                return os.path.abspath(path)
    raise RobotError("example-robot-data not found (pip install example-robot-data)")


def package_dirs(robots_dir: str) -> list[str]:
    # The Talos URDF names its meshes package://example-robot-data/robots/talos_data/...,
    # other files use package://talos_data/...: offer both roots.
    return [os.path.dirname(os.path.dirname(robots_dir)), robots_dir]


@lru_cache(maxsize=None)
def talos_left_arm_model() -> tuple[pin.Model, LazyGeometry]:
    robots_dir = erd_dir()
    urdf = os.path.join(robots_dir, TALOS_URDF)
    full = pin.buildModelFromUrdf(urdf)
    missing = [j for j in TALOS_ARM_JOINTS if not full.existJointName(j)]
    if missing:
        raise RobotError(f"Talos model lacks joints {', '.join(missing)}")
    locked = [jid for jid in range(1, full.njoints) if full.names[jid] not in TALOS_ARM_JOINTS]
    q_lock = pin.neutral(full)
    model = pin.buildReducedModel(full, locked, q_lock)
    model.name = "talos_left_arm"

    def geometry():
        # Same reduction as above, so joint and frame indices match the kinematic model.
        full_m, collision, visual = pin.buildModelsFromUrdf(urdf, package_dirs=package_dirs(robots_dir))
        _, (visual_r, collision_r) = pin.buildReducedModel(full_m, [visual, collision], locked, q_lock)
        return visual_r, collision_r

    return model, LazyGeometry(geometry)


# --------------------------------------------------------------------------------------
# Any URDF
# --------------------------------------------------------------------------------------


CONTINUOUS_LIMIT = 2.0 * np.pi
"""Position limits (+-, rad) given to a URDF ``continuous`` joint: one turn either way."""

_UNBOUNDED = {
    "JointModelRUBX": pin.JointModelRX,
    "JointModelRUBY": pin.JointModelRY,
    "JointModelRUBZ": pin.JointModelRZ,
}


def revolute_continuous_joints(model: pin.Model) -> tuple[pin.Model, tuple[str, ...]]:
    """``model`` with every continuous joint (Pinocchio's 2-coordinate ``cos, sin`` joint) made a
    1-coordinate revolute joint about the same axis, limited to +-:data:`CONTINUOUS_LIMIT`.

    Joint and frame indices are kept (joints and frames are added in the same order), so the
    URDF's geometry models fit the result. Returns the model and the converted joints' names.
    """
    converted = [str(model.names[j]) for j in range(1, model.njoints) if _is_unbounded(model.joints[j])]
    if not converted:
        return model, ()
    out = pin.Model()
    out.name = model.name
    for j in range(1, model.njoints):
        joint = model.joints[j]
        iv = joint.idx_v
        effort, velocity = model.effortLimit[iv : iv + joint.nv], model.velocityLimit[iv : iv + joint.nv]
        if _is_unbounded(joint):
            joint = _revolute_like(joint)
            lower, upper = np.array([-CONTINUOUS_LIMIT]), np.array([CONTINUOUS_LIMIT])
        else:
            iq = joint.idx_q
            lower = model.lowerPositionLimit[iq : iq + joint.nq]
            upper = model.upperPositionLimit[iq : iq + joint.nq]
        jid = out.addJoint(
            int(model.parents[j]),
            joint,
            model.jointPlacements[j],
            str(model.names[j]),
            np.array(effort),
            np.array(velocity),
            np.array(lower),
            np.array(upper),
        )
        out.appendBodyToJoint(jid, model.inertias[j], pin.SE3.Identity())
    for frame in list(model.frames)[1:]:  # frame 0 is the universe, made by pin.Model()
        out.addFrame(
            pin.Frame(frame.name, frame.parentJoint, frame.parentFrame, frame.placement, frame.type, frame.inertia),
            False,
        )  # (inertias were copied with the joints)
    return out, tuple(converted)


def _is_unbounded(joint) -> bool:
    return joint.nq == 2 and joint.nv == 1 and ("RUB" in joint.shortname() or "Unbounded" in joint.shortname())


def _revolute_like(joint):
    short = joint.shortname()
    if short in _UNBOUNDED:
        return _UNBOUNDED[short]()
    return pin.JointModelRevoluteUnaligned(np.array(joint.extract().axis, dtype=float))


@lru_cache(maxsize=16)
def urdf_model(path: str, mtime: float) -> tuple[pin.Model, LazyGeometry, tuple[str, ...]]:
    """Parse a URDF (cached per path and modification time); continuous joints made revolute.

    Returns the model, its lazily loaded geometry and the names of its continuous joints.
    """
    try:
        model = pin.buildModelFromUrdf(path)
    except Exception as exc:  # Pinocchio raises ValueError / RuntimeError on bad files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RobotError(f"cannot parse URDF {path}: {first}") from None
    if model.nq == 0:
        raise RobotError(f"URDF {path} has no movable joints")
    model, continuous = revolute_continuous_joints(model)

    def geometry():
        dirs = [os.path.dirname(path)]
        try:
            dirs += package_dirs(erd_dir())
        except RobotError:
            pass
        try:
            _, collision, visual = pin.buildModelsFromUrdf(path, package_dirs=dirs)
        except Exception as exc:
            # Missing meshes should not stop the kinematics: draw nothing instead.
            warnings.warn(f"URDF {path}: geometry not loaded ({exc})", stacklevel=3)
            return pin.GeometryModel(), pin.GeometryModel()
        return visual, collision

    return model, LazyGeometry(geometry), continuous
