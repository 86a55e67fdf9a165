"""The simulated robots' tracking model: their joint limits, rate and gain.

Tracking model (per joint, period dt): the position error decays exactly as the first-order
system e' = -kp e over one period (not an Euler step of it, which oscillates once kp dt > 2,
i.e. below 25 Hz with kp = 50), then the speed is saturated and the position clipped::

    qd_des = clip(qd_cmd + (q_cmd - q) * (1 - exp(-kp dt)) / dt, -v_max, v_max)
    q'     = clip(q + qd_des * dt, lower, upper)
    qd     = (q' - q) / dt                 # what is published, |qd| <= v_max

With qd_cmd = 0 the error shrinks by the factor exp(-kp dt) in (0, 1) per tick (less when
saturated), so a step converges monotonically, without overshoot, at any rate.
"""

from __future__ import annotations

import numpy as np

from server.wire.robot_io import effective_velocity_limits

#: Accepted simulation rates, Hz.
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 2000.0


def tracking_gain(kp: float, dt: float) -> float:
    """The gain that makes one period of ``track`` the exact first-order decay exp(-kp dt)."""
    return float(-np.expm1(-kp * dt) / dt)


def track(q, q_cmd, qd_cmd, dt, kp, lower, upper, vmax, gain=None):
    """One step of the tracking model; returns (q_next, qd). Pure, vectorised.

    Any shape that broadcasts: ``(n,)`` for one robot, ``(count, n)`` for a batch with the
    limits of shape ``(n,)``. ``gain`` is ``tracking_gain(kp, dt)`` (computed when not given):
    below 1/dt at any rate, so the error never changes sign within a period.
    """
    if gain is None:
        gain = tracking_gain(kp, dt)
    qd_des = np.clip(qd_cmd + gain * (q_cmd - q), -vmax, vmax)
    q_next = np.clip(q + qd_des * dt, lower, upper)
    # Clipping q can only shrink |qd|, so |qd| <= vmax.
    return q_next, (q_next - q) / dt


class TrackingModel:
    """``track`` with one model's limits at one rate (every robot of a process shares it).

    Parameters
    ----------
    robot : server.models.robots.Robot
        Its position limits, and its velocity limits (``effective_velocity_limits``).
    rate : float
        Simulation rate, Hz (``MIN_RATE_HZ`` .. ``MAX_RATE_HZ``); the period is ``1 / rate``.
    kp : float
        Tracking gain, 1/s (positive).
    """

    def __init__(self, robot, rate: float, kp: float):
        if not (np.isfinite(rate) and MIN_RATE_HZ <= rate <= MAX_RATE_HZ):
            raise ValueError(f"rate must be within [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, got {rate}")
        if not (np.isfinite(kp) and kp > 0):
            raise ValueError(f"kp must be a positive number, got {kp}")
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.kp = float(kp)
        self.gain = tracking_gain(self.kp, self.period)
        self.lower = np.asarray(robot.lower_limits, dtype=float).copy()
        self.upper = np.asarray(robot.upper_limits, dtype=float).copy()
        self.vmax = effective_velocity_limits(robot)

    def step(self, q, q_cmd, qd_cmd):
        """One period of ``track`` from ``q`` towards ``q_cmd`` (feed-forward ``qd_cmd``)."""
        return track(q, q_cmd, qd_cmd, self.period, self.kp, self.lower, self.upper, self.vmax, self.gain)
