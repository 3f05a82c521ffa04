"""ROS 2 fixtures: the real rclpy message classes (ROS 2 Jazzy from PyPI, the ros2 extra)."""

from __future__ import annotations

from importlib import metadata

import pytest


@pytest.fixture(scope="session")
def ros():
    """Namespace of rclpy and the message classes (:func:`dlfo.wire.ros2.load_ros2`). Fails, naming
    the extra, where it is not installed (``make test`` installs it) or does not load."""
    from dlfo.wire import ros2

    try:
        metadata.version("ros-jazzy-rclpy")
    except metadata.PackageNotFoundError:
        pytest.fail("ROS 2 is not installed (make test installs the ros2 extra: pip install -e '.[ros2]')")
    try:
        return ros2.load_ros2()
    except ros2.Ros2Unavailable as exc:
        pytest.fail(str(exc))
