"""The bridge's cloud thread: a serialized subscription taken outside rclpy's executor (real rclpy)."""

from __future__ import annotations

import random
import threading
import time
import uuid

import pytest

from dlfo.wire import ros2
from dlfo_services.ros2_bridge import taker


@pytest.fixture
def context(ros, monkeypatch):
    """A context of its own on a random domain, localhost only (no other test's traffic)."""
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy = ros.rclpy
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=random.randint(120, 220),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    yield ctx
    ctx.try_shutdown()


def test_messages_are_taken_serialized_on_their_own_thread_and_a_failing_handler_does_not_stop_it(ros, context):
    from rclpy.serialization import deserialize_message

    assert taker.available()
    topic = "/t" + uuid.uuid4().hex[:8] + "/points"
    qos = ros2.qos_profile(ros, "sensor_data", 10)
    got: list[tuple[str, str]] = []  # (frame, thread name)
    errors: list[Exception] = []
    arrived = threading.Event()

    def on_message(raw: bytes) -> None:
        assert type(raw) is bytes
        msg = deserialize_message(raw, ros.PointCloud2)
        got.append((msg.header.frame_id, threading.current_thread().name))
        if msg.header.frame_id == "bad":
            raise ValueError("refused on purpose")
        if msg.header.frame_id == "last":
            arrived.set()

    take = taker.RawTaker(ros, context, "taker_test", ros.PointCloud2, topic, qos, on_message, on_error=errors.append)
    node = ros.rclpy.create_node("taker_test_pub", context=context)
    try:
        pub = node.create_publisher(ros.PointCloud2, topic, qos)
        msg = ros.PointCloud2()
        deadline = time.monotonic() + 20
        msg.header.frame_id = "probe"
        while not got and time.monotonic() < deadline:  # discovery
            pub.publish(msg)
            time.sleep(0.05)
        assert got, "no message was taken within 20 s"
        for frame in ("bad", "after", "last"):
            msg.header.frame_id = frame
            pub.publish(msg)
            time.sleep(0.05)
        assert arrived.wait(10), f"the messages after the failing one did not arrive: {got}"
        frames = [f for f, _ in got]
        assert frames[frames.index("bad"):] == ["bad", "after", "last"]
        assert {name for _, name in got} == {f"take:{topic}"}  # the taker's thread, not the caller's
        assert len(errors) == 1 and "refused on purpose" in str(errors[0])
        assert take.taken == len(got)
    finally:
        take.close()
        node.destroy_node()
    assert not take._thread.is_alive()
    with pytest.raises(Exception):  # noqa: B017 - rclpy raises InvalidHandle for a destroyed node
        take.node.get_name()


def test_a_bridge_handler_that_raises_is_reported_and_does_not_reach_the_executor():
    """An exception escaping a subscription callback would end rclpy's spin, and with it every
    ROS 2 subscription of the bridge: the bridge wraps each handler."""
    from types import SimpleNamespace

    from dlfo_services.ros2_bridge.bridge import Ros2Bridge

    diagnostics = []
    bridge = SimpleNamespace(names={"odom_topic": "/j100/platform/odom"},
                             bus=SimpleNamespace(diagnostic=lambda code, detail, key: diagnostics.append((code, key))))
    bridge._handler_failed = lambda key, exc: Ros2Bridge._handler_failed(bridge, key, exc)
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
