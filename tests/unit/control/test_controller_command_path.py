"""The controller service's path from a state to its command: the command goes out before
the guard window's bookkeeping, and the window still pairs every state with the command
sent for it (or with nothing), whatever path the tick takes."""

from __future__ import annotations

import math

import numpy as np

from dlfo.control import scalar as sc
from dlfo.geometry import quat_to_matrix
from dlfo.wire import messages as m
from dlfo.wire import topics

from .test_controller_guard_service import Loop


def test_scalar_quaternion_map_equals_numpy() -> None:
    rng = np.random.default_rng(0)
    for q in [*rng.normal(size=(50, 4)), np.array([1.0, 0, 0, 0]), np.array([0.0, 0, 0, 3.0])]:
        np.testing.assert_allclose(np.reshape(sc.quat_to_rotation(q.tolist()), (3, 3)),
                                   quat_to_matrix(q), rtol=1e-14, atol=1e-15)
    for bad in ([0.0, 0.0, 0.0, 0.0], [math.nan, 0.0, 0.0, 1.0], [math.inf, 0.0, 0.0, 0.0]):
        assert all(math.isnan(x) for x in sc.quat_to_rotation(bad))


def _spy(loop: Loop) -> list[str]:
    """Record the order of command publications and window updates."""
    events: list[str] = []
    pub, window = loop.ctl.pub_cmd, loop.ctl.guard.window
    put, add, note = pub.put, window.add_state, window.note_command
    pub.put = lambda msg: (events.append("cmd"), put(msg))[1]
    window.add_state = lambda *a: (events.append("state"), add(*a))[1]
    window.note_command = lambda u: (events.append("note"), note(u))[1]
    return events


def test_command_leaves_before_the_window_takes_the_state() -> None:
    loop = Loop()
    loop.run(5)
    events = _spy(loop)
    loop.run(30)
    assert events == ["cmd", "state", "note"] * 30
    data = loop.ctl.guard.window.snapshot()
    sent = np.array([[c.left, c.right] for c in loop.cmds])
    # every stored interval carries the command sent for its state
    np.testing.assert_allclose(data.u[-30:-1], sent[-30:-1])
    assert loop.ctl.guard.window.intervals >= 29


def test_bad_state_gets_a_stop_command_and_is_still_recorded() -> None:
    loop = Loop()
    loop.run(5)
    events = _spy(loop)
    bad = m.RobotState(stamp_ns=int(round(loop.t * 1e9)), position=np.zeros(3),
                       orientation=np.zeros(4))               # no rotation: the law refuses it
    loop.send(loop.ctl.state_topic, bad)
    assert events == ["cmd", "state", "note"]
    assert loop.cmds[-1].stop and loop.cmds[-1].left == 0.0
    assert loop.codes("control_error")


def test_inactive_controller_records_states_without_commands() -> None:
    loop = Loop()
    loop.run(3)
    loop.send(topics.CONTROLLER_COMMAND, m.ControllerCommand(action="deactivate"))
    events = _spy(loop)
    n = len(loop.cmds)
    loop.run(4)
    assert events == ["state"] * 4 and len(loop.cmds) == n


def test_timer_trigger_records_on_arrival() -> None:
    loop = Loop("controller.trigger=timer")
    events = _spy(loop)
    loop.send(loop.ctl.state_topic, loop.state())
    assert events == ["state"]          # no tick on arrival
    loop.ctl.tick()
    assert events == ["state", "cmd", "note"]
