"""The command limiter's kernels, between the engine and the robot (docs/limits.md).

:func:`limit_commands` turns the engine's joint positions into commands that stay inside
``[lower + margin, upper - margin]`` and whose finite differences at ``dt`` respect the
velocity, acceleration and jerk bounds, for *any* input (NaN, inf, jumps, 1e9 rad/s),
after ros2_control's joint limiters and Franka's rate limiter, with braking-aware bounds;
:func:`reset_commands` starts a session from the robot's measured state.

Definitions: the limiter's outputs ``q_n`` are what the driver receives every ``dt``; the bounds
hold for their backward differences ``qd_n = (q_n - q_{n-1}) / dt``, ``qdd_n = (qd_n - qd_{n-1})
/ dt`` and ``qddd_n = (qdd_n - qdd_{n-1}) / dt`` (up to floating-point rounding).

Why the position bound holds with bounded acceleration and jerk: every accepted command leaves
the joint in a state ``(q, qd, qdd)`` from which the *stop policy* (:func:`stop_step`, a
jerk-limited bang-bang stop that ends at rest) stays inside the position and velocity bounds.
That set of states is invariant under the stop policy (the stop from the next state is the tail
of the stop from this one, computed by the same floating-point operations), so the stop step is
always an admissible fallback; a command is accepted only if it keeps the state in the set,
otherwise the limiter bisects between it and the stop step.

Layout: stateless ``numba`` kernels over ``(S, k)`` arrays (S sessions of one robot model,
k joints); the objects holding the limits and the state are in :mod:`server.coaching.limiter`.
"""

from __future__ import annotations

import math

from numba import njit

#: Kinds of limit hit, in the order of the last axis of the ``hits`` counters.
LIMIT_KINDS = ("position", "velocity", "acceleration", "jerk", "nonfinite")
POSITION, VELOCITY, ACCELERATION, JERK, NONFINITE = range(5)


_BISECTIONS = 8  # the choice between a command and the stop step: 2 J dt / 2^8 resolution
_REST = 1e-12  # relative |qd|, |qdd| below which a simulated stop is at rest


# --------------------------------------------------------------------------- stop policy
@njit(cache=True)
def residual_velocity(v, a, da, dt):
    """Velocity left once the acceleration ``a`` is ramped to zero at the jerk bound.

    The ramp's accelerations are ``a - i da`` (towards zero, ``da = j_max dt``) until zero,
    so ``v_r = v + dt sign(a) sum_i max(|a| - i da, 0)``.
    """
    x = abs(a)
    m = math.ceil(x / da) - 1.0
    if m < 0.0:
        m = 0.0
    s = dt * (m * x - da * m * (m + 1.0) * 0.5)
    return v + s if a > 0.0 else v - s


@njit(cache=True)
def stop_step(v, a, da, amax, dt):
    """Next acceleration of the stop policy: bring ``(qd, qdd)`` to rest within the bounds.

    Bang-bang on the jerk: while the residual velocity (:func:`residual_velocity`) is positive
    the acceleration decreases at the jerk bound down to ``-a_max``; on the step where that
    would overshoot, the acceleration is chosen so the residual velocity is zero, and from
    there it is ramped to zero, arriving at ``qd = 0`` (mirrored for a negative residual).
    The step changes the acceleration by at most ``da = j_max dt`` and keeps ``|qdd| <= a_max``.
    """
    vr = residual_velocity(v, a, da, dt)
    if abs(vr) <= 1e-14 * (abs(v) + dt * abs(a) * (abs(a) / da + 1.0)):  # zero but for rounding
        return a - min(abs(a), da) if a > 0.0 else a + min(abs(a), da)
    sign = 1.0 if vr > 0.0 else -1.0
    v *= sign
    a *= sign
    toward_zero = a - min(a, da) if a > 0.0 else a + min(-a, da)
    lo = max(a - da, -amax)
    if lo > toward_zero:  # only if |a| > a_max, which the limiter never produces
        lo = toward_zero
    if residual_velocity(v + lo * dt, lo, da, dt) >= 0.0:
        return sign * lo
    # The switching step. On [lo, toward_zero] (<= 0) the residual velocity of x is piecewise
    # linear, v + dt ((m + 1) x + da m (m + 1) / 2) with m = ceil(-x / da) - 1, and its root's
    # piece is the m with T(m) < v / (dt da) <= T(m + 1), T the triangular numbers.
    c = v / (dt * da)
    if not c > 0.0:  # v > 0 on this branch but for rounding
        return sign * toward_zero
    m = max(math.ceil(0.5 * (math.sqrt(1.0 + 8.0 * c) - 1.0)) - 1.0, 0.0)
    if m * (m + 1.0) * 0.5 >= c and m > 0.0:  # rounding at a piece boundary
        m -= 1.0
    x = -(c + 0.5 * m * (m + 1.0)) * da / (m + 1.0)
    x = min(max(x, lo), toward_zero)
    for _ in range(4):  # never leave a negative residual from rounding: the stop ends at rest
        if residual_velocity(v + x * dt, x, da, dt) >= 0.0:
            break
        x = min(x + 4e-16 * (da + abs(x)), toward_zero)
    return sign * x


@njit(cache=True)
def stop_excursion(p, v, a, da, amax, vmax, dt):
    """Lowest and highest position and highest speed of the stop policy from ``(p, v, a)``.

    Simulates :func:`stop_step` until rest with the limiter's own update (``v += a dt``,
    ``p += v dt``). Returns ``(p_min, p_max, speed_max, stopped)``; ``stopped`` is False if
    the stop did not end within the longest possible stop (then the state is not admissible).
    """
    p_min = p
    p_max = p
    speed = abs(v)
    cap = int(4.0 * amax / da + 3.0 * vmax / (amax * dt)) + 50
    rest_v = _REST * vmax
    rest_a = _REST * amax
    for _ in range(cap):
        if abs(v) <= rest_v and abs(a) <= rest_a:
            return p_min, p_max, speed, True
        a = stop_step(v, a, da, amax, dt)
        v = v + a * dt
        p = p + v * dt
        p_min = min(p_min, p)
        p_max = max(p_max, p)
        speed = max(speed, abs(v))
    return p_min, p_max, speed, False


@njit(cache=True)
def _admissible(p, v, a, a1, low, high, vmax, amax, da, dt):
    """Whether acceleration ``a1`` leaves an admissible state: -1 if so, else the refusing kind (POSITION, VELOCITY)."""
    v1 = v + a1 * dt
    p1 = p + v1 * dt
    if not (abs(v1) <= vmax):
        return VELOCITY
    vr = residual_velocity(v1, a1, da, dt)
    if not (abs(vr) <= vmax):
        return VELOCITY
    if not (low <= p1 <= high):
        return POSITION
    # Cheap sufficient test: the stop never exceeds max(|v1|, |vr|) and lasts at most n steps.
    speed = max(abs(v1), abs(vr))
    steps = 2.0 * (abs(a1) + amax) / da + 2.0 * speed / (amax * dt) + 4.0
    reach = speed * dt * steps
    if p1 - reach >= low and p1 + reach <= high:
        return -1
    return _stop_inside(p1, v1, a1, low, high, vmax, amax, da, dt)


@njit(cache=True)
def _stop_inside(p, v, a, low, high, vmax, amax, da, dt):
    """:func:`stop_excursion` against bounds, ending as soon as the answer is known."""
    cap = int(4.0 * amax / da + 3.0 * vmax / (amax * dt)) + 50
    rest_v = _REST * vmax
    rest_a = _REST * amax
    for n in range(cap):
        if abs(v) <= rest_v and abs(a) <= rest_a:
            return -1
        a = stop_step(v, a, da, amax, dt)
        v = v + a * dt
        p = p + v * dt
        if not (low <= p <= high):
            return POSITION
        if not abs(v) <= vmax:
            return VELOCITY
        if n % 8 == 7:
            speed = max(abs(v), abs(residual_velocity(v, a, da, dt)))
            reach = speed * dt * (2.0 * (abs(a) + amax) / da + 2.0 * speed / (amax * dt) + 4.0)
            if p - reach >= low and p + reach <= high:
                return -1
    return VELOCITY


# --------------------------------------------------------------------------- tracking
@njit(cache=True)
def _ramp(p, v, a, j, t):
    """State after ``t`` seconds of constant jerk ``j``."""
    return p + t * (v + t * (0.5 * a + t * j / 6.0)), v + t * (a + 0.5 * j * t), a + j * t


@njit(cache=True)
def stopping_offset(v, a, amax, jmax):
    """Distance travelled by a continuous time-optimal jerk-limited stop from ``(v, a)``.

    Jerk ``-j_max``, optionally a hold at ``-a_max``, then ``+j_max`` back to zero
    acceleration at zero velocity (mirrored when the residual ``v + a|a|/(2 j_max)`` is
    negative). Used only to steer the command towards the target; the limits are enforced by
    :func:`stop_excursion`.
    """
    vr = v + a * abs(a) / (2.0 * jmax)
    sign = 1.0 if vr >= 0.0 else -1.0
    v *= sign
    a *= sign
    peak_sq = jmax * v + 0.5 * a * a
    peak = math.sqrt(max(peak_sq, 0.0))
    p = 0.0
    if peak <= amax:
        p, v, a = _ramp(p, v, a, -jmax, max((a + peak) / jmax, 0.0))
    else:
        p, v, a = _ramp(p, v, a, -jmax, max((a + amax) / jmax, 0.0))
        hold = max((v - amax * amax / (2.0 * jmax)) / amax, 0.0)
        p, v, a = _ramp(p, v, a, 0.0, hold)
    p, v, a = _ramp(p, v, a, jmax, max(-a / jmax, 0.0))
    return sign * p


@njit(cache=True)
def _tracking_acceleration(p, v, target, target_v, target_a, lo, hi, amax, jmax, dt):
    """Acceleration in ``[lo, hi]`` that brings the joint onto the target without overshoot.

    Chosen so the error to the target would stop at zero (``e + stopping_offset(e', e'') = 0``,
    by bisection: the offset grows with the acceleration).
    """

    def gap(a1):
        v1 = v + a1 * dt
        return (p + v1 * dt - target) + stopping_offset(v1 - target_v, a1 - target_a, amax, jmax)

    if gap(hi) <= 0.0:
        return hi
    if gap(lo) >= 0.0:
        return lo
    for _ in range(_BISECTIONS + 4):
        mid = 0.5 * (lo + hi)
        if gap(mid) > 0.0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------- kernels
@njit(cache=True)
def _limit_joint(s, j, target, q, qd, qdd, q_ref, qd_ref, low, high, lower, upper, vmax, amax, jmax, dt, hits):
    p, v, a = q[s, j], qd[s, j], qdd[s, j]
    vm, am = vmax[j], amax[j]
    da = jmax[j] * dt
    box_lo = max(a - da, -am)
    box_hi = min(a + da, am)
    lo_j, hi_j = low[s, j], high[s, j]
    t = target[s, j]
    if not math.isfinite(t):
        hits[s, j, NONFINITE] += 1
        a1 = stop_step(v, a, da, am, dt)  # admissible from an admissible state
    else:
        clipped = not (lower[j] <= t <= upper[j])
        if clipped:
            hits[s, j, POSITION] += 1
            t = min(max(t, lower[j]), upper[j])
        t_v = min(max((t - q_ref[s, j]) / dt, -vm), vm)
        t_a = min(max((t_v - qd_ref[s, j]) / dt, -am), am)
        q_ref[s, j] = t
        qd_ref[s, j] = t_v
        v_pass = (t - p) / dt  # the command that reaches the target in one step
        a_pass = (v_pass - v) / dt
        kind = -1
        if not abs(v_pass) <= vm:
            kind = VELOCITY
        elif not abs(a_pass) <= am:
            kind = ACCELERATION
        elif not abs(a_pass - a) <= da:
            kind = JERK
        if kind < 0:
            a1 = a_pass
        else:
            hits[s, j, kind] += 1
            a1 = _tracking_acceleration(p, v, t, t_v, t_a, box_lo, box_hi, am, jmax[j], dt)
        refused = _admissible(p, v, a, a1, lo_j, hi_j, vm, am, da, dt)
        if refused >= 0:
            if refused != kind and not (refused == POSITION and clipped):
                hits[s, j, refused] += 1  # each kind counted once per tick
            good = stop_step(v, a, da, am, dt)
            bad = a1
            for _ in range(_BISECTIONS):
                mid = 0.5 * (good + bad)
                if _admissible(p, v, a, mid, lo_j, hi_j, vm, am, da, dt) >= 0:
                    bad = mid
                else:
                    good = mid
            a1 = good
    if not math.isfinite(a1):  # cannot happen (every branch above is finite); never let a NaN out
        a1 = a - min(a, da) if a > 0.0 else a + min(-a, da)
    v1 = v + a1 * dt
    p1 = p + v1 * dt
    if lo_j < lower[j] or hi_j > upper[j]:  # recovering from a start outside the margin
        p_min, p_max, peak, stopped = stop_excursion(p1, v1, a1, da, am, vm, dt)
        if stopped:
            low[s, j] = max(lo_j, min(lower[j], p_min))
            high[s, j] = min(hi_j, max(upper[j], p_max))
    q[s, j] = min(max(p1, lo_j), hi_j)  # a no-op but for rounding: the position is sacred
    qd[s, j] = v1
    qdd[s, j] = a1


@njit(cache=True)
def limit_commands(target, q, qd, qdd, q_ref, qd_ref, low, high, lower, upper, vmax, amax, jmax, dt, hits):
    """Limit one tick of joint commands for S sessions of one robot model, in place.

    Parameters
    ----------
    target : ndarray, shape (S, k)
        The engine's joint positions (any values: NaN, inf and jumps are handled).
    q, qd, qdd : ndarray, shape (S, k)
        The limiter's state, updated to this tick's command: the position to send and its
        backward differences (``qd`` is the velocity to send with it).
    q_ref, qd_ref : ndarray, shape (S, k)
        Last clipped target and its velocity estimate (the tracking reference).
    low, high : ndarray, shape (S, k)
        Position bounds in force: ``lower``/``upper`` except while a session recovers from a
        start outside the margin (set by :func:`reset_commands`, shrinking back).
    lower, upper, vmax, amax, jmax : ndarray, shape (k,)
        Position bounds with the margin, velocity, acceleration and jerk bounds.
    dt : float
        Control period, seconds.
    hits : ndarray of int64, shape (S, k, 5)
        Counters per session, joint and kind (:data:`LIMIT_KINDS`), incremented in place.
    """
    for s in range(target.shape[0]):
        for j in range(target.shape[1]):
            _limit_joint(s, j, target, q, qd, qdd, q_ref, qd_ref, low, high, lower, upper, vmax, amax, jmax, dt, hits)


@njit(cache=True)
def reset_commands(
    s,
    q_measured,
    qd_measured,
    q,
    qd,
    qdd,
    q_ref,
    qd_ref,
    low,
    high,
    lower,
    upper,
    hard_lower,
    hard_upper,
    vmax,
    amax,
    jmax,
    dt,
):
    """Start session ``s`` from the robot's measured state ``(q_measured, qd_measured)``, (k,).

    The position is clamped into the robot's limits and the velocity into ``+-v_max``, then
    reduced until the stop from there stays inside the robot's limits (at rest it always does);
    the acceleration starts at zero. A start outside the margin widens ``low``/``high`` to the
    stop's reach, and the limiter brings the joint back inside with bounded derivatives.
    Non-finite measured values count as the limits' middle at rest.
    """
    for j in range(q_measured.shape[0]):
        p = q_measured[j]
        v = qd_measured[j]
        if not math.isfinite(p):
            p = 0.5 * (hard_lower[j] + hard_upper[j]) if math.isfinite(hard_lower[j] + hard_upper[j]) else 0.0
            v = 0.0
        if not math.isfinite(v):
            v = 0.0
        p = min(max(p, hard_lower[j]), hard_upper[j])
        v = min(max(v, -vmax[j]), vmax[j])
        da = jmax[j] * dt
        p_min, p_max = p, p
        inside = False
        for _ in range(60):
            p_min, p_max, peak, stopped = stop_excursion(p, v, 0.0, da, amax[j], vmax[j], dt)
            if stopped and hard_lower[j] <= p_min and p_max <= hard_upper[j]:
                inside = True
                break
            v *= 0.5
        if not inside:
            v = 0.0
            p_min, p_max = p, p
        q[s, j], qd[s, j], qdd[s, j] = p, v, 0.0
        q_ref[s, j], qd_ref[s, j] = p, v
        low[s, j] = min(lower[j], p_min)
        high[s, j] = max(upper[j], p_max)
