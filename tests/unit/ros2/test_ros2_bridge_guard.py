"""The bridge's ROS 2 handlers: an exception in one is reported and never reaches rclpy's executor."""

from __future__ import annotations


def test_a_bridge_handler_that_raises_is_reported_and_does_not_reach_the_executor():
    """An exception escaping a subscription callback would end rclpy's spin, and with it every
    ROS 2 subscription of the bridge: the bridge wraps each handler."""
    from types import SimpleNamespace

    from dlfo_services.ros2_bridge.bridge import Ros2Bridge

    diagnostics = []
    bridge = SimpleNamespace(names={"odom_topic": "/j100/platform/odom"},
                             bus=SimpleNamespace(diagnostic=lambda code, detail, key: diagnostics.append((code, key))))
    seen = []

    def handler(msg):
        seen.append(msg)
        if msg == "bad":
            raise KeyError("no such field")

    run = Ros2Bridge._guarded(bridge, handler, "odom_topic")
    for msg in ("ok", "bad", "next"):
        run(msg)  # raises nothing
    assert seen == ["ok", "bad", "next"]
    assert diagnostics == [("handler_error", "/j100/platform/odom")]
