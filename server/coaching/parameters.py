"""Parameters of the method, with the paper's defaults (DESIGN section 1 and 2).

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
class EngineParameters:
    """Everything one coaching loop needs."""

    dmp: DMPParameters = field(default_factory=DMPParameters)
    oscillator: OscillatorParameters = field(default_factory=OscillatorParameters)
    learning: LearningParameters = field(default_factory=LearningParameters)
    coupling: CouplingParameters = field(default_factory=CouplingParameters)
    mapping: MappingParameters = field(default_factory=MappingParameters)
    gesture: GestureParameters = field(default_factory=GestureParameters)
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
