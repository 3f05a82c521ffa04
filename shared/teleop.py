"""Drive the robot by hand (``dlfo teleop``): keyboard, or a gamepad when one is connected.

Keys: ``w``/``s`` faster/slower forward, ``a``/``d`` turn left/right, space stops,
``q`` quits. A gamepad (through pygame's joystick API, ``pip install pygame``) maps its
left stick to forward speed and turn rate. The set-point (v [m/s], omega [rad/s]) is
turned into wheel-speed targets, and each tick into the robot's input: ``omega* - omega``
in velocity mode, a proportional wheel-speed loop in torque mode. Commands go out at the
control rate; when no wheel odometry arrives for ``collect.state_timeout_s`` the
command is zero. Record at the same time with ``dlfo record``, as the paper collected
its real-robot data with a joystick.
"""

from __future__ import annotations

import argparse
import logging
import os
import select
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from dlfo import messages as m
from dlfo import topics
from dlfo.bus import Bus
from dlfo.config import DlfoConfig
from dlfo.robot_params import DiffDriveGeometry
from dlfo.runtime import install_stop_handlers, setup_logging

log = logging.getLogger("dlfo.teleop")

SPEED_STEP_MPS = 0.1
TURN_STEP_RADPS = 0.2
#: Proportional gain of the torque-mode wheel-speed loop [N m s/rad].
TORQUE_GAIN = 0.8


@dataclass
class TeleopCore:
    """Set-point bookkeeping and the command law, free of terminals and buses."""

    max_speed_mps: float
    max_turn_radps: float = 1.5
    mode: str = "torque"
    limit: float = 10.0
    geometry: DiffDriveGeometry = field(default_factory=DiffDriveGeometry)
    v: float = 0.0
    omega: float = 0.0

    def key(self, ch: str) -> bool:
        """Apply one key; returns False when the user asked to quit."""
        if ch == "q":
            self.v = self.omega = 0.0
            return False
        step = {"w": (SPEED_STEP_MPS, 0.0), "s": (-SPEED_STEP_MPS, 0.0),
                "a": (0.0, TURN_STEP_RADPS), "d": (0.0, -TURN_STEP_RADPS)}.get(ch)
        if ch == " ":
            self.v = self.omega = 0.0
        elif step is not None:
            self.set(self.v + step[0], self.omega + step[1])
        return True

    def set(self, v: float, omega: float) -> None:
        self.v = float(np.clip(v, -self.max_speed_mps, self.max_speed_mps))
        self.omega = float(np.clip(omega, -self.max_turn_radps, self.max_turn_radps))

    def command(self, wheel_speeds: np.ndarray | None) -> np.ndarray:
        """(2,) input for this tick; zero without fresh wheel odometry."""
        if wheel_speeds is None:
            return np.zeros(2)
        target = np.array(self.geometry.body_to_wheel(self.v, self.omega))
        err = target - np.asarray(wheel_speeds, dtype=float)
        u = err if self.mode == "velocity" else TORQUE_GAIN * err
        return np.clip(u, -self.limit, self.limit)


def _gamepad():  # pragma: no cover - needs hardware
    try:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        import pygame

        pygame.init()
        pygame.joystick.init()
        if pygame.joystick.get_count() == 0:
            return None
        js = pygame.joystick.Joystick(0)
        js.init()
        log.info("gamepad: %s", js.get_name())
        return pygame, js
    except ImportError:
        return None


def cli_teleop(cfg: DlfoConfig, args: argparse.Namespace) -> int:  # pragma: no cover - interactive
    setup_logging("teleop")
    stop = threading.Event()
    install_stop_handlers(stop)
    core = TeleopCore(max_speed_mps=cfg.collect.max_speed_mps, mode=cfg.sim.input.mode,
                      limit=cfg.sim.input.command_limit())
    odom: dict = {"w": None, "t": 0.0}

    def on_odom(msg: m.WheelOdometry) -> None:
        odom["w"], odom["t"] = np.array([msg.left, msg.right]), time.monotonic()

    pad = _gamepad()
    tty = sys.stdin.isatty()
    if tty:
        import termios
        import tty as ttymod

        saved = termios.tcgetattr(sys.stdin)
        ttymod.setcbreak(sys.stdin)
    print("teleop: w/s speed, a/d turn, space stop, q quit", flush=True)
    try:
        with Bus(cfg.bus, "teleop") as bus:
            bus.subscribe(topics.WHEELS_ODOM, on_odom)
            pub = bus.publisher(topics.CMD_WHEELS)
            period = cfg.sim.physics.control_period_s
            while not stop.is_set():
                if tty and select.select([sys.stdin], [], [], 0)[0]:
                    if not core.key(sys.stdin.read(1)):
                        break
                if pad is not None:
                    pygame, js = pad
                    pygame.event.pump()
                    core.set(-js.get_axis(1) * core.max_speed_mps, -js.get_axis(0) * core.max_turn_radps)
                fresh = time.monotonic() - odom["t"] < cfg.collect.state_timeout_s
                u = core.command(odom["w"] if fresh else None)
                pub.put(m.WheelCommand(mode=core.mode, left=float(u[0]), right=float(u[1])))
                print(f"\rv={core.v:+.2f} m/s  omega={core.omega:+.2f} rad/s  u=({u[0]:+.2f}, {u[1]:+.2f})"
                      f"{'' if fresh else '  (no odometry: stopped)'}   ", end="", flush=True)
                stop.wait(period)
            pub.put(m.WheelCommand(mode=core.mode, left=0.0, right=0.0))
    finally:
        if tty:
            termios.tcsetattr(sys.stdin, termios.TCSADRAIN, saved)
        print()
    return 0
