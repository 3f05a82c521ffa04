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


def test_the_status_reports_each_cloud_s_stamp_age_and_the_bridge_s_own_work():
    """The medians over the last clouds, refreshed every CLOUD_TIMING_EVERY clouds: the age of a
    cloud's stamp when its callback ran, and the time from the callback to the bus."""
    import time
    from collections import deque
    from types import SimpleNamespace

    from dlfo_services.ros2_bridge.bridge import CLOUD_TIMING_EVERY, CLOUD_TIMING_WINDOW, Ros2Bridge

    info: dict = {}
    bridge = SimpleNamespace(cloud_timing=deque(maxlen=CLOUD_TIMING_WINDOW), pub_points=SimpleNamespace(sent=0),
                             bus=SimpleNamespace(info=info))
    for i in range(CLOUD_TIMING_EVERY):
        assert info == {}, f"reported after {i} clouds"
        bridge.pub_points.sent += 1  # the cloud was put on the bus
        arrived = time.time_ns() - 5_000_000  # the callback ran 5 ms ago
        Ros2Bridge._note_cloud(bridge, arrived, arrived - 2_000_000_000)  # on a cloud stamped 2 s before that
    assert info["cloud_stamp_age_ms_p50"] == 2000.0
    assert 5.0 <= info["cloud_work_ms_p50"] < 1000.0
