"""The bound on the learned weights, the second safety layer (docs/limits.md).

:func:`weight_bounds` gives, once per session, the interval of the periodic DMP's weights for
which its limit cycle (eq. 4-7) cannot leave the position limits; :func:`bound_weights` (one
session) and :func:`bound_weights_batch` (S sessions) clip the weights to it in place, every
tick. :func:`default_margin` is the margin taken off the robot's limits, here and by the
command limiter (:mod:`server.coaching.limiter`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from server.coaching.parameters import LimitParameters


def default_margin(lower, upper, fraction: float = LimitParameters.margin_fraction) -> np.ndarray:
    """``fraction`` (default 2 %) of each joint's range, on each side (zero for an unbounded joint)."""
    span = np.asarray(upper, dtype=float) - np.asarray(lower, dtype=float)
    return np.where(np.isfinite(span), fraction * span, 0.0)


def weight_bounds(lower, upper, goal, dmp_params, margin=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint interval of weights whose periodic DMP pattern stays inside the position limits.

    On the limit cycle of eq. 4-5 with ``a_z = 4 b_z`` (critically damped), ``y - g`` is the
    forcing term filtered by a non-negative impulse response of unit gain ``1 / (a_z b_z)``, and
    ``f`` (eq. 6) is ``r`` times a convex combination of the weights, so
    ``r min_i w_ji <= a_z b_z (y_j - g_j) <= r max_i w_ji``. Weights in
    ``[a_z b_z (lower_j - g_j) / r, a_z b_z (upper_j - g_j) / r]`` therefore keep joint j in
    ``[lower_j, upper_j]`` (docs/limits.md has the argument and its discrete-time check).

    Parameters
    ----------
    lower, upper : array_like, shape (k,)
        Position limits of the robot.
    goal : array_like, shape (k,)
        The DMP's goal g (must lie inside the limits less the margin).
    dmp_params : DMPParameters
        ``alpha_z``, ``beta_z`` and the amplitude r.
    margin : array_like, shape (k,), optional
        Taken off both limits; default :func:`default_margin`.

    Returns
    -------
    w_lo, w_hi : ndarray, shape (k,)
    """
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    goal = np.asarray(goal, dtype=float)
    margin = default_margin(lower, upper) if margin is None else np.broadcast_to(np.asarray(margin, float), lower.shape)
    a_z, b_z, r = float(dmp_params.alpha_z), float(dmp_params.beta_z), float(dmp_params.amplitude)
    if not (a_z > 0 and b_z > 0 and a_z >= 4.0 * b_z - 1e-12 and r > 0):
        raise ValueError("the weight bound needs a_z >= 4 b_z > 0 (no overshoot) and an amplitude r > 0")
    lo = lower + margin
    hi = upper - margin
    inside = np.isfinite(goal) & (lo <= goal) & (goal <= hi)
    if not np.all(inside):
        joints = ", ".join(str(int(j)) for j in np.flatnonzero(~inside))
        raise ValueError(
            f"the pattern's centre (goal) of joint(s) {joints} is outside the joint limits less the margin"
        )
    gain = a_z * b_z / r
    return gain * (lo - goal), gain * (hi - goal)


@njit(cache=True)
def bound_weights(weights, w_lo, w_hi, hits):
    """Clip the weights ``w_ji`` (k, N) of one session to ``[w_lo_j, w_hi_j]``; count clipped entries.

    ``hits`` (k,) int64 is incremented per joint by the number of entries clipped; returns the
    total. Non-finite weights are set to zero (the goal) and counted.
    """
    total = 0
    for j in range(weights.shape[0]):
        for i in range(weights.shape[1]):
            w = weights[j, i]
            if w > w_hi[j]:
                weights[j, i] = w_hi[j]
            elif w < w_lo[j]:
                weights[j, i] = w_lo[j]
            elif math.isfinite(w):
                continue
            else:
                weights[j, i] = 0.0
            hits[j] += 1
            total += 1
    return total


@njit(cache=True)
def bound_weights_batch(weights, w_lo, w_hi, hits):
    """:func:`bound_weights` for S sessions: ``weights`` (S, k, N), ``w_lo``, ``w_hi``, ``hits`` (S, k)."""
    total = 0
    for s in range(weights.shape[0]):
        total += bound_weights(weights[s], w_lo[s], w_hi[s], hits[s])
    return total
