"""From the task space to the joints: ``C_q = J# C_y`` (paper eq. 17).

``J`` is the position Jacobian of the end-effector (``m = 2`` rows x-y for the planar robot,
``m = 3`` otherwise; ``n >= m`` joints). ``J#`` is a damped least-squares inverse

    J# = J^T (J J^T + lambda^2 I)^-1

whose damping grows only near a singularity (Nakamura & Hanafusa 1986, Maciejewski & Klein
1988): with ``sigma_min`` the smallest singular value of ``J``,

    lambda^2 = 0                                                 if sigma_min >= threshold
    lambda^2 = (1 - (sigma_min / threshold)^2) * max_damping^2   otherwise.

Away from singularities ``J#`` is exactly the Moore-Penrose pseudo-inverse ``J^+`` the paper
uses; at and near them ``|C_q|`` stays bounded: ``|J#|_2 <= max over sigma of
sigma / (sigma^2 + lambda^2(sigma))``, which for ``max_damping == threshold`` (the default) is
``1 / threshold`` everywhere, with ``lambda`` continuous at ``sigma_min = threshold``.

``sigma_min^2`` is the smallest eigenvalue of the ``m x m`` matrix ``J J^T``, computed in closed
form (2x2: the quadratic formula; 3x3 symmetric: the trigonometric solution), and the
``m x m`` system is solved with its adjugate: no LAPACK, no allocation in
:func:`map_coupling_to_joints`.

Setting ``threshold = 0`` or ``max_damping = 0`` disables the damping (plain pseudo-inverse,
unbounded at a singularity; an exactly singular ``J J^T`` then gives ``C_q = 0``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .parameters import MappingParameters

__all__ = [
    "DampedJacobianMapping",
    "damped_pseudo_inverse",
    "damping_factor",
    "map_coupling_to_joints",
]

_TWO_PI_OVER_3 = 2.0 * math.pi / 3.0


@numba.njit(cache=True)
def damping_factor(sigma_min, threshold, max_damping):
    """Damping ``lambda^2`` of the least-squares inverse (eq. 17, Nakamura/Maciejewski style).

    Parameters
    ----------
    sigma_min : float
        Smallest singular value of ``J``.
    threshold : float
        Below this ``sigma_min`` the damping starts.
    max_damping : float
        ``lambda`` at an exact singularity (``sigma_min = 0``).

    Returns
    -------
    lambda2 : float
        ``0`` if ``sigma_min >= threshold``, else ``(1 - (sigma_min/threshold)^2) max_damping^2``.
    """
    if sigma_min >= threshold:
        return 0.0
    ratio = sigma_min / threshold
    return (1.0 - ratio * ratio) * max_damping * max_damping


@numba.njit(cache=True, inline="always")
def _damped_gram_inverse_2(J, threshold, max_damping):
    """Inverse of ``J J^T + lambda^2 I`` for ``m = 2`` (symmetric entries) and ``sigma_min``."""
    a00 = 0.0
    a01 = 0.0
    a11 = 0.0
    for k in range(J.shape[1]):
        j0 = J[0, k]
        j1 = J[1, k]
        a00 += j0 * j0
        a01 += j0 * j1
        a11 += j1 * j1
    lmax = 0.5 * (a00 + a11) + math.hypot(0.5 * (a00 - a11), a01)
    lmin = (a00 * a11 - a01 * a01) / lmax if lmax > 0.0 else 0.0  # det / lmax: no cancellation
    sigma_min = math.sqrt(lmin) if lmin > 0.0 else 0.0
    lam2 = damping_factor(sigma_min, threshold, max_damping)
    b00 = a00 + lam2
    b11 = a11 + lam2
    det = b00 * b11 - a01 * a01
    if not det > 0.0:  # exactly singular and undamped: no direction is defined
        return 0.0, 0.0, 0.0, sigma_min
    inv_det = 1.0 / det
    return b11 * inv_det, -a01 * inv_det, b00 * inv_det, sigma_min


@numba.njit(cache=True, inline="always")
def _gram_3(J):
    """The 6 distinct entries ``a00, a01, a02, a11, a12, a22`` of the symmetric ``J J^T``, ``m = 3``."""
    a00 = 0.0
    a01 = 0.0
    a02 = 0.0
    a11 = 0.0
    a12 = 0.0
    a22 = 0.0
    for k in range(J.shape[1]):
        j0 = J[0, k]
        j1 = J[1, k]
        j2 = J[2, k]
        a00 += j0 * j0
        a01 += j0 * j1
        a02 += j0 * j2
        a11 += j1 * j1
        a12 += j1 * j2
        a22 += j2 * j2
    return a00, a01, a02, a11, a12, a22


@numba.njit(cache=True, inline="always")
def _smallest_eigenvalue_3(a00, a01, a02, a11, a12, a22):
    """Smallest eigenvalue of a symmetric 3x3 matrix: ``sigma_min^2`` for ``J J^T`` (eq. 17).

    The trigonometric solution of the characteristic cubic (Smith 1961): with ``q`` the mean of
    the eigenvalues and ``B = (A - q I) / p``, the eigenvalues are
    ``q + 2 p cos(acos(det(B) / 2) / 3 + 2 pi i / 3)``; ``i = 1`` is the smallest.
    """
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    d0 = a00 - q
    d1 = a11 - q
    d2 = a22 - q
    p2 = d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1
    if not p2 > 0.0:  # a multiple of the identity
        return q
    p = math.sqrt(p2 / 6.0)
    ip = 1.0 / p
    c0 = d0 * ip
    c1 = d1 * ip
    c2 = d2 * ip
    e01 = a01 * ip
    e02 = a02 * ip
    e12 = a12 * ip
    half_det = 0.5 * (c0 * (c1 * c2 - e12 * e12) - e01 * (e01 * c2 - e12 * e02) + e02 * (e01 * e12 - c1 * e02))
    if half_det > 1.0:
        half_det = 1.0
    elif half_det < -1.0:
        half_det = -1.0
    return q + 2.0 * p * math.cos(math.acos(half_det) / 3.0 + _TWO_PI_OVER_3)


@numba.njit(cache=True, inline="always")
def _symmetric_inverse_3(b00, b01, b02, b11, b12, b22):
    """Inverse of a symmetric 3x3 matrix by its adjugate, its 6 distinct entries.

    Zeros if the determinant is not positive: ``J J^T + lambda^2 I`` exactly singular and
    undamped, where no direction is defined.
    """
    c00 = b11 * b22 - b12 * b12
    c01 = b02 * b12 - b01 * b22
    c02 = b01 * b12 - b02 * b11
    det = b00 * c00 + b01 * c01 + b02 * c02
    if not det > 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    inv_det = 1.0 / det
    c11 = b00 * b22 - b02 * b02
    c12 = b01 * b02 - b00 * b12
    c22 = b00 * b11 - b01 * b01
    return c00 * inv_det, c01 * inv_det, c02 * inv_det, c11 * inv_det, c12 * inv_det, c22 * inv_det


@numba.njit(cache=True, inline="always")
def _damped_gram_inverse_3(J, threshold, max_damping):
    """Inverse of ``J J^T + lambda^2 I`` for ``m = 3`` (6 symmetric entries) and ``sigma_min``."""
    a00, a01, a02, a11, a12, a22 = _gram_3(J)
    lmin = _smallest_eigenvalue_3(a00, a01, a02, a11, a12, a22)
    sigma_min = math.sqrt(lmin) if lmin > 0.0 else 0.0
    lam2 = damping_factor(sigma_min, threshold, max_damping)
    i00, i01, i02, i11, i12, i22 = _symmetric_inverse_3(a00 + lam2, a01, a02, a11 + lam2, a12, a22 + lam2)
    return i00, i01, i02, i11, i12, i22, sigma_min


@numba.njit(cache=True)
def map_coupling_to_joints(J, c_y, threshold, max_damping, out):
    """Joint-space coupling ``C_q = J# C_y`` with the damped inverse (eq. 17); allocation-free.

    Parameters
    ----------
    J : ndarray, shape (m, n), float64
        Task (position) Jacobian, ``m`` in {2, 3}, ``n >= m`` joints.
    c_y : ndarray, shape (m,)
        Task-space coupling term (eq. 14).
    threshold : float
        Singular-value threshold below which the damping starts.
    max_damping : float
        Damping ``lambda`` at an exact singularity.
    out : ndarray, shape (n,)
        Receives ``C_q``.

    Returns
    -------
    sigma_min : float
        Smallest singular value of ``J`` (telemetry: distance to a singularity).

    Raises
    ------
    ValueError
        If ``m`` is not 2 or 3 or the shapes do not match.
    """
    m = J.shape[0]
    n = J.shape[1]
    if c_y.shape[0] != m or out.shape[0] != n:
        raise ValueError("map_coupling_to_joints: need J (m, n), c_y (m,), out (n,)")
    if m == 2:
        i00, i01, i11, sigma_min = _damped_gram_inverse_2(J, threshold, max_damping)
        u0 = i00 * c_y[0] + i01 * c_y[1]
        u1 = i01 * c_y[0] + i11 * c_y[1]
        for k in range(n):
            out[k] = J[0, k] * u0 + J[1, k] * u1
    elif m == 3:
        i00, i01, i02, i11, i12, i22, sigma_min = _damped_gram_inverse_3(J, threshold, max_damping)
        u0 = i00 * c_y[0] + i01 * c_y[1] + i02 * c_y[2]
        u1 = i01 * c_y[0] + i11 * c_y[1] + i12 * c_y[2]
        u2 = i02 * c_y[0] + i12 * c_y[1] + i22 * c_y[2]
        for k in range(n):
            out[k] = J[0, k] * u0 + J[1, k] * u1 + J[2, k] * u2
    else:
        raise ValueError("map_coupling_to_joints: task dimension m must be 2 or 3")
    return sigma_min


@numba.njit(cache=True)
def damped_pseudo_inverse(J, threshold, max_damping):
    """Damped least-squares inverse ``J# = J^T (J J^T + lambda^2 I)^-1`` (eq. 17).

    Parameters
    ----------
    J : ndarray, shape (m, n), float64
        Task Jacobian, ``m`` in {2, 3}.
    threshold : float
        Singular-value threshold below which the damping starts.
    max_damping : float
        Damping ``lambda`` at an exact singularity.

    Returns
    -------
    J_sharp : ndarray, shape (n, m)
        Equal to ``np.linalg.pinv(J)`` when ``sigma_min(J) >= threshold``.
    """
    m = J.shape[0]
    n = J.shape[1]
    result = np.empty((n, m))
    if m == 2:
        i00, i01, i11, _ = _damped_gram_inverse_2(J, threshold, max_damping)
        for k in range(n):
            j0 = J[0, k]
            j1 = J[1, k]
            result[k, 0] = j0 * i00 + j1 * i01
            result[k, 1] = j0 * i01 + j1 * i11
    elif m == 3:
        i00, i01, i02, i11, i12, i22, _ = _damped_gram_inverse_3(J, threshold, max_damping)
        for k in range(n):
            j0 = J[0, k]
            j1 = J[1, k]
            j2 = J[2, k]
            result[k, 0] = j0 * i00 + j1 * i01 + j2 * i02
            result[k, 1] = j0 * i01 + j1 * i11 + j2 * i12
            result[k, 2] = j0 * i02 + j1 * i12 + j2 * i22
    else:
        raise ValueError("damped_pseudo_inverse: task dimension m must be 2 or 3")
    return result


class DampedJacobianMapping:
    """Maps the task-space coupling term to the joints, ``C_q = J# C_y`` (eq. 17).

    Parameters
    ----------
    parameters : MappingParameters
        ``singular_value_threshold`` and ``max_damping`` of the damped inverse.
    """

    __slots__ = ("parameters", "_threshold", "_max_damping", "_kernel")

    def __init__(self, parameters: MappingParameters | None = None):
        if parameters is None:
            parameters = MappingParameters()
        thr = parameters.singular_value_threshold
        md = parameters.max_damping
        if not (math.isfinite(thr) and math.isfinite(md) and thr >= 0.0 and md >= 0.0):
            raise ValueError(f"mapping parameters must be finite and >= 0, got {parameters}")
        self.parameters = parameters
        self._threshold = float(thr)
        self._max_damping = float(md)
        self._kernel = map_coupling_to_joints

    def coupling_to_joints(self, J, c_y):
        """``C_q = J# C_y`` for the Jacobian ``J`` at the current configuration.

        Parameters
        ----------
        J : ndarray, shape (m, n), float64
            Task Jacobian (C-contiguous is the fast path; ``J6[:3]`` of a Pinocchio (6, n)
            Jacobian qualifies), ``m`` in {2, 3}.
        c_y : ndarray, shape (m,), float64
            Task-space coupling term.

        Returns
        -------
        c_q : ndarray, shape (n,)
            Joint-space coupling term (a new array).
        """
        out = np.empty(J.shape[1])
        self._kernel(J, c_y, self._threshold, self._max_damping, out)
        return out
