"""Sensor-to-robot calibration: a rigid transform fitted to point pairs (paper Sec. IV).

The coach puts a hand where the robot's end-effector is; the sensor (body tracker) and the
robot report that point in their own frames. From ``N >= 4`` such pairs the least-squares
rigid transform ``p_robot = R p_sensor + t`` is found with the SVD method of Arun, Huang &
Blostein (1987), the paper's reference [22], made reflection-safe as in Kabsch (1976) and
Umeyama (1991): ``det(R) = +1`` always, even for coplanar or noisy points where the plain SVD
solution would be a reflection. No scale is fitted (both frames are metric).

The fit reports its residuals (``|R p_s + t - p_r|`` per pair: RMS and maximum) so a bad
calibration can be seen before it is used; with ``max_rms_residual`` a point set that no rigid
transform fits (RMS residual above the bound, e.g. points recorded in different units or
mismatched pairs) is refused.

Before any calibration a session uses :func:`default_calibration`: the coach faces the robot,
2 m in front of it. The sensor frame is the dashboard webcam's (docs/protocol.md): origin at
the coach's mid-hip, x to the coach's left, y up, z from the coach towards the camera (which
stands at the robot, looking at the coach), metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_COACH_DISTANCE",
    "Calibration",
    "CalibrationError",
    "MAX_RMS_RESIDUAL",
    "MIN_POINTS",
    "default_calibration",
    "fit_rigid_transform",
]

#: Fewest point pairs :func:`fit_rigid_transform` accepts (the paper uses at least four).
MIN_POINTS = 4
#: Largest RMS residual (m) of a calibration the service accepts (setting
#: ``calibration_max_rms_m``): a body tracker's joints are good to a few centimetres.
MAX_RMS_RESIDUAL = 0.05
#: Centred sensor points whose second singular value is below this fraction of the first
#: (or whose spread is below ``_MIN_SPREAD`` metres) are collinear or coincident.
_RANK_RTOL = 1e-6
_MIN_SPREAD = 1e-9
_ORTHONORMAL_TOL = 1e-6
#: Distance (m) from the robot's base to the coach's mid-hip in :func:`default_calibration`.
DEFAULT_COACH_DISTANCE = 2.0


class CalibrationError(ValueError):
    """Point pairs from which no rigid transform can be fitted, or a malformed calibration."""


def _points(value, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name} must be an (N, 3) array of numbers") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise CalibrationError(f"{name} must have shape (N, 3), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name} must be finite")
    return arr


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Calibration:
    """A rigid transform from the sensor frame to the robot's base frame.

    ``p_robot = rotation @ p_sensor + translation``.

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Proper rotation (orthonormal, ``det = +1``).
    translation : ndarray, shape (3,)
        Metres.
    rms_residual, max_residual : float
        RMS and largest distance between the mapped sensor points and the robot points of the
        fit, metres (0 for :meth:`identity` or a calibration given directly).
    n_points : int
        Number of point pairs of the fit (0 if not fitted).
    """

    rotation: np.ndarray
    translation: np.ndarray
    rms_residual: float = 0.0
    max_residual: float = 0.0
    n_points: int = 0

    def __post_init__(self):
        try:
            rotation = np.array(self.rotation, dtype=np.float64)
            translation = np.array(self.translation, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise CalibrationError("rotation and translation must be arrays of numbers") from exc
        if rotation.shape != (3, 3) or translation.shape != (3,):
            raise CalibrationError(
                f"rotation must be (3, 3) and translation (3,), got {rotation.shape} and {translation.shape}"
            )
        if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))):
            raise CalibrationError("rotation and translation must be finite")
        if np.abs(rotation @ rotation.T - np.eye(3)).max() > _ORTHONORMAL_TOL or np.linalg.det(rotation) < 0.0:
            raise CalibrationError("rotation must be a proper rotation matrix (R R^T = I, det +1)")
        for name in ("rms_residual", "max_residual"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise CalibrationError(f"{name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        n_points = self.n_points
        is_int = isinstance(n_points, (int, np.integer)) and not isinstance(n_points, bool)
        if not (is_int and n_points >= 0):
            raise CalibrationError(f"n_points must be an integer >= 0, got {n_points!r}")
        object.__setattr__(self, "n_points", int(n_points))
        object.__setattr__(self, "rotation", _readonly(rotation))
        object.__setattr__(self, "translation", _readonly(translation))

    @classmethod
    def identity(cls) -> Calibration:
        """The sensor frame is the robot frame."""
        return cls(np.eye(3), np.zeros(3))

    def apply(self, points) -> np.ndarray:
        """Map sensor-frame points to the robot frame.

        Parameters
        ----------
        points : array_like, shape (3,) or (k, 3)

        Returns
        -------
        ndarray, same shape
            ``R p + t`` for every point.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.shape == (3,):
            return self.rotation @ p + self.translation
        if p.ndim == 2 and p.shape[1] == 3:
            return p @ self.rotation.T + self.translation
        raise CalibrationError(f"points must have shape (3,) or (k, 3), got shape {p.shape}")

    def to_dict(self) -> dict:
        """JSON-friendly form (plain lists and numbers); :meth:`from_dict` reverses it."""
        return {
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "rms_residual": self.rms_residual,
            "max_residual": self.max_residual,
            "n_points": self.n_points,
        }

    @classmethod
    def from_dict(cls, data: dict) -> Calibration:
        """Rebuild a calibration from :meth:`to_dict`'s output (validated)."""
        if not isinstance(data, dict):
            raise CalibrationError(f"calibration must be a mapping, got {type(data).__name__}")
        missing = {"rotation", "translation"} - data.keys()
        if missing:
            raise CalibrationError(f"calibration is missing {sorted(missing)}")
        return cls(
            data["rotation"],
            data["translation"],
            data.get("rms_residual", 0.0),
            data.get("max_residual", 0.0),
            data.get("n_points", 0),
        )


def _point_pairs(sensor_points, robot_points) -> tuple[np.ndarray, np.ndarray]:
    """Both point sets checked: ``(N, 3)`` each, finite, the same ``N >= MIN_POINTS``."""
    sensor = _points(sensor_points, "sensor_points")
    robot = _points(robot_points, "robot_points")
    if sensor.shape[0] != robot.shape[0]:
        raise CalibrationError(
            f"need as many sensor points as robot points, got {sensor.shape[0]} and {robot.shape[0]}"
        )
    n = sensor.shape[0]
    if n < MIN_POINTS:
        raise CalibrationError(f"need at least {MIN_POINTS} point pairs, got {n}")
    return sensor, robot


def _require_spread(s_c: np.ndarray) -> None:
    """Refuse coincident or collinear centred sensor points (the rotation about their line is undefined)."""
    spread = np.linalg.svd(s_c, compute_uv=False)
    if spread[0] < _MIN_SPREAD or spread[1] < _RANK_RTOL * spread[0]:
        raise CalibrationError(
            "sensor points are degenerate (coincident or collinear), record points spread in a plane or in space"
        )


def _least_squares_rotation(s_c: np.ndarray, r_c: np.ndarray) -> np.ndarray:
    """Proper rotation minimising ``sum_i |R s_i - r_i|^2`` for centred points (Arun et al. 1987).

    ``H = sum_i s_i r_i^T = U S V^T`` and ``R = V diag(1, 1, sign det(V U^T)) U^T``: the
    correction of Kabsch (1976) and Umeyama (1991) turns the reflection the plain SVD solution
    gives for coplanar or noisy points into the best rotation.
    """
    u, _, vt = np.linalg.svd(s_c.T @ r_c)
    v = vt.T
    correction = np.diag([1.0, 1.0, 1.0 if np.linalg.det(v @ u.T) >= 0.0 else -1.0])
    return v @ correction @ u.T


def _rms_residual(residuals: np.ndarray, max_rms_residual: float | None) -> float:
    """RMS of the fit's residuals; refused above ``max_rms_residual`` (no bound if None)."""
    rms = float(np.sqrt(np.mean(residuals**2)))
    if max_rms_residual is not None and not rms <= max_rms_residual:
        raise CalibrationError(
            f"no rigid transform fits these points: the RMS residual of the best fit is {rms:.4g} m "
            f"(largest {float(residuals.max()):.4g} m), above the bound of {max_rms_residual:g} m; "
            "check that both point sets are in metres and that the pairs match"
        )
    return rms


def fit_rigid_transform(sensor_points, robot_points, max_rms_residual: float | None = None) -> Calibration:
    """Least-squares rigid transform from sensor points to robot points (Arun/Kabsch, SVD).

    Minimises ``sum_i |R s_i + t - r_i|^2`` over proper rotations ``R`` (``det = +1``) and
    translations ``t``: with the centroids ``s_bar``, ``r_bar`` and
    ``H = sum_i (s_i - s_bar)(r_i - r_bar)^T = U S V^T``,
    ``R = V diag(1, 1, sign det(V U^T)) U^T`` and ``t = r_bar - R s_bar``.

    Parameters
    ----------
    sensor_points : array_like, shape (N, 3)
        Points in the sensor frame, ``N >= 4``.
    robot_points : array_like, shape (N, 3)
        The same points in the robot's base frame.
    max_rms_residual : float, optional
        Refuse the fit when its RMS residual is above this many metres (no bound if None).

    Returns
    -------
    Calibration
        The transform with its RMS and maximum residual.

    Raises
    ------
    CalibrationError
        Fewer than 4 pairs, different counts, wrong shapes, non-finite values, or degenerate
        sensor points (all coincident or collinear: the rotation about the line is undefined),
        or an RMS residual above ``max_rms_residual`` (the message names it).
    """
    sensor, robot = _point_pairs(sensor_points, robot_points)
    s_bar = sensor.mean(axis=0)
    r_bar = robot.mean(axis=0)
    s_c = sensor - s_bar
    _require_spread(s_c)
    rotation = _least_squares_rotation(s_c, robot - r_bar)
    translation = r_bar - rotation @ s_bar
    residuals = np.linalg.norm(sensor @ rotation.T + translation - robot, axis=1)
    return Calibration(
        rotation,
        translation,
        rms_residual=_rms_residual(residuals, max_rms_residual),
        max_residual=float(residuals.max()),
        n_points=sensor.shape[0],
    )


def default_calibration(distance: float = DEFAULT_COACH_DISTANCE) -> Calibration:
    """The sensor-to-robot transform used before a session is calibrated.

    The coach stands ``distance`` metres in front of the robot (on its +x axis), facing it,
    mid-hip at the height of the robot's base. In the sensor frame (origin at the coach's
    mid-hip, x to the coach's left, y up, z towards the robot) that gives
    ``p_robot = R p_sensor + t`` with ``R`` mapping sensor x to robot -y, y to +z and z to -x
    and ``t = (distance, 0, 0)``: a hand held forward moves towards the robot (-x), a hand
    raised moves up (+z), the coach's right hand is on the robot's left (+y).

    Parameters
    ----------
    distance : float
        Robot base to coach, metres (finite, >= 0).

    Returns
    -------
    Calibration
        With zero residuals and ``n_points = 0`` (not fitted).
    """
    if not (isinstance(distance, (int, float)) and math.isfinite(distance) and distance >= 0.0):
        raise CalibrationError(f"distance must be a finite number >= 0, got {distance!r}")
    rotation = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return Calibration(rotation, np.array([float(distance), 0.0, 0.0]))
