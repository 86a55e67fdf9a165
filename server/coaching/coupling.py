"""The gesture field: the coupling term of the coaching gestures (paper eq. 14-16).

The coach's gesture defines a field origin ``o`` and a direction ``d`` in the task space. While
the end-effector ``x`` (moving with velocity ``x'``) is near ``o``, the field produces

    C_y = gamma * s(|o - x|) * A(phi_x) * d                                (eq. 14)

with the distance gate ``s`` (eq. 16) and the angular factor ``A`` of the approach angle
``phi_x`` between ``o - x`` and ``x'`` (eq. 15). ``C_y`` is not added to the motion: mapped to
the joints (:mod:`server.coaching.mapping`, eq. 17) it is the error the RLS learns from
(eq. 13), so the change is permanent.

Layout (after dfki-ric/movement_primitives): the numerical kernels are small stateless
``numba.njit`` functions (callable from Python and from other jitted code, e.g. a jitted
control tick); :class:`GestureCouplingTerm` holds the parameters and has one method.

Two choices this project makes where the paper is silent or would misbehave:

* **Angular factor.** The paper prints ``exp(-beta * phi_x)`` with ``beta < 0``; that grows
  with the angle up to ``exp(|beta| * pi)`` (e^8 for beta = -8/pi, e^20 in its Fig. 1) and the
  field would explode while the hand moves away from ``o``. Here
  ``A(phi_x) = exp(-|beta| * phi_x)`` in ``(0, 1]``: strongest (1) while the end-effector moves
  straight towards ``o``, weakest (``exp(-|beta| pi)``) while it moves straight away. The sign
  of ``beta`` is therefore ignored. :func:`angular_factor` is the one place this is decided.
* **Degenerate angle.** ``phi_x`` is undefined when ``|x'| ~ 0`` (the end-effector is at rest)
  or ``|o - x| ~ 0`` (it sits on the origin). Then ``phi_x = pi/2``: neutral, neither towards
  nor away, a defined finite value (never NaN).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .parameters import CouplingParameters

__all__ = [
    "DEGENERATE_EPS",
    "GestureCouplingTerm",
    "angular_factor",
    "approach_angle",
    "coupling_profile",
    "coupling_term",
    "field_gate",
]

#: Norms below this (metres, metres per second) make the approach angle degenerate (pi/2).
DEGENERATE_EPS = 1e-12


@numba.njit(cache=True, fastmath=False)
def field_gate(distance, eta, r_m):
    """Distance gate of the field, ``s(r) = 1 / (1 + exp(eta * (r - r_m)))`` (eq. 16).

    Evaluated as ``0.5 * (1 - tanh(eta * (r - r_m) / 2))``, which is the same function but
    cannot overflow for large arguments (``s -> 0`` far away, ``s -> 1`` close by).

    Parameters
    ----------
    distance : float or array_like
        Distance ``r = |o - x|`` between the field origin and the end-effector, metres.
    eta : float
        Steepness of the gate, 1/metres.
    r_m : float
        Distance at which the gate is one half, metres.

    Returns
    -------
    s : float or ndarray
        Gate value in ``[0, 1]``; ``s(r_m) = 0.5``.
    """
    return 0.5 * (1.0 - np.tanh(0.5 * eta * (distance - r_m)))


@numba.njit(cache=True)
def approach_angle(to_origin, velocity):
    """Approach angle ``phi_x`` between ``o - x`` and ``x'`` (eq. 15).

    ``phi_x = arccos((o - x)^T x' / (|o - x| |x'|))`` with the cosine clipped to ``[-1, 1]``.

    Parameters
    ----------
    to_origin : ndarray, shape (m,)
        ``o - x``, from the end-effector to the field origin.
    velocity : ndarray, shape (m,)
        End-effector velocity ``x'``.

    Returns
    -------
    phi_x : float
        Angle in ``[0, pi]``: 0 moving straight towards ``o``, pi moving straight away.
        ``pi / 2`` (neutral) when ``|x'|`` or ``|o - x|`` is below :data:`DEGENERATE_EPS`.
    """
    dot = 0.0
    nr2 = 0.0
    nv2 = 0.0
    for i in range(to_origin.shape[0]):
        r = to_origin[i]
        v = velocity[i]
        dot += r * v
        nr2 += r * r
        nv2 += v * v
    return _angle_from_sums(dot, nr2, nv2)


@numba.njit(cache=True, inline="always")
def _angle_from_sums(dot, nr2, nv2):
    nr = math.sqrt(nr2)
    nv = math.sqrt(nv2)
    if not (nr > DEGENERATE_EPS and nv > DEGENERATE_EPS):  # also catches NaN norms
        return 0.5 * math.pi
    c = dot / (nr * nv)
    if c > 1.0:
        c = 1.0
    elif c < -1.0:
        c = -1.0
    return math.acos(c)


@numba.njit(cache=True)
def angular_factor(phi_x, beta):
    """Angular factor of the field, ``A(phi_x) = exp(-|beta| * phi_x)`` (eq. 14, see module doc).

    The paper prints ``exp(-beta * phi_x)`` with ``beta < 0``, which grows to ``e^8`` and makes
    the field explode; this project uses ``|beta|`` so that ``A`` is in ``(0, 1]``, strongest
    (1) while the end-effector moves towards the origin (``phi_x = 0``). This is the one
    function that encodes the choice.

    Parameters
    ----------
    phi_x : float or ndarray
        Approach angle in ``[0, pi]`` (eq. 15).
    beta : float
        Angular scaling factor; only its magnitude is used.

    Returns
    -------
    A : float or ndarray
        ``exp(-|beta| * phi_x)``.
    """
    return np.exp(-abs(beta) * phi_x)


@numba.njit(cache=True)
def coupling_term(x, x_dot, o, d, gamma, eta, r_m, beta, out):
    """Coupling term of the gesture field, ``C_y = gamma s(|o-x|) A(phi_x) d`` (eq. 14-16).

    Allocation-free kernel for the control loop.

    Parameters
    ----------
    x : ndarray, shape (m,)
        End-effector position in the task space (m = 2 planar, 3 spatial).
    x_dot : ndarray, shape (m,)
        End-effector velocity.
    o : ndarray, shape (m,)
        Field origin.
    d : ndarray, shape (m,)
        Field direction, used as given (normally a unit vector; zero gives ``C_y = 0``).
    gamma, eta, r_m, beta : float
        Field gain, gate steepness (eq. 16), gate distance (eq. 16), angular scale.
    out : ndarray, shape (m,)
        Receives ``C_y``.

    Returns
    -------
    s : float
        The distance gate ``s(|o - x|)`` (reported as telemetry).

    Raises
    ------
    ValueError
        If the arrays do not all have the same length.
    """
    m = x.shape[0]
    if x_dot.shape[0] != m or o.shape[0] != m or d.shape[0] != m or out.shape[0] != m:
        raise ValueError("coupling_term: x, x_dot, o, d and out must have the same length")
    dot = 0.0
    nr2 = 0.0
    nv2 = 0.0
    for i in range(m):
        r = o[i] - x[i]
        v = x_dot[i]
        dot += r * v
        nr2 += r * r
        nv2 += v * v
    s = field_gate(math.sqrt(nr2), eta, r_m)
    scale = gamma * s * angular_factor(_angle_from_sums(dot, nr2, nv2), beta)
    for i in range(m):
        out[i] = scale * d[i]
    return s


class GestureCouplingTerm:
    """The gesture field of eq. 14-16 with fixed parameters.

    Parameters
    ----------
    parameters : CouplingParameters
        ``gamma``, ``eta``, ``r_m``, ``beta``.

    Examples
    --------
    >>> field = GestureCouplingTerm(CouplingParameters())
    >>> c_y, s = field.coupling_term(x, x_dot, o, d)  # doctest: +SKIP
    """

    __slots__ = ("parameters", "_gamma", "_eta", "_r_m", "_beta", "_kernel")

    def __init__(self, parameters: CouplingParameters | None = None):
        if parameters is None:
            parameters = CouplingParameters()
        values = (parameters.gamma, parameters.eta, parameters.r_m, parameters.beta)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"coupling parameters must be finite, got {parameters}")
        if parameters.eta < 0.0 or parameters.r_m < 0.0:
            raise ValueError(f"coupling parameters need eta >= 0 and r_m >= 0, got {parameters}")
        self.parameters = parameters
        self._gamma = float(parameters.gamma)
        self._eta = float(parameters.eta)
        self._r_m = float(parameters.r_m)
        self._beta = float(parameters.beta)
        self._kernel = coupling_term

    def coupling_term(self, x, x_dot, o, d):
        """``C_y`` and the gate ``s`` at end-effector state ``(x, x')`` (eq. 14).

        Parameters
        ----------
        x, x_dot, o, d : ndarray, shape (m,), float64
            End-effector position and velocity, field origin and direction (task space).

        Returns
        -------
        c_y : ndarray, shape (m,)
            Coupling term (a new array).
        s : float
            Distance gate ``s(|o - x|)``.
        """
        out = np.empty(x.shape[0])
        s = self._kernel(x, x_dot, o, d, self._gamma, self._eta, self._r_m, self._beta, out)
        return out, s


def coupling_profile(distances, angles, params: CouplingParameters):
    """Magnitude of the 1-DOF coupling term (``d = 1``) over distance and angle, for Fig. 1.

    ``gamma * s(r) * A(phi)`` evaluated elementwise with numpy broadcasting; for a grid pass
    ``distances[:, None]`` and ``angles[None, :]``.

    Parameters
    ----------
    distances : array_like
        Distances ``r = |o - x|``, metres.
    angles : array_like
        Approach angles ``phi_x`` in ``[0, pi]``.
    params : CouplingParameters
        Field parameters.

    Returns
    -------
    c : ndarray
        ``gamma * s(r) * exp(-|beta| phi)`` of the broadcast shape.
    """
    r = np.asarray(distances, dtype=np.float64)
    phi = np.asarray(angles, dtype=np.float64)
    r, phi = np.broadcast_arrays(r, phi)
    gate = field_gate(np.ascontiguousarray(r), float(params.eta), float(params.r_m))
    angular = angular_factor(np.ascontiguousarray(phi), float(params.beta))
    return (float(params.gamma) * gate * angular).reshape(r.shape)
