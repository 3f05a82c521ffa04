"""ROS 2 fixtures: the real rclpy message classes (ROS 2 Jazzy from PyPI, the ros2 extra)."""

from __future__ import annotations

from importlib import metadata

import pytest


@pytest.fixture(scope="session")
def ros():
    """Namespace of rclpy and the message classes (:func:`dlfo.ros2.load_ros2`). Skipped only
    where the ros2 extra is not installed; an installed ROS 2 that does not load fails."""
    from dlfo import ros2

    try:
        metadata.version("ros-jazzy-rclpy")
    except metadata.PackageNotFoundError:
        pytest.skip("ROS 2 is not installed here (pip install -e '.[ros2]')")
    try:
        return ros2.load_ros2()
    except ros2.Ros2Unavailable as exc:
        pytest.fail(str(exc))
