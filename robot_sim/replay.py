"""``dmp-coach sim --replay FILE``: a simulated robot that moves by itself, as a hand would move it.

While no coaching service commands it (no valid command for ``hold_after_s``), a replaying
robot follows a joint trajectory in a loop: a demonstration file (CSV or NPZ, the formats
``--demo`` reads) or ``default`` (the robot's default movement). That is what a user does in
kinesthetic teaching, so ``POST /api/robots/{rid}/demonstrations/record`` can be tried and
tested on a simulator. Once a service commands it, the robot follows the commands; it
resumes the replay when they stop.
"""

from __future__ import annotations

import numpy as np


class Replay:
    """A joint trajectory played in a loop: ``at(t)`` gives ``(q, qd)`` at robot time ``t``.

    Parameters
    ----------
    time : array_like, shape (T,)
        Seconds, strictly increasing.
    positions : array_like, shape (T, n_joints)
    periodic : bool
        True: the samples are exactly one period (the last wraps to the first one step later).
    """

    def __init__(self, time, positions, periodic: bool = False):
        t = np.asarray(time, dtype=float) - float(time[0])
        q = np.asarray(positions, dtype=float)
        if periodic:  # close the loop one step after the last sample
            dt = float(t[1] - t[0])
            t, q = np.append(t, t[-1] + dt), np.vstack([q, q[:1]])
        self.time, self.positions = t, q
        self.duration = float(t[-1])
        self.velocities = np.gradient(q, t, axis=0)

    @classmethod
    def load(cls, spec: str, robot) -> "Replay":
        """``default`` (the robot's default movement) or a CSV / NPZ file of the robot's joints.

        Raises
        ------
        DemonstrationError
            Unreadable file, wrong joint count, a trajectory that cannot be played.
        """
        from server.models.demos import default_demonstration, load_demonstration

        if spec == "default":
            demo = default_demonstration(robot)
        else:
            demo = load_demonstration(spec, robot.n_joints, joint_names=list(robot.joint_names))
        positions = np.clip(demo.positions, robot.lower_limits, robot.upper_limits)
        return cls(demo.time, positions, periodic=demo.periodic)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at time ``t`` (looped; linear between samples)."""
        s = float(t) % self.duration
        i = int(np.clip(np.searchsorted(self.time, s, side="right") - 1, 0, len(self.time) - 2))
        a = (s - self.time[i]) / (self.time[i + 1] - self.time[i])
        q = (1.0 - a) * self.positions[i] + a * self.positions[i + 1]
        return q, (1.0 - a) * self.velocities[i] + a * self.velocities[i + 1]
