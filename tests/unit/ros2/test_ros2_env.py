"""The loader environment rclpy needs: without it rclpy does not load; the bridge's start-up
restarts the process with it set, once."""

from __future__ import annotations

import os
import subprocess
import sys
from importlib import metadata

import pytest


def _bare_env() -> dict[str, str]:
    """This environment without the ROS 2 variables, and with the start-up hook of the PyPI
    ROS 2 wheels (which restarts every Python of the venv with LD_LIBRARY_PATH) marked done."""
    env = {k: v for k, v in os.environ.items() if k not in ("LD_LIBRARY_PATH", "AMENT_PREFIX_PATH", "DLFO_ROS2_ENV")}
    env["_ROS_WHEELS_BOOTSTRAP_COMPLETE"] = "1"
    return env


def test_rclpy_loads_only_with_the_venv_libraries_and_the_bridge_sets_them():
    try:
        metadata.version("ros-jazzy-rclpy")
    except metadata.PackageNotFoundError:
        pytest.fail("ROS 2 is not installed (make test installs the ros2 extra: pip install -e '.[ros2]')")
    plain = subprocess.run([sys.executable, "-c", "import rclpy; rclpy.init()"], env=_bare_env(),
                           capture_output=True, text=True, timeout=60)
    assert plain.returncode != 0 and "cannot open shared object file" in plain.stderr
    probe = ("from dlfo.wire import ros2; ros2.ensure_ros2_env(); import os, rclpy; rclpy.init(); "
             "print(os.environ['DLFO_ROS2_ENV'], os.environ['AMENT_PREFIX_PATH'].split(os.pathsep)[0])")
    fixed = subprocess.run([sys.executable, "-c", probe], env=_bare_env(), capture_output=True, text=True, timeout=60)
    assert fixed.returncode == 0, fixed.stderr[-1500:]
    flag, prefix = fixed.stdout.split()
    assert flag == "1" and os.path.samefile(prefix, sys.prefix)
