"""The paper's coaching experiments as runnable cases (README, "Decisions": the experiments).

A :class:`CoachingCase` says where, when and how the coach points; :func:`run_case` learns
the robot's demonstration, runs the coaching loop in simulated time at the control period
and records every tick in a :class:`RunRecord`, from which ``metrics.figures`` computes the
figures the project is judged by.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from server.models.demos import Demonstration, default_demonstration
from server.models.robots import Robot
from server.coaching.calibration import Calibration, fit_rigid_transform
from server.coaching.gestures import Hand, SkeletonGesture, interpret_skeleton, point_gesture
from server.coaching.parameters import EngineParameters, coupling_defaults
from server.coaching.session import CoachingLoop


@dataclass(frozen=True)
class SkeletonCoach:
    """A coach seen by a body tracker: one hand holds a push or pull gesture.

    The hand is placed so that eq. 18-21 give back ``origin`` and ``direction`` (robot frame);
    its wrist and elbow are observed in the sensor frame, with noise, and mapped back through a
    calibration fitted from noisy point pairs, as in the paper's Sec. IV.
    """

    hand: str  # "right" pushes, "left" pulls
    sensor_to_robot: Calibration
    calibration: Calibration
    noise_m: float = 0.002
    rate_hz: float = 30.0
    seed: int = 0


@dataclass(frozen=True)
class CoachingCase:
    """Where, when and how a coach points during one run.

    Attributes
    ----------
    origin, direction : tuple of float, optional
        The coaching point o and direction d in the robot's task frame.
    follow : float, optional
        Fig. 4: o kept at this distance from the end-effector, on the side away from the path's
        centre, and d pointing at the centre.
    coach_from, coach_until : float
        Coaching switched on and off (s); ``coach_until=None`` means until the end.
    switch_back_at : float, optional
        Fig. 7: switch back to the original pattern at this time (s).
    duration : float
        Length of the run (s).
    skeleton : SkeletonCoach, optional
        Give the gesture as a tracked skeleton through a calibration instead of as (o, d).
    """

    name: str = "custom"
    origin: tuple[float, ...] | None = None
    direction: tuple[float, ...] | None = None
    follow: float | None = None
    coach_from: float = 5.0
    coach_until: float | None = None
    switch_back_at: float | None = None
    duration: float = 40.0
    skeleton: SkeletonCoach | None = None
    description: str = ""


@dataclass
class RunRecord:
    """Every tick of a run (arrays over ticks) plus what the figures need to know."""

    robot: Robot
    case: CoachingCase
    parameters: EngineParameters
    dt: float
    omega: float
    t: np.ndarray
    phase: np.ndarray  # unwrapped
    q: np.ndarray
    x: np.ndarray  # end-effector, full 3-D
    coupling: np.ndarray  # |C_y|
    gate: np.ndarray
    origin: np.ndarray  # o per tick (task frame), NaN without a gesture
    direction: np.ndarray
    demonstration_path: np.ndarray  # (n, 3), the demonstration's mean period at phases 2 pi k / n
    learned_path: np.ndarray  # the learned pattern, same phases
    active_hand: list[str] = field(default_factory=list)
    imitation: object = None  # server.coaching.imitation.Imitation: the phase the demonstration was learned at


# --------------------------------------------------------------------------- named cases
def _talos_center(robot: Robot, demonstration: Demonstration) -> np.ndarray:
    return robot.ee_path(demonstration.positions).mean(axis=0)


def sensor_setup(robot: Robot, demonstration: Demonstration, seed: int = 0) -> tuple[Calibration, Calibration]:
    """A body tracker 2.5 m in front of the robot, facing it, and its calibration.

    Returns the true sensor-to-robot transform and the one fitted, as in the paper, from six
    point pairs (the coach's hand on the robot's end-effector) measured with 5 mm noise.
    """
    yaw = math.pi + 0.2  # looking back at the robot, slightly turned
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(0.1), -math.sin(0.1)], [0.0, math.sin(0.1), math.cos(0.1)]]
    )
    truth = Calibration(rotation, np.array([2.5, 0.3, 0.2]), 0.0, 0.0, 0)
    path = robot.ee_path(demonstration.positions)
    robot_points = path[:: max(1, path.shape[0] // 6)][:6]
    robot_points = np.vstack([robot_points, robot_points[:2] + [0.2, 0.1, -0.15]])  # not coplanar
    rng = np.random.default_rng(seed)
    sensor_points = (robot_points - truth.translation) @ rotation  # robot -> sensor: R^T (p - t)
    sensor_points = sensor_points + rng.normal(0.0, 0.005, sensor_points.shape)
    return truth, fit_rigid_transform(sensor_points, robot_points)


def named_cases(robot: Robot, demonstration: Demonstration | None = None) -> dict[str, CoachingCase]:
    """The paper's cases for ``robot``: Fig. 2-4 on planar3, Fig. 7 and 9 on talos_left_arm."""
    if robot.task_dim == 2:
        return {
            "push-in": CoachingCase("push-in", (1.8, -0.6), (0.0, 1.0), description="Fig. 2: circle pushed in"),
            "push-out": CoachingCase("push-out", (1.8, 0.8), (0.0, 1.0), description="Fig. 3: circle pushed out"),
            "follow": CoachingCase(
                "follow", follow=0.1, description="Fig. 4: o follows the end-effector, d to the centre"
            ),
        }
    demonstration = demonstration or default_demonstration(robot)
    center = _talos_center(robot, demonstration)
    truth, fitted = sensor_setup(robot, demonstration)
    push, pull = SkeletonCoach("right", truth, fitted), SkeletonCoach("left", truth, fitted, seed=1)
    radius = 0.1
    side = center + np.array([0.0, radius, 0.0])
    top, bottom = center + np.array([0.0, 0.0, radius]), center - np.array([0.0, 0.0, radius])

    def case(name, o, d, coach, text):
        return CoachingCase(name, tuple(o), tuple(d), duration=40.0, skeleton=coach, description=text)

    return {
        "xy-push": case(
            "xy-push", side + [0.04, 0.0, 0.0], (-1.0, 0.0, 0.0), push, "Fig. 9: pushed away from the coach (x-y)"
        ),
        "xy-pull": case(
            "xy-pull", side + [-0.04, 0.0, 0.0], (1.0, 0.0, 0.0), pull, "Fig. 9: pulled towards the coach (x-y)"
        ),
        "yz-push": case("yz-push", top + [0.0, 0.0, 0.04], (0.0, 0.0, -1.0), push, "Fig. 9: pushed down (y-z)"),
        "yz-pull": case("yz-pull", bottom + [0.0, 0.0, 0.04], (0.0, 0.0, -1.0), pull, "Fig. 9: pulled down (y-z)"),
        "timeline": replace(
            case(
                "timeline",
                side + [-0.04, 0.0, 0.0],
                (1.0, 0.0, 0.0),
                pull,
                "Fig. 7: coached from 5 s, stopped at 50 s, original back at 55 s",
            ),
            coach_until=50.0,
            switch_back_at=55.0,
            duration=65.0,
        ),
    }


def skeleton_for(
    coach: SkeletonCoach, origin: np.ndarray, direction: np.ndarray, xi: float, rng: np.random.Generator
) -> SkeletonGesture:
    """The tracked skeleton (sensor frame) of a hand that means (origin, direction) by eq. 18-21.

    The other hand hangs by the coach's side, farther from the robot's end-effector.
    """
    direction = direction / np.linalg.norm(direction)
    forearm = 0.25
    if coach.hand == "right":  # pushes: d = unit(wrist - elbow), o = wrist + xi d
        wrist = origin - xi * direction
        elbow = wrist - forearm * direction
    else:  # pulls: d = unit(elbow - wrist), o = wrist - xi d
        wrist = origin + xi * direction
        elbow = wrist + forearm * direction
    resting = coach.sensor_to_robot.apply(np.array([0.0, -0.3 if coach.hand == "right" else 0.3, -0.6]))
    hands = {
        coach.hand: (wrist, elbow),
        ("left" if coach.hand == "right" else "right"): (resting, resting + [0, 0, 0.25]),
    }

    def observed(point):  # robot frame -> sensor frame, with tracker noise
        rot, trans = coach.sensor_to_robot.rotation, coach.sensor_to_robot.translation
        return (np.asarray(point) - trans) @ rot + rng.normal(0.0, coach.noise_m, 3)

    return SkeletonGesture(
        left=Hand(observed(hands["left"][0]), observed(hands["left"][1])),
        right=Hand(observed(hands["right"][0]), observed(hands["right"][1])),
    )


# --------------------------------------------------------------------------- running
class _Coach:
    """The coach of a case tick by tick: the gesture held (kept while coaching is off) and the
    hand the tracker saw at each skeleton frame."""

    def __init__(self, robot: Robot, case: CoachingCase, parameters: EngineParameters, center: np.ndarray, dt: float):
        self.robot, self.case, self.parameters, self.center = robot, case, parameters, center
        skeleton = case.skeleton
        self.rng = np.random.default_rng(skeleton.seed if skeleton else 0)
        self.frame_ticks = max(1, int(round(1.0 / (skeleton.rate_hz * dt)))) if skeleton else 1
        self.gesture = None
        self.hands: list[str] = []

    def step(self, loop: CoachingLoop, k: int, coaching: bool) -> None:
        """Give ``loop`` the gesture of tick ``k`` while coaching, take it away once it stops."""
        if coaching:
            self.gesture = self._gesture(loop, k)
            loop.set_gesture(self.gesture)
            loop.coaching = True
        elif loop.gesture is not None:
            loop.set_gesture(None)
            loop.coaching = False

    def _gesture(self, loop: CoachingLoop, k: int):
        case = self.case
        if case.follow is not None:
            here = self.robot.kinematics(loop.dmp.y)[0]
            outward = (here - self.center) / max(np.linalg.norm(here - self.center), 1e-9)
            return point_gesture(here + case.follow * outward, -outward)
        if case.skeleton is not None:
            return self._tracked(loop) if k % self.frame_ticks == 0 or self.gesture is None else self.gesture
        return self.gesture if self.gesture is not None else point_gesture(case.origin, case.direction)

    def _tracked(self, loop: CoachingLoop):
        """The gesture read from a new skeleton frame, through the calibration."""
        coach, gesture_parameters = self.case.skeleton, self.parameters.gesture
        xi = gesture_parameters.xi_push if coach.hand == "right" else gesture_parameters.xi_pull
        skeleton = skeleton_for(coach, np.array(self.case.origin), np.array(self.case.direction), xi, self.rng)
        gesture = interpret_skeleton(
            skeleton, self.robot.ee_position(loop.dmp.y), gesture_parameters, coach.calibration
        )
        self.hands.append(gesture.active_hand)
        return gesture


class _Ticks:
    """The arrays of a run, filled one tick at a time; the phase unwrapped as it goes."""

    def __init__(self, robot: Robot, n: int):
        self.robot = robot
        self.t, self.phase, self.coupling, self.gate = (np.empty(n) for _ in range(4))
        self.q = np.empty((n, robot.n_joints))
        self.x = np.empty((n, 3))
        self.origin = np.full((n, robot.task_dim), np.nan)
        self.direction = np.full((n, robot.task_dim), np.nan)
        self.unwrapped = self.previous = 0.0

    def record(self, k: int, t: float, state, gesture) -> None:
        """Tick ``k`` at time ``t``: the loop's ``state`` after it and the ``gesture`` it held."""
        self.unwrapped += (state.phase - self.previous) % (2 * math.pi) if k else 0.0
        self.previous = state.phase
        self.t[k], self.phase[k] = t, self.unwrapped
        self.coupling[k], self.gate[k] = float(np.linalg.norm(state.coupling)), state.gate
        self.q[k] = state.q
        self.x[k] = self.robot.ee_position(state.q)
        if gesture is not None:
            self.origin[k], self.direction[k] = gesture.origin, gesture.direction


def run_case(
    robot: Robot,
    case: CoachingCase,
    parameters: EngineParameters | None = None,
    demonstration: Demonstration | None = None,
    progress: Callable[[float], None] | None = None,
) -> RunRecord:
    """Learn the demonstration, then run ``case`` for ``case.duration`` seconds of loop time.

    ``parameters`` default to the robot's coupling defaults (the paper's for its two robots).
    """
    parameters = parameters or EngineParameters(coupling=coupling_defaults(robot.name, robot.reach))
    demonstration = demonstration or default_demonstration(robot)
    loop = CoachingLoop.from_demonstration(robot, demonstration, parameters)
    learned_path = loop.path(360)
    demo_path = demonstration_path(robot, demonstration, loop.imitation, learned_path)
    dt = loop.dt
    n = int(round(case.duration / dt))
    coach = _Coach(robot, case, parameters, learned_path.mean(axis=0)[: robot.task_dim], dt)
    ticks = _Ticks(robot, n)
    coach_until = case.duration if case.coach_until is None else case.coach_until
    for k in range(n):
        t = k * dt
        if case.switch_back_at is not None and abs(t - case.switch_back_at) < dt / 2:
            loop.blend_weights(loop.original_weights)
        coach.step(loop, k, coaching=case.coach_from <= t < coach_until)
        ticks.record(k, t, loop.tick(), loop.gesture)
        if progress is not None and k % 500 == 0:
            progress(t / case.duration)
    return RunRecord(
        robot=robot,
        case=case,
        parameters=parameters,
        dt=dt,
        omega=loop.phase_source.omega,
        t=ticks.t,
        phase=ticks.phase,
        q=ticks.q,
        x=ticks.x,
        coupling=ticks.coupling,
        gate=ticks.gate,
        origin=ticks.origin,
        direction=ticks.direction,
        demonstration_path=demo_path,
        learned_path=learned_path,
        active_hand=coach.hands,
        imitation=loop.imitation,
    )


def demonstration_path(robot: Robot, demonstration: Demonstration, imitation, learned_path: np.ndarray) -> np.ndarray:
    """The demonstration's mean period, phase-aligned with ``learned_path`` (n, 3), phases 2 pi k / n.

    Every sample is placed at the phase it was learned at (``imitation``); its end-effector
    offset from the learned path at that phase is averaged in n phase bins, and the mean
    period is the learned path plus that mean offset. A one-period demonstration is thus
    compared sample by sample; a recording of several periods by its average period, so its
    sensor noise counts only as much as it survives averaging, and a drift of its mean counts.
    Bins no sample falls into take the offset interpolated from their neighbours.
    """
    n = learned_path.shape[0]
    phase = imitation.sample_phases(demonstration) % (2 * math.pi)
    grid = np.arange(n + 1) * (2 * math.pi / n)
    closed = np.vstack([learned_path, learned_path[:1]])
    learned_at_samples = np.column_stack([np.interp(phase, grid, closed[:, a]) for a in range(3)])
    offset = robot.ee_path(demonstration.positions) - learned_at_samples
    bins = np.rint(phase * n / (2 * math.pi)).astype(int) % n
    counts = np.bincount(bins, minlength=n)
    mean = np.column_stack([np.bincount(bins, offset[:, a], minlength=n) for a in range(3)])
    filled = counts > 0
    mean[filled] /= counts[filled, None]
    if not filled.all():
        centres = grid[:n]
        mean = np.column_stack(
            [np.interp(centres, centres[filled], mean[filled, a], period=2 * math.pi) for a in range(3)]
        )
    return learned_path + mean
