"""A serialized subscription taken on its own thread, outside rclpy's executor.

rclpy's Python executors rebuild a wait set over every entity of their nodes and run each
callback as a task on every wake-up; for a 360 KB cloud at 10 Hz that costs about 0.2-0.3 ms
of the bridge's delivery on a 2-core host (``dlfo bench ros2``). :class:`RawTaker` gives the
subscription a node of its own and waits on it alone with rcl's wait set, then takes every
waiting message serialized (``bytes``, CDR) and hands it to a callback on that thread.

rclpy has no public wait-set API in Python; the one its executors use
(``rclpy.impl.implementation_singleton.rclpy_implementation.WaitSet``) is taken when it is
there, and :func:`available` says whether it is, so that callers can fall back to the executor.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger("dlfo.ros2_bridge")

#: Longest wait before the thread looks at its stop flag [s].
POLL_S = 0.1


def _impl() -> Any | None:
    try:
        from rclpy.impl.implementation_singleton import rclpy_implementation
    except ImportError:
        return None
    return rclpy_implementation if hasattr(rclpy_implementation, "WaitSet") else None


def available() -> bool:
    """Whether this rclpy exposes the wait set that :class:`RawTaker` uses."""
    return _impl() is not None


class RawTaker:
    """Takes ``msg_type`` messages on ``topic`` serialized, on a thread of its own.

    ``on_message(raw: bytes)`` runs on that thread; an exception from it is logged and passed
    to ``on_error`` (when given), and taking goes on. :meth:`close` stops the thread and
    destroys the node; call it before the context shuts down.
    """

    def __init__(self, ros: Any, context: Any, node_name: str, msg_type: Any, topic: str, qos: Any,
                 on_message: Callable[[bytes], None], on_error: Callable[[Exception], None] | None = None) -> None:
        impl = _impl()
        if impl is None:
            raise RuntimeError("this rclpy has no wait set to take a subscription on its own thread")
        self._impl, self._context = impl, context
        self._on_message, self._on_error = on_message, on_error
        self.node = ros.rclpy.create_node(node_name, context=context)
        self.subscription = self.node.create_subscription(msg_type, topic, on_message, qos, raw=True)
        self.taken = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"take:{topic}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sub, ctx = self.subscription, self._context
        try:
            with sub.handle, ctx.handle:
                wait_set = self._impl.WaitSet(1, 0, 0, 0, 0, 0, ctx.handle)
                while not self._stop.is_set() and ctx.ok():
                    wait_set.clear_entities()
                    wait_set.add_subscription(sub.handle)
                    wait_set.wait(int(POLL_S * 1e9))
                    while not self._stop.is_set():
                        taken = sub.handle.take_message(sub.msg_type, True)
                        if taken is None:
                            break
                        self.taken += 1
                        self._deliver(taken[0])
        except Exception as exc:  # noqa: BLE001 - a context shut down under the wait, or an rcl error
            if ctx.ok() and not self._stop.is_set():
                log.exception("taking %s stopped: %r", sub.topic_name, exc)

    def _deliver(self, raw: bytes) -> None:
        try:
            self._on_message(raw)
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop the thread
            log.exception("handler for %s failed", self.subscription.topic_name)
            if self._on_error is not None:
                self._on_error(exc)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop taking, wait for the thread (at most ``timeout_s``) and destroy the node."""
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("the thread taking %s did not stop in %.1f s", self.subscription.topic_name, timeout_s)
            return  # destroying the node under a running wait would crash the process
        self.node.destroy_node()
