"""The coaching loop on real Pinocchio models: imitation, the paper's scenarios, safety."""

import math

import numpy as np
import pytest

from server.models.demos import Demonstration, default_demonstration
from server.models.robots import load_robot
from server.coaching.coupling import GestureCouplingTerm
from server.coaching.dmp import DiscreteDMP
from server.coaching.gestures import GestureError, point_gesture
from server.coaching.learning import PerKernelRLS
from server.coaching.mapping import DampedJacobianMapping
from server.coaching.parameters import CouplingParameters, EngineParameters, LearningParameters
from server.coaching.session import CoachingLoop
from server.experiments.metrics import figures
from server.experiments.scenarios import named_cases, run_case


@pytest.fixture(scope="module")
def planar():
    return load_robot("planar3")


@pytest.fixture(scope="module")
def runs(planar):
    """The three planar cases of the paper, each run once for the module (40 s of loop time)."""
    cases = named_cases(planar)
    return {name: figures(run_case(planar, cases[name])) for name in ("push-in", "push-out", "follow")}


@pytest.mark.parametrize("learner, bound", [("per_kernel", 0.025), ("global", 0.0025)])
def test_imitation_error_on_the_planar_circle(planar, learner, bound):
    """At equal phase (200 phases, each exactly a demonstration sample): 2.0 cm and 1.7 mm measured."""
    loop = CoachingLoop.from_demonstration(
        planar, default_demonstration(planar), EngineParameters(learning=LearningParameters(learner=learner))
    )
    demo = default_demonstration(planar)
    learned = loop.path(200)
    index = np.arange(200) * demo.positions.shape[0] // 200
    reference = planar.ee_path(demo.positions[index])
    error = np.linalg.norm(learned - reference, axis=1).max()
    assert error < bound


def test_push_in_moves_the_path_along_d_locally_and_the_coupling_decays(runs):
    result = runs["push-in"]
    assert result["displacement_m"] > 0.2
    assert result["far_change_m"] < 0.25 * result["displacement_m"]
    assert result["coupling_decay"] < 0.1


def test_push_out_moves_the_path_along_d_and_far_points_move_less(runs):
    result = runs["push-out"]
    assert result["displacement_m"] > 0.2
    # at equal phase the far points also slide along the path; geometrically they stay put
    assert result["far_change_m"] < result["displacement_m"]
    assert result["far_path_deviation_m"] < 0.25 * result["displacement_m"]
    assert result["coupling_decay"] < 0.5


def test_follow_pulls_the_whole_circle_towards_its_centre(runs):
    result = runs["follow"]
    assert result["displacement_m"] > 0.2  # along d, which points at the centre
    assert result["far_change_m"] is None  # o travels with the hand: no phase is far from it


def test_follow_shrinks_the_circle(planar):
    record = run_case(planar, named_cases(planar)["follow"])
    center = np.array([1.8, 0.1])
    start = np.linalg.norm(record.x[:1000, :2] - center, axis=1).mean()
    end = np.linalg.norm(record.x[-1000:, :2] - center, axis=1).mean()
    assert end < 0.5 * start


def test_commands_stay_smooth(runs):
    for result in runs.values():
        assert math.isfinite(result["max_joint_jerk"]) and result["max_joint_jerk"] < 5e3


def test_first_command_continues_from_the_robot_state_and_converges_without_a_jump(planar):
    loop = CoachingLoop.from_demonstration(planar, default_demonstration(planar))
    pattern = loop.joint_cycle(100)
    q_robot = np.array([-0.3, 1.2, 0.4])
    loop.reset_state(q_robot)
    commands = np.array([loop.tick().q.copy() for _ in range(5000)])
    assert np.abs(commands[0] - q_robot).max() < 0.01  # one 2 ms step from where the robot is
    assert np.abs(np.diff(commands, axis=0)).max() < 0.05  # no jump on the way
    last = commands[-1000:]
    distance = np.min(np.linalg.norm(last[:, None, :] - pattern[None, :, :], axis=2), axis=1)
    assert distance.max() < 0.05  # on the learned pattern


def test_non_finite_gestures_are_refused_and_weights_untouched(planar):
    loop = CoachingLoop.from_demonstration(planar, default_demonstration(planar))
    before = loop.weights.copy()
    for o, d in (((np.nan, 0.0), (0.0, 1.0)), ((1.8, -0.6), (np.inf, 1.0)), ((1.8, -0.6), (0.0, 0.0))):
        with pytest.raises(GestureError):
            loop.set_gesture(point_gesture(o, d))
    with pytest.raises(GestureError):
        loop.set_gesture(point_gesture((1.8, -0.6, 0.0), (0.0, 1.0, 0.0)))  # 3-D for a planar task
    loop.coaching = True
    for _ in range(500):
        loop.tick()
    assert np.array_equal(loop.weights, before)
    with pytest.raises(ValueError):
        loop.weights = np.full_like(before, np.nan)
    with pytest.raises(ValueError):
        loop.reset_state([0.0, np.nan, 0.0])
    with pytest.raises(ValueError):
        loop.reset_state([0.0, 1.0, 0.0], [0.0, np.inf, 0.0])
    assert np.all(np.isfinite(loop.tick().q))
    assert np.array_equal(loop.weights, before)


def test_blended_switch_back_restores_the_original_pattern_smoothly(planar):
    loop = CoachingLoop.from_demonstration(planar, default_demonstration(planar))
    loop.set_gesture(point_gesture((1.8, -0.6), (0.0, 1.0)))
    loop.coaching = True
    for _ in range(5000):
        loop.tick()
    assert not np.allclose(loop.weights, loop.original_weights)
    loop.set_gesture(None)
    loop.blend_weights(loop.original_weights, 0.5)
    q = np.array([loop.tick().q.copy() for _ in range(1000)])
    assert not loop.blending
    assert np.allclose(loop.weights, loop.original_weights)
    jerk = np.abs(np.diff(q, n=3, axis=0)).max() / loop.dt**3
    assert jerk < 2e3


def test_oscillator_learns_a_recording_without_a_given_frequency(planar):
    demo = default_demonstration(planar)
    periods = 12
    positions = np.tile(demo.positions, (periods, 1))
    recording = Demonstration(np.arange(positions.shape[0]) * demo.dt, positions, frequency_hz=None, periodic=False)
    loop = CoachingLoop.from_demonstration(planar, recording)
    assert loop.phase_source.omega == pytest.approx(math.pi, rel=0.01)  # 0.5 Hz
    path = loop.path(200)
    reference = planar.ee_path(demo.positions)
    nearest = np.min(np.linalg.norm(path[:, None, :] - reference[None, :, :], axis=2), axis=1)
    assert nearest.max() < 0.06


def test_discrete_dmp_is_coached_the_same_way(planar):
    """Point-to-point: imitation by RLS, then the gesture field through J# as the RLS error."""
    dt, duration = 0.002, 2.0
    start, goal = np.array([-0.9, 1.6, 0.3]), np.array([-0.2, 1.0, -0.2])
    t = np.arange(0, duration, dt)
    s = t / duration
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5  # minimum jerk
    y_d = start + (goal - start) * blend[:, None]
    y_d_dot = np.gradient(y_d, dt, axis=0)
    y_d_ddot = np.gradient(y_d_dot, dt, axis=0)
    dmp = DiscreteDMP(3, duration)
    learner = PerKernelRLS(dmp.centers.shape[0], LearningParameters(forgetting_factor=1.0))

    def rollout(field=None):
        dmp.reset(start, goal)
        path = []
        for n in range(t.shape[0] + 500):
            x_phase = dmp.x
            dmp.step(dt)
            if field is not None:
                x, jacobian = planar.kinematics(dmp.y)
                c_y, _ = field.coupling_term(x, jacobian @ dmp.y_dot, origin, direction)
                learner.coach(dmp.weights, dmp.psi, mapping.coupling_to_joints(jacobian, c_y), x_phase)
            path.append(planar.ee_position(dmp.y)[:2])
        return np.array(path)

    for _ in range(3):  # imitation passes
        dmp.reset(start, goal)
        for n in range(t.shape[0]):
            target = dmp.imitation_target(y_d[n], y_d_dot[n], y_d_ddot[n], dmp.x)
            dmp.step(dt)
            learner.imitate(dmp.weights, dmp.psi, target, dmp.regressor_amplitude())
    before = rollout()
    reference = np.array([planar.ee_position(q)[:2] for q in y_d])
    assert np.linalg.norm(before[: t.shape[0]] - reference, axis=1).max() < 0.05
    middle = before[t.shape[0] // 2]
    origin = middle + np.array([0.0, -0.1])
    direction = np.array([0.0, 1.0])
    field = GestureCouplingTerm(CouplingParameters(gamma=100.0, eta=20.0, r_m=0.35, beta=-8 / math.pi))
    mapping = DampedJacobianMapping()
    for _ in range(8):
        rollout(field)
    after = rollout()
    i = int(np.argmin(np.linalg.norm(before - origin, axis=1)))
    assert (after[i] - before[i]) @ direction > 0.05  # moved along d near o
    assert np.linalg.norm(after[-1] - before[-1]) < 0.01  # still ends at the goal
