"""Which of the service's commands go out to a ROS 2 arm, and when (docs/ros2.md, "Commands").

A command goes out at once while there is a *credit*; each accepted joint state gives one (at
most ``MAX_CREDITS``), so the arm gets commands at its own state rate: a 100 Hz arm 100 a
second (the newest), a 500 Hz arm each of the service's 500 without waiting. A command that
finds no credit waits for the next state; a newer one replaces it (``superseded``), except the
first after (re)arming, the service's reset to the measured state, which goes out before any
newer one. Commands of a service whose ownership has ended are refused by the fence.
"""

from __future__ import annotations

import numpy as np

from server.wire.robot_io import CommandFence

#: Commands that may go out ahead of the states (absorbs the jitter of two unsynchronised clocks).
MAX_CREDITS = 2


class CommandGate:
    """The credits, the waiting command and the fence of one ROS 2 link (one thread at a time).

    Parameters
    ----------
    lower, upper : array_like
        The URDF's joint limits: every command is clamped to them.
    """

    def __init__(self, lower, upper):
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        #: the highest fencing number of the commands taken (docs/fleet.md)
        self.fence = CommandFence()
        self.credits = 0
        self.pending: list | None = None
        self.pending_is_reset = False
        self.reset_due = False  # armed, and nothing sent since: the next command is the reset
        self.held = 0  # commands not forwarded: ROS 2 side silent, or before the service's reset
        self.superseded = 0  # valid commands a newer one replaced while waiting for a credit

    def arm(self) -> None:
        """A service asked for the robot's info: its next command is its reset."""
        self.reset_due = True

    def clear(self) -> None:
        """The ROS 2 side went silent: no credit, nothing waiting, no reset due."""
        self.credits, self.pending = 0, None
        self.pending_is_reset = self.reset_due = False

    def credit(self) -> list | None:
        """One joint state came: one more credit; the waiting command to send now, if any."""
        self.credits = min(MAX_CREDITS, self.credits + 1)
        return None if self.pending is None else self._take(self.pending)

    def offer(self, q, newest: bool = True) -> list | None:
        """A checked command: clamped, to send now (a credit is taken), or None (it waits for
        the next credit, the waiting reset goes first, or a newer one came with it: ``newest``
        False, unless the reset is due)."""
        if not newest and not self.reset_due:
            self.superseded += 1
            return None
        if self.pending is not None:
            self.superseded += 1
            if self.pending_is_reset:
                return None
        q = np.clip(np.asarray(q, dtype=float), self.lower, self.upper).tolist()
        if self.credits > 0:
            return self._take(q)
        self.pending, self.pending_is_reset = q, self.reset_due
        return None

    def _take(self, q: list) -> list:
        self.pending, self.pending_is_reset, self.reset_due = None, False, False
        self.credits -= 1
        return q
