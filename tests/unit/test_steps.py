"""The step state machine (server/service/steps.py) against a fake store."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from server.models.robots import load_robot
from server.coaching.dmp import PeriodicDMP
from server.coaching.phase import FixedFrequency
from server.coaching.session import CoachingLoop
from server.service.steps import StepMachine
from server.wire.protocol import ProtocolError


class FakeStore:
    """The four store methods the machine uses, in memory; ``fail`` makes the next write raise."""

    def __init__(self):
        self.steps: dict[int, dict] = {}
        self.session: dict = {}
        self.fail = False

    def _write(self):
        if self.fail:
            self.fail = False
            raise OSError("disk full")

    def add_step(
        self, session_id, kind, weights_before, weights_after, started_at, finished_at, summary, **session_fields
    ):
        self._write()
        step_id = len(self.steps) + 1
        self.steps[step_id] = {"kind": kind, "before": weights_before, "after": weights_after, "undone": False}
        self.session.update(session_fields)
        return step_id

    def undo_step(self, step_id, session_id, coached_weights, **fields):
        self._write()
        self.steps[step_id]["undone"] = True
        self.session.update(coached_weights=coached_weights, **fields)

    def redo_step(self, step_id, session_id, coached_weights, **fields):
        self._write()
        self.steps[step_id]["undone"] = False
        self.session.update(coached_weights=coached_weights, **fields)

    def update_session(self, session_id, **fields):
        self._write()
        self.session.update(fields)


@pytest.fixture
def machine():
    robot = load_robot("planar3")
    loop = CoachingLoop(robot, PeriodicDMP(3), FixedFrequency(np.pi))
    loop.original_weights = loop.weights.copy()
    return StepMachine("s-1", loop, FakeStore(), threading.RLock(), behaviour_id="b-base")


def _coach(m: StepMachine, delta: float) -> dict:
    """A coaching step whose learning adds ``delta`` to every weight."""
    m.start()
    m.loop.dmp.weights += delta  # what the RLS would do while coaching
    return m.stop()


def test_a_coaching_step_is_stored_and_versioned(machine):
    assert machine.coaching == "off" and not machine.can_undo
    step = _coach(machine, 1.0)
    assert step["kind"] == "coaching"
    assert machine.store.steps[step["id"]]["after"] == machine.loop.weights.tolist()
    assert machine.behaviour_version == 1 and machine.can_undo and not machine.can_redo
    assert np.array_equal(machine.coached_weights, machine.loop.weights)


def test_pause_suspends_learning_inside_a_step(machine):
    machine.start()
    machine.pause()
    assert machine.coaching == "paused" and machine.loop.coaching is False
    machine.start()
    assert machine.loop.coaching is True
    machine.stop()
    assert len(machine.steps) == 1


def test_undo_then_redo_then_a_new_step_empties_the_redo_stack(machine):
    _coach(machine, 1.0)
    _coach(machine, 2.0)
    machine.undo()
    assert np.allclose(machine.loop.target_weights, 1.0)
    assert machine.can_redo
    machine.redo()
    assert np.allclose(machine.loop.target_weights, 3.0)
    assert machine.store.steps[2]["undone"] is False
    machine.undo()
    _coach(machine, 5.0)
    assert not machine.can_redo
    with pytest.raises(ProtocolError) as exc:
        machine.redo()
    assert exc.value.status == 409
    assert machine.behaviour_version == 6


def test_undoing_a_load_gives_back_the_behaviour_it_came_from(machine):
    machine.load(np.full((3, 25), 0.5), "b-loaded")
    assert machine.behaviour_id == "b-loaded" and machine.store.session["behaviour_id"] == "b-loaded"
    machine.undo()
    assert machine.behaviour_id == "b-base" and machine.store.session["behaviour_id"] == "b-base"
    machine.redo()
    assert machine.behaviour_id == "b-loaded"


def test_the_original_pattern_refuses_coaching_undo_and_redo(machine):
    _coach(machine, 1.0)
    machine.switch_pattern("original")
    assert np.allclose(machine.loop.target_weights, 0.0)
    for op in (machine.start, machine.undo, machine.redo):
        with pytest.raises(ProtocolError) as exc:
            op()
        assert exc.value.status == 409
    machine.switch_pattern("coached")
    assert np.allclose(machine.loop.target_weights, 1.0)


def test_a_step_that_cannot_be_stored_goes_on(machine):
    machine.start()
    machine.store.fail = True
    with pytest.raises(OSError):
        machine.stop()
    assert machine.coaching == "on" and machine.loop.coaching is True and not machine.steps
    machine.stop()
    assert len(machine.steps) == 1


def test_changes_need_coaching_off(machine):
    machine.start()
    for op in (machine.undo, lambda: machine.switch_pattern("original"), lambda: machine.load(np.zeros((3, 25)), "b")):
        with pytest.raises(ProtocolError) as exc:
            op()
        assert exc.value.status == 409
    with pytest.raises(ProtocolError):
        StepMachine("s", machine.loop, FakeStore(), threading.RLock()).stop()
