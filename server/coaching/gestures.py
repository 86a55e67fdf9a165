"""Coaching gestures: from a skeleton (or a direct point gesture) to the field's ``(o, d)``.

The paper's interface (Sec. IV, eq. 18-21): the coach's **right** hand pushes the trajectory
away, the **left** hand pulls it towards the coach. The direction comes from the forearm,

    d_R = (x_wR - x_eR) / |x_wR - x_eR|        (eq. 18, wrist minus elbow: pointing away)
    d_L = (x_eL - x_wL) / |x_eL - x_wL|        (eq. 19, elbow minus wrist: towards the coach)

and the field origin sits a distance ``xi`` in front of the hand, in the pointing direction:

    o_R = x_R + xi_R d_R                        (eq. 20)
    o_L = x_L - xi_L d_L                        (eq. 21)

The paper's hand position ``x_R``, ``x_L`` is taken to be the **wrist** (the body trackers
report wrist and elbow; a hand joint, where present, is noisier). The active hand is the one
whose wrist is nearer to the robot's end-effector.

All points are in the robot's base frame; skeletons arrive in the sensor frame and are mapped
through a :class:`~server.coaching.calibration.Calibration` first (the session's, or
:func:`~server.coaching.calibration.default_calibration` before it has one: the coach faces
the robot, 2 m away). Every constructor validates
its input and raises :class:`GestureError` (a ``ValueError``) with a one-line message. The
dataclasses hold read-only float64 arrays and compare by identity (``eq=False``: an array
``==`` has no single truth value).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from .parameters import GestureParameters

from .calibration import default_calibration

if TYPE_CHECKING:
    from .calibration import Calibration

__all__ = [
    "GestureError",
    "Hand",
    "HandName",
    "InterpretedGesture",
    "PointGesture",
    "SkeletonGesture",
    "interpret_skeleton",
    "point_gesture",
    "pull_gesture",
    "push_gesture",
    "to_task_space",
]

HandName = Literal["left", "right"]

#: Lengths below this (metres) count as zero: a forearm or a direction that short is refused.
MIN_LENGTH = 1e-9


class GestureError(ValueError):
    """A gesture that cannot be interpreted (bad shape, non-finite, zero length, no hand)."""


def _vector(value, name: str, dims: tuple[int, ...] = (3,)) -> np.ndarray:
    """``value`` as a read-only float64 vector of one of the lengths ``dims``, finite."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GestureError(f"{name} must be a vector of numbers, got {value!r}") from exc
    if arr.ndim != 1 or arr.shape[0] not in dims:
        expected = " or ".join(f"({k},)" for k in dims)
        raise GestureError(f"{name} must have shape {expected}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GestureError(f"{name} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _unit(vector: np.ndarray, name: str) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    if not norm > MIN_LENGTH:
        raise GestureError(f"{name} has zero length ({norm:.3g} m), no direction is defined")
    unit = vector / norm
    unit.setflags(write=False)
    return unit


def _xi(value, name: str) -> float:
    try:
        xi = float(value)
    except (TypeError, ValueError) as exc:
        raise GestureError(f"{name} must be a number, got {value!r}") from exc
    if not (math.isfinite(xi) and xi >= 0.0):
        raise GestureError(f"{name} must be finite and >= 0, got {value!r}")
    return xi


@dataclass(frozen=True, eq=False)
class Hand:
    """Wrist and elbow of one of the coach's arms, each (3,), in one frame (sensor or robot)."""

    wrist: np.ndarray
    elbow: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "wrist", _vector(self.wrist, "wrist"))
        object.__setattr__(self, "elbow", _vector(self.elbow, "elbow"))


@dataclass(frozen=True, eq=False)
class SkeletonGesture:
    """The tracked arms of the coach; a hand the tracker lost is ``None``."""

    left: Hand | None = None
    right: Hand | None = None

    def __post_init__(self):
        for side in ("left", "right"):
            hand = getattr(self, side)
            if hand is not None and not isinstance(hand, Hand):
                raise GestureError(f"{side} must be a Hand or None, got {type(hand).__name__}")


@dataclass(frozen=True, eq=False)
class PointGesture:
    """A field origin ``o`` and unit direction ``d`` in the robot's task frame (2 or 3 dims).

    ``direction`` is normalised on construction; a zero direction is refused.
    """

    origin: np.ndarray
    direction: np.ndarray

    def __post_init__(self):
        origin = _vector(self.origin, "origin", (2, 3))
        direction = _vector(self.direction, "direction", (2, 3))
        if origin.shape != direction.shape:
            raise GestureError(
                f"origin and direction must have the same length, got {origin.shape[0]} and {direction.shape[0]}"
            )
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "direction", _unit(direction, "direction"))

    @property
    def dim(self) -> int:
        """Task dimension (2 or 3)."""
        return int(self.origin.shape[0])


@dataclass(frozen=True, eq=False)
class InterpretedGesture(PointGesture):
    """A skeleton gesture read as a point gesture (eq. 18-21), with the hand that made it."""

    active_hand: HandName = "right"

    def __post_init__(self):
        super().__post_init__()
        if self.active_hand not in ("left", "right"):
            raise GestureError(f"active_hand must be 'left' or 'right', got {self.active_hand!r}")


def point_gesture(o, d) -> PointGesture:
    """A validated point gesture; ``d`` is normalised.

    Parameters
    ----------
    o : array_like, shape (2,) or (3,)
        Field origin in the robot's task frame.
    d : array_like, same shape
        Field direction, any non-zero length.

    Returns
    -------
    PointGesture

    Raises
    ------
    GestureError
        Wrong shapes, non-finite values or a zero ``d``.
    """
    return PointGesture(o, d)


def _as_hand(hand) -> Hand:
    if not isinstance(hand, Hand):
        raise GestureError(f"expected a Hand, got {type(hand).__name__}")
    return hand


def push_gesture(hand: Hand, xi: float) -> PointGesture:
    """The right hand's push (eq. 18, 20): ``d_R = unit(x_wR - x_eR)``, ``o_R = x_wR + xi d_R``.

    Parameters
    ----------
    hand : Hand
        The right arm (wrist and elbow), in the robot frame.
    xi : float
        Distance from the hand (the wrist) to the field origin along ``d_R``, metres.

    Returns
    -------
    PointGesture
        Origin in front of the hand; direction away from the coach.
    """
    hand = _as_hand(hand)
    xi = _xi(xi, "xi_push")
    d = _unit(hand.wrist - hand.elbow, "right forearm (wrist - elbow)")
    return PointGesture(hand.wrist + xi * d, d)


def pull_gesture(hand: Hand, xi: float) -> PointGesture:
    """The left hand's pull (eq. 19, 21): ``d_L = unit(x_eL - x_wL)``, ``o_L = x_wL - xi d_L``.

    Parameters
    ----------
    hand : Hand
        The left arm (wrist and elbow), in the robot frame.
    xi : float
        Distance from the hand (the wrist) to the field origin against ``d_L``, metres.

    Returns
    -------
    PointGesture
        Origin in front of the hand; direction towards the coach.
    """
    hand = _as_hand(hand)
    xi = _xi(xi, "xi_pull")
    d = _unit(hand.elbow - hand.wrist, "left forearm (elbow - wrist)")
    return PointGesture(hand.wrist - xi * d, d)


def _to_robot_frame(hand: Hand | None, calibration: Calibration) -> Hand | None:
    """A tracked arm mapped from the sensor frame to the robot's base frame (None stays None)."""
    if hand is None:
        return None
    return Hand(calibration.apply(hand.wrist), calibration.apply(hand.elbow))


def _active_hand(left: Hand | None, right: Hand | None, ee: np.ndarray) -> HandName:
    """The hand whose wrist is nearer to the end-effector ``ee`` (compared in its 2 or 3 dims).

    The only hand if the other is missing, the right hand on an exact tie.
    """
    if left is None and right is None:
        raise GestureError("skeleton has neither a left nor a right hand")
    if left is None:
        return "right"
    if right is None:
        return "left"
    k = ee.shape[0]
    dist_left = float(np.linalg.norm(left.wrist[:k] - ee))
    dist_right = float(np.linalg.norm(right.wrist[:k] - ee))
    return "left" if dist_left < dist_right else "right"


def interpret_skeleton(
    skeleton: SkeletonGesture,
    ee_position,
    gesture_params: GestureParameters | None = None,
    calibration: Calibration | None = None,
) -> InterpretedGesture:
    """Read a skeleton as a push (right hand) or pull (left hand) gesture (eq. 18-21).

    Parameters
    ----------
    skeleton : SkeletonGesture
        Wrist and elbow of each tracked arm, in the sensor frame.
    ee_position : array_like, shape (3,) or (2,)
        The robot's end-effector position in its base frame; a (2,) position compares the
        wrists in x-y only.
    gesture_params : GestureParameters, optional
        ``xi_push`` and ``xi_pull`` (defaults if None).
    calibration : Calibration, optional
        Sensor-to-robot transform applied to every point first; None (a session not yet
        calibrated) applies :func:`~server.coaching.calibration.default_calibration`. Pass
        ``Calibration.identity()`` for a skeleton already in the robot frame.

    Returns
    -------
    InterpretedGesture
        ``(origin, direction)`` in the robot frame (3 dims) and the active hand: the one whose
        wrist is nearer to the end-effector (the only one if the other is missing; the right
        hand on an exact tie).

    Raises
    ------
    GestureError
        Both hands missing, a zero-length forearm, non-finite or mis-shaped points.
    """
    if not isinstance(skeleton, SkeletonGesture):
        raise GestureError(f"expected a SkeletonGesture, got {type(skeleton).__name__}")
    params = GestureParameters() if gesture_params is None else gesture_params
    if calibration is None:
        calibration = default_calibration()
    ee = _vector(ee_position, "ee_position", (2, 3))
    left = _to_robot_frame(skeleton.left, calibration)
    right = _to_robot_frame(skeleton.right, calibration)
    active = _active_hand(left, right, ee)
    if active == "right":
        point = push_gesture(right, params.xi_push)
    else:
        point = pull_gesture(left, params.xi_pull)
    return InterpretedGesture(point.origin, point.direction, active)


def to_task_space(gesture: PointGesture, task_dim: int) -> PointGesture:
    """The gesture in a robot's task space: x-y only for ``task_dim = 2`` (planar robot).

    Dropping z re-normalises ``d``; the gesture keeps its type (an
    :class:`InterpretedGesture` keeps its ``active_hand``).

    Parameters
    ----------
    gesture : PointGesture
        A gesture in 2 or 3 dimensions.
    task_dim : int
        2 (x-y) or 3.

    Returns
    -------
    PointGesture
        Of dimension ``task_dim``.

    Raises
    ------
    GestureError
        ``task_dim`` not 2 or 3, a 2-D gesture for a 3-D task, or a ``d`` with no x-y
        component (pointing straight up or down) for a planar task.
    """
    if not isinstance(gesture, PointGesture):
        raise GestureError(f"expected a PointGesture, got {type(gesture).__name__}")
    if task_dim not in (2, 3):
        raise GestureError(f"task_dim must be 2 or 3, got {task_dim!r}")
    if gesture.dim == task_dim:
        return gesture
    if gesture.dim < task_dim:
        raise GestureError(f"a {gesture.dim}-D gesture cannot drive a {task_dim}-D task")
    planar_d = gesture.direction[:2]
    if not float(np.linalg.norm(planar_d)) > 1e-6:
        raise GestureError("direction has no x-y component, it cannot drive a planar task")
    return dataclasses.replace(gesture, origin=gesture.origin[:2], direction=planar_d)
