"""The batched engine (server/coaching/batch.py) computes exactly what CoachingLoop.tick does."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from server.models.demos import default_demonstration
from server.models.robots import load_robot
from server.coaching.batch import LoopBatch, batchable
from server.coaching.batch_state import DMP_ARRAYS
from server.coaching.gestures import PointGesture
from server.coaching.phase import AdaptiveFrequencyOscillator
from server.coaching.parameters import EngineParameters, LearningParameters
from server.coaching.session import CoachingLoop


@pytest.fixture(scope="module")
def planar_loop():
    robot = load_robot("planar3")
    return CoachingLoop.from_demonstration(robot, default_demonstration(robot), EngineParameters())


def _clone(loop, robot_name):
    # the twin gets its own robot instance (own Pinocchio data); everything else is copied
    return copy.deepcopy(loop, memo={id(loop.robot): load_robot(robot_name)})


def _prepare(batch: LoopBatch) -> None:
    """What the service's scheduler does before ``batch.step()``: every row ticks."""
    for s in range(batch.parameters.size):
        batch.arm(s)


def test_batched_ticks_equal_loop_ticks_bit_for_bit(planar_loop):
    reference = [_clone(planar_loop, "planar3") for _ in range(3)]
    batched = [_clone(planar_loop, "planar3") for _ in range(3)]
    gestures = [
        PointGesture(np.array([1.8, -0.6]), np.array([0.0, 1.0])),
        None,
        PointGesture(np.array([1.8, 0.8]), np.array([0.0, 1.0])),
    ]
    for loops in (reference, batched):
        for loop, g in zip(loops, gestures):
            loop.set_gesture(g)
        loops[0].coaching = True  # learns
        loops[2].coaching = False  # field only
    batch = LoopBatch(batched)
    for _ in range(1500):
        for loop in reference:
            loop.tick()
        _prepare(batch)
        batch.step()
    for s, (ref, got) in enumerate(zip(reference, batched)):
        assert np.array_equal(ref.dmp.y, got.dmp.y), s
        assert np.array_equal(ref.dmp.y_dot, got.dmp.y_dot), s
        assert np.array_equal(ref.weights, got.weights), s
        assert np.array_equal(ref.learner.covariance, got.learner.covariance), s
        assert ref.phase_source.phase == pytest.approx(batch.dmp.phase[s], abs=0.0)
        if gestures[s] is not None:
            assert np.array_equal(ref.state.coupling, batch.field.c_y[s]), s
            assert ref.state.gate == batch.field.gate[s], s
    # coaching changed the learning loop only
    assert not np.array_equal(batched[0].weights, planar_loop.weights)
    assert np.array_equal(batched[2].weights, planar_loop.weights)


def test_global_learner_loops_learn_in_a_batch(planar_loop):
    params = EngineParameters(learning=LearningParameters(learner="global"))
    robot = load_robot("planar3")
    loop = CoachingLoop.from_demonstration(robot, default_demonstration(robot), params)
    reference = _clone(loop, "planar3")
    batch = LoopBatch([loop])
    for twin in (loop, reference):
        twin.set_gesture(PointGesture(np.array([1.8, -0.6]), np.array([0.0, 1.0])))
        twin.coaching = True
    for _ in range(500):
        reference.tick()
        _prepare(batch)
        batch.step()
    assert np.array_equal(reference.weights, loop.weights)
    assert not np.array_equal(reference.weights, reference.original_weights)


def test_loops_keep_their_api_inside_a_batch_and_after_release(planar_loop):
    loops = [_clone(planar_loop, "planar3") for _ in range(2)]
    batch = LoopBatch(loops)
    new = loops[1].weights * 0.5
    loops[1].weights = new  # in place: the batch row changes
    assert np.array_equal(batch.dmp.weights[1], new)
    loops[0].reset_state(np.zeros(3))
    assert np.array_equal(batch.dmp.y[0], np.zeros(3))
    batch.release()
    batch.dmp.weights[1][:] = 0.0
    assert np.array_equal(loops[1].weights, new)  # its own array again


def _arrays(rows) -> dict:
    return {f.name: getattr(rows, f.name) for f in dataclasses.fields(rows)}


def test_the_kernels_get_contiguous_float64_rows_the_loops_view(planar_loop):
    loops = [_clone(planar_loop, "planar3") for _ in range(2)]
    batch = LoopBatch(loops)
    for rows in (batch.dmp, batch.field):
        for name, array in _arrays(rows).items():
            assert array.dtype == np.float64 and array.flags.c_contiguous, name
    for name, array in _arrays(batch.flags).items():
        assert array.dtype == np.bool_ and array.shape == (2,), name
    for s, loop in enumerate(loops):
        for name in DMP_ARRAYS:
            assert np.shares_memory(getattr(loop.dmp, name), getattr(batch.dmp, name)[s]), name
        assert np.shares_memory(loop.learner.covariance, batch.covariance[s])
        assert np.shares_memory(loop.state.coupling, batch.field.c_y[s])
    with pytest.raises(dataclasses.FrozenInstanceError):
        batch.parameters.dt = 0.001


def test_a_batch_refuses_what_it_cannot_step(planar_loop):
    adaptive = _clone(planar_loop, "planar3")
    adaptive.phase_source = AdaptiveFrequencyOscillator(3.0)
    assert not batchable(adaptive)
    with pytest.raises(ValueError):
        LoopBatch([adaptive])
    talos = load_robot("talos_left_arm")
    other = CoachingLoop.from_demonstration(talos, default_demonstration(talos), EngineParameters())
    with pytest.raises(ValueError):
        LoopBatch([_clone(planar_loop, "planar3"), other])
