"""Parameters of the method, with the paper's defaults (README, "Decisions").

Plain frozen dataclasses: the engine takes them as they are, the service and API convert
them from and to their pydantic schemas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

LearnerName = Literal["per_kernel", "global"]


@dataclass(frozen=True)
class DMPParameters:
    """Periodic DMP (eq. 4-7): ``N`` kernels of width ``h`` on [0, 2pi), gains ``a_z``, ``b_z``."""

    n_kernels: int = 25
    width: float | None = None  # h; None means 2.5 * n_kernels
    alpha_z: float = 8.0
    beta_z: float = 2.0
    amplitude: float = 1.0  # r

    @property
    def kernel_width(self) -> float:
        return 2.5 * self.n_kernels if self.width is None else self.width


@dataclass(frozen=True)
class OscillatorParameters:
    """Adaptive frequency oscillator with its Fourier estimate (eq. 1-3).

    ``coupling_strength`` is K, ``learning_rate`` is eta_f, ``n_harmonics`` is M. The paper's
    lineage uses K = 20, eta_f = 2; integrated at 1-2 ms those leave Omega rippling a few
    percent, so the default K locks within 1 % instead (see tests/unit/test_phase.py).
    """

    coupling_strength: float = 2.0
    learning_rate: float = 2.0
    n_harmonics: int = 10


@dataclass(frozen=True)
class LearningParameters:
    """RLS with forgetting (eq. 9-11), per kernel (the paper's) or global (full covariance)."""

    learner: LearnerName = "per_kernel"
    forgetting_factor: float = 0.9995  # lambda
    initial_covariance: float = 1.0  # P_i(0)
    # P is kept inside these bounds so an idle kernel or a stopped phase cannot wind it up.
    min_covariance: float = 1e-9
    max_covariance: float = 1.0


@dataclass(frozen=True)
class CouplingParameters:
    """Gesture field (eq. 14-16): C_y = gamma * s(|o - x|) * A(phi_x) * d."""

    gamma: float = 100.0
    eta: float = 20.0
    r_m: float = 0.35
    beta: float = -8.0 / math.pi


@dataclass(frozen=True)
class MappingParameters:
    """Damped least-squares J# (eq. 17): damping grows only when sigma_min < threshold."""

    singular_value_threshold: float = 0.05
    max_damping: float = 0.05


@dataclass(frozen=True)
class GestureParameters:
    """Distances xi between a hand and the field origin it defines (eq. 20-21), metres."""

    xi_push: float = 0.1
    xi_pull: float = 0.1


@dataclass(frozen=True)
class LimitParameters:
    """Command limiter and weight bound (docs/limits.md).

    URDFs carry position and velocity limits only: the margin is a fraction of each joint's
    range, and ``a_max = v_max / acceleration_time``, ``j_max = a_max / jerk_time``.
    """

    margin_fraction: float = 0.02
    acceleration_time: float = 0.1  # s to full speed at a_max
    jerk_time: float = 0.02  # s to full acceleration at j_max
    bound_weights: bool = True  # clip the learned weights to the interval that keeps the pattern inside


@dataclass(frozen=True)
class EngineParameters:
    """Everything one coaching loop needs."""

    dmp: DMPParameters = field(default_factory=DMPParameters)
    oscillator: OscillatorParameters = field(default_factory=OscillatorParameters)
    learning: LearningParameters = field(default_factory=LearningParameters)
    coupling: CouplingParameters = field(default_factory=CouplingParameters)
    mapping: MappingParameters = field(default_factory=MappingParameters)
    gesture: GestureParameters = field(default_factory=GestureParameters)
    limits: LimitParameters = field(default_factory=LimitParameters)
    control_period: float = 0.002  # dt, 500 Hz
    imitation_periods: int = 20  # periods of the demonstration learned before t = 0 (>= 10)


#: The paper's coaching parameters per robot (Sec. III for the planar arm, Sec. IV for the humanoid).
PAPER_COUPLING: dict[str, CouplingParameters] = {
    "planar3": CouplingParameters(gamma=100.0, eta=20.0, r_m=0.35, beta=-8.0 / math.pi),
    "talos_left_arm": CouplingParameters(gamma=10.0, eta=10.0, r_m=0.15, beta=-10.0 / math.pi),
}


#: Reach (m) of the paper's robots, ``Robot.reach``: the sum of the link lengths from the first
#: joint to the end-effector frame (planar3: three 1 m links; Talos' arm to gripper_left_base_link).
PAPER_REACH: dict[str, float] = {"planar3": 3.0, "talos_left_arm": 0.7756}

# How each coupling parameter scales with the robot's size outside the paper robots' span
# (similarity: the gate's radius with the robot, its steepness with 1/size, gamma with the
# size so that J# C_y, in rad, stays the same; beta is an angle's factor, dimensionless).
_SIZE_EXPONENT = {"gamma": 1.0, "eta": -1.0, "r_m": 1.0, "beta": 0.0}


def paper_coupling(robot_name: str) -> CouplingParameters:
    """The paper's coaching parameters for ``robot_name`` (the humanoid's for other URDFs).

    Kept for callers that have no robot; :func:`coupling_defaults` scales them to any robot.
    """
    return PAPER_COUPLING.get(paper_robot(robot_name) or "", PAPER_COUPLING["talos_left_arm"])


def paper_robot(robot_name: str) -> str | None:
    """The paper robot ``robot_name`` is (another frame or a subset of its joints), or None."""
    base = robot_name.partition("#")[0].partition("[")[0]
    return base if base in PAPER_COUPLING else None


def coupling_defaults(robot_name: str, reach: float | None = None) -> CouplingParameters:
    """Coupling parameters (eq. 14-16) that fit a robot of size ``reach``.

    The paper's values for planar3 and talos_left_arm (whatever ``reach``). Any other robot:
    each parameter p follows the power law through the two paper robots, ``p = p_T (R /
    R_T)^k`` with ``k = log(p_P / p_T) / log(R_P / R_T)`` (T: the humanoid arm, P: the planar
    robot), for a reach R between theirs (0.78 m to 3 m); beyond them it scales by similarity
    from the nearer one (gamma and r_m with R, eta with 1/R, beta constant), so the field keeps
    its size relative to the robot and J# C_y its size in rad. Clamped into
    :data:`COUPLING_RANGES`. README, "Decisions": coupling defaults per robot.

    Parameters
    ----------
    robot_name : str
        ``Robot.name``.
    reach : float, optional
        ``Robot.reach`` in metres; None (or not finite and positive): the humanoid arm's values.

    Returns
    -------
    CouplingParameters
    """
    paper = paper_robot(robot_name)
    if paper is not None:
        return PAPER_COUPLING[paper]
    if reach is None or not (math.isfinite(reach) and reach > 0):
        return PAPER_COUPLING["talos_left_arm"]
    small, large = PAPER_COUPLING["talos_left_arm"], PAPER_COUPLING["planar3"]
    r_small, r_large = PAPER_REACH["talos_left_arm"], PAPER_REACH["planar3"]
    values = {}
    for name in ("gamma", "eta", "r_m", "beta"):
        p_small, p_large = getattr(small, name), getattr(large, name)
        if reach <= r_small:
            value = p_small * (reach / r_small) ** _SIZE_EXPONENT[name]
        elif reach >= r_large:
            value = p_large * (reach / r_large) ** _SIZE_EXPONENT[name]
        else:
            k = math.log(p_large / p_small) / math.log(r_large / r_small)
            value = p_small * (reach / r_small) ** k
        values[name] = value
    clamped, _ = clamp_to_range(values, COUPLING_RANGES)
    return CouplingParameters(**clamped)


# --------------------------------------------------------------------------- accepted ranges
# Inclusive (min, max) for the API's pydantic ``Field(ge=..., le=...)``. With the weight bound and
# the command limiter no set inside these ranges can drive the pattern or the commands out of the
# joint limits (docs/limits.md); the ranges keep the numbers meaningful and the RLS well scaled.

#: Coupling (eq. 14-16): gamma (field strength), eta (gate steepness, 1/m), r_m (gate radius, m),
#: beta (angular factor; only |beta| is used).
COUPLING_RANGES: dict[str, tuple[float, float]] = {
    "gamma": (0.0, 1000.0),
    "eta": (0.0, 1000.0),
    "r_m": (0.0, 10.0),
    "beta": (-10.0, 10.0),
}

#: Gesture distances xi between a hand and its field origin (eq. 20-21), metres.
GESTURE_RANGES: dict[str, tuple[float, float]] = {
    "xi_push": (0.0, 1.0),
    "xi_pull": (0.0, 1.0),
}

#: Limiter parameters (:class:`LimitParameters`).
LIMIT_RANGES: dict[str, tuple[float, float]] = {
    "margin_fraction": (0.0, 0.25),
    "acceleration_time": (0.01, 10.0),
    "jerk_time": (0.001, 1.0),
}


def clamp_to_range(values: dict, ranges: dict[str, tuple[float, float]]) -> tuple[dict, list[str]]:
    """``values`` with every entry named in ``ranges`` clamped into it, and the names clamped.

    For callers that clamp and report instead of refusing (the API refuses with a 422).
    Non-finite values are not clamped: they raise ValueError naming the parameter.
    """
    out, clamped = dict(values), []
    for name, (lo, hi) in ranges.items():
        if name not in out:
            continue
        value = float(out[name])
        if not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {out[name]!r}")
        if value < lo or value > hi:
            out[name] = min(max(value, lo), hi)
            clamped.append(name)
    return out, clamped
