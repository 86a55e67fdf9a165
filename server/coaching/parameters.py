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


def paper_coupling(robot_name: str) -> CouplingParameters:
    """The paper's coaching parameters for ``robot_name`` (the humanoid's for other URDFs)."""
    return PAPER_COUPLING.get(robot_name, PAPER_COUPLING["talos_left_arm"])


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
