"""The simulated robots' safe stop when their commands stop (docs/simulator.md, "Braking").

When no valid command has arrived for ``hold_after_s`` (100 ms), a robot brakes: every joint's
speed falls at most ``a_max dt`` per tick (``a_max`` the command limiter's acceleration bound,
``v_max / 0.1 s``, docs/limits.md), so it stops within 0.1 s and ``v^2 / (2 a_max)`` of travel,
and then holds that position (what a real driver's safe stop does: a category-1/2 stop).
"""

from __future__ import annotations

import numpy as np

from robot_sim.tracking import TrackingModel
from server.coaching.parameters import LimitParameters


def brake(q, qd, dv, dt, lower, upper):
    """One tick of a safe stop; returns (q_next, qd). Pure, vectorised.

    Each joint's speed falls by at most ``dv`` (``a_max dt``) towards zero, so the backward
    differences a driver sees keep ``|qdd| <= a_max``; once at rest it stays there. A joint that
    reaches its position limit stops there (clipped, as in ``track``).
    """
    v = np.sign(qd) * np.maximum(np.abs(qd) - dv, 0.0)
    q_next = np.clip(q + v * dt, lower, upper)
    return q_next, (q_next - q) / dt


class SafeStop:
    """The hold state of ``count`` robots: which are holding (braking, or at rest), and the brake.

    Parameters
    ----------
    model : robot_sim.tracking.TrackingModel
        The robots' limits and period.
    count : int
        Robots (all holding at first: none has a command yet).
    hold_after_s : float
        Seconds without a valid command after which a robot brakes.
    """

    def __init__(self, model: TrackingModel, count: int, hold_after_s: float):
        self.model = model
        self.hold_after_s = float(hold_after_s)
        #: the brake's deceleration: the command limiter's acceleration bound (docs/limits.md)
        self.amax = model.vmax / LimitParameters().acceleration_time
        self._dv = self.amax * model.period
        self.holding = np.ones(count, dtype=bool)

    def apply(self, fresh, q, qd, q_next, qd_next) -> None:
        """Brake, from ``q``, ``qd``, every robot without a ``fresh`` command: its rows of
        ``q_next``, ``qd_next`` (the tracking step's) are replaced in place."""
        self.holding = held = ~fresh
        if not fresh.all():
            model = self.model
            q_next[held], qd_next[held] = brake(q[held], qd[held], self._dv, model.period, model.lower, model.upper)
