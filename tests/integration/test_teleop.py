"""``dlfo teleop`` as a person uses it: in a pseudo-terminal, keys typed one at a time and in
a burst, the screen read back, the robot's motion measured; against the simulator on the
bus (torque input) and against a ROS 2 robot through the bridge (the stand-in Jackal)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pexpect  # noqa: E402
import pytest

from dlfo.runtime.bus import Bus
from dlfo.wire import topics
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

LINE = re.compile(r"set v=([+-]\d+\.\d+) m/s w=([+-]\d+\.\d+) rad/s \| measured ([+-]\d+\.\d+) m/s")


class Screen:
    """A teleop process in a pseudo-terminal, and what its status line says."""

    def __init__(self, sets: list[str], env: dict | None = None):
        self.child = pexpect.spawn(sys.executable, ["-m", "dlfo.apps.cli", "teleop", *set_args(sets)], env=env,
                                   encoding="utf-8", timeout=30, dimensions=(24, 200))
        self.text = ""

    def read(self, wait_s: float = 0.3) -> str:
        """The newest status line on the screen (after reading for ``wait_s``)."""
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            try:
                self.text += self.child.read_nonblocking(65536, timeout=0.05)
            except pexpect.TIMEOUT:
                pass
        self.text = self.text[-20000:]
        lines = [seg for seg in self.text.split("\r") if "set v=" in seg]
        return lines[-1] if lines else ""

    def values(self) -> tuple[float, float, float]:
        match = LINE.search(self.read())
        assert match, f"no status line on the screen: {self.text[-300:]!r}"
        return float(match[1]), float(match[2]), float(match[3])

    def close(self) -> int:
        self.child.send("q")
        self.child.expect(pexpect.EOF, timeout=15)
        self.child.close()
        return self.child.exitstatus


def _speed(states) -> float:
    return float(np.mean([s.linear_velocity[0] for s in states[-10:]]))


def _drive_and_check(screen: Screen, bus: Bus, states: list, at_speed=None) -> None:
    wait_for(lambda: "odometry" in screen.read() and "Hz" in screen.read(), 60, what="live odometry on the screen")
    assert "no odometry" not in screen.read(0.5)
    for _ in range(5):  # one key at a time, as a person presses them
        screen.child.send("w")
        time.sleep(0.5)
    v_set, _w, _ = screen.values()
    assert v_set == pytest.approx(0.5)
    time.sleep(3.0)
    v_set, _w, v_meas = screen.values()
    # the screen's measured speed and the robot's true speed both settle on the set-point
    assert v_meas == pytest.approx(0.5, abs=0.03), screen.read()
    assert _speed(states) == pytest.approx(0.5, abs=0.03)
    screen.child.send("wwwww")  # five keys at once: all five count
    time.sleep(0.5)
    assert screen.values()[0] == pytest.approx(1.0)
    time.sleep(3.0)
    assert _speed(states) == pytest.approx(1.0, abs=0.05)
    if at_speed is not None:
        at_speed()
    screen.child.send(" ")
    time.sleep(3.0)
    assert screen.values()[0] == 0.0 and abs(_speed(states)) < 0.03


def test_teleop_drives_the_simulator_in_a_terminal(bus_sets, bus_cfg):
    sim = subprocess.Popen(dlfo_argv("run", "sim_robot", *set_args(bus_sets), "--set", "sim.world=empty"),
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    screen = None
    try:
        with Bus(bus_cfg.bus, "probe", liveliness=False, status=False) as bus:
            states: list = []
            bus.subscribe(topics.STATE_TRUTH, states.append)
            wait_for(lambda: states, 30, what="the simulator")
            screen = Screen(bus_sets)
            _drive_and_check(screen, bus, states)
            assert screen.close() == 0
            screen = None
    finally:
        if screen is not None:
            screen.child.terminate(force=True)
        stop_process(sim)


def test_teleop_drives_a_ros2_robot_through_the_bridge(bus_sets, bus_cfg):
    import uuid

    import rclpy  # noqa: F401 - the ros2 extra, installed by make test

    from tests.integration.test_ros2_bridge import ros2_test_env

    env = ros2_test_env()
    sets = bus_sets + [f"ros2_bridge.namespace=/tele{uuid.uuid4().hex[:8]}", "ros2_bridge.truth_topic=sim/ground_truth",
                       "sim.input.mode=velocity", "sim.world=empty"]
    procs = [subprocess.Popen([sys.executable, "-m", "dlfo_services.ros2_bridge.standin", *set_args(sets)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True),
             subprocess.Popen(dlfo_argv("run", "ros2_bridge", *set_args(sets)), env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)]
    screen = None
    try:
        with Bus(bus_cfg.bus, "probe", liveliness=False, status=False) as bus:
            states: list = []
            bus.subscribe(topics.STATE_TRUTH, states.append)
            wait_for(lambda: states, 60, what="the stand-in through the bridge")
            diags, bridge_status = [], []
            bus.subscribe(topics.DIAGNOSTICS, diags.append)
            bus.subscribe(topics.status_topic("ros2_bridge"), bridge_status.append)
            screen = Screen(sets, env=env)

            def emergency_stop():
                """The robot's e-stop while teleop still asks for 1 m/s: stopped and reported."""
                os.kill(procs[0].pid, signal.SIGUSR1)  # the stand-in's e-stop button
                wait_for(lambda: any(d.code == "emergency_stop" and d.source == "ros2_bridge" for d in diags), 10,
                         what="the bridge reporting the e-stop")
                wait_for(lambda: bridge_status and bridge_status[-1].info.get("estop") is True, 10,
                         what="estop in the bridge's status")
                time.sleep(2.5)
                assert abs(_speed(states)) < 0.05 and screen.values()[0] == pytest.approx(1.0)
                assert any(d.code == "estop_refused" for d in diags)
                os.kill(procs[0].pid, signal.SIGUSR1)  # released: teleop drives it again
                wait_for(lambda: _speed(states) > 0.9, 10, what="driving again after the e-stop")

            _drive_and_check(screen, bus, states, at_speed=emergency_stop)
            assert screen.close() == 0
            screen = None
    finally:
        if screen is not None:
            screen.child.terminate(force=True)
        for p in reversed(procs):
            stop_process(p)
